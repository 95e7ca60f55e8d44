"""The one monitor interface every monitor implements (DESIGN.md, "Contracts").

PATCH (:class:`~monitor.patch.PatchMonitor`), each of its ablations (the same class with other
switches) and the scalar baselines (:mod:`monitor.baselines`) are all a :class:`Monitor`:

- ``fit(dataset, clean=None)`` fits on D_train (a :class:`~patchmon.dataset.Dataset` or its
  folder); ``clean`` (D_clean) sets the operating point of the clean-calibrated baselines only;
- ``freeze()`` fixes every threshold before scoring (:class:`~patchmon.errors.FrozenError`
  on any later change);
- ``reset()`` starts a new episode; ``step(frame) -> {arm: InterventionSignal}`` is one tick,
  with streaming state (histories, belief memory, latch, windows), never an exception: a
  monitor that cannot decide returns a fail-safe hold signal with its reason;
- ``save(path)`` / ``Monitor.load(path)`` (:func:`load_monitor` dispatches on the file's
  format); checkpoints load with ``torch.load(weights_only=True)`` only.

Two fast paths sit behind the same interface, for the offline benchmark: ``step_features`` (one
tick from precomputed :class:`~monitor.features.TickFeatures`, what ``step`` computes
internally) and ``run_features`` (a whole episode of features at once; the default steps tick
by tick, the baselines vectorise — tests show both equal to stepping). Replay, the offline
benchmark, ``bench speed``, the executor and the dashboard use nothing else.
"""

from __future__ import annotations

import logging
import math
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from monitor.encoders import make_encoder
from monitor.features import EpisodeFeatures, FeatureExtractor, GeometrySettings, TickFeatures
from patchmon.cell import CellConfig
from patchmon.contracts import ARMS, Frame, InterventionSignal
from patchmon.errors import CheckpointError, ConfigError, FrozenError, PatchmonError
from patchmon.outputs import atomic_output
from patchmon.settings import get_settings

log = logging.getLogger(__name__)

Signals = dict[str, InterventionSignal]
ArmResult = tuple[np.ndarray, np.ndarray]
"""(y (T,) bool, score (T,) float) of one arm over one episode."""


class MonitorError(PatchmonError, RuntimeError):
    """A monitor is used in a way it does not support (unfitted, wrong features, ...)."""


@dataclass(frozen=True)
class MonitorSpec:
    """What a monitor is: its registry ``name``, its display ``title``, its class ``kind``,
    whether D_clean sets its operating point, and that operating point."""

    name: str
    title: str
    kind: str
    clean_calib: bool
    operating_point: dict[str, Any] = field(default_factory=dict)


def failsafe_signal(
    arm: str,
    reason: str,
    *,
    monitor: str = "",
    policy_id: str = "",
    q: Any = None,
    tau: Any = None,
    tau_innov: float = math.nan,
) -> InterventionSignal:
    """A hold signal for a tick the monitor could not decide (``y`` and ``failsafe`` set)."""
    return InterventionSignal(
        arm=arm,
        y=True,
        rho=math.nan,
        policy_id=policy_id,
        q=np.asarray(q, np.float64) if q is not None else np.full(7, np.nan),
        tau=np.asarray(tau, np.float64) if tau is not None else np.full(7, np.nan),
        failsafe=True,
        reason=reason,
        tau_innov=tau_innov,
        monitor=monitor,
        score=math.nan,
    )


def failsafe_frame(frame: Frame | None, reason: str, *, monitor: str = "") -> Signals:
    """Fail-safe signals for both arms of a frame (whatever of it is readable)."""
    out = {}
    for arm in ARMS:
        st = frame.arms.get(arm) if frame is not None else None
        pol = frame.policy.get(arm) if frame is not None else None
        out[arm] = failsafe_signal(
            arm,
            reason,
            monitor=monitor,
            policy_id=pol.policy_id if pol is not None else "",
            q=st.q if st is not None else None,
            tau=st.tau if st is not None else None,
        )
    return out


def stamp(signals: Mapping[str, InterventionSignal], seq: int, t: float, name: str) -> Signals:
    """The signals with the frame's ``seq``/``t`` and the monitor's name filled in."""
    return {
        arm: replace(s, seq=int(seq), t=float(t), monitor=s.monitor or name)
        for arm, s in signals.items()
    }


class Monitor(ABC):
    """A runtime monitor for the two-arm cell (see the module docstring)."""

    name: str = ""
    title: str = ""
    clean_calib: bool = False
    encoders: tuple[str, ...] = ("effnet",)
    """The encoders whose latents :meth:`step_features` reads."""

    def __init__(self) -> None:
        self._frozen = False
        self.cell: CellConfig | None = None
        self._extractor: FeatureExtractor | None = None
        self.wrist_size: int = get_settings().wrist_size
        """The side its wrist views are encoded at (a fitted monitor keeps the one its features
        had; :meth:`~monitor.encoders.DenseEncoder.encode_wrist`)."""

    # ------------------------------------------------------------------ lifecycle
    @abstractmethod
    def fit(self, dataset: Any, clean: Any = None, **options: Any) -> dict:
        """Fit on D_train (``dataset``) and, for clean-calibrated monitors, set the operating
        point on D_clean (``clean``; default: the dataset's ``clean`` split). Returns a
        summary. Refused once frozen."""

    def freeze(self) -> None:
        """Fix every threshold, percentile and window before scoring."""
        self._frozen = True

    @property
    def frozen(self) -> bool:
        return self._frozen

    def _check_unfrozen(self, what: str = "re-fitted") -> None:
        if self._frozen:
            raise FrozenError(f"{self.name} is frozen for scoring; it cannot be {what}")

    @abstractmethod
    def reset(self) -> None:
        """Start a new episode: clear every history, window and latch."""

    @abstractmethod
    def operating_point(self) -> dict:
        """Everything that decides a trigger (what a frozen run must not change)."""

    @property
    def spec(self) -> MonitorSpec:
        return MonitorSpec(
            self.name,
            self.title or self.name,
            type(self).__name__,
            self.clean_calib,
            self.operating_point(),
        )

    # ------------------------------------------------------------------ stepping
    def step(self, frame: Frame) -> Signals:
        """One tick: a signal per arm, stamped with the frame's seq/t. Never raises."""
        try:
            sigs = self._step_frame(frame)
        except Exception as exc:  # an internal failure must hold the arms, not crash the loop
            log.exception("%s failed on frame %s", self.name, getattr(frame, "seq", "?"))
            sigs = failsafe_frame(frame, f"{self.name} error: {exc}; holding", monitor=self.name)
        return stamp(sigs, getattr(frame, "seq", -1), getattr(frame, "t", math.nan), self.name)

    def _step_frame(self, frame: Frame) -> Signals:
        """Default: the frame's features, then :meth:`step_features`."""
        return self.step_features(self.extractor().extract(frame))

    @abstractmethod
    def step_features(self, tf: TickFeatures) -> Signals:
        """One tick from precomputed features (fail-safe on an invalid tick, never raises)."""

    def run_features(self, ep: EpisodeFeatures) -> dict[str, ArmResult]:
        """A whole episode from its first tick, causally: per arm ``(y, score)``."""
        return _step_episode([self], ep)[0]

    @property
    def steps_features(self) -> bool:
        """Whether :meth:`run_features` steps the ticks one by one (the default) — then
        :func:`run_features_together` may interleave this monitor with others."""
        return type(self).run_features is Monitor.run_features

    def extractor(self) -> FeatureExtractor:
        """The frame → features pass this monitor's :meth:`step` uses (built once)."""
        if self._extractor is None:
            if self.cell is None:
                raise MonitorError(f"{self.name} has no cell: fit or load it before stepping")
            self._extractor = FeatureExtractor(
                self.cell,
                {e: make_encoder(e, wrist_size=self.wrist_size) for e in self.encoders},
                GeometrySettings(),
            )
        return self._extractor

    # ------------------------------------------------------------------ persistence
    @abstractmethod
    def save(self, path: Path) -> None:
        """Write the fitted monitor to ``path`` (atomically)."""

    @classmethod
    def load(cls, path: Path) -> Monitor:
        """A monitor saved by :meth:`save` (of this class)."""
        mon = load_monitor(path)
        if not isinstance(mon, cls):
            raise CheckpointError(f"{path} holds a {type(mon).__name__}, not a {cls.__name__}")
        return mon


def run_features_together(
    monitors: Sequence[Monitor], ep: EpisodeFeatures
) -> list[dict[str, ArmResult]]:
    """Several monitors over one episode, each from its first tick: per monitor what its
    :meth:`~Monitor.run_features` returns. Monitors that step tick by tick
    (:attr:`~Monitor.steps_features`) run in lockstep — every monitor's tick k before any
    tick k + 1 — so calls they share within a tick (F_θ through a
    :class:`~monitor.patch.PredictionMemo`) meet while both are still held; each monitor gets
    its own tick object, and monitors share no state, so the order changes nothing else. The
    others run their own (batch) path."""
    stepped = [m for m in monitors if m.steps_features]
    together = iter(_step_episode(stepped, ep))
    return [next(together) if m.steps_features else m.run_features(ep) for m in monitors]


def _step_episode(monitors: Sequence[Monitor], ep: EpisodeFeatures) -> list[dict[str, ArmResult]]:
    """Step ``monitors`` through ``ep`` tick by tick, in lockstep."""
    n = ep.n_ticks
    ys = [np.zeros((n, len(ARMS)), bool) for _ in monitors]
    ss = [np.zeros((n, len(ARMS))) for _ in monitors]
    for m in monitors:
        m.reset()
    for t in range(n):
        for m, y, s in zip(monitors, ys, ss, strict=True):
            sig = m.step_features(ep.tick(t, m.encoders))
            for i, arm in enumerate(ARMS):
                y[t, i], s[t, i] = sig[arm].y, sig[arm].score
    return [
        {arm: (y[:, i], s[:, i]) for i, arm in enumerate(ARMS)} for y, s in zip(ys, ss, strict=True)
    ]


# --------------------------------------------------------------------------- checkpoints

_LOADERS: dict[str, Callable[[dict, Path], Monitor]] = {}


def register_format(fmt: str):
    """Register the loader of a checkpoint format (``blob["format"]``)."""

    def deco(fn: Callable[[dict, Path], Monitor]):
        _LOADERS[fmt] = fn
        return fn

    return deco


def save_blob(blob: dict, path: Path) -> None:
    """``torch.save`` to a temporary name beside ``path``, then rename."""
    with atomic_output(Path(path)) as tmp:
        torch.save(blob, tmp)


def read_blob(path: Path) -> dict:
    """A checkpoint's contents, loaded safely (``weights_only=True``: tensors and plain data,
    never arbitrary pickled objects)."""
    path = Path(path)
    if path.is_dir():
        raise CheckpointError(f"{path} is a directory, not a checkpoint file")
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise CheckpointError(
            f"checkpoint {path} not found; train one with `patchmon train`"
        ) from None
    except Exception as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise CheckpointError(f"{path} is not a readable patchmon checkpoint ({first})") from None
    if not isinstance(blob, dict) or "format" not in blob:
        raise CheckpointError(f"{path} is a torch file but not a patchmon monitor checkpoint")
    return blob


def load_monitor(path: Path | str) -> Monitor:
    """Any saved monitor (PATCH or a baseline), by its checkpoint's format."""
    path = Path(path)
    blob = read_blob(path)
    fmt = blob["format"]
    loader = _LOADERS.get(fmt)
    if loader is None:
        raise CheckpointError(
            f"{path} has checkpoint format {fmt!r}; this patchmon reads {sorted(_LOADERS)}"
        )
    return loader(blob, path)


def signal_row(seq: int, t: float, sig: InterventionSignal) -> dict[str, Any]:
    """One CSV/log row of a signal (the per-frame audit log of the paper's appendix)."""
    return {
        "seq": seq,
        "t": round(t, 4),
        "arm": sig.arm,
        "y": int(sig.y),
        "rho": sig.rho,
        "policy_id": sig.policy_id,
        "failsafe": int(sig.failsafe),
        "reason": sig.reason,
        "tau_innov": sig.tau_innov,
        "overlap_fraction": sig.overlap_fraction,
        "overlap_count": sig.overlap_count,
        "corridor_count": sig.corridor_count,
        "region_patches": int(sig.region.sum()) if sig.region is not None else 0,
        "box": "" if sig.box is None else " ".join(f"{v:.0f}" for v in sig.box),
        "e_max": float(np.max(sig.e)) if sig.e is not None else math.nan,
        "X_max": float(np.max(sig.X)) if sig.X is not None else math.nan,
        "monitor": sig.monitor,
        "count_on": sig.latch.count_on if sig.latch is not None else 0,
        "count_off": sig.latch.count_off if sig.latch is not None else 0,
        "gated": sig.latch.gated if sig.latch is not None else "",
    }


def check_arm(arm: str) -> str:
    if arm not in ARMS:
        raise ConfigError(f"unknown arm {arm!r}; choose one of {', '.join(ARMS)}")
    return arm


class NullMonitor(Monitor):
    """No monitor ("none"): never triggers on a tick it can read, and still fails safe on a
    frame with a missing camera or a non-finite state (nothing moves on undecidable input).
    The closed-loop study's "no monitor" row."""

    name = "none"
    title = "no monitor"
    encoders = ()

    def __init__(self, cell: CellConfig | None = None) -> None:
        super().__init__()
        self.cell = cell

    def fit(self, dataset: Any, clean: Any = None, **options: Any) -> dict:
        self._check_unfrozen()
        return {}

    def reset(self) -> None:
        pass

    def operating_point(self) -> dict:
        return {}

    def _step_frame(self, frame: Frame) -> Signals:
        out = {}
        for arm in ARMS:
            st, pol = frame.arms.get(arm), frame.policy.get(arm)
            problem = None
            if frame.top is None or frame.wrist.get(arm) is None:
                problem = "a camera returned no frame; holding"
            elif st is None or not st.finite():
                problem = f"arm '{arm}' has no finite joint state; holding"
            elif pol is None or not np.all(np.isfinite(pol.chunk)):
                problem = f"arm '{arm}' has no finite policy chunk; holding"
            if problem is not None:
                out[arm] = failsafe_frame(frame, problem, monitor=self.name)[arm]
            else:
                out[arm] = self._clear(arm, pol.policy_id, st.q, st.tau)
        return out

    def _clear(self, arm: str, policy_id: str, q: Any, tau: Any) -> InterventionSignal:
        return InterventionSignal(
            arm=arm,
            y=False,
            rho=0.0,
            policy_id=policy_id,
            q=np.asarray(q, np.float64),
            tau=np.asarray(tau, np.float64),
            monitor=self.name,
        )

    def step_features(self, tf: TickFeatures) -> Signals:
        if not tf.valid:
            reason = f"{tf.reason or 'incomplete tick'}; holding"
            bad = {arm: failsafe_signal(arm, reason, monitor=self.name) for arm in ARMS}
            return stamp(bad, tf.seq, tf.t, self.name)
        sigs = {
            arm: self._clear(arm, tf.policy_id[i], tf.q[i], tf.tau[i]) for i, arm in enumerate(ARMS)
        }
        return stamp(sigs, tf.seq, tf.t, self.name)

    def save(self, path: Path) -> None:
        save_blob({"format": NULL_FORMAT}, Path(path))


NULL_FORMAT = "patchmon.none/1"


@register_format(NULL_FORMAT)
def _load_null(blob: dict, path: Path) -> NullMonitor:
    return NullMonitor()


__all__ = [
    "ArmResult",
    "Monitor",
    "MonitorError",
    "MonitorSpec",
    "NullMonitor",
    "Signals",
    "check_arm",
    "failsafe_frame",
    "failsafe_signal",
    "load_monitor",
    "read_blob",
    "register_format",
    "run_features_together",
    "save_blob",
    "signal_row",
    "stamp",
]
