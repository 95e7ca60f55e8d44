"""Recalibration from labels: new thresholds for a PATCH checkpoint, F_θ unchanged.

:func:`recalibrate` takes spans of recordings an operator has called clean (sessions labelled
C1, and the windows of triggers they marked "false alarm") and refits what the paper's rules
allow without retraining:

1. **η, s_η per arm** (eq. 4, appendix "Score and Threshold Audit"): the checkpoint's rule on
   the new clean data. η = the ``percentile`` (the checkpoint's, p99.5) of the per-patch
   residuals e_t inside the arm's clean-session spans where the robot's own motion explains
   nothing (S_t < :data:`UNEXPLAINED_S`: the patches where a residual can become evidence),
   s_η = that percentile − their median.
   Each is never set below the checkpoint's own value: what D_train showed to be normal stays
   normal. False-alarm spans do not enter η: they hold the change that raised the alarm, whose
   residuals are not the normal scene's (p99.5 over them lifts η to that change's level and
   mutes every event of its size, real obstructions included); they enter ρ_on's windows.
2. **ρ_on by split conformal** (:mod:`monitor.conformal`) on the clean windows' scores
   :func:`window_scores` at level α, with ρ_t recomputed under the new η, s_η, so ρ_on matches
   the ψ it will see. ρ_on is set strictly above the conformal threshold (the latch compares
   ``ρ ≥ ρ_on``) and never below the checkpoint's ρ_on: recalibration only removes alarms the
   clean data shows. ρ_off keeps the checkpoint's ratio ρ_off/ρ_on (the paper's hysteresis).

The promise: for a new clean window exchangeable with the calibration windows, the latch rises
in it with probability at most α. Windows of one session are not independent (a scene that
looks odd looks odd for a while), so the promise holds as far as the windows are exchangeable.
The score reads ρ_t and the latch's holds as the replay with the checkpoint's latch produced
them (the latch feeds back into the belief, so another ρ_on can change later ticks' ρ_t); the
report therefore also measures the real latch on the calibration windows before and after.

When the windows are too few for α (the conformal rank exceeds their number), η and s_η are
still refit and ρ_on keeps the checkpoint's value; the report says so and how many windows α
needs. The same holds when the clean windows' scores reach ρ's ceiling of 1 (a ρ_on above it
would switch the monitor off). Everything else that cannot be done is an error.
"""

from __future__ import annotations

import heapq
import logging
import math
from collections import defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from monitor.conformal import ConformalThreshold, conformal_threshold, windows_needed
from monitor.equations import LatchConfig
from monitor.patch import Calibration, PatchMonitor
from patchmon.contracts import ARMS
from patchmon.errors import PatchmonError
from patchmon.recording import RecordingError, RecordingReader, location

log = logging.getLogger(__name__)

FALSE_ALARM = "false_alarm"
"""The source of a span an operator marked a false alarm. Every other source (``clean_session``,
``C1``) is a clean session: its residuals refit η and s_η; every source gives ρ_on windows."""

SOURCES = ("clean_session", FALSE_ALARM)
CLEAN_SOURCES = frozenset({"clean_session", "C1"})
"""Span sources whose residuals refit η and s_η (a clean scene). Every other source (a false
alarm; a C2 / C3 label: something beside the path or passing through it, nothing needed a
person) gives ρ_on windows only: its residuals hold the change itself."""
"""The span sources the report always counts windows by (others under their own name)."""

HOLD_GATES = frozenset({"occluded", "occluded-contact", "uncertain", "contact-hold"})
"""Latch gates that keep a rise count whatever ρ_t is (the occlusion, uncertain-prediction and
contact holds): a tick the replay showed under one of them never breaks a run in the score."""

COUNT_GATES = frozenset({"occluded-contact"})
"""Occluded ticks in sustained contact: the occlusion hold counts them whatever ρ_t is."""

ROUNDS = 3
"""At most this many replays at raised thresholds (each scores the windows again)."""
UNEXPLAINED_S = 0.5
"""η's residuals are the patches whose self-motion support S_t is below this: where a residual
can become evidence (X = ψ(e)(1 − S)). The robot's own sweep, which S_t explains, holds the
largest residuals of a replay (its prediction runs from the belief, not from the observed
latents as in D_train's teacher-forced residuals) and would set η to the arm's motion."""
Progress = Callable[[str, int, int, str], None]


class RecalibrationError(PatchmonError, ValueError):
    """Recalibration cannot be done with these inputs (the message says why and what to do)."""


class RecalibrationCancelled(PatchmonError, RuntimeError):
    """The caller's ``cancelled()`` said stop; nothing was changed."""


@dataclass(frozen=True)
class CleanSpan:
    """A stretch of one arm in a recording that an operator called clean: ``t0 ≤ t < t1``
    on the recording's session clock (s). ``source``: ``false_alarm`` (a trigger where nothing
    needed a person) or a clean session's label (``clean_session``, ``C1``)."""

    recording: Path | str
    """The recording's file, or its URL (read through fsspec)."""
    arm: str
    t0: float
    t1: float
    source: str
    session_id: int | None = None
    label_id: int | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "recording", location.locate(self.recording).ref_value())
        if self.arm not in ARMS:
            raise RecalibrationError(f"span arm must be one of {ARMS}, got {self.arm!r}")
        if not (math.isfinite(self.t0) and math.isfinite(self.t1) and self.t1 > self.t0):
            name = location.locate(self.recording).name
            raise RecalibrationError(
                f"span of {name} needs finite t0 < t1, got {self.t0}, {self.t1}"
            )
        if not (isinstance(self.source, str) and self.source):
            raise RecalibrationError(f"span source must be a name, got {self.source!r}")


def _exists(path: Path | str) -> bool:
    """Whether a span's recording is there (a file, or a URL's object; False where the URL's
    storage cannot be reached or its package is missing)."""
    try:
        return location.exists(path)
    except PatchmonError:
        return False


# --------------------------------------------------------------------------- the window score


def _rise_levels(
    rho: npt.ArrayLike,
    *,
    n_on: int,
    kappa: float,
    gated: Sequence[str] | None = None,
) -> np.ndarray:
    """Per tick t, r(t): the largest ρ_on at which ``Latch_int`` could rise at t (see
    :func:`window_scores`). ``rho`` (T,); ``kappa`` = ρ_off/ρ_on (1 without rise hysteresis);
    ``gated`` the latch's gate per tick in the replay (``LatchState.gated``; "failsafe" for a
    fail-safe tick)."""
    rho = np.asarray(rho, dtype=np.float64).ravel()
    T = rho.size
    g = list(gated) if gated is not None else [""] * T
    if len(g) != T:
        raise ValueError(f"gated has {len(g)} ticks, rho {T}")
    inc = np.where(np.isfinite(rho), rho, 0.0)
    keep = inc / kappa
    for u, name in enumerate(g):
        if name in COUNT_GATES:
            inc[u] = math.inf
        if name in HOLD_GATES or name == "failsafe":
            keep[u] = math.inf
    keep = np.maximum(keep, inc)
    out = np.zeros(T)
    need = n_on - 1  # increments before the rise tick's own
    for t in range(T):
        best = -math.inf
        top: list[float] = []  # a min-heap of the `need` largest incs in [τ, t-1]
        floor = min(inc[t], keep[t])
        for tau in range(t - 1, -2, -1):
            if need == 0:
                best = floor
                break
            if tau < 0 or floor <= best:
                break
            floor = min(floor, keep[tau])
            if len(top) < need:
                heapq.heappush(top, inc[tau])
            elif inc[tau] > top[0]:
                heapq.heapreplace(top, inc[tau])
            if len(top) == need:
                best = max(best, min(floor, top[0]))
        out[t] = best if best > -math.inf else 0.0
    return out


def window_scores(
    rho: npt.ArrayLike,
    windows: Sequence[tuple[int, int]],
    latch: LatchConfig,
    gated: Sequence[str] | None = None,
) -> np.ndarray:
    """The score s(w) of each window ``[i0, i1)`` of ticks: the largest ρ_on at which
    ``Latch_int`` (eq. 8, :class:`~monitor.equations.Latch`) could rise at a tick of w, ρ_off
    kept at ``latch``'s ratio. The latch rises in w at ρ_on only if ``s(w) ≥ ρ_on``.

    Derivation from the rise rule. While y is down, the rise count ``count_on`` goes up on an
    *active* tick (ρ_t ≥ ρ_on; one inside a contact transient is only held) and on an occluded
    tick in sustained contact (the occlusion hold); it is held on a rise-hold tick (ρ_t ≥
    ρ_off), on an occluded, uncertain or contact-hold tick and on a transient; on any other
    tick it is reset. y rises on
    the tick that brings it to ``n_on``. So a rise at tick t at ρ_on = r needs a run [τ, t] in
    which every tick keeps the count (ρ_u ≥ κ r, κ = ρ_off/ρ_on, or a hold) and ``n_on`` ticks,
    t among them, may count (ρ_u ≥ r, or occluded in contact). With ``inc(u)`` = ρ_u (+∞ there)
    and ``keep(u)`` = max(inc(u), ρ_u/κ) (+∞ under a hold):

        r(t) = max over τ ≤ t of min(inc(t), min keep[τ..t], the (n_on−1)-th largest inc[τ..t−1])

    and s(w) = max of r(t) over t in w; τ may lie before w (a count begun before the window
    latches into it). The rule's other conditions (the region K_t's ``min_region_patches``,
    transients not counting) only remove rises, so s(w) stays an upper bound. Holds are taken
    where the replay's latch showed them (``gated``); a fail-safe tick (the latch not updated)
    counts as a hold that does not count.
    Without rise hysteresis κ = 1. ``rho`` (T,), a recording's ρ_t for one arm."""
    kappa = latch.rho_off / latch.rho_on if latch.rise_hold else 1.0
    r = _rise_levels(rho, n_on=latch.n_on, kappa=kappa, gated=gated)
    out = np.empty(len(windows))
    for k, (i0, i1) in enumerate(windows):
        if not 0 <= i0 < i1 <= r.size:
            raise ValueError(f"window [{i0}, {i1}) outside the {r.size} ticks")
        out[k] = float(r[i0:i1].max())
    return out


# --------------------------------------------------------------------------- replay


@dataclass
class _Trace:
    """One arm of one replay: per tick t, ρ_t, y_t, the latch's gate, fail-safe."""

    t: list[float] = field(default_factory=list)
    rho: list[float] = field(default_factory=list)
    y: list[bool] = field(default_factory=list)
    gated: list[str] = field(default_factory=list)
    residuals: list[np.ndarray] = field(default_factory=list)
    """Per-patch e_t inside this arm's spans (when collected)."""


def _inside(t: float, spans: Sequence[CleanSpan]) -> bool:
    return any(s.t0 <= t < s.t1 for s in spans)


def _evidence_residuals(sig: Any) -> np.ndarray:
    """The residuals of one tick that can become corridor evidence: inside the corridor
    (P_t ≥ 0.5) where the robot's own motion explains nothing (S_t < :data:`UNEXPLAINED_S`)."""
    e = np.asarray(sig.e, np.float32)
    keep = np.ones(e.shape, bool)
    if sig.S is not None:
        keep &= np.asarray(sig.S) < UNEXPLAINED_S
    if sig.P is not None:
        keep &= np.asarray(sig.P) >= 0.5
    return e[keep].ravel()


def _replay(
    path: Path,
    monitor: PatchMonitor,
    stride: int,
    spans: Sequence[CleanSpan],
    *,
    residuals: bool,
) -> tuple[dict[str, _Trace], str | None]:
    """Run ``monitor`` causally over the recording at ``stride``; per arm its trace (and the
    residuals inside its clean-session ``spans`` when asked). Returns the traces and the
    reader's error (a damaged tail), if any."""
    try:
        reader = RecordingReader(path)
    except RecordingError as exc:
        raise RecalibrationError(f"cannot read the recording of a span: {exc}") from exc
    by_arm = {arm: [s for s in spans if s.arm == arm and s.source in CLEAN_SOURCES] for arm in ARMS}
    traces = {arm: _Trace() for arm in ARMS}
    monitor.reset()
    try:
        for k, rf in enumerate(reader.frames()):
            if k % stride:
                continue
            f = rf.frame
            sigs = monitor.step(f)
            for arm in ARMS:
                sig, tr = sigs[arm], traces[arm]
                tr.t.append(float(f.t))
                tr.rho.append(float(sig.rho))
                tr.y.append(bool(sig.y))
                gate = "failsafe" if sig.failsafe else (sig.latch.gated if sig.latch else "")
                tr.gated.append(gate)
                if residuals and sig.e is not None and _inside(f.t, by_arm[arm]):
                    tr.residuals.append(_evidence_residuals(sig))
    except RecordingError as exc:
        raise RecalibrationError(f"cannot read the recording of a span: {exc}") from exc
    if not traces[ARMS[0]].t:
        raise RecalibrationError(f"the recording {path} has no intact frame to replay")
    return traces, (str(reader.error) if reader.error is not None else None)


def _windows(t: np.ndarray, span: CleanSpan, window_ticks: int) -> list[tuple[int, int]]:
    """Non-overlapping windows of ``window_ticks`` consecutive ticks inside the span (a
    shorter remainder at its end is left out). A false alarm's span shorter than a window (a
    trigger that released within a second) gives the one window from its first tick on, so
    the trigger it marks is never left out."""
    idx = np.flatnonzero((t >= span.t0) & (t < span.t1))
    if span.source == FALSE_ALARM and 0 < len(idx) < window_ticks:
        i0 = int(idx[0])
        return [(i0, min(i0 + window_ticks, len(t)))]
    out = []
    for k in range(len(idx) // window_ticks):
        part = idx[k * window_ticks : (k + 1) * window_ticks]
        if part[-1] - part[0] == window_ticks - 1:  # consecutive ticks
            out.append((int(part[0]), int(part[-1]) + 1))
    return out


def _rises(y: np.ndarray, gated: Sequence[str], i0: int, i1: int) -> bool:
    """Did the latch rise (y from down to up, not a fail-safe hold) at a tick of [i0, i1)?"""
    for i in range(i0, i1):
        if (
            y[i]
            and gated[i] != "failsafe"
            and (i == 0 or not y[i - 1] or gated[i - 1] == "failsafe")
        ):
            return True
    return False


# --------------------------------------------------------------------------- recalibrate


def _monitor_with(
    base: PatchMonitor, calibration: dict[str, Calibration], latch: LatchConfig
) -> PatchMonitor:
    """``base`` with another calibration and latch: the same encoder and F_θ weights."""
    config = replace(base.config, latch=latch)
    mon = PatchMonitor(base.cell, config, base.encoder, base.models, dict(calibration))
    mon.extra = dict(base.extra)
    return mon


def _ceil_grid(x: float, step: float = 1e-4) -> float:
    """The smallest multiple of ``step`` strictly above ``x``."""
    v = (math.floor(x / step) + 1) * step
    v = round(v, 10)
    return v if v > x else float(np.nextafter(x, math.inf))


def _floor_grid(x: float, step: float = 1e-4) -> float:
    """The largest multiple of ``step`` at or below ``x`` (a ρ_on the latch still reaches)."""
    return round(math.floor(x / step) * step, 10)


def _span_ticks(tr: _Trace, span: CleanSpan) -> tuple[int, int] | None:
    t = np.asarray(tr.t)
    idx = np.flatnonzero((t >= span.t0) & (t < span.t1))
    return (int(idx[0]), int(idx[-1]) + 1) if idx.size else None


def _detected(
    traces: dict[Path, dict[str, _Trace]],
    pos_rec: dict[Path, list[CleanSpan]],
    latch: LatchConfig,
) -> list[CleanSpan]:
    """The positive spans whose latch is up at one of their ticks in ``traces``."""
    out = []
    for path, spans in pos_rec.items():
        for sp in spans:
            tr = traces[path][sp.arm]
            w = _span_ticks(tr, sp)
            if w is not None and any(tr.y[w[0] : w[1]]):
                out.append(sp)
    return out


def _positive_levels(
    traces: dict[Path, dict[str, _Trace]], spans: Sequence[CleanSpan], latch: LatchConfig
) -> list[tuple[CleanSpan, float]]:
    """Per positive span, the largest ρ_on at which the latch could rise in it (its window
    score over the whole span, the ticks before it counting) under ``traces``' ρ_t."""
    out = []
    for sp in spans:
        tr = traces[sp.recording][sp.arm]
        w = _span_ticks(tr, sp)
        if w is None:
            continue
        (lv,) = window_scores(tr.rho, [w], latch, tr.gated)
        out.append((sp, float(lv)))
    return out


def rho_thresholds(conf: ConformalThreshold, latch: LatchConfig) -> tuple[float, float, str]:
    """ρ_on and ρ_off from the conformal threshold of the window scores: ρ_on the smallest
    multiple of 10⁻⁴ strictly above it (the latch rises on ``ρ ≥ ρ_on``) and never below
    ``latch.rho_on``; ρ_off at ``latch``'s ratio. ``latch``'s pair is kept, with the reason,
    when the threshold is +∞ (too few windows) or reaches ρ's ceiling of 1. Returns
    ``(rho_on, rho_off, reason)`` (reason empty when ρ_on was raised)."""
    if not conf.finite:
        return latch.rho_on, latch.rho_off, f"ρ_on kept: {conf.reason}"
    if conf.threshold >= 1.0:
        return (
            latch.rho_on,
            latch.rho_off,
            f"ρ_on kept: the conformal threshold {conf.threshold:.4g} reaches ρ's ceiling of 1 "
            "(a ρ_on above it would switch the monitor off); check that these windows are clean",
        )
    rho_on = _ceil_grid(conf.threshold)
    if rho_on <= latch.rho_on:
        return (
            latch.rho_on,
            latch.rho_off,
            "ρ_on kept: the conformal threshold lies below the checkpoint's ρ_on",
        )
    return rho_on, rho_on * (latch.rho_off / latch.rho_on), ""


def recalibrate(
    monitor: PatchMonitor,
    spans: Sequence[CleanSpan],
    *,
    alpha: float = 0.05,
    percentile: float | None = None,
    window_ticks: int = 15,
    stride: int | None = None,
    progress: Progress | None = None,
    cancelled: Callable[[], bool] | None = None,
    positives: Sequence[CleanSpan] = (),
) -> tuple[PatchMonitor, dict[str, Any]]:
    """New thresholds for ``monitor`` from clean ``spans`` (module docstring): returns a new
    PatchMonitor (the same F_θ, the new η, s_η per arm and latch) and a JSON-ready report.

    ``positives``: spans where an operator said something needed a person (C4 labels, approved
    human interventions). Every one the checkpoint detects is kept detected: an arm's η and
    s_η stay the checkpoint's where the refit ones would lose one of its detections, and ρ_on
    is capped below the lowest level at which a kept detection's latch still rises (the report
    says when the cap binds: the conformal bound at α then does not hold).

    ``percentile``: η's percentile (default the checkpoint's ``config.percentile``);
    ``window_ticks``: a window's length in monitor ticks (15 at 15 Hz: 1 s); ``stride``: the
    camera frames per monitor tick (default the checkpoint's). ``progress(stage, done, total,
    message)`` is called per recording of each stage (``replay-checkpoint``, then
    ``replay-calibrated`` when η or s_η changed, then ``replay-recalibrated`` when ρ_on did);
    ``cancelled()`` is asked before each recording (True: :class:`RecalibrationCancelled`).

    The report (JSON-ready): per arm η and s_η before/after with their residual count; ρ_on and
    ρ_off before/after (``rho_reason`` when ρ_on was kept); the windows per source, k, α, the
    conformal result (:meth:`ConformalThreshold.to_dict`), the percentile rule on the same
    scores beside it, the real latch's false alarms on the windows before and after (a rise at
    one of the window's ticks), the guarantee sentence, and every window (its first and last
    tick's time, its score, its false alarm before and after).

    Errors (:class:`RecalibrationError`): no spans, a monitor that is not PATCH, a span whose
    recording cannot be read, no whole window in the spans, bad settings."""
    if not isinstance(monitor, PatchMonitor):
        raise RecalibrationError(
            f"recalibration refits PATCH's thresholds; {type(monitor).__name__} "
            f"({getattr(monitor, 'name', '?')}) is not a PATCH monitor"
        )
    spans = list(spans)
    if not spans:
        raise RecalibrationError(
            "no clean spans to recalibrate from: label sessions clean (C1) or mark false "
            "alarms in Review first"
        )
    for s in spans:
        if not isinstance(s, CleanSpan):
            raise RecalibrationError(f"spans must be CleanSpan, got {type(s).__name__}")
    if not 0.0 < alpha < 1.0:
        raise RecalibrationError(f"alpha must lie in (0, 1), got {alpha!r}")
    cfg = monitor.config
    pct = cfg.percentile if percentile is None else float(percentile)
    if not 0.0 < pct < 100.0:
        raise RecalibrationError(f"percentile must lie in (0, 100), got {pct!r}")
    if isinstance(window_ticks, bool) or not isinstance(window_ticks, int) or window_ticks < 1:
        raise RecalibrationError(f"window_ticks must be a whole number >= 1, got {window_ticks!r}")
    stride = cfg.stride if stride is None else stride
    if isinstance(stride, bool) or not isinstance(stride, int) or stride < 1:
        raise RecalibrationError(f"stride must be a whole number >= 1, got {stride!r}")
    missing = [a for a in ARMS if a not in monitor.calibration]
    if missing:
        raise RecalibrationError(f"the monitor has no calibration for arm(s) {missing}")

    positives = list(positives)
    for s in positives:
        if not isinstance(s, CleanSpan):
            raise RecalibrationError(f"positives must be CleanSpan, got {type(s).__name__}")
    by_rec: dict[Path, list[CleanSpan]] = defaultdict(list)
    for s in spans:
        by_rec[s.recording].append(s)
    pos_rec: dict[Path, list[CleanSpan]] = defaultdict(list)
    for s in positives:
        pos_rec[s.recording].append(s)
        by_rec.setdefault(s.recording, [])
    recordings = sorted(by_rec, key=str)
    for path in recordings:
        if not _exists(path):
            raise RecalibrationError(
                f"the recording of {len(by_rec[path]) + len(pos_rec[path])} span(s) is not "
                f"there: {path}"
            )
    warnings: list[str] = []

    def stage(name: str, mon: PatchMonitor, *, residuals: bool) -> dict[Path, dict[str, _Trace]]:
        out = {}
        for i, path in enumerate(recordings):
            if cancelled is not None and cancelled():
                raise RecalibrationCancelled(f"recalibration cancelled during {name}")
            if progress is not None:
                progress(name, i, len(recordings), location.locate(path).name)
            traces, err = _replay(path, mon, stride, by_rec[path], residuals=residuals)
            if err and name == "replay-checkpoint":
                warnings.append(f"{location.locate(path).name}: read up to damage ({err})")
            out[path] = traces
        if progress is not None:
            progress(name, len(recordings), len(recordings), "done")
        return out

    # 1. the checkpoint as it is: residuals and the false alarms before
    before = stage("replay-checkpoint", monitor, residuals=True)

    # 2. η, s_η per arm by the checkpoint's rule, never below its own
    calibration: dict[str, Calibration] = {}
    arms_report: dict[str, Any] = {}
    for arm in ARMS:
        old = monitor.calibration[arm]
        res = [r for path in recordings for r in before[path][arm].residuals]
        entry: dict[str, Any] = {
            "eta_before": old.eta,
            "s_eta_before": old.s_eta,
            "n_residuals": int(sum(r.size for r in res)),
            "n_ticks": len(res),
        }
        if not res:
            calibration[arm] = Calibration(old.eta, old.s_eta)
            entry.update(
                eta_after=old.eta,
                s_eta_after=old.s_eta,
                reason="η and s_η kept: no clean-session span on this arm",
            )
        else:
            e = np.concatenate(res).astype(np.float64)
            e = e[np.isfinite(e)]
            if e.size == 0:
                raise RecalibrationError(f"the {arm} arm's residuals in the spans are all NaN")
            p, med = float(np.percentile(e, pct)), float(np.median(e))
            eta, s_eta = max(p, old.eta), max(p - med, old.s_eta)
            calibration[arm] = Calibration(eta, s_eta)
            entry.update(
                eta_clean=p,
                s_eta_clean=p - med,
                eta_after=eta,
                s_eta_after=s_eta,
                eta_kept=eta == old.eta,
                s_eta_kept=s_eta == old.s_eta,
            )
        arms_report[arm] = entry

    # 3. the windows (ticks are the same in every replay), then their scores under the new
    # η, s_η with the checkpoint's latch
    windows: list[dict[str, Any]] = []
    for path in recordings:
        for s in by_rec[path]:
            t = np.asarray(before[path][s.arm].t)
            for i0, i1 in _windows(t, s, window_ticks):
                windows.append(
                    {
                        "recording": str(path),
                        "arm": s.arm,
                        "source": s.source,
                        "session_id": s.session_id,
                        "label_id": s.label_id,
                        "t0": float(t[i0]),
                        "t1": float(t[i1 - 1]),
                        "i": (i0, i1),
                    }
                )
    if not windows:
        raise RecalibrationError(
            f"the spans hold no window of {window_ticks} monitor ticks (at stride {stride}); "
            "label longer clean stretches or shorten window_ticks"
        )
    changed = any(
        (calibration[a].eta, calibration[a].s_eta)
        != (monitor.calibration[a].eta, monitor.calibration[a].s_eta)
        for a in ARMS
    )
    latch0 = cfg.latch
    mid_mon = _monitor_with(monitor, calibration, latch0)
    mid = stage("replay-calibrated", mid_mon, residuals=False) if changed else before
    kept = _detected(before, pos_rec, latch0)
    levels = _positive_levels(mid, kept, latch0)
    lost_arms = sorted({p.arm for p, lv in levels if lv < latch0.rho_on})
    for arm in lost_arms:  # the refit η would lose a detection on this arm: keep the old one
        old = monitor.calibration[arm]
        n_lost = sum(1 for p, lv in levels if p.arm == arm and lv < latch0.rho_on)
        calibration[arm] = Calibration(old.eta, old.s_eta)
        arms_report[arm].update(
            eta_after=old.eta,
            s_eta_after=old.s_eta,
            eta_kept=True,
            s_eta_kept=True,
            reason=f"η and s_η kept: the refit ones (η {arms_report[arm].get('eta_clean', 0):.4g}) "
            f"would lose {n_lost} of the arm's labelled detections",
        )
    if lost_arms:
        changed = any(
            (calibration[a].eta, calibration[a].s_eta)
            != (monitor.calibration[a].eta, monitor.calibration[a].s_eta)
            for a in ARMS
        )
        mid_mon = _monitor_with(monitor, calibration, latch0)
        mid = stage("replay-calibrated", mid_mon, residuals=False) if changed else before
        levels = _positive_levels(mid, kept, latch0)

    def score(traces: dict[Path, dict[str, _Trace]], latch: LatchConfig) -> np.ndarray:
        for path in recordings:
            for arm in ARMS:
                mine = [w for w in windows if w["recording"] == str(path) and w["arm"] == arm]
                if not mine:
                    continue
                tr = traces[path][arm]
                sc = window_scores(tr.rho, [w["i"] for w in mine], latch, tr.gated)
                for w, v in zip(mine, sc, strict=True):
                    w["score"] = float(v)
        return np.array([w["score"] for w in windows])

    # 4. ρ_on by split conformal, never below the checkpoint's; ρ_off at its ratio. The scores
    # are read from a replay, and the latch feeds back into the belief (another ρ_on changes
    # later ticks' ρ_t): so the windows are scored again on the replay at the new thresholds,
    # and ρ_on raised again where they ask, for at most ROUNDS replays.
    latch_cur, traces, rounds = latch0, mid, []
    capped = False
    for _ in range(ROUNDS):
        scores = score(traces, latch_cur)
        conf: ConformalThreshold = conformal_threshold(scores, alpha, what="clean window")
        rho_on, rho_off, rho_reason = rho_thresholds(conf, latch_cur)
        cap = min((lv for _, lv in _positive_levels(traces, kept, latch_cur)), default=math.inf)
        if rho_on > latch_cur.rho_on and rho_on > cap:
            new_on = max(latch_cur.rho_on, _floor_grid(cap))
            capped = True
            rho_reason = (
                f"ρ_on capped at {new_on:.4g} (the conformal threshold asks {rho_on:.4g}) to keep "
                f"the {len(kept)} labelled detection(s) the checkpoint makes: the bound at α "
                "does not hold at this ρ_on; the calibration windows' false alarms after are "
                "measured below"
            )
            rho_on, rho_off = new_on, new_on * (latch0.rho_off / latch0.rho_on)
        latch1 = replace(latch_cur, rho_on=rho_on, rho_off=rho_off)
        if latch1 == latch_cur:
            break
        rounds.append(rho_on)
        new = _monitor_with(monitor, calibration, latch1)
        tried = stage("replay-recalibrated", new, residuals=False)
        lost = len(kept) - len(_detected(tried, pos_rec, latch1)) if kept else 0
        if lost > 0:  # the level bounds a rise from above: the replay is the check
            capped = True
            rho_reason = (
                f"ρ_on held at {latch_cur.rho_on:.4g}: at {rho_on:.4g} (what the windows ask) "
                f"{lost} of the {len(kept)} labelled detection(s) the checkpoint makes were lost; "
                "the bound at α does not hold at this ρ_on; the calibration windows' false "
                "alarms after are measured below"
            )
            break
        traces, latch_cur = tried, latch1
        if capped:
            break
    latch1 = latch_cur
    rho_on, rho_off = latch1.rho_on, latch1.rho_off
    if rounds and not capped:
        rho_reason = ""  # raised (the last round's "kept" speaks of its own start)
    new = _monitor_with(monitor, calibration, latch1)
    levels = _positive_levels(traces, kept, latch1)
    cap = min((lv for _, lv in levels), default=math.inf)
    for w in windows:  # JSON-ready: a window a hold made unbounded scores None (+∞)
        if not math.isfinite(w["score"]):
            w["score"] = None

    # 5. the real latch on the calibration windows, before and after
    after = traces
    by_source: dict[str, int] = defaultdict(int)
    fa_source: dict[str, dict[str, int]] = defaultdict(lambda: {"before": 0, "after": 0})
    fa_before = fa_after = 0
    for w in windows:
        path, (i0, i1) = location.locate(w["recording"]).ref_value(), w.pop("i")
        tb, ta = before[path][w["arm"]], after[path][w["arm"]]
        w["false_alarm_before"] = _rises(np.asarray(tb.y), tb.gated, i0, i1)
        w["false_alarm_after"] = _rises(np.asarray(ta.y), ta.gated, i0, i1)
        fa_before += w["false_alarm_before"]
        fa_after += w["false_alarm_after"]
        by_source[w["source"]] += 1
        fa_source[w["source"]]["before"] += w["false_alarm_before"]
        fa_source[w["source"]]["after"] += w["false_alarm_after"]
    n = len(windows)
    ref = float(np.percentile(scores, pct)) if np.isfinite(scores).all() else None
    new.extra = {
        **monitor.extra,
        "recalibration": {
            "alpha": float(alpha),
            "n_windows": n,
            "rho_on": rho_on,
            "eta": {a: calibration[a].eta for a in ARMS},
        },
    }
    pos_after = _detected(after, pos_rec, latch1) if pos_rec else []
    if capped:
        guarantee = (
            f"No guarantee at α = {alpha:g}: {rho_reason}. Of the {n} calibration windows "
            f"{fa_after} raise a false alarm after (before: {fa_before})."
        )
    elif not conf.finite:
        guarantee = (
            f"No guarantee at α = {alpha:g}: {conf.reason}. η and s_η were refit; ρ_on is the "
            "checkpoint's."
        )
    else:
        lo, hi = conf.interval
        guarantee = (
            f"For a new clean window of {window_ticks} ticks exchangeable with these {n} "
            f"windows, the latch rises in it with probability at most α = {alpha:g}; the rate "
            f"this calibration realises has mean {conf.expected_rate:.4f} and lies in "
            f"[{lo:.4f}, {hi:.4f}] with probability {conf.confidence:g}. Windows of one "
            "session are not independent: the bound holds as far as they are exchangeable."
        )
        if rho_reason:
            guarantee += f" {rho_reason}."
    report: dict[str, Any] = {
        "alpha": float(alpha),
        "percentile": pct,
        "window_ticks": window_ticks,
        "stride": stride,
        "rate_hz": cfg.rate_hz,
        "recordings": len(recordings),
        "spans": len(spans),
        "arms": arms_report,
        "rho_on_before": latch0.rho_on,
        "rho_off_before": latch0.rho_off,
        "rho_on_after": rho_on,
        "rho_off_after": rho_off,
        "rho_reason": rho_reason,
        "n_windows": n,
        "windows_by_source": {k: by_source.get(k, 0) for k in (*SOURCES, *sorted(by_source))},
        "windows_needed": windows_needed(alpha),
        "k": conf.rank,
        "conformal": conf.to_dict(),
        "percentile_reference": {
            "percentile": pct,
            "threshold": ref,
            "note": "the paper's percentile rule applied to the window scores, no (n+1) "
            "correction and no stated guarantee",
        },
        "false_alarms_before": fa_before,
        "false_alarms_after": fa_after,
        "false_alarm_rate_before": fa_before / n,
        "false_alarm_rate_after": fa_after / n,
        "false_alarms_by_source": dict(fa_source),
        "guarantee": guarantee,
        "positives": {
            "spans": len(positives),
            "detected_before": len(kept),
            "detected_after": len(pos_after),
            "lowest_level": None if not math.isfinite(cap) else cap,
            "capped": capped,
        },
        "rounds": rounds,
        "notes": [
            "η and s_η are never set below the checkpoint's: what D_train showed to be normal "
            "stays normal",
            "ρ_on is never set below the checkpoint's: recalibration only removes alarms the "
            "clean data shows",
            "every labelled detection the checkpoint makes is kept: η and s_η stay an arm's own "
            "where refitting them would lose one, and ρ_on stays below their lowest rise level",
            "ρ_off keeps the checkpoint's ρ_off/ρ_on ratio",
        ],
        "warnings": warnings,
        "windows": windows,
    }
    return new, report


__all__ = [
    "FALSE_ALARM",
    "HOLD_GATES",
    "SOURCES",
    "CleanSpan",
    "RecalibrationCancelled",
    "RecalibrationError",
    "recalibrate",
    "rho_thresholds",
    "window_scores",
]
