"""A bimanual run on the simulated cell: ONE remote policy drives both arms over LeRobot's
protocol (``patchmon policy serve``'s standard mode, ``patchmon-act:bimanual``: 14 values,
cameras top / wrist_left / wrist_right, real gRPC on loopback), the real PATCH monitor triggers
on a C4 hand in the right arm's path, and the router holds only the right arm while the left
keeps executing its rows of the joint chunk (real MuJoCo renders, the shipped ACT checkpoints
and the frozen encoder)."""

from __future__ import annotations

import os
from functools import lru_cache

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest
import torch

from backend.runtime.executor import HOLD_LAG_RAD, ExecutorConfig
from backend.runtime.session import run_sim_session
from drivers.sim.episode import EpisodeConfig
from patchmon.joint import ArmView
from policies.lerobot.config import RemoteCellPolicies
from policies.lerobot.sim_server import ActPolicies, serve

URI = "patchmon-act:bimanual"


@pytest.fixture(scope="module")
def server():
    from monitor.encoders import make_encoder

    torch.set_num_threads(1)
    srv, port, servicer = serve(
        "127.0.0.1", 0, act=ActPolicies(lru_cache(maxsize=None)(make_encoder))
    )
    yield f"127.0.0.1:{port}"
    srv.stop(0)
    servicer.close()


@pytest.mark.slow
def test_one_bimanual_remote_policy_patch_holds_only_the_blocked_arm(server):
    from monitor import make_monitor

    factory = RemoteCellPolicies(
        {"both": {"server": server, "pretrained_name_or_path": URI, "timeout_s": 30.0,
                  "connect_timeout_s": 60.0}}
    )  # fmt: skip
    cfg = EpisodeConfig(
        task="both", scenario="C4", target_arm="right", seed=5, seconds=7.0, policy="learned"
    )
    ticks = []
    res = run_sim_session(
        cfg,
        make_monitor("patch").with_config(belief_fill="memory"),
        policies=factory,
        executor=ExecutorConfig(approve_after_s=None),  # the operator never approves here
        on_tick=ticks.append,
    )
    assert res.scenario["target_arm"] == "right"
    assert factory.describe()["remote"]["both"]["arms"] == ["left", "right"]
    assert {t.frame.policy[a].policy_id for t in ticks for a in ("left", "right")} == {f"act:{URI}"}
    modes = [(t.decisions["left"].mode, t.decisions["right"].mode) for t in ticks]
    held = [i for i, (_, r) in enumerate(modes) if r != "run"]
    assert held, "PATCH never triggered on the right arm's hand"
    first = held[0]
    assert (
        modes[first][1] == "hold" and "monitor triggered" in ticks[first].decisions["right"].reason
    )
    assert all(m[0] == "run" for m in modes), "the left arm was held too"
    assert held == list(range(first, len(ticks)))  # right stays held (no approval)
    after = ticks[first + 1 :]
    assert len(after) >= 30
    # the right arm's chunk is preserved, not advancing; it does not move
    right = [t.frame.policy["right"] for t in after]
    assert all(c.paused for c in right) and len({c.chunk_step for c in right}) == 1
    # it is sent one target all along, within HOLD_LAG_RAD of where it was when held (the
    # learned arm may lag its targets); the policy may have been swinging it fast when the hand
    # came into view (its targets then lie far outside the joint limits, which clamp them), so
    # it comes to rest on that target first and then does not move
    sent_r = np.stack([t.actions["right"] for t in ticks[first:]])
    assert np.abs(sent_r - sent_r[0]).max() == 0.0
    q_held = ticks[first].frame.arms["right"].q
    assert np.abs(sent_r[0][:6] - q_held[:6]).max() <= HOLD_LAG_RAD + 1e-9
    q_r = np.stack([t.frame.arms["right"].q for t in after[10:]])  # 0.33 s to come to rest
    assert np.abs(q_r - q_r[0]).max() < HOLD_LAG_RAD
    # the left arm plays its rows of the joint chunk on, re-planned on schedule
    left = [t.frame.policy["left"] for t in after]
    assert not any(c.paused for c in left)
    steps = [c.chunk_step for c in left]
    assert steps.count(0) >= 2 and max(steps) == 9  # re-plans every 10 ticks
    q_l = np.stack([t.frame.arms["left"].q for t in after])
    assert np.linalg.norm(q_l[-1] - q_l[0]) > 0.05  # and it moved
    sent = [t.actions["left"] for t in after]
    assert not all(np.allclose(s, sent[0]) for s in sent)


def test_the_factory_builds_one_joint_policy_for_both_arms(server):
    from drivers.sim.sim_cell import SimCell

    factory = RemoteCellPolicies({"both": {"server": server, "pretrained_name_or_path": URI}})
    cfg = EpisodeConfig(task="both", scenario="C1", seed=1, seconds=1.0, render=False)
    with SimCell(cfg) as cell:
        pols = factory(cell)
    assert isinstance(pols["left"], ArmView) and pols["left"].hub is pols["right"].hub
    pols["left"].close()
    half = RemoteCellPolicies({"left": {"server": server, "policy_type": "act"}})
    with SimCell(cfg) as cell:
        pols = half(cell)
    assert pols["right"].policy_id == "idle" and pols["left"].arm == "left"
    pols["left"].close()
