"""patchmon's one-arm RemotePolicy against the real LeRobot PolicyServer (tiny one-arm ACT).

The chunks RemotePolicy plays must be the ones lerobot's own pipeline computes for the same
observation (``raw_observation_to_observation`` → preprocessor → ``predict_action_chunk`` →
postprocessor per row): a wrong state order, unit, camera key or image layout on patchmon's
side would change them.
"""

from __future__ import annotations

import time

import numpy as np

from patchmon.contracts import ArmState
from policies.lerobot.client import RemotePolicy, RemotePolicyOptions
from tests.interop.robot_clients import random_images, reference_chunk

REPLAN_EVERY = 5
TICKS = 12


def _images(hw: tuple[int, int], seed: int) -> dict[str, np.ndarray]:
    return random_images(hw, seed, ("top", "wrist"))


def test_one_arm_remote_policy_plays_the_real_servers_chunks(
    tiny_act_one_arm, policy_server, interop_figure
):
    act = tiny_act_one_arm
    current = {"images": _images(act.image_hw, 0)}
    options = RemotePolicyOptions(
        policy_type="act",
        pretrained_name_or_path=str(act.path),
        actions_per_chunk=act.chunk_size,
        replan_every=REPLAN_EVERY,
        timeout_s=60.0,  # a busy 2-core machine; the test times nothing
        connect_timeout_s=120.0,
    )
    policy = RemotePolicy("left", policy_server.address, options, images=lambda: current["images"])
    rng = np.random.default_rng(7)
    q = rng.uniform(-0.5, 0.5, 7)
    q[6] = 0.03  # gripper opening (m)
    policy.reset(ArmState(q=q.copy(), tau=np.zeros(7), gripper_effort=0.0))
    sent: list[tuple[np.ndarray, dict[str, np.ndarray]]] = []
    played: list[np.ndarray] = []
    latency_ms: list[float] = []
    try:
        for tick in range(TICKS):
            if tick % REPLAN_EVERY == 0:
                current["images"] = _images(act.image_hw, tick + 1)
                sent.append((q.copy(), dict(current["images"])))
            t0 = time.perf_counter()
            ctx = policy.step(ArmState(q=q.copy(), tau=np.zeros(7), gripper_effort=0.0))
            if tick % REPLAN_EVERY == 0:
                latency_ms.append(1000 * (time.perf_counter() - t0))
                assert ctx.chunk_step == 0
                played.append(np.asarray(ctx.chunk, dtype=np.float64).copy())
            else:
                assert ctx.chunk_step == tick % REPLAN_EVERY
            q = np.asarray(ctx.chunk[ctx.chunk_step], dtype=np.float64)  # the arm follows
    finally:
        policy.close()
    assert policy.replans == len(sent) == 3, policy_server.log()[-3000:]
    assert policy.failures == 0
    for (q_sent, imgs), chunk in zip(sent, played, strict=True):
        assert chunk.shape == (act.chunk_size, 7)
        assert np.all(np.isfinite(chunk))
        raw = {name: float(v) for name, v in zip(act.state_names, q_sent, strict=True)}
        raw.update(imgs)
        want = reference_chunk(act, raw, act.chunk_size)
        np.testing.assert_allclose(chunk, want, rtol=1e-4, atol=1e-5)
    # a different observation gives a different chunk: the server did not answer a constant
    assert not np.allclose(played[0], played[1])
    assert "Action chunk #" in policy_server.log()
    interop_figure("RemotePolicy → PolicyServer: chunks received (one-arm ACT)", len(played))
    interop_figure(
        "RemotePolicy → PolicyServer: first chunk (handshake + checkpoint load + inference)",
        latency_ms[0],
        "ms",
    )
    interop_figure(
        "RemotePolicy → PolicyServer: later re-plan round trip, median",
        float(np.median(latency_ms[1:])),
        "ms",
        note="tiny untrained ACT on CPU, 48x64 images; the machine's load included",
    )
