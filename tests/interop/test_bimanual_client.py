"""One patchmon RemotePolicy driving both arms against the real LeRobot PolicyServer (a tiny
untrained bimanual ACT: state 14, action 14, cameras top / wrist_left / wrist_right).

(a) the joint policy's views get the server's chunks end to end, the ones lerobot's own
pipeline computes for the same observation, split per arm; (b) a 7-value or wrong-camera
layout is refused at reset, before anything streams, with the names; (c) where the features
cannot be checked here (a stale local copy of the config), the missing chunk's message says
what to look at — the real server's log shows the mismatch.
"""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from drivers.base import Observation
from patchmon.contracts import ARMS, ArmState
from patchmon.errors import ConfigError
from policies.lerobot.client import (
    RemotePolicy,
    RemotePolicyError,
    RemotePolicyOptions,
    remote_joint_policy,
)
from tests.interop.robot_clients import random_images, reference_chunk

REPLAN_EVERY = 5
TICKS = 11


def _images(hw: tuple[int, int], seed: int) -> dict[str, np.ndarray]:
    return random_images(hw, seed, ("top", "wrist_left", "wrist_right"))


def _options(act, **kw) -> RemotePolicyOptions:
    base = dict(
        policy_type="act",
        pretrained_name_or_path=str(act.path),
        actions_per_chunk=act.chunk_size,
        replan_every=REPLAN_EVERY,
        timeout_s=60.0,  # a busy 2-core machine; the test times nothing
        connect_timeout_s=120.0,
    )
    return RemotePolicyOptions(**{**base, **kw})


def _state(q: np.ndarray) -> ArmState:
    return ArmState(q=np.asarray(q, dtype=np.float64).copy(), tau=np.zeros(7), gripper_effort=0.0)


def test_one_remote_policy_drives_both_arms_with_the_real_servers_chunks(
    tiny_act_bimanual, policy_server, interop_figure
):
    act = tiny_act_bimanual
    hub = remote_joint_policy(policy_server.address, _options(act))
    rng = np.random.default_rng(3)
    q = {a: rng.uniform(-0.5, 0.5, 7) for a in ARMS}
    for a in ARMS:
        q[a][6] = 0.03
    hub.reset({a: _state(q[a]) for a in ARMS})  # features checked: they match
    sent, played, latency_ms = [], [], []
    try:
        for tick in range(TICKS):
            if tick == 7:
                hub.views["left"].pause()  # hold the left arm: the right keeps playing
            images = _images(act.image_hw, tick + 1)
            arms = {a: _state(q[a]) for a in ARMS}
            wrist = {a: images[f"wrist_{a}"] for a in ARMS}
            hub.observe_cell(Observation(tick, tick / 30, images["top"], wrist, arms))
            before = hub.replans
            t0 = time.perf_counter()
            ctxs = {a: v.step(_state(q[a])) for a, v in hub.views.items() if not v.paused}
            if hub.replans > before:
                latency_ms.append(1000 * (time.perf_counter() - t0))
                sent.append(({a: q[a].copy() for a in ARMS}, images))
                played.append({a: c.chunk.copy() for a, c in ctxs.items()})
            for a, c in ctxs.items():
                q[a] = np.asarray(c.chunk[c.chunk_step], dtype=np.float64)
    finally:
        hub.close()
    assert hub.planner.failures == 0, policy_server.log()[-3000:]
    assert len(sent) == 3  # ticks 0, 5 and 10 (at 10 only the right arm was stepped)
    assert (
        hub.views["left"].paused and hub.views["left"].context().chunk_step == 1
    )  # its last row: tick 6
    for (qs, imgs), chunks in zip(sent, played, strict=True):
        raw = {
            n: float(v)
            for n, v in zip(act.state_names, np.concatenate([qs["left"], qs["right"]]), strict=True)
        }
        raw.update(imgs)
        want = reference_chunk(act, raw, act.chunk_size)
        assert want.shape == (act.chunk_size, 14)
        for arm, chunk in chunks.items():
            part = want[:, :7] if arm == "left" else want[:, 7:]
            np.testing.assert_allclose(chunk, part, rtol=1e-4, atol=1e-5)
    assert not np.allclose(played[0]["right"], played[1]["right"])
    log = policy_server.log()
    assert log.count("connected and ready") == 1  # one session for both arms
    interop_figure("RemotePolicy (both arms) → PolicyServer: chunks received", len(played))
    interop_figure(
        "RemotePolicy (both arms) → PolicyServer: re-plan round trip, median",
        float(np.median(latency_ms)),
        "ms",
        note="tiny untrained bimanual ACT on CPU, 48x64 images, busy 2-core machine",
    )


def test_a_layout_that_does_not_match_the_policy_is_refused_before_streaming(
    tiny_act_bimanual, policy_server
):
    act = tiny_act_bimanual
    one = RemotePolicy("left", policy_server.address, _options(act))
    with pytest.raises(ConfigError) as err:
        one.reset(_state(np.zeros(7)))
    msg = str(err.value)
    assert "observation.state of shape [14], the layout sends 7 values" in msg
    assert "it needs wrist_left, wrist_right that the layout does not send" in msg
    assert "action of shape [14], the layout takes 7" in msg
    cams = {"top": "top", "wrist_left": "left", "wrist_right": "right"}
    hub = remote_joint_policy(policy_server.address, _options(act, cameras=cams))
    with pytest.raises(ConfigError, match="needs wrist_left, wrist_right that the layout"):
        hub.reset({a: _state(np.zeros(7)) for a in ARMS})
    assert "connected and ready" not in policy_server.log()  # nothing reached the server


def test_a_mismatch_the_client_cannot_see_points_at_the_servers_log(
    tiny_act_bimanual, start_policy_server, tmp_path
):
    act = tiny_act_bimanual
    server = start_policy_server(obs_queue_timeout=0.5)
    stale = dict(act.config_json)  # a local copy that says "one arm", the server has two
    stale["input_features"] = {
        "observation.state": {"type": "STATE", "shape": [7]},
        "observation.images.top": {"type": "VISUAL", "shape": [3, *act.image_hw]},
        "observation.images.wrist": {"type": "VISUAL", "shape": [3, *act.image_hw]},
    }
    stale["output_features"] = {"action": {"type": "ACTION", "shape": [7]}}
    copy = tmp_path / "config.json"
    copy.write_text(json.dumps(stale))
    h, w = act.image_hw
    img = np.zeros((h, w, 3), np.uint8)
    opts = _options(act, policy_config=str(copy), timeout_s=8.0)
    pol = RemotePolicy("left", server.address, opts, images=lambda: {"top": img, "wrist": img})
    pol.reset(_state(np.zeros(7)))  # the stale copy matches the layout: not refused here
    try:
        with pytest.raises(RemotePolicyError) as err:
            pol.step(_state(np.zeros(7)))
    finally:
        pol.close()
    msg = str(err.value)
    assert "sent no chunk for step 0" in msg or "did not answer" in msg
    assert "usual sign of a feature mismatch" in msg and "check the server's log" in msg
    log = server.log()
    assert "connected and ready" in log and "observation.images.wrist" in log, log[-3000:]
