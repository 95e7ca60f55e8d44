"""The real LeRobot ``RobotClient`` driving the stand-in robot ``SimLeRobot``: shared by the
interop tests (imported only where lerobot is installed: every test file here skips first).

RobotClient builds its robot with ``make_robot_from_config(config.robot)``; a third-party robot
is a registered ``RobotConfig`` subclass. This module registers :class:`PatchmonSimConfig`
(``--robot.type=patchmon_sim``) and :func:`robot_client_fixture` makes
``make_robot_from_config`` build a ``SimLeRobot`` for it (lerobot's own lookup searches modules
derived from the config's module path, which a test module cannot offer). Everything else —
the handshake, its feature mapping, the observation and action threads, the queue aggregation,
``send_action`` — is lerobot's code as shipped. :func:`run_client` runs one client as lerobot's
``async_client`` does, until it executed a number of actions; :func:`reference_chunk` is what
lerobot's own server pipeline computes for an observation (to compare patchmon's chunks with).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from lerobot.robots.config import RobotConfig

from drivers.sim.episode import EpisodeConfig
from drivers.sim.lerobot_robot import SimLeRobot

RUN_ACTIONS = 90
"""Actions a run waits for (3 s of the cell at 30 Hz)."""


@RobotConfig.register_subclass("patchmon_sim")
@dataclass(kw_only=True)
class PatchmonSimConfig(RobotConfig):
    """The stand-in robot as lerobot configures robots (``--robot.type=patchmon_sim``)."""

    arm: str | None = None
    """None: bimanual (``bi_*`` names); ``left`` / ``right``: one arm."""
    task: str = "both"
    scenario: str = "C1"
    seed: int = 1


def robot_client_fixture(monkeypatch, tmp_path):
    """lerobot's RobotClient module and the robots it built (a SimLeRobot per
    PatchmonSimConfig). A test file makes it its fixture:
    ``robot_client = pytest.fixture(robot_client_fixture, name="robot_client")``."""
    monkeypatch.chdir(tmp_path)  # lerobot's loggers write logs/ into the working directory
    from lerobot.async_inference import robot_client as rc

    built: list[SimLeRobot] = []
    original = rc.make_robot_from_config

    def make(config):
        if not isinstance(config, PatchmonSimConfig):
            return original(config)
        ep = EpisodeConfig(task=config.task, scenario=config.scenario, seed=config.seed)
        robot = SimLeRobot(ep, arm=config.arm, id=config.id)
        built.append(robot)
        return robot

    monkeypatch.setattr(rc, "make_robot_from_config", make)
    return rc, built


def run_client(
    rc,
    built: list[SimLeRobot],
    cfg,
    *,
    deadline_s: float,
    actions: int = RUN_ACTIONS,
    wrap_stub: Callable | None = None,
) -> dict:
    """One RobotClient of ``cfg`` (a RobotClientConfig) until it executed ``actions`` actions or
    ``deadline_s`` passed: whether it started, the actions executed, their rate after the
    first, and how far each arm moved. ``wrap_stub``: wraps the client's gRPC stub (to count
    or time its calls)."""
    client = rc.RobotClient(cfg)
    if wrap_stub is not None:
        client.stub = wrap_stub(client.stub)
    robot = built[-1]
    q0 = robot.joint_positions()
    if not client.start():
        client.stop()
        return {"started": False}
    receiver = threading.Thread(target=client.receive_actions, daemon=True)
    control = threading.Thread(target=client.control_loop, kwargs={"task": ""}, daemon=True)
    receiver.start()
    control.start()
    t0 = time.monotonic()
    first = None
    while robot.actions_sent < actions and time.monotonic() - t0 < deadline_s:
        if first is None and robot.actions_sent:
            first = (time.monotonic(), robot.actions_sent)
        time.sleep(0.05)
    t1, n = time.monotonic(), robot.actions_sent
    q1 = robot.joint_positions()
    client.shutdown_event.set()
    control.join(timeout=30)
    receiver.join(timeout=30)
    client.stop()
    rate = (n - first[1]) / (t1 - first[0]) if first and t1 > first[0] else 0.0
    moved = {a: float(abs(q1[a] - q0[a]).max()) for a in q0}
    return {"started": True, "actions": n, "rate": rate, "moved": moved}


def random_images(hw: tuple[int, int], seed: int, cams: tuple[str, ...]) -> dict:
    """One random (H, W, 3) uint8 image per camera name."""
    import numpy as np

    rng = np.random.default_rng(seed)
    h, w = hw
    return {c: rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for c in cams}


def reference_chunk(act, raw: dict, actions_per_chunk: int):
    """What lerobot's PolicyServer computes for the raw observation ``raw`` with the tiny ACT
    ``act`` (its ``_predict_action_chunk``): the chunk's rows (n, D) float64."""
    import numpy as np
    import torch
    from lerobot.async_inference.helpers import raw_observation_to_observation
    from lerobot.policies.act.modeling_act import ACTPolicy
    from lerobot.policies.factory import make_pre_post_processors

    policy = ACTPolicy.from_pretrained(str(act.path))
    cpu = {"device": "cpu"}
    pre, post = make_pre_post_processors(
        policy.config,
        pretrained_path=str(act.path),
        preprocessor_overrides={
            "device_processor": cpu,
            "rename_observations_processor": {"rename_map": {}},
        },
        postprocessor_overrides={"device_processor": cpu},
    )
    image_features = {k: v for k, v in policy.config.input_features.items() if "image" in k}
    obs = raw_observation_to_observation(raw, act.lerobot_features(), image_features)
    with torch.no_grad():
        chunk = policy.predict_action_chunk(pre(obs))[:, :actions_per_chunk, :]
        rows = [post(chunk[:, i, :]) for i in range(chunk.shape[1])]
    return torch.stack(rows, dim=1).squeeze(0).numpy().astype(np.float64)


__all__ = [
    "RUN_ACTIONS",
    "PatchmonSimConfig",
    "random_images",
    "reference_chunk",
    "robot_client_fixture",
    "run_client",
]
