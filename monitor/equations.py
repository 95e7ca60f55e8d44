"""The PATCH monitor's equations (paper section 3.2), one small pure function each.

Every function here is a pure function of arrays (numpy; eq. 3 also torch), named after the
paper, with the equation it implements in its docstring, so the code can be held against the
paper line by line. The only state is :class:`Latch` (``Latch_int`` of eq. 8), a small class.
The rules beyond the paper are named for what they do; their reasons and measurements are in
docs/benchmark.md, "The monitor's rules beyond the paper".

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
    the observation is kept where innovation is low or self-explained, the predicted normal
    latent written where external innovation is active. ``settled`` (boolean ``(h, w)``,
    :func:`settled_patches` / :func:`event_departed`, the re-settling rules): patches whose
    event has receded are accepted too (α = 1).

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
    """Re-settling while held: where a latched event has receded (eq. 6's release side).

    ``change_now``: :func:`latent_change` of the observation from the belief before the event;
    ``change_event``: the largest such change per patch while the event was localised. A patch
    is settled where the event changed it and at most ``kappa`` of that is left (relative, so
    no latent scale enters). With ``core`` (K at the rise, boolean ``(h, w)``): once every core
    patch is down to κ of the core's largest change, every changed patch where that holds
    settles too — unless a core patch has not settled by its own ratio and the view is not
    ``at_rest`` (boolean ``(h, w)``; None: everywhere). An obstacle that stays keeps its
    strongest patch changed and settles nothing this way.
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
    """Re-settling while a rise is counted: where the counted event has gone (eq. 6's rise
    side). The event has gone when what is left in *every* ``core`` patch (where it was
    localised) is at most ``kappa`` of the core's largest change; then every patch it changed
    where that holds is returned, else none. A whole-event test: an obstacle that stays but
    recedes in patches it only passed through keeps its strongest patch changed.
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

    ``η`` = the ``percentile`` (p99.5, appendix "Score and Threshold Audit") of the training
    residuals; ``s_η`` = ``p_percentile(val) − median(val)`` of the validation residuals, how
    far a normal residual's tail reaches above its middle (robust, in nats per channel), at
    least ``min_scale``. Inputs of any shape are flattened. Returns ``(eta, s_eta)``; raises
    ValueError on empty or non-finite residuals (a broken F_θ or encoder, not to be hidden).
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
    """Parameters of ``Latch_int`` (eq. 8); counts are in monitor frames."""

    rho_on: float = 0.25
    """ρ_t at or above which a frame is active (``rho_off < rho_on``)."""
    rho_off: float = 0.10
    """ρ_t below which a frame is a release frame."""
    n_on: int = 5
    """Consecutive counted active frames before y rises."""
    n_off: int = 10
    """Consecutive release frames before y clears."""
    patch_on: float = 0.3
    """R̄_t at or above which a patch is in the region K_t."""
    min_region_patches: int = 1
    """Patches K_t needs for a frame to be active."""
    effort_gate: float = float("inf")
    """N·m: above it (:func:`effort_measure`) the arm is in high-effort contact."""
    transient_frames: int = 3
    """A high-effort run this short is a contact transient (its active frames not counted)."""
    release_region: bool = True
    """Release on the latched region: a release frame also needs X over K_rise < ``rho_off``."""
    rise_hold: bool = True
    """Rise hysteresis: ρ_t in [``rho_off``, ``rho_on``) holds a rise count, not resets it."""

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
    """One frame's output of ``Latch_int``: the trigger ``y``, the region K_t (boolean
    ``(h, w)``), whether the frame was ``active``, the counters, the ``effort`` measure (N·m)
    and ``gated``, the rule that acted on the frame: ``""`` none; ``"transient"`` (an active
    frame in a contact transient, not counted) and ``"contact"`` (a release frame in contact,
    not counted), the paper's effort terms; ``"occluded"`` (neither counted nor
    reset) and ``"occluded-contact"`` (counted: sustained contact), the occlusion hold;
    ``"contact-hold"``; ``"rise-hold"`` (rise hysteresis); ``"region"`` (release on the latched
    region); ``"uncertain"`` (the uncertain-prediction hold); ``"departed"`` (the counted
    event has gone: the frame is not counted).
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
    """``Latch_int`` of eq. 8: (y_t, K_t) = Latch_int(R̄_t, ρ_t, q_t, τ_t), per :meth:`update`.

    The paper's latch: a frame is active when ρ_t ≥ ``rho_on`` and the region
    ``R̄_t ≥ patch_on`` has ``min_region_patches``; y rises on the ``n_on``-th consecutive
    counted active frame and clears on the ``n_off``-th consecutive release frame (ρ_t <
    ``rho_off`` at low effort). Its effort terms: an active frame in a high-effort run of at
    most ``transient_frames`` is not counted (an expected contact transient), and a release
    frame in high effort resets the release count (no release during contact). While y is up,
    K_t is the region frozen at the rise (K_rise) ∪ the region now. ``q`` is validated only.

    Beyond the paper (switches in :class:`LatchConfig`, inputs of :meth:`update`): the
    occlusion hold, the contact hold, rise hysteresis, the uncertain-prediction hold and
    release on the latched region (docs/benchmark.md).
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
        departed: bool = False,
    ) -> LatchState:
        """Advance one frame. ``R_bar`` (h, w); ``rho`` the score of eq. 7; ``q``, ``tau``
        (7,); ``tau_ref`` optional expected efforts (7,) or (6,). The inputs of the rules
        beyond the paper: ``occluded``, the evidence region is hidden by the robot itself (the
        occlusion hold); ``covered``, the frame would be active without the self-motion
        discount (the contact hold); ``region_x``, the mean X over K_rise (release on the
        latched region; None: the corridor decides); ``uncertain``, F_θ's σ over the evidence
        region has grown (the uncertain-prediction hold); ``departed``, the event the rise is
        counted on has gone from the view (:func:`event_departed`): the frame is not counted
        (nor does it reset the count), so what the event leaves behind for a few frames while
        the belief settles is not counted as its presence; the count resets as usual once the
        evidence has gone."""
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
            if departed and self.count_on > 0:
                gated = "departed"  # neither counted nor reset: what it left is settling
            elif active:
                if 1 <= self.high_run <= cfg.transient_frames:
                    gated = "transient"
                else:
                    self.count_on += 1
            elif occluded and high and self.high_run > cfg.transient_frames:
                gated = "occluded-contact"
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
            if self.count_on >= cfg.n_on:
                self.y = True
                self.count_on = 0
                self.count_off = 0
                self.region_rise = region_now.copy()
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
