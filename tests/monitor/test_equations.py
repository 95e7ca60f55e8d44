"""The PATCH equations (paper section 3.2) on small hand-made arrays with answers worked by
hand, and the latch Latch_int (eq. 8) frame by frame."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from monitor.equations import (
    LOG_2PI_HALF,
    Latch,
    LatchConfig,
    audit,
    belief_update,
    calibrate,
    corridor_evidence,
    effort_measure,
    ema,
    event_departed,
    external_evidence,
    gaussian_nll,
    innovation,
    latent_change,
    psi,
    settled_patches,
)

# --------------------------------------------------------------------------- eq. 3


def test_innovation_of_a_perfect_prediction_is_the_gaussian_constant():
    z = np.random.default_rng(0).normal(size=(4, 3, 2))
    e = innovation(z, z.copy(), np.zeros_like(z))
    assert e.shape == (3, 2)
    np.testing.assert_allclose(e, 0.5 * math.log(2 * math.pi))
    assert pytest.approx(0.9189385332) == LOG_2PI_HALF


def test_innovation_by_hand():
    # C = 2 channels on a 1x2 grid.
    # patch (0,0): c0 z-mu = 2, sigma = 1 -> 0.919 + 0 + 2; c1 z-mu = 0, sigma = e -> 0.919 + 1
    #   mean = 0.919 + 1.5
    # patch (0,1): c0 z-mu = 1, sigma = 2 -> 0.919 + log 2 + 1/8; c1 = perfect, sigma 1
    #   mean = 0.919 + (log 2 + 0.125) / 2
    z = np.array([[[2.0, 1.0]], [[0.0, 0.0]]])
    mu = np.zeros_like(z)
    log_sigma = np.array([[[0.0, math.log(2.0)]], [[1.0, 0.0]]])
    e = innovation(z, mu, log_sigma)
    c = 0.5 * math.log(2 * math.pi)
    np.testing.assert_allclose(e, [[c + 1.5, c + (math.log(2.0) + 0.125) / 2]])


def _eq3_inputs(rng, shape, scale_ls=1.0):
    z, mu = rng.normal(size=shape), rng.normal(size=shape)
    return z, mu, scale_ls * rng.normal(size=shape)


@pytest.mark.parametrize(
    "case",
    ["random", "tiny variances", "large residuals", "sigma = 1", "batched"],
)
def test_innovation_numpy_and_torch_agree(case):
    """One eq. 3 for every caller: the monitor's numpy step (float64), training's torch loss
    (float32, float64) and the persistence model (σ = 1) give the same e to float tolerance,
    on random inputs and at the edges (σ down to e⁻¹², residuals of 1e4)."""
    rng = np.random.default_rng(7)
    shape = (3, 16, 5, 5) if case == "batched" else (16, 5, 5)
    z, mu, ls = _eq3_inputs(rng, shape)
    if case == "tiny variances":
        ls = rng.uniform(-12.0, -8.0, size=shape)
    if case == "large residuals":
        z = mu + rng.choice([-1.0, 1.0], size=shape) * rng.uniform(1e3, 1e4, size=shape)
    if case == "sigma = 1":
        ls = np.zeros(shape)
    e_np = innovation(z, mu, ls)
    assert e_np.dtype == np.float64 and e_np.shape == shape[:-3] + shape[-2:]
    ref = -torch.distributions.Normal(torch.tensor(mu), torch.tensor(ls).exp()).log_prob(
        torch.tensor(z)
    )
    np.testing.assert_allclose(e_np, ref.mean(dim=-3).numpy(), rtol=1e-12)
    e64 = innovation(*(torch.tensor(a) for a in (z, mu, ls)))
    assert isinstance(e64, torch.Tensor) and e64.dtype == torch.float64
    np.testing.assert_allclose(e64.numpy(), e_np, rtol=1e-12)
    e32 = innovation(*(torch.tensor(a, dtype=torch.float32) for a in (z, mu, ls)))
    assert e32.dtype == torch.float32
    np.testing.assert_allclose(e32.numpy(), e_np, rtol=2e-6)
    np_32 = innovation(z, mu, ls, dtype=np.float32)
    assert np_32.dtype == np.float32
    np.testing.assert_allclose(np_32, e_np, rtol=2e-6)
    if case == "sigma = 1":  # the persistence form (no log σ given) is the same number
        np.testing.assert_allclose(innovation(z, mu), e_np, rtol=1e-12)
        np.testing.assert_allclose(
            innovation(torch.tensor(z), torch.tensor(mu)).numpy(), e_np, rtol=1e-12
        )


def test_eq3_keeps_the_torch_graph():
    z = torch.randn(4, 3, 3, dtype=torch.float64)
    ls = torch.zeros(4, 3, 3, dtype=torch.float64, requires_grad=True)
    mu = torch.zeros(4, 3, 3, dtype=torch.float64, requires_grad=True)
    innovation(z, mu, ls).sum().backward()
    # d e / d μ = −(z − μ) / (C σ²); d e / d log σ = (1 − (z − μ)² / σ²) / C
    torch.testing.assert_close(mu.grad, -z / 4)
    torch.testing.assert_close(ls.grad, (1 - z * z) / 4)
    np.testing.assert_allclose(
        gaussian_nll(z.numpy(), np.zeros((4, 3, 3)), np.zeros((4, 3, 3))),
        LOG_2PI_HALF + 0.5 * z.numpy() ** 2,
    )


def test_innovation_refuses_mixed_array_types():
    z = np.zeros((2, 3, 3))
    with pytest.raises(TypeError, match="all as numpy or all as torch"):
        innovation(torch.zeros(2, 3, 3), z, z)


def test_innovation_shape_errors():
    z = np.zeros((2, 3, 3))
    with pytest.raises(ValueError, match="share one"):
        innovation(z, np.zeros((2, 3, 4)), z)
    with pytest.raises(ValueError, match=r"\(C, h, w\)"):
        innovation(np.zeros((3, 3)), np.zeros((3, 3)), np.zeros((3, 3)))


# --------------------------------------------------------------------------- eq. 4


def test_psi_clips_at_both_ends():
    e = np.array([[0.0, 1.0, 1.5, 2.0, 5.0]])
    np.testing.assert_allclose(psi(e, eta=1.0, s_eta=1.0), [[0.0, 0.0, 0.5, 1.0, 1.0]])
    np.testing.assert_allclose(psi(e, eta=1.0, s_eta=4.0), [[0.0, 0.0, 0.125, 0.25, 1.0]])
    with pytest.raises(ValueError, match="positive s_eta"):
        psi(e, 1.0, 0.0)


def test_external_evidence_removes_self_motion():
    p = np.array([[1.0, 0.5], [0.8, 0.0]])
    S = np.array([[0.0, 1.0], [0.25, 0.5]])
    np.testing.assert_allclose(external_evidence(p, S), [[1.0, 0.0], [0.6, 0.0]])
    with pytest.raises(ValueError, match="share one"):
        external_evidence(p, np.zeros((3, 2)))


# --------------------------------------------------------------------------- eq. 6


def test_belief_keeps_self_explained_and_low_innovation_patches():
    z = np.full((3, 1, 3), 10.0)
    mu = np.zeros((3, 1, 3))
    ps = np.array([[1.0, 1.0, 0.0]])
    S = np.array([[1.0, 0.0, 0.0]])
    b, alpha = belief_update(z, mu, ps, S)
    # patch 0: external innovation but self-explained (S=1) -> keep z
    # patch 1: external innovation, not explained -> write mu
    # patch 2: no innovation -> keep z
    np.testing.assert_allclose(alpha, [[1.0, 0.0, 1.0]])
    np.testing.assert_allclose(b[:, 0, 0], 10.0)
    np.testing.assert_allclose(b[:, 0, 1], 0.0)
    np.testing.assert_allclose(b[:, 0, 2], 10.0)


def test_belief_accepts_the_observation_where_the_event_settled():
    z = np.ones((2, 1, 2))
    mu = np.zeros((2, 1, 2))
    ps = np.ones((1, 2))  # saturated innovation: alpha = 0 everywhere
    S = np.zeros((1, 2))
    settled = np.array([[True, False]])
    b, alpha = belief_update(z, mu, ps, S, settled)
    np.testing.assert_allclose(alpha, [[1.0, 0.0]])
    np.testing.assert_allclose(b[:, 0, 0], 1.0)  # the settled patch takes z
    np.testing.assert_allclose(b[:, 0, 1], 0.0)  # the other keeps the fill
    with pytest.raises(ValueError):
        belief_update(z, mu, ps, S, np.zeros((2, 2), bool))


def test_latent_change_and_settled_patches_by_hand():
    z = np.zeros((2, 1, 3))
    ref = np.zeros((2, 1, 3))
    ref[:, 0, 0] = 1.0  # (1² + 1²)/2 = 1
    ref[:, 0, 1] = [0.2, 0.0]  # 0.04/2 = 0.02
    d = latent_change(z, ref)
    np.testing.assert_allclose(d, [[1.0, 0.02, 0.0]])
    ev = np.array([[1.0, 0.5, 0.0]])
    # patch 0: all of the event's change is left; patch 1: 4% of it; patch 2: the event never
    # changed it (never "settled", whatever it shows)
    assert settled_patches(d, ev, 0.2).tolist() == [[False, True, False]]
    assert settled_patches(d, ev, 0.0).tolist() == [[False, False, False]]
    with pytest.raises(ValueError):
        settled_patches(d, ev, 1.0)
    with pytest.raises(ValueError):
        latent_change(z, ref[:1])


def test_event_departed_is_a_whole_event_test():
    """The counted event has gone only when its strongest patch is down to κ of the event's
    largest change; then every patch it changed where that holds is returned, else none —
    unlike the per-patch ratio, which lets a staying obstacle's passed-through patches go."""
    core = np.array([[True, True, False, False]])
    ev = np.array([[4.0, 1.0, 0.5, 0.0]])
    gone = np.array([[0.6, 0.9, 0.2, 0.1]])  # max over the core 0.9 ≤ 0.375·4
    assert event_departed(gone, ev, 0.375, core).tolist() == [[True, True, True, False]]
    stays = np.array([[2.0, 0.1, 0.2, 0.1]])  # the strong patch still changed
    assert not event_departed(stays, ev, 0.375, core).any()
    assert settled_patches(stays, ev, 0.375)[0, 1]  # the per-patch ratio would let one go
    assert not event_departed(gone, ev, 0.375, np.zeros_like(core)).any()
    assert not event_departed(gone, np.zeros_like(ev), 0.375, core).any()
    with pytest.raises(ValueError):
        event_departed(gone, ev, 1.0, core)
    with pytest.raises(ValueError):
        event_departed(gone, ev, 0.375, core[:, :3])


def test_settled_periphery_follows_the_core():
    """Around an event's core (K at the rise), a patch the event changed a little (a cloth
    pulled aside under a box: own change 0.25 beside the core's 2.0) whose change stays put
    (0.26, above its own κ) settles once every core patch has settled — and never while the
    core is still there (an obstacle that stays), nor where the event changed nothing."""
    ev = np.array([[2.0, 1.5, 0.25, 0.0]])
    core = np.array([[True, True, False, False]])
    gone = np.array([[0.05, 0.1, 0.26, 0.3]])
    assert settled_patches(gone, ev, 0.375).tolist() == [[True, True, False, False]]
    assert settled_patches(gone, ev, 0.375, core=core).tolist() == [[True, True, True, False]]
    stays = np.array([[1.2, 0.1, 0.26, 0.3]])  # the core's strongest patch still changed
    assert settled_patches(stays, ev, 0.375, core=core).tolist() == [[False, True, False, False]]
    big = np.array([[0.05, 0.1, 0.9, 0.0]])  # more than κ of the core's change is left
    assert settled_patches(big, ev, 0.375, core=core)[0, 2] == False  # noqa: E712


def test_belief_blends_by_alpha():
    z = np.array([[[4.0]], [[8.0]]])
    mu = np.zeros_like(z)
    b, alpha = belief_update(z, mu, np.array([[0.75]]), np.array([[0.1]]))
    assert alpha[0, 0] == pytest.approx(0.25)  # max(1 - 0.75, 0.1)
    np.testing.assert_allclose(b[:, 0, 0], [1.0, 2.0])


# --------------------------------------------------------------------------- eq. 7


def test_rho_of_a_binary_corridor_is_the_mean_evidence_inside_it():
    X = np.array([[0.2, 0.9, 1.0], [0.4, 0.0, 0.7]])
    P = np.array([[1.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
    R, rho = corridor_evidence(X, P)
    np.testing.assert_allclose(R, [[0.2, 0.0, 1.0], [0.4, 0.0, 0.0]])
    assert rho == pytest.approx((0.2 + 1.0 + 0.4) / 3, abs=1e-6)


def test_rho_of_a_soft_corridor_and_an_empty_one():
    X = np.array([[1.0, 0.5]])
    P = np.array([[0.5, 1.0]])
    # <R,P> = 0.25*1 + 1*0.5 = 0.75; <P,P> = 1.25
    _, rho = corridor_evidence(X, P, eps=0.0)
    assert rho == pytest.approx(0.6)
    _, rho0 = corridor_evidence(X, np.zeros_like(P))
    assert rho0 == 0.0


# --------------------------------------------------------------------------- eq. 8


def test_ema():
    R = np.array([[1.0, 0.0]])
    first = ema(None, R, 0.8)
    np.testing.assert_allclose(first, [[0.2, 0.0]])
    second = ema(first, R, 0.8)
    np.testing.assert_allclose(second, [[0.8 * 0.2 + 0.2, 0.0]])
    np.testing.assert_allclose(ema(np.array([[0.5, 0.5]]), R, 0.0), R)
    with pytest.raises(ValueError, match="lambda"):
        ema(None, R, 1.0)


# --------------------------------------------------------------------------- calibration


def test_calibrate_on_known_distributions():
    rng = np.random.default_rng(1)
    train = rng.uniform(0.0, 1.0, size=400_000)
    val = rng.uniform(0.0, 1.0, size=(1000, 16, 16))
    eta, s_eta = calibrate(train, val)
    assert eta == pytest.approx(0.995, abs=2e-3)  # p99.5 of U(0, 1)
    assert s_eta == pytest.approx(0.995 - 0.5, abs=4e-3)  # p99.5 - median of U(0, 1)

    train = rng.normal(2.0, 1.0, size=400_000)
    val = rng.normal(3.0, 0.5, size=400_000)
    eta, s_eta = calibrate(train, val, percentile=97.5)
    assert eta == pytest.approx(2.0 + 1.95996, abs=0.03)
    assert s_eta == pytest.approx(0.5 * 1.95996, abs=0.02)


def test_calibrate_degenerate_and_bad_input():
    eta, s_eta = calibrate(np.full(100, 3.0), np.full(50, 7.0))
    assert eta == 3.0
    assert s_eta > 0 and math.isfinite(s_eta)
    with pytest.raises(ValueError, match="empty"):
        calibrate([], [1.0])
    with pytest.raises(ValueError, match="empty"):
        calibrate([1.0], np.zeros((0, 16, 16)))
    with pytest.raises(ValueError, match="NaN"):
        calibrate([1.0, np.nan], [1.0])
    with pytest.raises(ValueError, match="NaN"):
        calibrate([1.0], [np.inf])


# --------------------------------------------------------------------------- audit


def test_audit_counts():
    P = np.array([[0.9, 0.6, 0.5], [0.2, 1.0, 0.0]])
    R_bar = np.array([[0.5, 0.1, 0.9], [0.9, 0.3, 0.9]])
    out = audit(P, R_bar, patch_on=0.3)
    # corridor: (0,0) (0,1) (1,1); overlap: (0,0) and (1,1)
    assert out == {"overlap_fraction": 2 / 3, "overlap_count": 2, "corridor_count": 3}
    empty = audit(np.zeros((2, 2)), np.ones((2, 2)), 0.3)
    assert empty == {"overlap_fraction": 0.0, "overlap_count": 0, "corridor_count": 0}


# --------------------------------------------------------------------------- Latch_int

Q = np.zeros(7)
TAU_LOW = np.array([0.1, -0.2, 0.3, 0.0, 0.0, 0.1, 5.0])  # gripper force (N) is not effort
TAU_HIGH = np.array([0.1, -3.0, 0.3, 0.0, 0.0, 0.1, 0.0])
HOT = np.zeros((4, 4))
HOT[1, 2] = HOT[2, 2] = 0.8
COLD = np.zeros((4, 4))
CFG = LatchConfig(
    rho_on=0.5,
    rho_off=0.2,
    n_on=3,
    n_off=4,
    patch_on=0.4,
    min_region_patches=2,
    effort_gate=1.0,
    transient_frames=2,
)


def _run(latch: Latch, frames):
    return [latch.update(R_bar, rho, Q, tau) for R_bar, rho, tau in frames]


def _active(n, tau=TAU_LOW):
    return [(HOT, 0.9, tau)] * n


def _quiet(n, tau=TAU_LOW):
    return [(COLD, 0.0, tau)] * n


def test_effort_measure():
    assert effort_measure(TAU_LOW) == pytest.approx(0.3)
    assert effort_measure(TAU_HIGH) == pytest.approx(3.0)
    assert effort_measure(TAU_HIGH, tau_ref=TAU_HIGH) == 0.0
    assert math.isnan(effort_measure(np.full(7, np.nan)))


def test_latch_rises_exactly_on_the_n_on_th_active_frame():
    out = _run(Latch(CFG), _active(5))
    assert [s.y for s in out] == [False, False, True, True, True]
    assert [s.count_on for s in out[:2]] == [1, 2]
    assert all(s.active for s in out)


def test_latch_a_gap_resets_the_count():
    out = _run(Latch(CFG), _active(2) + _quiet(1) + _active(3))
    assert [s.y for s in out] == [False, False, False, False, False, True]
    assert out[2].count_on == 0


def test_latch_activity_needs_the_region_and_rho():
    one_patch = np.zeros((4, 4))
    one_patch[0, 0] = 0.9
    # rho high but only one region patch (< min_region_patches = 2): never active
    out = _run(Latch(CFG), [(one_patch, 0.9, TAU_LOW)] * 5)
    assert not any(s.active or s.y for s in out)
    # two region patches but rho below rho_on: never active
    out = _run(Latch(CFG), [(HOT, 0.45, TAU_LOW)] * 5)
    assert not any(s.active or s.y for s in out)


def test_latch_clears_exactly_after_n_off_release_frames():
    latch = Latch(CFG)
    _run(latch, _active(3))
    out = _run(latch, _quiet(5))
    assert [s.y for s in out] == [True, True, True, False, False]
    assert [s.count_off for s in out[:3]] == [1, 2, 3]


def test_latch_hysteresis_band_neither_rises_nor_releases():
    mid = [(HOT, 0.35, TAU_LOW)] * 10  # rho_off < 0.35 < rho_on
    assert not any(s.y for s in _run(Latch(CFG), mid))
    latch = Latch(CFG)
    _run(latch, _active(3))
    assert all(s.y for s in _run(latch, mid))
    # a mid-band frame inside the release window restarts it
    out = _run(latch, _quiet(3) + mid[:1] + _quiet(3))
    assert all(s.y for s in out)
    assert out[3].count_off == 0
    assert not _run(latch, _quiet(1))[0].y


def test_latch_no_release_during_high_effort_contact():
    latch = Latch(CFG)
    _run(latch, _active(3))
    out = _run(latch, _quiet(10, tau=TAU_HIGH))
    assert all(s.y for s in out)
    assert all(s.gated == "contact" and s.count_off == 0 for s in out)
    out = _run(latch, _quiet(4))
    assert [s.y for s in out] == [True, True, True, False]


def test_latch_a_short_high_effort_transient_does_not_trigger():
    # evidence that coincides with a 2-frame contact spike (<= transient_frames) is not
    # counted; the same evidence at low effort would have triggered (n_on = 3)
    frames = _quiet(2) + _active(2, tau=TAU_HIGH) + _quiet(3)
    out = _run(Latch(CFG), frames)
    assert not any(s.y for s in out)
    assert [s.gated for s in out[2:4]] == ["transient", "transient"]
    # the transient holds the count: 2 active frames before it + 1 after rise on that one
    out = _run(Latch(CFG), _active(2) + _active(2, tau=TAU_HIGH) + _active(1))
    assert [s.y for s in out] == [False, False, False, False, True]
    # NaN effort counts as high effort
    nan_tau = np.full(7, np.nan)
    assert not any(s.y for s in _run(Latch(CFG), _active(2, tau=nan_tau)))


def test_latch_sustained_high_effort_contact_can_trigger():
    # pushing against an obstacle for longer than transient_frames is not a transient
    out = _run(Latch(CFG), _active(6, tau=TAU_HIGH))
    assert [s.y for s in out] == [False, False, False, False, True, True]


def test_latch_region_is_the_thresholded_patches_and_stays_latched():
    latch = Latch(CFG)
    out = _run(latch, _active(3))
    np.testing.assert_array_equal(out[0].region, HOT >= 0.4)
    assert out[0].region.dtype == bool
    # while latched the region keeps the rising region and adds where the evidence is now
    moved = np.zeros((4, 4))
    moved[3, 0] = 0.9
    s = latch.update(moved, 0.35, Q, TAU_LOW)
    assert s.y
    np.testing.assert_array_equal(s.region, (HOT >= 0.4) | (moved >= 0.4))
    s = latch.update(COLD, 0.0, Q, TAU_LOW)
    np.testing.assert_array_equal(s.region, HOT >= 0.4)
    # after release the region is the current thresholded map again
    out = _run(latch, _quiet(3))
    assert not out[-1].y
    assert not out[-1].region.any()


def test_latch_reset():
    latch = Latch(CFG)
    _run(latch, _active(3))
    assert latch.y
    latch.reset()
    assert not latch.y and latch.count_on == 0 and latch.count_off == 0
    out = _run(latch, _active(3))
    assert [s.y for s in out] == [False, False, True]


def test_latch_config_validation():
    with pytest.raises(ValueError, match="rho_off < rho_on"):
        LatchConfig(rho_on=0.2, rho_off=0.2)
    with pytest.raises(ValueError, match="n_on"):
        LatchConfig(n_on=0)


def test_latch_occlusion_neither_resets_the_rise_nor_counts_as_release():
    from monitor.equations import Latch, LatchConfig

    cfg = LatchConfig(rho_on=0.3, rho_off=0.1, n_on=3, n_off=2, patch_on=0.5)
    latch = Latch(cfg)
    hot = np.full((4, 4), 0.9)
    cold = np.zeros((4, 4))
    q, tau = np.zeros(7), np.zeros(7)
    latch.update(hot, 0.5, q, tau)
    latch.update(hot, 0.5, q, tau)
    s = latch.update(cold, 0.0, q, tau, occluded=True)  # hidden: the count is held, not reset
    assert not s.y and s.count_on == 2 and s.gated == "occluded"
    assert latch.update(hot, 0.5, q, tau).y  # the third active frame rises
    for _ in range(5):  # evidence gone but the region is hidden under the robot: stays up
        s = latch.update(cold, 0.0, q, tau, occluded=True)
        assert s.y and s.gated == "occluded"
    assert latch.update(cold, 0.0, q, tau).y
    assert not latch.update(cold, 0.0, q, tau).y  # two visible quiet frames release it
    latch.reset()
    latch.update(hot, 0.5, q, tau)
    assert latch.update(cold, 0.0, q, tau).count_on == 0  # a visible gap still resets


def test_latch_counts_sustained_contact_inside_the_hidden_region():
    from monitor.equations import Latch, LatchConfig

    cfg = LatchConfig(
        rho_on=0.3, rho_off=0.1, n_on=5, n_off=2, patch_on=0.5, effort_gate=10.0,
        transient_frames=2,
    )  # fmt: skip
    latch = Latch(cfg)
    hot, cold = np.full((4, 4), 0.9), np.zeros((4, 4))
    q = np.zeros(7)
    calm, push = np.zeros(7), np.r_[0, 15.0, 0, 0, 0, 0, 0]
    latch.update(hot, 0.5, q, calm)
    latch.update(hot, 0.5, q, calm)  # 2 counted, then the arm covers the region and pushes
    s = latch.update(cold, 0.0, q, push, occluded=True)
    s = latch.update(cold, 0.0, q, push, occluded=True)
    assert s.count_on == 2 and s.gated == "occluded"  # still a possible transient
    s = latch.update(cold, 0.0, q, push, occluded=True)  # sustained contact: counts
    assert s.gated == "occluded-contact" and s.count_on == 3
    latch.update(cold, 0.0, q, push, occluded=True)
    assert latch.update(cold, 0.0, q, push, occluded=True).y
    # hidden but not pushing: never counts
    latch.reset()
    latch.update(hot, 0.5, q, calm)
    for _ in range(10):
        s = latch.update(cold, 0.0, q, calm, occluded=True)
    assert not s.y and s.count_on == 1


def test_latch_sustained_contact_holds_a_rise_count_through_dimmed_frames():
    """The contact hold: the arm stalls against the change it was approaching; its body covers the
    evidence (rho drops) while the effort stays high — the count is held, not reset."""

    def dimmed(latch, n, tau=TAU_HIGH, covered=True):
        return [latch.update(COLD, 0.0, Q, tau, covered=covered) for _ in range(n)]

    latch = Latch(CFG)
    out = _run(latch, _active(1) + _active(3, tau=TAU_HIGH))  # 1 + (2 transient) + 1 counted
    assert out[-1].count_on == 2
    out = dimmed(latch, 4)
    assert all(s.gated == "contact-hold" and s.count_on == 2 and not s.y for s in out)
    assert _run(latch, _active(1, tau=TAU_HIGH))[0].y  # the third counted frame rises
    # the innovation itself gone (not covered by the arm, e.g. the change withdrew): reset
    latch = Latch(CFG)
    _run(latch, _active(1) + _active(3, tau=TAU_HIGH))
    assert dimmed(latch, 1, covered=False)[0].count_on == 0
    # the same covered frames at low effort reset the count (the paper's rise count)
    latch = Latch(CFG)
    _run(latch, _active(2))
    assert dimmed(latch, 1, tau=TAU_LOW)[0].count_on == 0
    # sustained contact alone, with nothing being counted, never starts a count
    latch = Latch(CFG)
    out = dimmed(latch, 8)
    assert all(s.count_on == 0 and s.gated == "" for s in out)


def test_latch_never_counts_hidden_frames_without_contact():
    """The occlusion hold holds a rise count through frames the robot's own body hides but does
    not count them (the rule audit removed counting them: the count then rose on what the arm's
    body showed, ρ ≈ 0, long after the change): a rise needs the change seen again. Occlusion
    alone, with nothing counted before, never rises; while y is up it is still no release."""
    from monitor.equations import Latch, LatchConfig

    latch = Latch(LatchConfig(rho_on=0.3, rho_off=0.1, n_on=4, n_off=2, patch_on=0.5))
    hot, cold = np.full((4, 4), 0.9), np.zeros((4, 4))
    q, tau = np.zeros(7), np.zeros(7)
    latch.update(hot, 0.5, q, tau)
    for _ in range(30):  # hidden far longer than n_on: held at 1, never rises
        s = latch.update(cold, 0.0, q, tau, occluded=True)
        assert not s.y and s.gated == "occluded" and s.count_on == 1
    for _ in range(2):
        assert not latch.update(hot, 0.5, q, tau).y
    assert latch.update(hot, 0.5, q, tau).y  # the fourth seen frame rises
    for _ in range(4):
        assert latch.update(cold, 0.0, q, tau, occluded=True).y
    latch.reset()
    for _ in range(10):  # hidden, but nothing was ever counted
        s = latch.update(cold, 0.0, q, tau, occluded=True)
    assert not s.y and s.count_on == 0


def test_settled_core_follows_its_largest_change():
    """A weak core patch whose own ratio stays high (the towel the arm carried lies elsewhere
    once the box on it is gone: 0.25 of an event change of 0.3) settles with the rest once
    every core patch is down to κ of the core's largest change (2.0) — never while the
    strongest patch still shows the obstacle."""
    ev = np.array([[2.0, 0.3, 0.5]])
    core = np.array([[True, True, False]])
    gone = np.array([[0.1, 0.25, 0.4]])
    assert settled_patches(gone, ev, 0.375).tolist() == [[True, False, False]]
    assert settled_patches(gone, ev, 0.375, core=core).tolist() == [[True, True, True]]
    stays = np.array([[1.9, 0.05, 0.4]])
    assert settled_patches(stays, ev, 0.375, core=core).tolist() == [[False, True, False]]
    # a view still moving (a person's hand passing through) settles nothing this way
    moving = np.array([[True, False, True]])
    out = settled_patches(gone, ev, 0.375, core=core, at_rest=moving)
    assert out.tolist() == [[True, False, False]]


def test_latch_rise_hold_keeps_a_count_through_a_dip_between_the_thresholds():
    """Rise hysteresis (``rise_hold``): a rise being counted survives a frame whose ρ dips
    between ρ_off and ρ_on with the region still there (it neither counts nor resets); a dip
    below ρ_off, or an empty region, still resets. Off, the same dip resets (the paper's)."""
    cfg = replace(CFG, rise_hold=True)
    latch = Latch(cfg)
    _run(latch, _active(2))
    dip = latch.update(HOT, 0.3, Q, TAU_LOW)
    assert dip.gated == "rise-hold" and dip.count_on == 2 and not dip.y
    assert _run(latch, _active(1))[0].y
    for frame in [(HOT, 0.1, TAU_LOW), (COLD, 0.3, TAU_LOW)]:  # below ρ_off / no region
        latch = Latch(cfg)
        _run(latch, _active(2))
        assert _run(latch, [frame])[0].count_on == 0
    latch = Latch(cfg)  # nothing counted: a frame between the thresholds starts nothing
    assert _run(latch, [(HOT, 0.3, TAU_LOW)] * 5)[-1].count_on == 0
    latch = Latch(replace(CFG, rise_hold=False))
    _run(latch, _active(2))
    assert latch.update(HOT, 0.3, Q, TAU_LOW).count_on == 0


def test_latch_release_region_waits_for_the_latched_region_to_clear():
    """``release_region``: with y up, quiet corridor frames (ρ < ρ_off) are release frames only
    once the latched region's own evidence (``region_x``) is below ρ_off too — an arm whose
    corridor moved off the change it triggered on does not release; NaN is not clear."""
    cfg = replace(CFG, release_region=True)
    latch = Latch(cfg)
    assert _run(latch, _active(3))[-1].y
    for _ in range(8):
        s = latch.update(COLD, 0.0, Q, TAU_LOW, region_x=0.6)
        assert s.y and s.gated == "region" and s.count_off == 0
    assert latch.update(COLD, 0.0, Q, TAU_LOW, region_x=float("nan")).gated == "region"
    out = [latch.update(COLD, 0.0, Q, TAU_LOW, region_x=0.05) for _ in range(cfg.n_off)]
    assert all(s.y for s in out[:-1]) and not out[-1].y
    latch = Latch(replace(CFG, release_region=False))  # off: the corridor alone decides
    _run(latch, _active(3))
    out = [latch.update(COLD, 0.0, Q, TAU_LOW, region_x=0.6) for _ in range(CFG.n_off)]
    assert not out[-1].y


def test_a_departed_event_is_not_counted_and_its_afterglow_does_not_latch():
    cfg = LatchConfig(rho_on=0.2, rho_off=0.08, n_on=4, n_off=2, patch_on=0.25)
    R = np.zeros((4, 4))
    R[1, 1] = R[1, 2] = 1.0
    q, tau = np.zeros(7), np.zeros(7)
    latch = Latch(cfg)
    for _ in range(3):
        st = latch.update(R, 0.5, q, tau)
    assert (st.count_on, st.y) == (3, False)
    # the event has gone, the frames still active (the belief settling): not counted, held
    for _ in range(5):
        st = latch.update(R, 0.5, q, tau, departed=True)
        assert (st.count_on, st.gated, st.y) == (3, "departed", False)
    st = latch.update(R * 0, 0.0, q, tau)  # the evidence has gone too: the count resets
    assert (st.count_on, st.y) == (0, False)
    for _ in range(4):  # a presence of n_on frames still rises
        st = latch.update(R, 0.5, q, tau)
    assert st.y
    # while y is up, departed is the release rules' business, not this one's
    assert latch.update(R, 0.5, q, tau, departed=True).y


def test_an_uncertain_frame_holds_the_count_on_the_rise_side_only():
    cfg = LatchConfig(rho_on=0.2, rho_off=0.08, n_on=3, n_off=2, patch_on=0.25)
    R = np.zeros((4, 4))
    R[1, 1] = 1.0
    q, tau = np.zeros(7), np.zeros(7)
    latch = Latch(cfg)
    latch.update(R, 0.5, q, tau)
    st = latch.update(R * 0, 0.0, q, tau, uncertain=True)  # discounted: held, not reset
    assert (st.count_on, st.gated, st.y) == (1, "uncertain", False)
    st = latch.update(R * 0, 0.0, q, tau)  # a quiet frame that can tell resets
    assert st.count_on == 0
    for _ in range(3):
        st = latch.update(R, 0.5, q, tau)
    assert st.y
    st = latch.update(R * 0, 0.0, q, tau, uncertain=True)  # a release frame as any other
    assert st.y and st.gated == "" and st.count_off == 1
    assert not latch.update(R * 0, 0.0, q, tau).y
