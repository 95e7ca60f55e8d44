"""The checks against the real lerobot 0.6.1 (``make interop``; never part of ``make test``).

Every ``test_*.py`` here skips at collection, with the reason, unless ``lerobot`` is installed:
``make test``'s venv (Python 3.11) cannot have it, ``make interop``'s .venv-interop (Python 3.12)
does. Run one file by hand beside an existing lerobot venv::

    PYTHONPATH=. /path/to/py312-venv/bin/python -m pytest tests/interop/test_remote_policy.py

Shared fixtures (use them; do not build a second one):

- ``tiny_act_bimanual`` / ``tiny_act_one_arm`` (session): a real, untrained
  ``lerobot.policies.act`` ACTPolicy with tiny transformer dims, saved with its pre/post
  processors by ``save_pretrained`` into a tmp folder, ready for ``RemotePolicyConfig(
  pretrained_name_or_path=act.path)``. Bimanual: state 14, action 14 (``left_joint_1.pos`` …
  ``right_gripper.pos``), cameras ``top``, ``wrist_left``, ``wrist_right``; one arm: state 7,
  action 7, cameras ``top``, ``wrist``. Images are ``TINY_IMAGE_HW`` (h, w).
- ``policy_server`` (function) / ``start_policy_server`` (factory): a real LeRobot
  ``PolicyServer`` (``python -m lerobot.async_inference.policy_server``) in a subprocess on a
  free loopback port, ready (gRPC channel up) before the test starts, stopped after it;
  ``.address`` is ``"127.0.0.1:PORT"``, ``.log()`` its stdout + stderr so far.
- ``interop_figure`` (function): ``interop_figure("proxy added latency per chunk", 3.1, "ms")``
  records a figure that ``make interop`` prints at the end and writes to
  ``$PATCHMON_INTEROP_FIGURES`` (default ``out/interop/figures.json``).
"""

from __future__ import annotations

import importlib.util
import json
import os
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

HAVE_LEROBOT = importlib.util.find_spec("lerobot") is not None
SKIP_REASON = (
    "lerobot is not installed in this Python: the real-lerobot checks run with `make interop` "
    "(.venv-interop, Python 3.12, lerobot 0.6.1)"
)

BIMANUAL_STATE_NAMES = tuple(
    f"{arm}_{m}.pos"
    for arm in ("left", "right")
    for m in ("joint_1", "joint_2", "joint_3", "joint_4", "joint_5", "joint_6", "gripper")
)
ONE_ARM_STATE_NAMES = tuple(n.removeprefix("left_") for n in BIMANUAL_STATE_NAMES[:7])
BIMANUAL_CAMERAS = ("top", "wrist_left", "wrist_right")
ONE_ARM_CAMERAS = ("top", "wrist")
TINY_IMAGE_HW = (48, 64)
TINY_CHUNK = 10
SERVER_START_TIMEOUT_S = 120.0  # lerobot + torch import on a busy 2-core machine

_FIGURES: list[dict[str, Any]] = []


class _SkippedModule(pytest.Module):
    """A test file of this folder without lerobot: skipped at collection, nothing imported."""

    def collect(self):  # type: ignore[override]
        pytest.skip(f"{self.path.name}: {SKIP_REASON}")


def pytest_pycollect_makemodule(module_path: Path, parent: pytest.Collector) -> Any:
    if HAVE_LEROBOT or Path(__file__).parent not in module_path.parents:
        return None
    return _SkippedModule.from_parent(parent, path=module_path)


# --- the tiny ACTs ---------------------------------------------------------------------------


@dataclass(frozen=True)
class TinyACT:
    """A saved, untrained ACT: ``path`` is its pretrained folder (config.json, weights,
    policy_preprocessor.json, policy_postprocessor.json)."""

    path: Path
    state_names: tuple[str, ...]
    cameras: tuple[str, ...]
    image_hw: tuple[int, int]
    chunk_size: int

    @property
    def state_dim(self) -> int:
        return len(self.state_names)

    @property
    def action_dim(self) -> int:
        return len(self.state_names)

    @property
    def config_json(self) -> dict[str, Any]:
        return json.loads((self.path / "config.json").read_text())

    def lerobot_features(self) -> dict[str, dict[str, Any]]:
        """What a stock ``RobotClient`` sends as ``RemotePolicyConfig.lerobot_features`` for a
        robot with these motors and cameras (``map_robot_keys_to_lerobot_features``)."""
        from lerobot.utils.feature_utils import hw_to_dataset_features

        h, w = self.image_hw
        hw: dict[str, Any] = {n: float for n in self.state_names}
        hw.update({c: (h, w, 3) for c in self.cameras})
        return hw_to_dataset_features(hw, "observation", use_video=False)


def build_tiny_act(
    out: Path,
    state_names: tuple[str, ...],
    cameras: tuple[str, ...],
    *,
    image_hw: tuple[int, int] = TINY_IMAGE_HW,
    chunk_size: int = TINY_CHUNK,
    seed: int = 0,
) -> TinyACT:
    """Build and ``save_pretrained`` a real untrained ACTPolicy (seeded) with tiny dims."""
    import torch
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.act.modeling_act import ACTPolicy
    from lerobot.policies.factory import make_pre_post_processors

    h, w = image_hw
    n = len(state_names)
    inputs = {"observation.state": PolicyFeature(type=FeatureType.STATE, shape=(n,))}
    for cam in cameras:
        key = f"observation.images.{cam}"
        inputs[key] = PolicyFeature(type=FeatureType.VISUAL, shape=(3, h, w))
    cfg = ACTConfig(
        device="cpu",
        input_features=inputs,
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(n,))},
        chunk_size=chunk_size,
        n_action_steps=chunk_size,
        pretrained_backbone_weights=None,  # no download: a random resnet18
        dim_model=32,
        n_heads=2,
        dim_feedforward=64,
        n_encoder_layers=1,
        n_decoder_layers=1,
        use_vae=False,
        push_to_hub=False,
    )
    torch.manual_seed(seed)
    policy = ACTPolicy(cfg)
    policy.eval()
    # stats of a plausible arm: joint positions within ±1 rad, images in [0, 1]
    stats: dict[str, dict[str, torch.Tensor]] = {
        "observation.state": {"mean": torch.zeros(n), "std": torch.full((n,), 0.5)},
        "action": {"mean": torch.zeros(n), "std": torch.full((n,), 0.5)},
    }
    for cam in cameras:
        stats[f"observation.images.{cam}"] = {
            "mean": torch.full((3, 1, 1), 0.5),
            "std": torch.full((3, 1, 1), 0.25),
        }
    pre, post = make_pre_post_processors(cfg, dataset_stats=stats)
    out.mkdir(parents=True, exist_ok=True)
    policy.save_pretrained(out)
    pre.save_pretrained(out)
    post.save_pretrained(out)
    return TinyACT(out, tuple(state_names), tuple(cameras), (h, w), chunk_size)


@pytest.fixture(scope="session")
def tiny_act_bimanual(tmp_path_factory: pytest.TempPathFactory) -> TinyACT:
    """The tiny two-arm ACT: state 14, action 14, cameras top / wrist_left / wrist_right."""
    out = tmp_path_factory.mktemp("tiny_act_bimanual")
    return build_tiny_act(out, BIMANUAL_STATE_NAMES, BIMANUAL_CAMERAS)


@pytest.fixture(scope="session")
def tiny_act_one_arm(tmp_path_factory: pytest.TempPathFactory) -> TinyACT:
    """The tiny one-arm ACT: state 7, action 7, cameras top / wrist."""
    out = tmp_path_factory.mktemp("tiny_act_one_arm")
    return build_tiny_act(out, ONE_ARM_STATE_NAMES, ONE_ARM_CAMERAS, seed=1)


# --- the real PolicyServer -------------------------------------------------------------------


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class PolicyServerProcess:
    """A running ``lerobot.async_inference.policy_server`` subprocess."""

    host: str
    port: int
    log_path: Path
    proc: subprocess.Popen[bytes]
    args: list[str] = field(default_factory=list)

    @property
    def address(self) -> str:
        return f"{self.host}:{self.port}"

    def log(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path.exists() else ""

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self, timeout_s: float = 10.0) -> int:
        """SIGTERM, then SIGKILL after ``timeout_s``; returns the exit code."""
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=timeout_s)
        return self.proc.returncode


def _wait_ready(server: PolicyServerProcess, timeout_s: float) -> None:
    import grpc

    deadline = time.monotonic() + timeout_s
    with grpc.insecure_channel(server.address) as channel:
        while True:
            if not server.alive():
                raise RuntimeError(
                    f"lerobot's PolicyServer exited ({server.proc.returncode}) before it "
                    f"listened on {server.address}; its log:\n{server.log()[-4000:]}"
                )
            try:
                grpc.channel_ready_future(channel).result(timeout=1.0)
                return
            except grpc.FutureTimeoutError:
                if time.monotonic() > deadline:
                    raise RuntimeError(
                        f"lerobot's PolicyServer did not listen on {server.address} within "
                        f"{timeout_s:.0f} s; its log:\n{server.log()[-4000:]}"
                    ) from None


def launch_policy_server(
    log_path: Path,
    *,
    fps: int = 30,
    inference_latency: float = 0.0,
    obs_queue_timeout: float = 2.0,
    python: str = sys.executable,
) -> PolicyServerProcess:
    """Start ``python -m lerobot.async_inference.policy_server`` on a free loopback port (its
    output to ``log_path``) and return once it listens; the caller stops it."""
    port = free_port()
    args = [
        python,
        "-m",
        "lerobot.async_inference.policy_server",
        "--host=127.0.0.1",
        f"--port={port}",
        f"--fps={fps}",
        f"--inference_latency={inference_latency}",
        f"--obs_queue_timeout={obs_queue_timeout}",
    ]
    env = dict(os.environ, PYTHONUNBUFFERED="1", CUDA_VISIBLE_DEVICES="")
    with log_path.open("wb") as log:
        proc = subprocess.Popen(
            args, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env
        )
    server = PolicyServerProcess("127.0.0.1", port, log_path, proc, args)
    try:
        _wait_ready(server, SERVER_START_TIMEOUT_S)
    except BaseException:
        server.stop()
        raise
    return server


@pytest.fixture
def start_policy_server(
    tmp_path_factory: pytest.TempPathFactory,
) -> Iterator[Callable[..., PolicyServerProcess]]:
    """Factory: ``start_policy_server(fps=30, inference_latency=0.0, obs_queue_timeout=2.0)``
    starts a real PolicyServer and returns once it listens; every one started is stopped when
    the test ends."""
    started: list[PolicyServerProcess] = []

    def start(**kwargs: Any) -> PolicyServerProcess:
        log_path = tmp_path_factory.mktemp("policy_server") / "server.log"
        server = launch_policy_server(log_path, **kwargs)
        started.append(server)
        return server

    yield start
    for server in started:
        server.stop()


@pytest.fixture
def policy_server(start_policy_server: Callable[..., PolicyServerProcess]) -> PolicyServerProcess:
    """A real LeRobot PolicyServer with its default settings but no added latency."""
    return start_policy_server()


# --- figures ---------------------------------------------------------------------------------


@pytest.fixture
def interop_figure(request: pytest.FixtureRequest) -> Callable[..., None]:
    """``interop_figure(name, value, unit="", **detail)``: one figure for the summary."""

    def record(name: str, value: float, unit: str = "", **detail: Any) -> None:
        _FIGURES.append(
            {"test": request.node.nodeid, "name": name, "value": value, "unit": unit, **detail}
        )

    return record


def pytest_terminal_summary(terminalreporter: Any) -> None:
    if not _FIGURES:
        return
    terminalreporter.section("interop figures")
    for f in _FIGURES:
        terminalreporter.write_line(f"{f['name']}: {f['value']:g} {f['unit']}".rstrip())
    out = Path(os.environ.get("PATCHMON_INTEROP_FIGURES", "out/interop/figures.json"))
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(_FIGURES, indent=2) + "\n")
    terminalreporter.write_line(f"(written to {out})")
