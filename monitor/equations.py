"""The PATCH monitor's equations (paper section 3.2), one small pure function each.

Every function here is a pure numpy function of arrays, named after the paper, with the
equation it implements in its docstring, so the code can be held against the paper line by
line. The only state is :class:`Latch` (``Latch_int`` of eq. 8), a small class.

Shapes: a latent ``z`` is ``(C, h, w)``; every map (``e``, ``psi``, ``S``, ``P``, ``X``, ``R``,
``R_bar``, ``alpha``) is ``(h, w)``. Maps are returned as ``float64``.

Equation numbers follow the paper's order of display equations in section 3.2:
eq. 3 innovation, eq. 4 evidence (psi, X), eq. 5 corridor (``monitor/geometry.py``),
eq. 6 belief, eq. 7 spatial (R, rho), eq. 8 certify (EMA, Latch_int), eq. 9 the signal.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt
import torch

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
Array = Any
"""A numpy array or a torch tensor (eq. 3 takes either)."""

LOG_2PI_HALF = 0.5 * math.log(2.0 * math.pi)
"""The constant 0.5·log(2π) of the Gaussian negative log-likelihood."""


def _map(name: str, value: npt.ArrayLike) -> FloatArray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim != 2:
        raise ValueError(f"{name} must be an (h, w) map, got shape {arr.shape}")
    return arr


def _same_shape(**maps: np.ndarray) -> None:
    shapes = {name: np.shape(m) for name, m in maps.items()}
    if len(set(shapes.values())) > 1:
        raise ValueError(f"maps must share one (h, w) shape, got {shapes}")


# --------------------------------------------------------------------------- eq. 3


def gaussian_nll(z: Array, mu: Array, log_sigma: Array) -> Array:
    """Per element ``−log N(z; μ, σ²) = ½ log 2π + log σ + ½ ((z − μ) / σ)²``, the summand of
    eq. 3, for numpy arrays or torch tensors in their own precision (torch keeps the graph)."""
    exp = torch.exp if isinstance(z, torch.Tensor) else np.exp
    return LOG_2PI_HALF + log_sigma + 0.5 * ((z - mu) * exp(-log_sigma)) ** 2


def innovation(
    z: Array,
    mu: Array,
    log_sigma: Array | None = None,
    *,
    dtype: npt.DTypeLike = np.float64,
) -> Array:
    """Patch-wise latent innovation e_t (eq. 3, ``eq:innovation``), nats per channel:
    ``e(i, j) = 1/C · Σ_c −log N(z(c,i,j); μ(c,i,j), σ²(c,i,j))``.

    ``z``, ``mu``, ``log_sigma``: ``(…, C, h, w)`` (the observed latent, F_θ's predicted mean
    and log standard deviation, eq. 2); returns ``(…, h, w)``. ``log_sigma`` None: σ = 1
    (the persistence model), ``e = ½ log 2π + ½ · mean_c (z − μ)²``. Torch tensors in: a
    tensor of their dtype out (the training loss). numpy in: numpy out, computed in ``dtype``
    (float64 as every map here; float32 halves a calibration's memory).
    """
    ins = (z, mu) if log_sigma is None else (z, mu, log_sigma)
    on_torch = isinstance(z, torch.Tensor)
    if any(isinstance(a, torch.Tensor) != on_torch for a in ins):
        raise TypeError("innovation: give z, mu and log_sigma all as numpy or all as torch")
    if not on_torch:
        ins = tuple(np.asarray(a, dtype=dtype) for a in ins)
    _check_latents(*ins)
    if log_sigma is None:
        d = ins[0] - ins[1]
        return LOG_2PI_HALF + 0.5 * (d * d).mean(axis=-3)
    return gaussian_nll(*ins).mean(axis=-3)


def _check_latents(z: Array, *others: Array) -> None:
    if z.ndim < 3:
        raise ValueError(f"latent z must be (C, h, w) or (…, C, h, w), got shape {tuple(z.shape)}")
    if any(tuple(o.shape) != tuple(z.shape) for o in others):
        shapes = ", ".join(str(tuple(a.shape)) for a in (z, *others))
        raise ValueError(f"z, mu and log_sigma must share one (C, h, w) shape, got {shapes}")


# --------------------------------------------------------------------------- eq. 4


def psi(e: npt.ArrayLike, eta: float, s_eta: float) -> FloatArray:
    """Normalised innovation ψ(e) (eq. 4, ``eq:evidence``): ``clip((e − η)/s_η, 0, 1)``.

    ``eta`` (η): the training residual threshold; ``s_eta`` (s_η > 0): the validation
    residual scale (both from :func:`calibrate`).
    """
    if not (math.isfinite(eta) and math.isfinite(s_eta)) or s_eta <= 0:
        raise ValueError(f"psi needs a finite eta and a positive s_eta, got {eta}, {s_eta}")
    e = _map("e", e)
    return np.clip((e - eta) / s_eta, 0.0, 1.0)


def external_evidence(psi_map: npt.ArrayLike, S: npt.ArrayLike) -> FloatArray:
    """External evidence X_t (eq. 4, ``eq:evidence``): ``X = ψ(e) · (1 − S)``.

    ``psi_map``: ψ(e_t) ``(h, w)``; ``S``: the self-motion support S_t ∈ [0, 1] ``(h, w)``.
    """
    psi_map, S = _map("psi", psi_map), _map("S", S)
    _same_shape(psi=psi_map, S=S)
    return psi_map * (1.0 - S)


# --------------------------------------------------------------------------- eq. 6


def belief_update(
    z: npt.ArrayLike,
    mu: npt.ArrayLike,
    psi_map: npt.ArrayLike,
    S: npt.ArrayLike,
    settled: npt.ArrayLike | None = None,
) -> tuple[FloatArray, FloatArray]:
    """Belief memory b_t (eq. 6, ``eq:belief``).

    ``α(i,j) = max(1 − ψ(e(i,j)), S(i,j))``, ``b(c,i,j) = α z(c,i,j) + (1 − α) μ(c,i,j)``:
    the observed latent is kept where innovation is low or self-explained, the predicted
    normal latent is written where external innovation is active.

    ``settled`` (optional boolean ``(h, w)``, see :func:`settled_patches`): patches of a
    latched event whose change has receded while the robot holds still; the observation is
    accepted there too (``α = 1``), so a region that re-settled close to — but not exactly at
    — its pre-event view becomes the monitor's context again instead of staying frozen.

    ``z``, ``mu``: ``(C, h, w)``; ``psi_map``, ``S``: ``(h, w)``. Returns ``(b (C, h, w),
    alpha (h, w))``.
    """
    z = np.asarray(z, dtype=np.float64)
    mu = np.asarray(mu, dtype=np.float64)
    psi_map, S = _map("psi", psi_map), _map("S", S)
    if z.ndim != 3 or mu.shape != z.shape:
        raise ValueError(f"z and mu must share one (C, h, w) shape, got {z.shape}, {mu.shape}")
    _same_shape(psi=psi_map, S=S, z=z[0])
    alpha = np.maximum(1.0 - psi_map, S)
    if settled is not None:
        settled = np.asarray(settled, dtype=bool)
        _same_shape(psi=psi_map, settled=settled)
        alpha = np.where(settled, 1.0, alpha)
    b = alpha[None] * z + (1.0 - alpha[None]) * mu
    return b, alpha


def latent_change(z: npt.ArrayLike, ref: npt.ArrayLike) -> FloatArray:
    """Per-patch squared latent change ``d(i,j) = 1/C · Σ_c (z(c,i,j) − ref(c,i,j))²``.

    ``z``, ``ref``: ``(C, h, w)``. Returns ``(h, w)``."""
    z = np.asarray(z, dtype=np.float64)
    ref = np.asarray(ref, dtype=np.float64)
    if z.ndim != 3 or ref.shape != z.shape:
        raise ValueError(f"z and ref must share one (C, h, w) shape, got {z.shape}, {ref.shape}")
    d = z - ref
    return (d * d).mean(axis=0)


def settled_patches(
    change_now: npt.ArrayLike,
    change_event: npt.ArrayLike,
    kappa: float,
    core: npt.ArrayLike | None = None,
    at_rest: npt.ArrayLike | None = None,
) -> BoolArray:
    """Where a latched event has receded (the release side of eq. 6 and the latch, eq. 8).

    ``change_now``: :func:`latent_change` of the current observation from the belief held
    before the event began; ``change_event``: the largest such change each patch showed while
    the event was being localised (up to the latch rising). A patch is settled when the event
    changed it (``change_event > 0``) and what is left of that change is at most the fraction
    ``kappa`` of it: ``change_now ≤ κ · change_event``. Relative to the event's own change, so
    no absolute latent scale enters (obstacle colour, lighting and camera set the scale).

    ``core`` (optional boolean ``(h, w)``): the region where the event was localised (the
    latch's K at the rise). Once what is left in *every* core patch is at most κ of the
    core's largest change (``change_now ≤ κ · max_core change_event`` — the event itself has
    gone), every patch the event changed is settled where that holds too, core or periphery:
    a cloth the arm carried or pulled aside under a box, the box's edge, are small beside what
    the event did and stay put, so their own ratio never falls. The core patch with the
    largest change must come down to κ of its *own* change, so an obstacle that stays (its
    strongest patch still changed) settles nothing this way. Where a core patch has not
    settled by its own ratio, this needs the view at rest (``at_rest``, boolean ``(h, w)``;
    None: everywhere): a person still standing a rack up passes through views that are, for
    a moment, close to the pre-event one (development split 3, rack 503008: released while
    the hand was still moving, then re-triggered on the rack's final pose).
    """
    now, ev = _map("change_now", change_now), _map("change_event", change_event)
    _same_shape(change_now=now, change_event=ev)
    if not 0.0 <= kappa < 1.0:
        raise ValueError(f"kappa must lie in [0, 1), got {kappa}")
    settled = (ev > 0.0) & (now <= kappa * ev)
    if core is None:
        return settled
    core = np.asarray(core, dtype=bool)
    _same_shape(change_now=now, core=core)
    if not core.any():
        return settled
    peak = float(ev[core].max())
    receded = (ev > 0.0) & (now <= kappa * peak)
    if settled[core].all():
        return settled | receded
    rest = np.ones(now.shape, bool) if at_rest is None else np.asarray(at_rest, dtype=bool)
    _same_shape(change_now=now, at_rest=rest)
    receded &= rest
    if not (settled | receded)[core].all():
        return settled
    return settled | receded


def event_departed(
    change_now: npt.ArrayLike,
    change_event: npt.ArrayLike,
    kappa: float,
    core: npt.ArrayLike,
) -> BoolArray:
    """Where an event whose rise is being counted has gone (the rise side of eq. 6).

    The event has departed when what is left of it in *every* patch of ``core`` (the region
    where it has been localised while counted) is at most the fraction ``kappa`` of the
    core's largest change: ``max_core change_now ≤ κ · max_core change_event``. Then every
    patch it changed where that holds (``change_event > 0`` and ``change_now ≤ κ · max``) is
    returned; otherwise none. A whole-event test, unlike the per-patch ratio of
    :func:`settled_patches`: an obstacle that stays but looks smaller at rest than while it
    came in (closer to the camera) recedes in the patches it only passed through, while
    its strongest patch stays changed, so nothing of it departs.
    """
    now, ev = _map("change_now", change_now), _map("change_event", change_event)
    core = np.asarray(core, dtype=bool)
    _same_shape(change_now=now, change_event=ev, core=core)
    if not 0.0 <= kappa < 1.0:
        raise ValueError(f"kappa must lie in [0, 1), got {kappa}")
    none = np.zeros(now.shape, bool)
    if not core.any():
        return none
    peak = float(ev[core].max())
    if peak <= 0.0 or float(now[core].max()) > kappa * peak:
        return none
    return (ev > 0.0) & (now <= kappa * peak)


# --------------------------------------------------------------------------- eq. 7


def corridor_evidence(
    X: npt.ArrayLike, P: npt.ArrayLike, eps: float = 1e-6
) -> tuple[FloatArray, float]:
    """Corridor evidence R_t and score ρ_t (eq. 7, ``eq:spatial``).

    ``R = P ⊙ X`` and ``ρ = <R, P> / (<P, P> + ε)``. For a binary corridor P, ρ is the mean
    of X inside the corridor (up to ε); for a soft P it is the P-weighted score. An empty
    corridor (P = 0) gives ρ = 0.
    """
    X, P = _map("X", X), _map("P", P)
    _same_shape(X=X, P=P)
    R = P * X
    rho = float(np.sum(R * P) / (np.sum(P * P) + eps))
    return R, rho


# --------------------------------------------------------------------------- eq. 8


def ema(R_bar_prev: npt.ArrayLike | None, R: npt.ArrayLike, lam: float) -> FloatArray:
    """Temporal accumulation R̄_t (eq. 8, ``eq:certify``): ``R̄_t = λ R̄_{t−1} + (1 − λ) R_t``.

    ``R_bar_prev`` None means the memory starts empty (R̄_{−1} = 0). ``lam`` (λ) ∈ [0, 1).
    """
    if not 0.0 <= lam < 1.0:
        raise ValueError(f"EMA factor lambda must lie in [0, 1), got {lam}")
    R = _map("R", R)
    if R_bar_prev is None:
        return (1.0 - lam) * R
    prev = _map("R_bar_prev", R_bar_prev)
    _same_shape(R_bar_prev=prev, R=R)
    return lam * prev + (1.0 - lam) * R


# --------------------------------------------------------------------------- calibration


def calibrate(
    residuals_train: npt.ArrayLike,
    residuals_val: npt.ArrayLike,
    percentile: float = 99.5,
    *,
    min_scale: float = 1e-3,
) -> tuple[float, float]:
    """Residual calibration of eq. 4: the threshold η and the scale s_η.

    - ``η`` = the ``percentile`` (p99.5, paper appendix "Score and Threshold Audit") of the
      training per-patch residuals e (all frames, all patches, flattened).
    - ``s_η`` = ``p_percentile(val) − median(val)``: the distance from the middle to the tail
      of the *validation* residuals, i.e. how far a normal residual's tail reaches above its
      typical value. ψ then reaches 1 when a residual exceeds η by as much again, so a patch
      needs roughly twice the normal tail excess to count as full evidence. It is robust (two
      order statistics, no variance) and in the same units as e (nats per channel). It is
      clipped below at ``min_scale`` so a degenerate (constant) validation set still gives
      a usable positive scale.

    Both inputs may have any shape; they are flattened. Returns ``(eta, s_eta)``, finite,
    ``s_eta > 0``. Raises ValueError on empty input or on any non-finite residual (NaN/inf
    residuals mean the dynamics model or the encoder is broken; calibrating on them would
    hide that).
    """
    if not 0.0 < percentile < 100.0:
        raise ValueError(f"percentile must lie in (0, 100), got {percentile}")
    if not min_scale > 0:
        raise ValueError(f"min_scale must be positive, got {min_scale}")
    out = []
    for name, r in (("training", residuals_train), ("validation", residuals_val)):
        r = np.asarray(r, dtype=np.float64).ravel()
        if r.size == 0:
            raise ValueError(f"calibrate: the {name} residuals are empty")
        bad = int(np.count_nonzero(~np.isfinite(r)))
        if bad:
            raise ValueError(
                f"calibrate: {bad} of {r.size} {name} residuals are NaN or inf; "
                "check the latent dynamics model's outputs before calibrating"
            )
        out.append(r)
    train, val = out
    eta = float(np.percentile(train, percentile))
    s_eta = float(np.percentile(val, percentile) - np.median(val))
    return eta, max(s_eta, float(min_scale))


# --------------------------------------------------------------------------- eq. 8: Latch_int


@dataclass(frozen=True)
class LatchConfig:
    """Parameters of ``Latch_int`` (eq. 8).

    - ``rho_on`` / ``rho_off``: hysteresis on ρ_t; ``rho_off < rho_on``.
    - ``n_on``: consecutive counted active frames before y rises.
    - ``n_off``: consecutive release frames before y clears.
    - ``patch_on``: per-patch threshold on R̄_t that defines the region K_t.
    - ``min_region_patches``: an active frame needs at least this many K patches.
    - ``effort_gate``: N·m; the arm is in high-effort contact while its effort measure
      (see :func:`effort_measure`) exceeds it.
    - ``transient_frames``: a high-effort run of at most this many consecutive frames is an
      expected contact transient: active frames inside it are not counted toward ``n_on``.
    """

    rho_on: float = 0.25
    rho_off: float = 0.10
    n_on: int = 5
    n_off: int = 10
    patch_on: float = 0.3
    min_region_patches: int = 1
    effort_gate: float = float("inf")
    transient_frames: int = 3
    occluded_counts: bool = True
    """Rule 7 while a rise is counted: an occluded frame counts toward ``n_on`` (else it only
    holds the count)."""
    release_region: bool = True
    """Rule 10: release needs the latched region to clear too: a release frame also has the mean
    external evidence X over K_rise (``region_x``, wherever the corridor now is) below
    ``rho_off``. Without it an arm pushing past the change it triggered on moves its
    corridor off the change and releases with the change still there."""
    rise_hold: bool = True
    """Rule 9, hysteresis on the rise side: while a rise is counted, a frame whose ρ_t has
    fallen below ``rho_on`` but not below ``rho_off``, with the region still there, neither
    counts nor resets ``count_on`` (``gated = "rise-hold"``)."""

    rise_core_free: bool = True
    """Rule 12: the latched region is where the event was localised while the arm was free.
    Once a high-effort run begins while a rise is counted, the region stops being learned
    (``region_free``: the union of ``region_now`` over the counted frames before it); on the
    rising frame ``K_rise = region_now ∩ region_free`` when that keeps at least
    ``min_region_patches`` (else ``region_now``). In contact the stall gate withholds the
    arm's own S_t, so its own body and whatever it pushed show as evidence (and stay in R̄_t
    through the EMA); latched into K_rise, that is a region the release (rule 10) waits on
    and that never returns to the pre-event view while the arm holds where it stalled."""

    def __post_init__(self) -> None:
        if not self.rho_off < self.rho_on:
            raise ValueError(f"latch needs rho_off < rho_on, got {self.rho_off}, {self.rho_on}")
        if self.n_on < 1 or self.n_off < 1:
            raise ValueError(f"latch needs n_on, n_off >= 1, got {self.n_on}, {self.n_off}")
        if self.min_region_patches < 0 or self.transient_frames < 0:
            raise ValueError("min_region_patches and transient_frames must be >= 0")
        if not self.effort_gate > 0:
            raise ValueError(f"effort_gate must be positive (N·m), got {self.effort_gate}")


@dataclass(frozen=True)
class LatchState:
    """One frame's output of ``Latch_int``.

    ``y``: the trigger y_t. ``region``: K_t, a boolean ``(h, w)`` patch mask. ``active``: this
    frame met the rise condition (before effort gating). ``count_on`` / ``count_off``: the
    current consecutive-frame counters. ``effort``: the effort measure (N·m). ``gated``: ``""``
    (no gating this frame), ``"transient"`` (an active frame inside a short high-effort
    transient was not counted), ``"contact"`` (a release frame during high-effort contact
    was not counted), ``"occluded"`` / ``"occluded-contact"`` / ``"occluded-count"`` (rule 7)
    or ``"contact-hold"`` (rule 8: a rise count held through a non-active frame of sustained
    contact), ``"rise-hold"`` (rule 9: held between ρ_off and ρ_on), ``"region"`` (rule 10:
    a quiet corridor frame that is no release frame while the latched region still shows the
    change) or ``"uncertain"`` (rule 11: a rise count held while the prediction's σ over the
    region has grown).
    """

    y: bool
    region: BoolArray
    active: bool
    count_on: int
    count_off: int
    effort: float = 0.0
    gated: str = ""


def effort_measure(tau: npt.ArrayLike, tau_ref: npt.ArrayLike | None = None) -> float:
    """The latch's effort measure (N·m): ``max_j |τ_j − τ_ref,j|`` over the 6 arm joints,
    or ``max_j |τ_j|`` without a reference. The gripper force (index 6, N) is not part of it.
    NaN in τ gives NaN (the latch treats that as high effort)."""
    tau = np.asarray(tau, dtype=np.float64).ravel()[:6]
    if tau_ref is not None:
        tau = tau - np.asarray(tau_ref, dtype=np.float64).ravel()[:6]
    if tau.size == 0:
        raise ValueError("tau is empty")
    a = np.abs(tau)
    return float("nan") if np.isnan(a).any() else float(a.max())


@dataclass
class Latch:
    """``Latch_int`` of eq. 8: (y_t, K_t) = Latch_int(R̄_t, ρ_t, q_t, τ_t).

    Per frame:

    1. *Region*: ``region_now = R̄_t ≥ patch_on``.
    2. *Active*: ``ρ_t ≥ rho_on`` and ``|region_now| ≥ min_region_patches``.
    3. *Effort*: ``high = effort_measure(τ_t, τ_ref) > effort_gate`` (NaN counts as high);
       ``high_run`` counts consecutive high-effort frames.
    4. *Rise* (y down): an active frame increments ``count_on``; a non-active frame resets it
       to 0 (a gap restarts the count). An active frame while ``1 ≤ high_run ≤
       transient_frames`` (an expected contact transient) is not counted and does not reset
       the count (``gated = "transient"``). Once a high-effort run outlasts
       ``transient_frames`` it is sustained contact (e.g. pushing against an obstacle) and
       active frames count again. y rises on the ``n_on``-th counted active frame.
    5. *Release* (y up): a release frame is ``ρ_t < rho_off`` with low effort; it increments
       ``count_off``. Any other frame resets ``count_off`` to 0: ρ between ``rho_off`` and
       ``rho_on`` (hysteresis) and release frames during high-effort contact
       (``gated = "contact"``) both do, so the release window is ``n_off`` consecutive
       quiet, low-effort frames. y clears on the ``n_off``-th.
    6. *Region policy*: while y is down, ``K_t = region_now``. On the rising frame the region
       is frozen as ``K_rise``; while y stays up ``K_t = K_rise ∪ region_now`` (a stable
       target that always contains where the event was first localised, plus wherever the
       evidence is now). When y clears, ``K_t = region_now`` again.

    7. *Occlusion* (``occluded=True``: the robot's own body covers the evidence region, so
       the monitor cannot see whether the change is still there): while y is down, a
       non-active occluded frame neither counts nor resets ``count_on`` — unless the arm is in
       sustained high-effort contact (a high-effort run longer than ``transient_frames``):
       then it is pushing into the hidden region where the external change was localised, and
       the frame counts (``gated = "occluded-contact"``). With ``occluded_counts`` (the
       default) an occluded frame while a rise is being counted (``count_on ≥ 1``) counts too
       (``gated = "occluded-count"``): the robot is then *at* the place where an external
       change was localised and cannot see whether it is still there, and a monitor that
       cannot decide holds — held counts that only waited for the robot to move off were
       reset by the belief it had learned meanwhile, or never resumed while the arm hovered
       over a hand (development split 3/4: racks at 22–23 of 24 for 4 s, a hand at 20 of 24
       to the end). While y is up, an occluded frame is not a release frame
       (``gated = "occluded"``). Not seeing is never evidence of clearance — the fail-safe
       reading of "clears after n_off release frames".

    8. *Contact* (y down, a rise being counted, ``count_on ≥ 1``): during sustained
       high-effort contact (a high-effort run longer than ``transient_frames``) a non-active
       frame that is ``covered`` — the innovation is still there, only the self-motion
       support S_t discounts it — neither counts nor resets ``count_on``
       (``gated = "contact-hold"``). An arm
       pushing into the corridor where external evidence was being counted covers that
       evidence with its own body (S_t explains it away, X = ψ(1 − S) drops) while it is
       stalled against the change; the dimming is the contact, not the change going away.
       Measured (development split, a hand on the towel arm's path): the count reached 22 of
       24 before the arm's body covered the hand and ρ fell below ρ_on, with the effort
       measure at 40 N·m against a 12 N·m gate.

    9. *Rise hysteresis* (``rise_hold``; y down, a rise being counted): a frame whose ρ_t is
       below ``rho_on`` but not below ``rho_off``, with at least ``min_region_patches`` in
       the region, neither counts nor resets ``count_on`` (``gated = "rise-hold"``) — the
       hysteresis of eq. 8 on the rising side as well as the releasing one. A change the arm
       approaches dims for a frame or two as its body starts to cover it; that dip is not the
       change going away.
    10. *Release on the region* (``release_region``; y up): a quiet corridor frame is a release
       frame only if the latched region's own external evidence (``region_x``, the mean of X
       over K_rise) is below ``rho_off`` as well (else ``gated = "region"``) — the router
       releases once K_t has cleared for the release window (§ Router), not when the corridor of the
       chunk now running has moved off it.
    11. *Uncertain prediction* (``uncertain=True``: F_θ's own σ over the evidence region has
       grown, so eq. 3 discounts whatever is there): while a rise is counted, a non-active
       uncertain frame neither counts nor resets ``count_on`` (``gated = "uncertain"``). The
       rise side only: held on the release side as well (no release frame while σ stood above
       1.5× its lowest since the count began), 7 of Table 2's 20 held arms never resumed —
       σ over a region a hand has reached into and left does not come back down to the low
       of the count.

    12. *The latched region is localised free* (``rise_core_free``): ``K_rise`` is
       ``region_now`` on the rising frame narrowed to the patches the region showed on the
       frames of the count before its first high-effort frame, when at least
       ``min_region_patches`` remain (else ``region_now``). A count that saw no contact
       latches ``region_now`` as before. Measured (Table 2, C4 hand 500003, with the gate
       fitted on D_train at 9.97 N·m): the first contact frame fell in the transient, the rise
       waited 0.27 s of withheld S and latched 10 patches (the hand's 4 and the arm's own
       push); after the hand had gone 4 of them stayed at ψ = 1 and rule 10 never released.
       With the rule K_rise is 7 patches and the arm resumes at 7.9 s.

    ``q`` is taken for fidelity with eq. 8 and validated, but the default gating uses only τ
    (the effort measure); ``count_on`` is 0 while y is up.
    """

    config: LatchConfig = field(default_factory=LatchConfig)

    def __post_init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        """Back to the initial state: y down, counters zero, no latched region."""
        self.y = False
        self.count_on = 0
        self.count_off = 0
        self.high_run = 0
        self.region_rise: BoolArray | None = None
        self.region_free: BoolArray | None = None
        self.contact_seen = False

    def _learn_free_region(self, region_now: BoolArray, high: bool) -> None:
        """Rule 12's bookkeeping, while y is down: the region localised on counted frames before
        the first high-effort frame of the count (``count_on == 0`` starts afresh)."""
        if self.count_on == 0:
            self.region_free, self.contact_seen = None, False
            return
        if high:
            self.contact_seen = True
        if self.contact_seen:
            return
        if self.region_free is None or self.region_free.shape != region_now.shape:
            self.region_free = region_now.copy()
        else:
            self.region_free |= region_now

    def _rise_region(self, region_now: BoolArray) -> BoolArray:
        """K_rise (rule 12): ``region_now`` narrowed to where the event showed while the arm
        was free, when that keeps enough patches."""
        free = self.region_free
        if not self.config.rise_core_free or free is None or free.shape != region_now.shape:
            return region_now.copy()
        core = region_now & free
        if int(core.sum()) < max(1, self.config.min_region_patches):
            return region_now.copy()
        return core

    def update(
        self,
        R_bar: npt.ArrayLike,
        rho: float,
        q: npt.ArrayLike,
        tau: npt.ArrayLike,
        *,
        tau_ref: npt.ArrayLike | None = None,
        occluded: bool = False,
        covered: bool = False,
        region_x: float | None = None,
        uncertain: bool = False,
    ) -> LatchState:
        """Advance one frame. ``R_bar`` (h, w), ``rho`` the score of eq. 7, ``q`` (7,),
        ``tau`` (7,), ``tau_ref`` optional expected efforts (7,) or (6,); ``occluded``: the
        evidence region is hidden by the robot itself this frame (rule 7); ``covered``: the frame
        would be active without the self-motion discount — ρ of ψ rather than of X = ψ(1 − S)
        reaches ``rho_on`` (rule 8); ``region_x``: the mean external evidence X over the
        latched region K_rise this frame (rule 10; None: not given, the corridor decides);
        ``uncertain``: the prediction cannot tell over the evidence region this frame — its σ
        has grown there (rule 11)."""
        cfg = self.config
        R_bar = _map("R_bar", R_bar)
        q = np.asarray(q, dtype=np.float64)
        if q.ndim != 1 or q.size < 6:
            raise ValueError(f"q must be a joint vector (7,), got shape {q.shape}")
        rho = float(rho)

        region_now = R_bar >= cfg.patch_on
        active = rho >= cfg.rho_on and int(region_now.sum()) >= cfg.min_region_patches
        effort = effort_measure(tau, tau_ref)
        high = math.isnan(effort) or effort > cfg.effort_gate
        self.high_run = self.high_run + 1 if high else 0
        gated = ""

        if not self.y:
            if active:
                if 1 <= self.high_run <= cfg.transient_frames:
                    gated = "transient"
                else:
                    self.count_on += 1
            elif occluded and high and self.high_run > cfg.transient_frames:
                gated = "occluded-contact"
                self.count_on += 1
            elif occluded and cfg.occluded_counts and self.count_on > 0:
                gated = "occluded-count"
                self.count_on += 1
            elif occluded:
                gated = "occluded"
            elif uncertain and self.count_on > 0:
                gated = "uncertain"
            elif covered and self.count_on > 0 and high and self.high_run > cfg.transient_frames:
                gated = "contact-hold"
            elif (
                cfg.rise_hold
                and self.count_on > 0
                and rho >= cfg.rho_off
                and int(region_now.sum()) >= cfg.min_region_patches
            ):
                gated = "rise-hold"
            else:
                self.count_on = 0
            self._learn_free_region(region_now, high)
            if self.count_on >= cfg.n_on:
                self.y = True
                self.count_on = 0
                self.count_off = 0
                self.region_rise = self._rise_region(region_now)
                self.region_free, self.contact_seen = None, False
        else:
            if occluded:
                gated = "occluded"
                self.count_off = 0
            elif rho < cfg.rho_off and (
                cfg.release_region
                and region_x is not None
                and not region_x < cfg.rho_off  # NaN: not clear
            ):
                gated = "region"
                self.count_off = 0
            elif rho < cfg.rho_off:
                if high:
                    gated = "contact"
                    self.count_off = 0
                else:
                    self.count_off += 1
            else:
                self.count_off = 0
            if self.count_off >= cfg.n_off:
                self.y = False
                self.count_off = 0
                self.count_on = 0
                self.region_rise = None

        if self.y and self.region_rise is not None:
            if self.region_rise.shape != region_now.shape:
                raise ValueError(
                    f"R_bar changed shape while latched: {self.region_rise.shape} -> "
                    f"{region_now.shape}"
                )
            region = self.region_rise | region_now
        else:
            region = region_now
        return LatchState(
            y=self.y,
            region=region,
            active=bool(active),
            count_on=self.count_on,
            count_off=self.count_off,
            effort=effort,
            gated=gated,
        )


# --------------------------------------------------------------------------- audit


def audit(P: npt.ArrayLike, R_bar: npt.ArrayLike, patch_on: float) -> dict[str, float | int]:
    """The corridor-overlap audit fields (appendix "Score and Threshold Audit").

    ``corridor_count`` = #patches with P > 0.5; ``overlap_count`` = #patches with P > 0.5
    and R̄ ≥ ``patch_on``; ``overlap_fraction`` = overlap_count / max(corridor_count, 1).
    """
    P, R_bar = _map("P", P), _map("R_bar", R_bar)
    _same_shape(P=P, R_bar=R_bar)
    corridor = P > 0.5
    corridor_count = int(corridor.sum())
    overlap_count = int((corridor & (R_bar >= patch_on)).sum())
    return {
        "overlap_fraction": overlap_count / max(corridor_count, 1),
        "overlap_count": overlap_count,
        "corridor_count": corridor_count,
    }
