"""The streaming PatchMonitor: signals, fail-safe holds, checkpoints, replay.

Real encoder (the pretrained EfficientNet-Lite0), real sim frames; the latent dynamics is a
tiny untrained network here (the benchmark evaluates trained ones), so these tests check the
plumbing and the fail-safe contract, not detection quality.
"""

from __future__ import annotations

import csv
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from drivers.sim.episode import EpisodeConfig, run_episode
from monitor.dynamics import DynamicsConfig, LatentDynamics
from monitor.encoders import make_encoder
from monitor.equations import LatchConfig
from monitor.patch import RETIRED_SETTINGS, Calibration, PatchConfig, PatchMonitor, PredictionMemo
from patchmon.contracts import ARMS, ArmState, Frame
from patchmon.errors import ConfigError, FrozenError


@pytest.fixture(scope="module")
def frames():
    out = []
    run_episode(EpisodeConfig(scenario="C1", seed=4, seconds=0.7), lambda f, t: out.append(f))
    return out


@pytest.fixture(scope="module")
def encoder():
    return make_encoder("effnet")


def _monitor(cell, encoder, **cfg):
    torch.manual_seed(0)
    dc = DynamicsConfig.light(hidden=32, n_res=1)
    models = {arm: LatentDynamics(dc) for arm in ARMS}
    cal = {arm: Calibration(2.0, 0.5) for arm in ARMS}
    return PatchMonitor(cell, PatchConfig(**cfg), encoder, models, cal)


def test_signals_for_both_arms_with_maps_and_audit(cell, encoder, frames):
    mon = _monitor(cell, encoder)
    for f in frames[:6]:
        sigs = mon.step(f)
    assert set(sigs) == set(ARMS)
    for arm, s in sigs.items():
        assert not s.failsafe and s.reason == ""
        assert s.policy_id == frames[5].policy[arm].policy_id
        for m in (s.e, s.X, s.S, s.P, s.R_bar):
            assert m.shape == (16, 16) and np.all(np.isfinite(m))
        assert 0 <= s.rho <= 1 and s.tau_innov == 2.0
        assert s.corridor_count == int((s.P > 0.5).sum()) and s.corridor_count > 0
        assert s.region.dtype == bool
    # the self-motion support covers both arms' bodies (shared top view)
    assert sigs["left"].S.sum() == pytest.approx(sigs["right"].S.sum())
    stages = {"encode", "dynamics", "geometry", "evidence"}
    assert set(mon.timings) == (stages | {"geometry_beside"} if mon.lanes() == 2 else stages)


def test_two_lanes_decide_as_one_lane(cell, encoder, frames):
    """With two threads the tick runs on two lanes (encoder halves, geometry beside it, the two
    arms' F_θ side by side — one-thread ONNX Runtime sessions on a worker thread and this
    one); with one lane everything runs in turn. Same inputs, same numbers: every map and
    score of both arms agrees to float tolerance on every tick (the encoder's batch of three
    becomes calls of one image, which only reorders float sums)."""
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        two, one = _monitor(cell, encoder), _monitor(cell, encoder)
        one.max_lanes = 1
        assert two.lanes() == 2 and one.lanes() == 1
        for f in frames[:8]:
            a, b = two.step(f), one.step(f)
            for arm in ARMS:
                assert not a[arm].failsafe and not b[arm].failsafe
                for m in ("e", "X", "S", "P", "R_bar"):
                    np.testing.assert_allclose(
                        getattr(a[arm], m), getattr(b[arm], m), rtol=1e-4, atol=1e-4
                    )
                assert a[arm].rho == pytest.approx(b[arm].rho, abs=1e-5)
                assert a[arm].y == b[arm].y
        assert two.timings["geometry_beside"] > 0 and "geometry_beside" not in one.timings
        torch.set_num_threads(1)
        assert two.lanes() == 1  # one thread: one lane, whatever max_lanes says
    finally:
        torch.set_num_threads(before)


def test_two_lanes_decide_as_one_lane_with_wrists_at_128(cell, frames, tmp_path):
    """Quarter-size wrist views split the lanes as top | both wrists (the sizes' pixels
    balance); the numbers stay those of one lane."""
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        enc = make_encoder("effnet", wrist_size=128)
        two, one = _monitor(cell, enc), _monitor(cell, enc)
        one.max_lanes = 1
        assert two.lanes() == 2
        for f in frames[:6]:
            a, b = two.step(f), one.step(f)
            for arm in ARMS:
                assert not a[arm].failsafe
                np.testing.assert_allclose(a[arm].e, b[arm].e, rtol=1e-4, atol=1e-4)
                assert a[arm].rho == pytest.approx(b[arm].rho, abs=1e-5)
        # the checkpoint keeps the size it was built with, whatever the setting says now
        two.save(tmp_path / "w128.pt")
        back = PatchMonitor.from_checkpoint(tmp_path / "w128.pt")
        assert back.encoder.wrist_size == 128 and back.encoder.spec() == enc.spec()
    finally:
        torch.set_num_threads(before)


def test_a_lane_error_fails_safe_and_leaves_no_call_running(cell, encoder, frames):
    """An exception on the worker lane reaches the tick (both arms hold, the reason says why)
    and the next tick runs normally: the lane was waited for, nothing is left half-done."""
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        mon = _monitor(cell, encoder)
        real = mon.encoder.encode
        calls = []

        def flaky(images, **kw):
            calls.append(len(images))
            if len(calls) == 1:  # whichever half of the images runs first
                raise RuntimeError("lane exploded")
            return real(images, **kw)

        mon.encoder = _Wrapped(encoder, flaky)
        sigs = mon.step(frames[0])
        assert all(s.failsafe and "lane exploded" in s.reason for s in sigs.values())
        sigs = mon.step(frames[1])
        assert not any(s.failsafe for s in sigs.values())
    finally:
        torch.set_num_threads(before)


class _Wrapped:
    """``encoder`` with its ``encode`` replaced (runtime and spec as the real one)."""

    def __init__(self, encoder, encode):
        self._enc, self.encode = encoder, encode

    def __getattr__(self, name):
        return getattr(self._enc, name)


def _with_arm(f: Frame, arm: str, **kw) -> Frame:
    arms = dict(f.arms)
    st = arms[arm]
    arms[arm] = ArmState(
        kw.get("q", st.q), kw.get("tau", st.tau), kw.get("gripper_effort", st.gripper_effort)
    )
    return Frame(f.seq, f.t, f.top, f.wrist, arms, f.policy)


def test_nan_joint_state_fails_safe_for_that_arm(cell, encoder, frames):
    mon = _monitor(cell, encoder)
    mon.step(frames[0])
    q = frames[1].arms["left"].q.copy()
    q[2] = np.nan
    sigs = mon.step(_with_arm(frames[1], "left", q=q))
    assert sigs["left"].y and sigs["left"].failsafe and "non-finite" in sigs["left"].reason
    assert not sigs["right"].failsafe


def test_missing_images_fail_safe(cell, encoder, frames):
    mon = _monitor(cell, encoder)
    f = frames[2]
    no_top = Frame(f.seq, f.t, None, f.wrist, f.arms, f.policy)
    sigs = mon.step(no_top)
    assert all(s.y and s.failsafe for s in sigs.values())
    assert "camera 'top' returned no frame" in sigs["left"].reason
    no_wrist = Frame(f.seq, f.t, f.top, {"left": f.wrist["left"], "right": None}, f.arms, f.policy)
    sigs = mon.step(no_wrist)
    assert sigs["right"].failsafe and "wrist_right" in sigs["right"].reason
    assert not sigs["left"].failsafe


def test_internal_error_holds_instead_of_raising(cell, encoder, frames):
    mon = _monitor(cell, encoder)

    class Broken:
        input_size = wrist_size = 256

        def encode(self, images):
            raise RuntimeError("encoder exploded")

        def spec(self):  # pragma: no cover - not reached
            raise NotImplementedError

    mon.encoder = Broken()
    sigs = mon.step(frames[0])
    assert all(s.y and s.failsafe and "encoder exploded" in s.reason for s in sigs.values())


def test_checkpoint_round_trip_gives_the_same_signals(cell, encoder, frames, tmp_path):
    mon = _monitor(cell, encoder)
    path = tmp_path / "patch.pt"
    mon.save(path)
    back = PatchMonitor.from_checkpoint(path)
    assert back.config == mon.config and back.calibration == mon.calibration
    for f in frames[:5]:
        a, b = mon.step(f), back.step(f)
    for arm in ARMS:
        np.testing.assert_allclose(a[arm].e, b[arm].e, rtol=1e-5, atol=1e-5)
        assert a[arm].rho == pytest.approx(b[arm].rho, abs=1e-6)


class _Payload:
    """Any pickled object: a weights-only load must refuse to build it."""

    def __reduce__(self):
        return (print, ("this ran while loading a checkpoint",))


def test_not_a_checkpoint_is_a_clear_error(tmp_path, cell, encoder):
    from monitor.base import load_monitor
    from patchmon.errors import CheckpointError, PatchmonError

    bad = tmp_path / "x.pt"
    bad.write_text("nope")
    with pytest.raises(CheckpointError, match="not a readable patchmon checkpoint"):
        PatchMonitor.from_checkpoint(bad)
    with pytest.raises(CheckpointError, match="not found"):
        PatchMonitor.from_checkpoint(tmp_path / "missing.pt")
    with pytest.raises(CheckpointError, match="directory"):
        PatchMonitor.from_checkpoint(tmp_path)
    noise = tmp_path / "noise.pt"
    noise.write_bytes(np.random.default_rng(0).bytes(4096))
    with pytest.raises(CheckpointError):
        load_monitor(noise)
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(3)}, other)  # a torch file of another kind
    with pytest.raises(CheckpointError, match="not a patchmon monitor checkpoint"):
        PatchMonitor.from_checkpoint(other)
    wrong = tmp_path / "wrong.pt"
    torch.save({"format": "someone.else/3"}, wrong)
    with pytest.raises(CheckpointError, match="someone.else/3"):
        load_monitor(wrong)
    with pytest.raises(CheckpointError, match="not a PATCH checkpoint"):
        PatchMonitor.from_checkpoint(wrong)
    evil = tmp_path / "evil.pt"
    torch.save({"format": "patchmon.patch/1", "x": _Payload()}, evil)
    with pytest.raises(CheckpointError):  # weights_only: nothing is unpickled
        PatchMonitor.from_checkpoint(evil)
    assert issubclass(CheckpointError, PatchmonError)


def test_signals_carry_seq_t_name_and_latch_state(cell, encoder, frames, tmp_path):
    from monitor.base import load_monitor

    mon = _monitor(cell, encoder)
    sigs = [mon.step(f) for f in frames[:4]]
    for f, s in zip(frames, sigs, strict=False):
        for arm in ARMS:
            assert s[arm].seq == f.seq and s[arm].t == f.t and s[arm].monitor == "patch"
            assert s[arm].latch.n_on == mon.config.latch.n_on
            assert s[arm].latch.n_off == mon.config.latch.n_off
            assert s[arm].threshold == mon.config.latch.rho_on
    bad = mon.step(replace(frames[4], top=None))
    assert bad["left"].seq == frames[4].seq and bad["left"].failsafe
    path = tmp_path / "p.pt"
    mon.save(path)
    back = load_monitor(path)  # any monitor by its checkpoint's format
    assert isinstance(back, PatchMonitor) and back.spec.name == "patch"
    assert back.spec.operating_point == mon.spec.operating_point


def test_frozen_monitor_refuses_threshold_changes(cell, encoder):
    mon = _monitor(cell, encoder)
    mon.with_config(lam=0.5)  # fine before freezing
    mon.freeze()
    with pytest.raises(FrozenError):
        mon.with_config(lam=0.5)
    with pytest.raises(FrozenError):
        mon.set_calibration("left", 1.0, 1.0)


def test_latch_needs_persistence(cell, encoder, frames):
    """With ψ saturated everywhere (η far below the residuals), the corridor is full of
    evidence: y must not rise before n_on ticks and must rise at n_on."""
    n_on = 4
    mon = _monitor(cell, encoder)
    mon = PatchMonitor(
        cell,
        replace(mon.config, latch=replace(mon.config.latch, n_on=n_on, rho_on=0.05, rho_off=0.01)),
        mon.encoder,
        mon.models,
        {arm: Calibration(-100.0, 1.0) for arm in ARMS},
    )
    ys = [mon.step(f)["right"].y for f in frames[:8]]
    assert ys[: n_on - 1] == [False] * (n_on - 1)
    assert ys[n_on - 1] is True


@pytest.mark.parametrize("fill", ["prediction", "memory"])
def test_belief_fill_where_innovation_is_external(cell, encoder, frames, fill):
    """Eq. 6 with ψ saturated (η far below the residuals): outside the self-motion support
    the belief takes the predicted latent μ_t (``prediction``, the paper) or keeps the previous
    belief b_{t−1} (``memory``); where S = 1 it takes the observation either way."""
    from monitor import DEFAULT_CHECKPOINT

    base = PatchMonitor.from_checkpoint(DEFAULT_CHECKPOINT, belief_fill=fill)  # a trained F_θ
    mon = PatchMonitor(
        cell, base.config, base.encoder, base.models, {a: Calibration(-100.0, 1.0) for a in ARMS}
    )
    for f in frames[:3]:
        mon.step(f)
    st = mon._arm["right"]
    b_prev = np.array(st.b_hist[-1])
    sig = mon.step(frames[3])["right"]
    b_now = np.array(st.b_hist[-1])
    ext = sig.S < 1e-6  # not self-explained: α = max(1 − ψ, S) = 0 there
    assert ext.sum() > 50
    if fill == "memory":
        np.testing.assert_allclose(b_now[:, ext], b_prev[:, ext], atol=1e-6)
    else:
        assert not np.allclose(b_now[:, ext], b_prev[:, ext], atol=1e-6)
    with pytest.raises(Exception, match="belief_fill"):
        PatchConfig.from_dict({**base.config.to_dict(), "belief_fill": "guess"})


def test_replay_writes_scores_and_the_evidence_trace(cell, encoder, tmp_path):
    from drivers.sim.dataset import record_episode
    from monitor.replay import evidence_trace, replay

    rec = tmp_path / "ep.mcap"
    record_episode(EpisodeConfig(scenario="C3", seed=5, seconds=0.6, target_arm="right"), rec)
    mon = _monitor(cell, encoder)
    out = tmp_path / "scores.csv"
    res = replay(rec, mon, out, snapshot_every=4)
    rows = list(csv.DictReader(out.open()))
    assert len(rows) == 2 * 18 and {r["arm"] for r in rows} == {"left", "right"}
    assert {
        "seq",
        "t",
        "arm",
        "y",
        "rho",
        "tau_innov",
        "overlap_fraction",
        "overlap_count",
        "corridor_count",
        "gt_class",
    } <= set(rows[0])
    png = evidence_trace(res, tmp_path / "trace.png")
    assert png.stat().st_size > 10_000


def test_replay_cli_uses_the_shipped_checkpoint(tmp_path):
    """`patchmon replay FILE --out scores.csv` with no --ckpt: the shipped sim checkpoint."""
    import os
    import subprocess
    import sys

    from drivers.sim.dataset import record_episode

    rec = tmp_path / "ep.mcap"
    record_episode(EpisodeConfig(scenario="C1", seed=8, seconds=0.8), rec)
    out = tmp_path / "scores.csv"
    r = subprocess.run(
        [sys.executable, "-m", "backend.cli", "replay", str(rec), "--out", str(out)],
        capture_output=True,
        text=True,
        env=dict(os.environ, MUJOCO_GL="egl"),
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    assert "shipped checkpoint" in r.stderr
    rows = list(csv.DictReader(out.open()))
    assert len(rows) == 2 * 12  # 24 frames at the checkpoint's stride 2, two arms
    assert {r["arm"] for r in rows} == {"left", "right"} and {r["y"] for r in rows} <= {"0", "1"}
    assert all(float(r["tau_innov"]) > 0 for r in rows)
    assert out.with_suffix(".png").stat().st_size > 10_000


def _held_event(mon, *, after, paused=True, n_before=4, n_event=12, n_after=30):
    """Drive one arm of ``mon`` through background → a strong change on a 2×2 block of its
    corridor (the latch rises) → ``after`` (the scene once the change is over) for
    ``n_after`` ticks with the policy ``paused`` (held). Returns the y of every tick."""
    rng = np.random.default_rng(0)
    C, h, w = 128, 16, 16
    bg = rng.normal(size=(C, h, w)).astype(np.float32)
    obstacle = bg.copy()
    obstacle[:, 6:8, 6:8] += 2.0  # latent change 4.0 per patch
    P = np.zeros((h, w), np.float32)
    P[5:9, 5:9] = 1.0  # a 4×4 corridor around it
    S = np.zeros((h, w), np.float32)
    zw = np.zeros((C, h, w), np.float32)
    q, a = np.zeros(7), np.zeros(7, np.float32)
    ys = []
    frames = [(bg, False)] * n_before + [(obstacle, False)] * n_event
    frames += [(after(bg), paused)] * n_after
    for z, held in frames:
        s = _arm_tick(mon, z, zw, S, P, q=q, action=a, paused=held)
        ys.append(s.y)
    return ys


def _arm_tick(mon, z, zw, S, P, *, q=None, action=None, paused=False):
    """One tick of the right arm from its latents and maps: eq. 2 (``_predict_arms``) then
    eqs. 3–9 (``_arm_step``), as ``step`` runs them."""
    q = np.zeros(7) if q is None else q
    action = np.zeros(7, np.float32) if action is None else action
    pred = mon._predict_arms({"right": (z, zw, action)})["right"]
    return mon._arm_step(
        "right", z, S, P, q=q, tau=np.zeros(7), policy_id="p", pred=pred, paused=paused
    )


def _persistence_monitor(cell, encoder, **cfg):
    """F_θ replaced by the persistence model (μ = b_{t−1}, σ = 1) so the test controls e:
    e = 0.92 + d/2 with d the latent change; η = 1.0, s_η = 0.1 saturate ψ at d ≥ 0.36."""
    latch = LatchConfig(
        rho_on=0.2, rho_off=0.08, n_on=4, n_off=5, patch_on=0.25, min_region_patches=2
    )
    mon = _monitor(cell, encoder, use_dynamics=False, belief_fill="memory", latch=latch, **cfg)
    mon.calibration = {a: Calibration(1.0, 0.1) for a in ARMS}
    return mon


def _residual(bg):
    """The region once the obstacle is gone, 0.8 off its pre-event view in every channel:
    latent change 0.64 (ψ saturated), 16% of the obstacle's 4.0."""
    z = bg.copy()
    z[:, 6:8, 6:8] += 0.8
    return z


def test_a_held_region_that_resettles_near_its_pre_event_view_releases(cell, encoder):
    """Re-settling while held: after the obstacle is removed, a patch that comes back *close to* its
    pre-event view (here 16% of the obstacle's latent change, which still saturates ψ) is
    accepted into the belief while the arm is held, so the evidence clears and y drops after
    n_off release frames; with re-settling off (``settle_kappa=0``) the memory fill freezes
    the patch and y never clears."""
    ys = _held_event(_persistence_monitor(cell, encoder), after=_residual)
    assert ys.index(True) < 16 and ys[15] and not ys[-1]  # risen on the obstacle, released
    assert ys[16:].index(False) <= 5 + 2  # n_off release frames after the first settled tick
    ys = _held_event(_persistence_monitor(cell, encoder, settle_kappa=0.0), after=_residual)
    assert ys[-1] and all(ys[ys.index(True) :])


def test_resettling_never_releases_an_obstacle_that_stays(cell, encoder):
    """The obstacle still there during the hold (its full change left) keeps y up."""

    def stays(bg):
        z = bg.copy()
        z[:, 6:8, 6:8] += 2.0
        return z

    ys = _held_event(_persistence_monitor(cell, encoder), after=stays)
    assert all(ys[ys.index(True) :])
    # nor one that moved a little (more than a fifth of its change is left everywhere)
    ys = _held_event(_persistence_monitor(cell, encoder), after=lambda bg: stays(bg) - 1.05)
    assert all(ys[ys.index(True) :])


def test_resettling_applies_only_while_the_arm_is_held(cell, encoder):
    """A running arm (policy not paused) changes the scene itself: the re-settling test does
    not apply, the residual stays evidence (the offline windows, never paused, are unchanged)."""
    ys = _held_event(_persistence_monitor(cell, encoder), after=_residual, paused=False)
    assert all(ys[ys.index(True) :])


def test_a_transient_that_left_while_its_rise_was_counted_does_not_latch(cell, encoder):
    """Re-settling while a rise is counted: the change is gone after two ticks (the count is at 2 of
    n_on = 4) but the region comes back 16% off its pre-event view (the moving arm's change in
    the receptive field, say), which still saturates ψ against the frozen belief. Re-settling
    while the rise is counted accepts it and the count ends; without it the stale belief
    keeps the region evidence, the count runs on and the latch rises on nothing."""
    on = _persistence_monitor(cell, encoder, settle_rising=True)
    assert not any(_held_event(on, after=_residual, paused=False, n_event=2))
    off = _persistence_monitor(cell, encoder, settle_rising=False)
    ys = _held_event(off, after=_residual, paused=False, n_event=2)
    assert ys[-1] and all(ys[ys.index(True) :])


def test_resettling_during_the_rise_keeps_an_obstacle_that_stays(cell, encoder):
    """The same short change that stays (its full change left): the count runs on and the
    latch rises and stays up with re-settling on during the rise."""

    def stays(bg):
        z = bg.copy()
        z[:, 6:8, 6:8] += 2.0
        return z

    ys = _held_event(
        _persistence_monitor(cell, encoder, settle_rising=True), after=stays, paused=False,
        n_event=2,
    )  # fmt: skip
    assert ys.index(True) <= 4 + 4 and all(ys[ys.index(True) :])


def _uncertain_obstacle(mon, *, n_spike=3):
    """Background → a change on a 2×2 block of the right arm's corridor, predicted with σ = 0.1
    for two ticks, then with σ = 0.4 over the whole map for ``n_spike`` ticks (eq. 3 then
    discounts the change: e ≈ 0.3 against e ≈ 3.1, η = 1.0), then σ = 0.1 again with the change
    still there. μ = b_{t−1} (persistence). Returns y per tick."""
    bg, obstacle, P, zw = _block_scene(2, change=0.3)
    S = np.zeros_like(P)
    ticks = [(bg, 0.1)] * 4 + [(obstacle, 0.1)] * 2 + [(obstacle, 0.4)] * n_spike
    ticks += [(obstacle, 0.1)] * 12
    ys = []
    for z, sigma in ticks:
        mu, _ = mon._predict_arms({"right": (z, zw, np.zeros(7, np.float32))})["right"]
        log_sigma = np.full(z.shape, np.log(sigma), np.float32)
        s = mon._arm_step(
            "right", z, S, P, q=np.zeros(7), tau=np.zeros(7), policy_id="p", pred=(mu, log_sigma)
        )
        ys.append(s.y)
    return ys


def test_a_change_an_uncertain_prediction_discounts_is_not_learned(cell, encoder):
    """The uncertain-prediction hold: F_θ's σ over an obstacle grows for three
    ticks (beside a closing gripper) and ψ falls with the obstacle still there. With
    ``sigma_hides`` the count is held and the region not written into the belief, so when σ
    comes back the change is evidence again and the latch rises; without it α = 1 − ψ takes
    the obstacle into the belief and it never does."""
    on = _persistence_monitor(cell, encoder, sigma_hides=1.5)
    ys = _uncertain_obstacle(on)
    assert not any(ys[:9]) and ys[-1] and all(ys[ys.index(True) :])
    off = _persistence_monitor(cell, encoder, sigma_hides=0.0)
    assert not any(_uncertain_obstacle(off))


def _stalled_hand(
    mon, *, tau_contact: float, n_before=4, n_free=6, n_stall=40, s_free=0.0, s_stall=0.4
):
    """Through ``step_features``: background → a strong change on a 2×2 block of the right
    arm's corridor for ``n_free`` ticks while the arm is still away (S = ``s_free`` there,
    and over the background ticks too) → the arm reaches it and stays against it for
    ``n_stall`` ticks: its S covers the block (by default partly, S = 0.4, below the
    occlusion level; its chunk still sweeps through it) and its effort measure is
    ``tau_contact``. Returns y per tick."""
    from monitor.features import TickFeatures

    rng = np.random.default_rng(1)
    C, h, w = 128, 16, 16
    bg = rng.normal(size=(C, h, w)).astype(np.float32)
    hand = bg.copy()
    hand[:, 6:8, 6:8] += 2.0
    P = np.zeros((2, h, w), np.float32)
    P[1, 5:9, 5:9] = 1.0
    ys = []
    ticks = [(bg, s_free, 0.0)] * n_before + [(hand, s_free, 0.0)] * n_free
    ticks += [(hand, s_stall, tau_contact)] * n_stall
    for k, (z, s_cov, tau) in enumerate(ticks):
        S = np.zeros((2, h, w), np.float32)
        S[1, 6:8, 6:8] = s_cov
        taus = np.zeros((2, 7), np.float32)
        taus[1, 1] = tau
        tf = TickFeatures(
            seq=k, t=k / 15, valid=True, reason=None,
            z_top={"effnet": z}, z_wrist={"effnet": np.zeros((2, C, h, w), np.float32)},
            S=S, P=P, q=np.zeros((2, 7)), tau=taus, effort=np.abs(taus).max(1),
            action=np.zeros((2, 7), np.float32), chunk_step=np.zeros(2, int),
            chunk=np.zeros((2, 10, 7)), ends=np.full((2, 1, 3), np.nan),
            policy_id=["l", "r"],
        )  # fmt: skip
        ys.append(mon.step_features(tf)["right"].y)
    return ys


def test_a_stalled_arm_does_not_explain_away_what_it_is_stuck_against(cell, encoder):
    """The stall gate: the change was external before the arm got
    there; once the arm is stuck against it (sustained high effort) its S must not discount
    it, so y rises. An arm that covers the same patches in free motion (low effort) explains
    them — the evidence is absorbed and y never rises; with the stall gate off so does the
    stuck arm."""
    latch = LatchConfig(
        rho_on=0.2, rho_off=0.08, n_on=12, n_off=5, patch_on=0.25, min_region_patches=2,
        effort_gate=12.0,
    )  # fmt: skip

    def run(tau_contact, **cfg):
        mon = _persistence_monitor(cell, encoder, **cfg)
        mon = mon.with_config(latch=latch)
        return _stalled_hand(mon, tau_contact=tau_contact)

    assert any(run(40.0))  # stuck against it: external evidence, held
    assert not any(run(5.0))  # moving through it in free motion: self-motion
    assert not any(run(40.0, stall_gate=False))  # the old behaviour: explained away


def test_a_checkpoint_with_a_removed_rules_setting_loads_without_it():
    """The stall rollback and the contact-free latched region were removed by the rule audit
    (docs/benchmark.md): a checkpoint that stores their settings (the shipped one does) loads,
    the settings dropped; an unknown setting is still an error."""
    assert {"stall_rollback_s", "latch.rise_core_free"} <= set(RETIRED_SETTINGS)
    old = {"stall_rollback_s": 0.5, "lam": 0.5, "latch": {"rise_core_free": True, "n_on": 7}}
    assert PatchConfig.from_dict(old) == PatchConfig.from_dict({"lam": 0.5, "latch": {"n_on": 7}})
    with pytest.raises(TypeError, match="no_such"):
        PatchConfig.from_dict({"latch": {"no_such": 1}})
    with pytest.raises(ConfigError, match="no_such_setting"):
        PatchConfig.from_dict({"no_such_setting": 1})
    with pytest.raises(ConfigError, match="effort_gate_margin"):
        PatchConfig.from_dict({"effort_gate_margin": -1.0})


def _block_scene(seed, change=2.0):
    """A random background latent, the same with ``change`` added on a 2×2 block (by default
    a strong change: latent change 4.0 per patch), a 4×4 corridor around the block, and zero
    wrist latents."""
    rng = np.random.default_rng(seed)
    C, h, w = 128, 16, 16
    bg = rng.normal(size=(C, h, w)).astype(np.float32)
    block = bg.copy()
    block[:, 6:8, 6:8] += change
    P = np.zeros((h, w), np.float32)
    P[5:9, 5:9] = 1.0
    return bg, block, P, np.zeros((C, h, w), np.float32)


def _drive(mon, ticks, P):
    """y of the right arm over ``ticks`` of (z, S, paused) through ``_arm_step``."""
    out = []
    for z, S, held in ticks:
        s = _arm_tick(mon, z, np.zeros_like(z), S, P, paused=held)
        out.append(s.y)
    return out


def _covered_block(seed, where, s, *, counts):
    """Ticks (z, S, paused) of :func:`_block_scene`: ``counts`` = (background, the change
    uncovered, the change with S = ``s`` on ``where``, the change uncovered again); and P."""
    bg, block, P, _ = _block_scene(seed)
    cover = np.zeros_like(P)
    cover[where] = s
    free = np.zeros_like(P)
    n_bg, n_on, n_cover, n_after = counts
    ticks = [(bg, free, False)] * n_bg + [(block, free, False)] * n_on
    ticks += [(block, cover, False)] * n_cover + [(block, free, False)] * n_after
    return ticks, P


def test_a_held_arm_explains_change_with_its_body_only(cell, encoder, frames):
    """A held (paused) arm follows no chunk, so its S_t is its body at q — not the sweep of
    the chunk it would resume (which stays its corridor P). With the sweep, a held arm writes
    whatever sits in its path into the belief (α = S in eq. 6) — a hand still there becomes
    "normal" and the arm resumes into it — and hides the region from the occlusion hold for as
    long as the hold lasts."""
    f = frames[-1]
    pol = f.policy["right"]
    moving = replace(pol, chunk=pol.chunk.copy())
    moving.chunk[:, :6] = f.arms["right"].q[:6] + np.linspace(0, 0.6, len(pol.chunk))[:, None]
    run = _monitor(cell, encoder).step(replace(f, policy={**f.policy, "right": moving}))
    held = _monitor(cell, encoder).step(
        replace(f, policy={**f.policy, "right": replace(moving, paused=True)})
    )
    assert np.all(held["right"].S <= run["right"].S + 1e-6)
    assert held["right"].S.sum() < run["right"].S.sum() - 1.0  # the sweep is gone
    assert held["right"].S.sum() > 0  # the body is still there
    np.testing.assert_allclose(held["right"].P, run["right"].P)  # the same chunk's corridor


def test_what_the_robot_covers_while_a_rise_is_counted_is_not_learned(cell, encoder):
    """The occlusion hold, belief side (``PatchConfig.occlusion_keeps``): a change is being counted
    when the arm passes over it (S = 1 on the region: occluded, the count is held); the
    change is still there when the arm moves off, so the count goes on and y rises. With the
    region written into the belief under S (``occlusion_keeps=False``) the change has become
    "normal" by the time the arm moves off and the held count resets."""
    ticks, P = _covered_block(2, (slice(5, 9), slice(5, 9)), 1.0, counts=(4, 3, 6, 8))

    def ys(**cfg):
        mon = _persistence_monitor(cell, encoder, **cfg)  # n_on = 4
        return _drive(mon, ticks, P)

    assert not any(ys()[:13]) and any(ys()[13:])  # rises once the arm has moved off
    assert not any(ys(occlusion_keeps=False))


def _lane_in_child(q):
    from monitor.patch import _beside

    q.put(_beside(lambda: "lane", lambda: "here"))


def test_the_lane_survives_a_fork():
    """A process forked after the lane's worker thread started has no such thread: the lane is
    rebuilt in the child (else the child's first two-lane tick would wait forever)."""
    import multiprocessing

    from monitor.patch import _beside

    assert _beside(lambda: 1, lambda: 2) == (1, 2)  # the parent's lane is running
    ctx = multiprocessing.get_context("fork")
    q = ctx.Queue()
    child = ctx.Process(target=_lane_in_child, args=(q,))
    child.start()
    child.join(timeout=20)
    alive = child.is_alive()
    if alive:
        child.kill()
    assert not alive and q.get(timeout=1) == ("lane", "here")


def test_a_corridor_that_moves_off_a_latched_change_does_not_release_it(cell, encoder):
    """``release_region``: y is up on a change in the corridor; the arm's corridor then moves
    elsewhere (it pushes past) while the change stays in view. ρ over the new corridor is
    zero, but the latched region still shows the change: no release. Without the rule y
    releases after n_off frames."""
    bg, block, P, _ = _block_scene(5)
    away = np.zeros_like(P)
    away[11:15, 11:15] = 1.0
    S, zw = np.zeros_like(P), np.zeros_like(block)

    def ys(release_region):
        mon = _persistence_monitor(cell, encoder)
        mon = mon.with_config(latch=replace(mon.config.latch, release_region=release_region))
        out = [_arm_tick(mon, z, zw, S, P).y for z in [bg] * 4 + [block] * 6]
        return out + [_arm_tick(mon, block, zw, S, away).y for _ in range(12)]

    assert any(ys(True)[:10]) and all(ys(True)[10:])
    assert not ys(False)[-1]


def test_the_fitted_stall_gate_is_a_margin_over_d_trains_largest_effort():
    """``PatchConfig.fitted``: the stall / contact gate = ``effort_gate_margin`` × D_train's
    largest effort; a margin of 0, or no effort seen, keeps the configured gate; a bad margin
    in a stored config is refused by name."""
    cfg = PatchConfig()
    assert cfg.latch.effort_gate == 12.0 and cfg.effort_gate_margin == 1.25
    assert cfg.fitted(8.0).latch.effort_gate == 10.0
    assert cfg.fitted(8.0).latch.rho_on == cfg.latch.rho_on  # nothing else moves
    assert cfg.fitted(float("nan")) == cfg
    assert replace(cfg, effort_gate_margin=0.0).fitted(8.0).latch.effort_gate == 12.0
    with pytest.raises(ConfigError, match="effort_gate_margin"):
        PatchConfig.from_dict({**cfg.to_dict(), "effort_gate_margin": -1})


def test_a_partial_latch_change_keeps_the_rest_of_the_checkpoints_latch():
    """Ablation rows change one latch switch by name (``latch={...}``); every other latch
    setting stays the checkpoint's, and the full monitor's rules are on by default."""
    from backend.bench.offline import PATCH_ROWS

    ckpt = Path(__file__).resolve().parents[2] / "monitor/checkpoints/patch_sim_default.pt"
    full = PatchMonitor.from_checkpoint(ckpt)
    assert full.config.latch.rise_hold and full.config.latch.release_region
    assert full.config.settle_rising
    assert full.config.sigma_hides == 1.5
    before = PatchMonitor.from_checkpoint(ckpt, **PATCH_ROWS["patch-no-region"][1])
    assert not before.config.latch.rise_hold and not before.config.latch.release_region
    assert not before.config.settle_rising
    assert before.config.sigma_hides == 0.0
    gate = full.config.latch.effort_gate  # the shipped checkpoint's own (12 N·m, not refitted)
    assert before.config.latch.effort_gate == 12.0
    assert (
        replace(
            before.config.latch,
            rise_hold=True,
            release_region=True,
            effort_gate=gate,
        )
        == full.config.latch
    )


def test_prediction_memo_hits_only_the_same_bytes():
    """The memo hands out a kept call's outputs (copies) only for inputs of the same bytes —
    not for -0.0 against 0.0, another shape or dtype, another arm or weights — and keeps the
    last ``keep`` calls per (weights, arm)."""
    rng = np.random.default_rng(0)
    memo = PredictionMemo()
    x = [rng.standard_normal((4, 8, 2, 2)).astype(np.float32), np.zeros((5, 14), np.float32)]
    mu, ls = np.ones((8, 2, 2), np.float32), np.zeros((8, 2, 2), np.float32)
    assert memo.get("w", "left", x) is None
    memo.put("w", "left", x, mu, ls)
    got = memo.get("w", "left", [a.copy() for a in x])
    assert got is not None and np.array_equal(got[0], mu)
    got[0][:] = 7  # a copy: the kept output is untouched
    assert np.array_equal(memo.get("w", "left", x)[0], mu)
    neg = [x[0], -x[1]]  # -0.0 equals 0.0 but is not the same bytes
    assert np.array_equal(neg[1], x[1]) and memo.get("w", "left", neg) is None
    assert memo.get("w", "right", x) is None and memo.get("v", "left", x) is None
    assert memo.get("w", "left", [x[0], x[1].astype(np.float64)]) is None
    assert memo.get("w", "left", [x[0], x[1][:4]]) is None
    assert memo.get("w", "left", x[:1]) is None
    for k in range(PredictionMemo.keep):
        memo.put("w", "left", [x[0] + k + 1, x[1]], mu + k, ls)
    assert memo.get("w", "left", x) is None  # pushed out by newer calls
    assert np.array_equal(memo.get("w", "left", [x[0] + 1, x[1]])[0], mu)
    assert memo.hits == 3 and memo.calls == 11


def test_the_shipped_checkpoint_loads_with_the_settings_it_was_saved_with():
    """The checkpoint stores its settings by field name; every field it holds still names a
    setting (or one of a removed rule, dropped), and it loads as exactly this PATCH
    configuration (the rules beyond the paper all on, the stall / contact gate its stored
    12 N·m)."""
    from monitor import DEFAULT_CHECKPOINT
    from monitor.base import read_blob

    stored = read_blob(DEFAULT_CHECKPOINT)["config"]
    assert set(stored) - set(RETIRED_SETTINGS) == set(PatchConfig.__dataclass_fields__)
    retired = {f"latch.{k}" for k in stored["latch"]} & set(RETIRED_SETTINGS)
    assert set(stored["latch"]) - {k[6:] for k in retired} == set(LatchConfig.__dataclass_fields__)
    expected = PatchConfig(
        name="patch",
        encoder="effnet",
        encoder_weights=None,
        lam=0.7,
        percentile=99.5,
        latch=LatchConfig(
            rho_on=0.2, rho_off=0.08, n_on=24, n_off=15, patch_on=0.25, min_region_patches=2,
            effort_gate=12.0, transient_frames=3, release_region=True, rise_hold=True,
        ),
        corridor_stride=2, blend_steps=5, self_motion_horizon=15, occlusion_s=0.5,
        use_dynamics=True, use_self_motion=True, use_corridor=True, use_belief=True,
        belief_fill="prediction", settle_kappa=0.375, settle_rising=True, sigma_hides=1.5,
        settle_rest=0.02, settle_rest_ticks=8, stall_gate=True, occlusion_keeps=True,
        effort_gate_margin=1.25, use_latch=True,
        stride=2, rate_hz=15.0,
    )  # fmt: skip
    mon = PatchMonitor.from_checkpoint(DEFAULT_CHECKPOINT)
    assert mon.config == expected
    assert PatchConfig.from_dict(expected.to_dict()) == expected
