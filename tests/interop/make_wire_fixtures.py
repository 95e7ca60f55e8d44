"""Capture tests/fixtures/lerobot_wire/ from the real lerobot 0.6.1 (never part of ``make test``).

Run in a Python 3.12 venv with ``lerobot[async,dataset]==0.6.1`` (``make interop-setup`` builds
one)::

    PYTHONPATH=. .venv-interop/bin/python tests/interop/make_wire_fixtures.py \\
        --out tests/fixtures/lerobot_wire

What runs: LeRobot's own ``RobotClient`` (unchanged) drives a small numpy stand-in of a ``bi_*``
robot (14 motors ``left_joint_1.pos`` … ``right_gripper.pos``, cameras ``top``, ``wrist_left``,
``wrist_right`` at 48×64) against LeRobot's own ``PolicyServer`` (a subprocess) serving the tiny
untrained bimanual ACT of tests/interop/conftest.py. Between them a recording tap forwards every
call unchanged and keeps the exact bytes on the wire:

- ``remote_policy_config.pkl``: ``PolicySetup.data`` (a pickled ``RemotePolicyConfig``);
- ``timed_observation.pkl``: the ``Observation`` stream of the first observation the server
  answered, joined (a pickled ``TimedObservation``, must_go);
- ``timed_actions.pkl``: ``Actions.data`` of that answer (a pickled ``list[TimedAction]``, torch
  tensors);
- ``act_config.json``: the tiny ACT's ``config.json`` (its input / output features);
- ``manifest.json``: versions, the robot's names and shapes, sizes and sha256 of each file.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import pickle
import shutil
import sys
import tempfile
import threading
import time
from concurrent import futures
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import grpc
import numpy as np
from lerobot.async_inference.configs import RobotClientConfig
from lerobot.async_inference.robot_client import RobotClient
from lerobot.robots.config import RobotConfig
from lerobot.robots.robot import Robot
from lerobot.transport import services_pb2_grpc

sys.path.insert(0, str(Path(__file__).resolve().parent))
from conftest import (  # noqa: E402  (the harness of this folder, not a package)
    BIMANUAL_CAMERAS,
    BIMANUAL_STATE_NAMES,
    TINY_IMAGE_HW,
    build_tiny_act,
    launch_policy_server,
)

TASK = "hand the cube from the left arm to the right"
ACTIONS_PER_CHUNK = 10


# --- the stand-in robot ----------------------------------------------------------------------


@RobotConfig.register_subclass("numpy_bimanual")
@dataclass
class NumpyBimanualConfig(RobotConfig):
    """A numpy stand-in of a LeRobot ``bi_*`` robot: 14 motors, three cameras."""

    height: int = TINY_IMAGE_HW[0]
    width: int = TINY_IMAGE_HW[1]
    seed: int = 0
    calibration_dir: Path | None = field(default_factory=lambda: Path(tempfile.mkdtemp()))


class NumpyBimanual(Robot):
    """Positions follow the actions sent; each camera is a fixed seeded image."""

    config_class = NumpyBimanualConfig
    name = "numpy_bimanual"

    def __init__(self, config: NumpyBimanualConfig) -> None:
        super().__init__(config)
        self.config = config
        rng = np.random.default_rng(config.seed)
        self.q = rng.uniform(-0.3, 0.3, len(BIMANUAL_STATE_NAMES))  # joints (rad)
        self.q[[6, 13]] = rng.uniform(0.02, 0.05, 2)  # grippers' opening (m)
        self.images = {
            c: rng.integers(0, 256, (config.height, config.width, 3), dtype=np.uint8)
            for c in BIMANUAL_CAMERAS
        }
        self.actions: list[dict[str, float]] = []
        self._connected = False

    @property
    def observation_features(self) -> dict:
        cams = {c: (self.config.height, self.config.width, 3) for c in BIMANUAL_CAMERAS}
        return {**{n: float for n in BIMANUAL_STATE_NAMES}, **cams}

    @property
    def action_features(self) -> dict:
        return {n: float for n in BIMANUAL_STATE_NAMES}

    @property
    def is_connected(self) -> bool:
        return self._connected

    def connect(self, calibrate: bool = True) -> None:
        self._connected = True

    @property
    def is_calibrated(self) -> bool:
        return True

    def calibrate(self) -> None:
        pass

    def configure(self) -> None:
        pass

    def get_observation(self) -> dict[str, Any]:
        pairs = zip(BIMANUAL_STATE_NAMES, self.q, strict=True)
        obs: dict[str, Any] = {n: float(v) for n, v in pairs}
        obs.update({c: img.copy() for c, img in self.images.items()})
        return obs

    def send_action(self, action: dict[str, float]) -> dict[str, float]:
        self.actions.append(dict(action))
        self.q = np.array([action[n] for n in BIMANUAL_STATE_NAMES], dtype=np.float64)
        return action

    def disconnect(self) -> None:
        self._connected = False


# --- the recording tap -----------------------------------------------------------------------


class Tap(services_pb2_grpc.AsyncInferenceServicer):
    """Forwards each AsyncInference call to ``upstream`` unchanged and keeps the payloads."""

    def __init__(self, upstream: str) -> None:
        self.channel = grpc.insecure_channel(upstream)
        self.stub = services_pb2_grpc.AsyncInferenceStub(self.channel)
        self.lock = threading.Lock()
        self.policy_setup: bytes | None = None
        self.observations: list[bytes] = []
        self.actions: list[bytes] = []

    def _forward(self, context: grpc.ServicerContext, call, *args):
        try:
            return call(*args)
        except grpc.RpcError as exc:
            context.abort(exc.code(), exc.details())

    def Ready(self, request, context):  # noqa: N802
        return self._forward(context, self.stub.Ready, request)

    def SendPolicyInstructions(self, request, context):  # noqa: N802
        with self.lock:
            self.policy_setup = bytes(request.data)
        return self._forward(context, self.stub.SendPolicyInstructions, request)

    def SendObservations(self, request_iterator, context):  # noqa: N802
        pieces = list(request_iterator)
        with self.lock:
            self.observations.append(b"".join(bytes(p.data) for p in pieces))
        return self._forward(context, self.stub.SendObservations, iter(pieces))

    def GetActions(self, request, context):  # noqa: N802
        reply = self._forward(context, self.stub.GetActions, request)
        if reply is not None and reply.data:
            with self.lock:
                self.actions.append(bytes(reply.data))
        return reply


def _sha256(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


def capture(out: Path, *, min_actions: int = 2 * ACTIONS_PER_CHUNK, timeout_s: float = 300.0):
    import lerobot
    import torch

    work = Path(tempfile.mkdtemp(prefix="lerobot_wire_"))
    act = build_tiny_act(work / "act", BIMANUAL_STATE_NAMES, BIMANUAL_CAMERAS)
    server = launch_policy_server(work / "server.log")
    tap = Tap(server.address)
    grpc_server = grpc.server(futures.ThreadPoolExecutor(max_workers=4))
    services_pb2_grpc.add_AsyncInferenceServicer_to_server(tap, grpc_server)
    tap_port = grpc_server.add_insecure_port("127.0.0.1:0")
    grpc_server.start()
    try:
        cfg = RobotClientConfig(
            policy_type="act",
            pretrained_name_or_path=str(act.path),
            robot=NumpyBimanualConfig(),
            actions_per_chunk=ACTIONS_PER_CHUNK,
            task=TASK,
            server_address=f"127.0.0.1:{tap_port}",
            policy_device="cpu",
            fps=30,
        )
        client = RobotClient(cfg)
        robot: NumpyBimanual = client.robot  # type: ignore[assignment]
        if not client.start():
            raise SystemExit(f"RobotClient did not connect; server log:\n{server.log()[-3000:]}")
        receiver = threading.Thread(target=client.receive_actions, daemon=True)
        loop = threading.Thread(target=client.control_loop, kwargs={"task": TASK}, daemon=True)
        receiver.start()
        loop.start()
        deadline = time.monotonic() + timeout_s
        while len(robot.actions) < min_actions or not tap.actions:
            if time.monotonic() > deadline:
                client.stop()
                raise SystemExit(
                    f"only {len(robot.actions)} actions ran in {timeout_s:.0f} s; server log:\n"
                    f"{server.log()[-3000:]}"
                )
            time.sleep(0.05)
        client.stop()
        loop.join(timeout=10)
        receiver.join(timeout=10)
    finally:
        grpc_server.stop(grace=None)
        tap.channel.close()
        server.stop()

    actions_bytes = tap.actions[0]
    chunk = pickle.loads(actions_bytes)  # nosec: our own capture, read by the real lerobot
    t0 = chunk[0].get_timestep()
    obs_bytes = next(
        b
        for b in tap.observations
        if (o := pickle.loads(b)).get_timestep() == t0 and o.must_go  # nosec
    )
    assert tap.policy_setup is not None
    out.mkdir(parents=True, exist_ok=True)
    files = {
        "remote_policy_config.pkl": tap.policy_setup,
        "timed_observation.pkl": obs_bytes,
        "timed_actions.pkl": actions_bytes,
    }
    for name, data in files.items():
        (out / name).write_bytes(data)
    shutil.copyfile(act.path / "config.json", out / "act_config.json")
    obs = pickle.loads(obs_bytes)  # nosec
    manifest = {
        "made_by": "tests/interop/make_wire_fixtures.py",
        "lerobot": lerobot.__version__,
        "torch": torch.__version__,
        "numpy": np.__version__,
        "python": sys.version.split()[0],
        "robot": "numpy stand-in of a bi_* robot (RobotClient unchanged)",
        "policy_type": "act",
        "actions_per_chunk": ACTIONS_PER_CHUNK,
        "task": TASK,
        "state_names": list(BIMANUAL_STATE_NAMES),
        "cameras": {c: list(obs.get_observation()[c].shape) for c in BIMANUAL_CAMERAS},
        "observation_timestep": t0,
        "chunk_timesteps": [a.get_timestep() for a in chunk],
        "actions_executed": len(robot.actions),
        "observations_sent": len(tap.observations),
        "chunks_received": len(tap.actions),
        "files": {
            p.name: {"bytes": p.stat().st_size, "sha256": _sha256(p)}
            for p in sorted(out.iterdir())
            if p.name != "manifest.json" and p.name != "README.md"
        },
    }
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
    shutil.rmtree(work, ignore_errors=True)
    return manifest


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("tests/fixtures/lerobot_wire"))
    args = ap.parse_args()
    m = capture(args.out)
    print(
        f"wrote {args.out}: {m['observations_sent']} observations sent, "
        f"{m['chunks_received']} chunks, {m['actions_executed']} actions executed by the robot"
    )


if __name__ == "__main__":
    main()
