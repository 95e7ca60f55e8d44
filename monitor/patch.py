"""PatchMonitor: the streaming PATCH monitor for one cell (paper Sec. 3.2, eqs. 2–9).

Each :meth:`PatchMonitor.step` takes a :class:`~patchmon.contracts.Frame` and returns one
:class:`~patchmon.contracts.InterventionSignal` per arm: the frame's features (the top and
wrist latents, each arm's S_t and P_t) from :class:`~monitor.features.FeatureExtractor`, the
benchmark's frame path; per arm F_θ's prediction (eq. 2), the innovation (eq. 3), ψ and the
self-motion discount of *both* arms (eq. 4), the belief (eq. 6), corridor evidence (eq. 7),
the EMA and the latch (eq. 8), and the signal with its maps and audit fields (eq. 9).
:meth:`PatchMonitor.step_features` does the same from stored features.

It fails safe: a missing image, NaN joint states, a broken chunk or an internal error gives
that arm (or both, for the top camera) ``y=True``, ``failsafe=True`` and the reason, never an
exception into the control loop. Histories are padded with the first frame after
:meth:`reset` (the arms start at rest). Thresholds live in :class:`PatchConfig` and the
checkpoint's calibration; :meth:`freeze` fixes them before an evaluation is scored.
"""

from __future__ import annotations

import logging
import math
import os
import shutil
import tempfile
import threading
import time
from collections import defaultdict, deque
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from monitor.base import (
    Monitor,
    MonitorError,
    Signals,
    failsafe_frame,
    failsafe_signal,
    read_blob,
    register_format,
    save_blob,
    stamp,
)
from monitor.dynamics import DynamicsConfig, LatentDynamics
from monitor.encoders import encoder_from_spec, make_monitor_encoder
from monitor.equations import (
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
    innovation,
    latent_change,
    psi,
    settled_patches,
)
from monitor.features import FeatureExtractor, GeometrySettings, TickFeatures
from monitor.geometry import CellGeometry, combined_self_motion
from monitor.training import TrainingConfig, load_dynamics, train_dynamics
from patchmon.cell import CellConfig
from patchmon.contracts import ARMS, Frame, InterventionSignal, LatchStatus
from patchmon.dataset import as_dataset
from patchmon.errors import CheckpointError, ConfigError
from patchmon.settings import DEFAULTS

log = logging.getLogger(__name__)

CHECKPOINT_FORMAT = "patchmon.patch/1"

RETIRED_SETTINGS = (
    "stall_rollback_s",
    "latch.rise_core_free",
    "latch.occluded_counts",
    "latched_keeps",
)
"""Settings of rules the rule audit removed (docs/benchmark.md, "The rule audit"; ``latch.``:
a ``LatchConfig`` field): a checkpoint that still stores one loads, and the setting is
dropped."""

_LANE: tuple[int, ThreadPoolExecutor] | None = None
"""(pid, the lane worker) of this process."""
_LANE_LOCK = threading.Lock()


def _beside(on_lane: Callable[[], Any], here: Callable[[], Any]) -> tuple[Any, Any]:
    """Run ``on_lane`` on the process's one lane worker thread while ``here`` runs on this one;
    both results. The lane is always waited for — also when ``here`` raises — so no call
    outlives the tick that made it (the next tick's state is never read half-written). Calls
    from several monitors queue on the one lane (still correct, only slower)."""
    global _LANE
    if _LANE is None or _LANE[0] != os.getpid():  # a forked child has no worker thread
        with _LANE_LOCK:
            if _LANE is None or _LANE[0] != os.getpid():
                _LANE = (os.getpid(), ThreadPoolExecutor(1, thread_name_prefix="patch-lane"))
    fut = _LANE[1].submit(on_lane)
    try:
        mine = here()
    finally:
        theirs = fut.result()
    return theirs, mine


@dataclass(frozen=True)
class PatchConfig:
    """Everything that decides a trigger, fixed before evaluation. The ``use_*`` switches
    give the paper's ablations; the rules beyond the paper are named for what they do, each
    one's reason and measurement in docs/benchmark.md ("The monitor's rules beyond the
    paper")."""

    name: str = "patch"
    """The monitor's name (an ablation row carries its own: ``ld``, ``li``...)."""
    encoder: str = "effnet"
    """f_φ by registry name (:func:`~monitor.encoders.make_encoder`)."""
    encoder_weights: str | None = None
    """The weights folder of an encoder that needs one (DINOv3)."""
    lam: float = 0.7
    """λ, the EMA factor of eq. 8."""
    percentile: float = 99.5
    """η is this percentile of the D_train residuals (eq. 4)."""
    latch: LatchConfig = field(
        default_factory=lambda: LatchConfig(
            rho_on=0.2,
            rho_off=0.08,
            n_on=24,
            n_off=15,
            patch_on=0.25,
            min_region_patches=2,
            effort_gate=12.0,
        )
    )
    """Latch_int (eq. 8); at 15 Hz it rises after 1.6 s of corridor evidence (longer than a C3
    transient's 1.5 s, ``drivers.sim.scenarios.C3_MAX_IN_CORRIDOR``) and releases after 1 s."""
    corridor_stride: int = DEFAULTS.corridor_stride
    """Chunk rows between the corridor's samples (eq. 5)."""
    blend_steps: int = DEFAULTS.blend_steps
    """Rows over which the predicted trajectory blends from q_t into the chunk (servo lag)."""
    self_motion_horizon: int = DEFAULTS.self_motion_horizon
    """Chunk rows ahead that S_t sweeps (eq. 4)."""
    occlusion_s: float = 0.5
    """Occlusion hold: the evidence region is hidden by the robot when its mean S_t reaches it."""
    use_dynamics: bool = True
    """Ablation: F_θ (off: persistence, μ_t = b_{t−1} with σ = 1)."""
    use_self_motion: bool = True
    """Ablation: self-motion filtering (off: S_t = 0)."""
    use_corridor: bool = True
    """Ablation: the corridor P_t (off: the workspace ROI)."""
    use_belief: bool = True
    """Ablation: belief memory, eq. 6 (off: b_t = z_t)."""
    belief_fill: str = "prediction"
    """What eq. 6 writes where innovation is external: μ_t (``"prediction"``, the paper) or
    b_{t−1} (``"memory"``, an ablation row)."""
    settle_kappa: float = 0.375
    """Re-settling while held (0: off): a patch down to κ of its event's change is accepted."""
    settle_rising: bool = True
    """Re-settling while a rise is counted: once the counted event has gone, it is accepted
    into the belief, and its afterglow is not counted (nor kept in R̄ or the occlusion hold)."""
    sigma_hides: float = 1.5
    """Uncertain-prediction hold (0: off): σ over the evidence region at this × its low."""
    settle_rest: float = 0.02
    """Re-settling while held, at rest: changed by at most this share of the event's peak..."""
    settle_rest_ticks: int = 8
    """... over this many monitor frames."""
    stall_gate: bool = True
    """Stall gate: an arm above the effort gate explains no change (its S_t withheld)."""
    occlusion_keeps: bool = True
    """Occlusion hold, belief side: an occluded counted region is not written under S_t."""
    effort_gate_margin: float = 1.25
    """Fitted effort gate: the fit sets ``latch.effort_gate`` to this × D_train's largest
    effort (0: keep the configured gate)."""
    use_latch: bool = True
    """Ablation: Latch_int (off: y_t = ρ_t ≥ ``rho_on``, the region R̄_t ≥ ``patch_on``)."""
    stride: int = DEFAULTS.monitor_stride
    """The monitor sees every ``stride``-th camera frame."""
    rate_hz: float = 15.0
    """The monitor's rate (the camera's over ``stride``)."""

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        return d

    @staticmethod
    def from_dict(d: dict[str, Any]) -> PatchConfig:
        d = dict(d)
        latch = dict(d.get("latch", {}))
        for name in RETIRED_SETTINGS:  # a checkpoint written before the rule was removed
            section, _, key = name.rpartition(".")
            (latch if section == "latch" else d).pop(key, None)
        d["latch"] = LatchConfig(**latch)
        if d.get("belief_fill", "prediction") not in ("prediction", "memory"):
            raise ConfigError(
                f"belief_fill must be 'prediction' or 'memory', got {d['belief_fill']!r}"
            )
        known = set(PatchConfig.__dataclass_fields__)
        unknown = sorted(set(d) - known)
        if unknown:
            raise ConfigError(f"unknown PATCH settings {unknown}; known: {sorted(known)}")
        v = d.get("effort_gate_margin", PatchConfig.effort_gate_margin)
        if not (isinstance(v, int | float) and v >= 0 and math.isfinite(v)):
            raise ConfigError(f"effort_gate_margin must be a number >= 0, got {v!r}")
        return PatchConfig(**d)

    def fitted(self, effort_max: float) -> PatchConfig:
        """These settings with the stall / contact gate set from D_train's largest effort
        (``effort_gate_margin`` × ``effort_max``); unchanged when the margin is 0 or no
        effort was seen."""
        gate = self.effort_gate_margin * float(effort_max)
        if not (self.effort_gate_margin > 0 and math.isfinite(gate) and gate > 0):
            return self
        return replace(self, latch=replace(self.latch, effort_gate=round(gate, 3)))


@dataclass
class _ArmState:
    b_hist: deque
    zw_hist: deque
    actions: deque
    R_bar: np.ndarray | None = None
    latch: Latch | None = None
    region_mem: np.ndarray | None = None
    bg: np.ndarray | None = None
    """(C, h, w): the belief before the current event began (re-settling reference)."""
    change_event: np.ndarray | None = None
    """(h, w): the largest latent change from ``bg`` per patch while the event was localised."""
    recent: deque | None = None
    """The last ``settle_rest_ticks + 1`` observations (is the held scene at rest?)."""
    sigma_low: float | None = None
    """The lowest mean σ over the evidence region since the count began."""
    departed: bool = False
    """This tick: the event a rise is being counted on has gone (``settle_rising``): the
    latch does not count the frame."""


@dataclass
class Calibration:
    eta: float
    s_eta: float


class PredictionMemo:
    """F_θ's outputs shared by monitors that run the same weights over the same episode.

    The offline benchmark scores several rows of one checkpoint (``ld``, ``patch``,
    ``patch-memory``, ``patch-no-region``) on each episode; they differ in what they do with a
    prediction, and their beliefs — F_θ's only row-dependent input — agree on many ticks. The
    rows step the episode in lockstep (:func:`~monitor.base.run_features_together`), and a
    monitor given a memo (:attr:`PatchMonitor.memo`, with a ``memo_scope`` naming its weights)
    first looks for a call of the same weights and arm, among the last :attr:`keep`, whose every
    input (the belief, wrist, state and action histories) has the *same bytes* as its own; only
    on a miss it runs F_θ. A hit hands out a copy of that call's outputs: what F_θ would have
    computed, bit for bit, by construction (an exact comparison, not a hash). Comparing costs
    little against F_θ: the small histories (actions, states) differ from one tick to the next
    and are compared first. Older calls are dropped as new ones come in."""

    keep = 8
    """Calls kept per (weights, arm): enough for the rows of one checkpoint within a tick."""

    def __init__(self) -> None:
        self._d: dict[tuple[str, str], deque] = {}
        self.calls = 0
        self.hits = 0

    def clear(self) -> None:
        self._d.clear()

    @staticmethod
    def _same(a: Sequence[np.ndarray], b: Sequence[np.ndarray]) -> bool:
        if len(a) != len(b):
            return False
        # smallest first: a call of another tick differs in its actions and states already
        for k in sorted(range(len(a)), key=lambda k: a[k].size):
            x, y = a[k], b[k]
            if x.shape != y.shape or x.dtype != y.dtype:
                return False
            xb = np.ascontiguousarray(x).reshape(-1).view(np.uint8)
            yb = np.ascontiguousarray(y).reshape(-1).view(np.uint8)
            if not np.array_equal(xb, yb):
                return False
        return True

    def get(
        self, scope: str, arm: str, inputs: Sequence[np.ndarray]
    ) -> tuple[np.ndarray, np.ndarray] | None:
        """The outputs of a kept call with these exact inputs (copies), or None."""
        self.calls += 1
        for kept, mu, log_sigma in self._d.get((scope, arm), ()):
            if self._same(inputs, kept):
                self.hits += 1
                return mu.copy(), log_sigma.copy()
        return None

    def put(
        self,
        scope: str,
        arm: str,
        inputs: Sequence[np.ndarray],
        mu: np.ndarray,
        log_sigma: np.ndarray,
    ) -> None:
        """Keep a call: its outputs (copied) and its inputs, as given — the caller hands over
        arrays it will not change (:meth:`PatchMonitor._predict` stacks them afresh)."""
        q = self._d.setdefault((scope, arm), deque(maxlen=self.keep))
        q.appendleft((list(inputs), mu.copy(), log_sigma.copy()))


class PatchMonitor(Monitor):
    """The PATCH monitor for a two-arm cell. Build with :meth:`from_checkpoint` (or
    :meth:`Monitor.load`), train with :func:`fit_patch`, or construct with an encoder, per-arm
    models and calibrations."""

    title = "PATCH"

    def __init__(
        self,
        cell: CellConfig,
        config: PatchConfig,
        encoder,
        models: dict[str, torch.nn.Module],
        calibration: dict[str, Calibration],
    ) -> None:
        super().__init__()
        self.cell = cell
        self.config = config
        self.encoder = encoder
        self.models = models
        for m in models.values():
            m.eval()
        self.calibration = calibration
        self.geometry = CellGeometry(cell)
        self.top, self.grid = self.geometry.top, self.geometry.grid
        self.roi, self.kins = self.geometry.roi, self.geometry.kins
        self._states: deque = deque(maxlen=5)
        self._arm: dict[str, _ArmState] = {}
        self._frozen = False
        self.timings: dict[str, float] = defaultdict(float)
        """Accumulated seconds per stage: encode, dynamics, geometry (corridor + S), evidence."""
        any_model = next(iter(models.values()))
        self.dyn_config = any_model.config
        self.extra: dict[str, Any] = {}
        self.max_lanes = 2
        """At most this many lanes a tick (:meth:`lanes`); how it runs, not what it decides."""
        self.memo: PredictionMemo | None = None
        """F_θ's outputs shared with other monitors of the same weights (:class:`PredictionMemo`;
        the offline benchmark's scoring processes); None: every call runs F_θ."""
        self.memo_scope = ""
        """What names this monitor's weights in :attr:`memo` (e.g. its checkpoint's path)."""
        self.reset()

    @property
    def name(self) -> str:  # type: ignore[override]
        return self.config.name

    @property
    def encoders(self) -> tuple[str, ...]:  # type: ignore[override]
        return (self.config.encoder,)

    def operating_point(self) -> dict:
        return {
            "config": self.config.to_dict(),
            "calibration": {a: asdict(c) for a, c in self.calibration.items()},
        }

    # ------------------------------------------------------------------ lifecycle
    def reset(self) -> None:
        L = self.dyn_config.L
        self._states = deque(maxlen=self.dyn_config.n_states)
        self._arm = {
            arm: _ArmState(
                b_hist=deque(maxlen=L),
                zw_hist=deque(maxlen=L),
                actions=deque(maxlen=self.dyn_config.n_actions),
                latch=Latch(self.config.latch),
            )
            for arm in ARMS
        }

    def fit(self, dataset: Any, clean: Any = None, **options: Any) -> dict:
        """Re-fit F_θ per arm and (η, s_η) on the ``train`` split of ``dataset`` by
        :func:`fit_patch`, keeping this monitor's settings, its F_θ shape and stride (the
        training defaults here); ``options`` are :func:`fit_patch`'s keywords (``out`` also
        writes the checkpoint). PATCH uses no clean-rollout calibration (``clean`` is ignored,
        as in the paper). Returns the training summary."""
        self._check_unfrozen()
        training = options.pop("training", None) or TrainingConfig(
            dynamics=self.dyn_config, stride=self.config.stride
        )
        out = options.pop("out", None)
        fitted, summary = fit_patch(dataset, out, config=self.config, training=training, **options)
        self.cell, self.config, self.encoder = fitted.cell, fitted.config, fitted.encoder
        self.models, self.calibration = fitted.models, fitted.calibration
        self.dyn_config, self.extra = fitted.dyn_config, fitted.extra
        self.geometry = fitted.geometry
        self.top, self.grid = self.geometry.top, self.geometry.grid
        self.roi, self.kins = self.geometry.roi, self.geometry.kins
        self.reset()
        return summary

    def with_config(self, **changes) -> PatchMonitor:
        """A copy with other settings (ablations); refused once frozen."""
        self._check_unfrozen("given other settings")
        mon = PatchMonitor(
            self.cell,
            replace(self.config, **changes),
            self.encoder,
            self.models,
            dict(self.calibration),
        )
        mon.extra = dict(self.extra)
        return mon

    def set_calibration(self, arm: str, eta: float, s_eta: float) -> None:
        self._check_unfrozen("re-calibrated")
        self.calibration[arm] = Calibration(float(eta), float(s_eta))

    # ------------------------------------------------------------------ stepping
    def _step_frame(self, frame: Frame) -> Signals:
        return self._step(frame)

    def step_features(self, tf: TickFeatures) -> Signals:
        """One tick from precomputed :class:`~monitor.features.TickFeatures` (latents of this
        monitor's encoder, the arms' S and P maps, states, actions): the same decision as
        :meth:`step` on the frame they came from, without encoding or geometry. Fail-safe on
        an invalid tick, never raises."""
        try:
            sigs = self._step_features(tf)
        except Exception as exc:
            log.exception("PATCH monitor failed on tick %s", getattr(tf, "seq", "?"))
            sigs = {
                arm: failsafe_signal(arm, f"monitor error: {exc}", monitor=self.name)
                for arm in ARMS
            }
        return stamp(sigs, tf.seq, tf.t, self.name)

    def _step_features(self, tf) -> dict[str, InterventionSignal]:
        if not tf.valid:
            reason = tf.reason or "incomplete tick"
            return {arm: self._failsafe_tick(tf, arm, f"{reason}; holding") for arm in ARMS}
        key = self.config.encoder
        if key not in tf.z_top:
            raise MonitorError(f"the features hold no latents of encoder {key!r}")
        z_top = np.asarray(tf.z_top[key], np.float32)
        z_wrist = {arm: np.asarray(tf.z_wrist[key][i], np.float32) for i, arm in enumerate(ARMS)}
        self._push(self._states, np.concatenate([tf.q[0], tf.q[1]]).astype(np.float32))
        S_arm = {arm: np.asarray(tf.S[i], np.float32) for i, arm in enumerate(ARMS)}
        S_arm = self._withhold_stalled(S_arm, {arm: tf.tau[i] for i, arm in enumerate(ARMS)})
        P_arm = {arm: np.asarray(tf.P[i], np.float32) for i, arm in enumerate(ARMS)}
        S = self._combined_S(S_arm)
        preds = self._predict_arms(
            {
                arm: (z_top, z_wrist[arm], np.asarray(tf.action[i], np.float32))
                for i, arm in enumerate(ARMS)
            },
            self.lanes(),
        )
        out = {}
        for i, arm in enumerate(ARMS):
            out[arm] = self._arm_step(
                arm,
                z_top,
                S,
                P_arm[arm] if self.config.use_corridor else None,
                q=np.asarray(tf.q[i]),
                tau=np.asarray(tf.tau[i]),
                policy_id=tf.policy_id[i],
                pred=preds[arm],
                paused=tf.paused is not None and bool(tf.paused[i]),
            )
        return out

    def _eta(self, arm: str) -> float:
        return self.calibration[arm].eta if arm in self.calibration else float("nan")

    def _failsafe_tick(self, tf, arm: str, reason: str) -> InterventionSignal:
        i = ARMS.index(arm)
        self._arm[arm].latch.reset()
        return failsafe_signal(
            arm,
            reason,
            monitor=self.name,
            policy_id=tf.policy_id[i],
            q=tf.q[i],
            tau=tf.tau[i],
            tau_innov=self._eta(arm),
        )

    def _failsafe(self, frame: Frame, arm: str, reason: str) -> InterventionSignal:
        sig = failsafe_frame(frame, reason, monitor=self.name)[arm]
        return replace(sig, tau_innov=self._eta(arm))

    def _withhold_stalled(
        self, S_arm: dict[str, np.ndarray], tau: dict[str, Any]
    ) -> dict[str, np.ndarray]:
        """Each arm's S_t, with that of an arm in high-effort contact set to zero
        (``PatchConfig.stall_gate``; NaN efforts count as high, as in the latch)."""
        if not self.config.stall_gate:
            return S_arm
        gate = self.config.latch.effort_gate
        out = dict(S_arm)
        for arm, S in S_arm.items():
            effort = effort_measure(tau[arm])
            high = not effort <= gate
            if high:
                out[arm] = np.zeros_like(S)
        return out

    def _combined_S(self, S_arm: dict[str, np.ndarray]) -> np.ndarray:
        zero = np.zeros(self.grid.shape, np.float32)
        if not self.config.use_self_motion:
            return zero
        return combined_self_motion(S_arm.get("left", zero), S_arm.get("right", zero))

    def lanes(self) -> int:
        """How many concurrent one-thread lanes a tick runs on: 2 when this process may use two
        threads (``torch.get_num_threads()``, the ``--threads`` / ``PATCHMON_THREADS``
        setting) and both the encoder and F_θ run on ONNX Runtime, else 1 (everything in turn,
        on the thread setting). ``max_lanes`` = 1 turns the lanes off (the sequential path,
        timed beside the lanes by ``patchmon bench speed``). See :meth:`_step`."""
        if torch.get_num_threads() < 2 or self.max_lanes < 2:
            return 1
        runtimes = {getattr(self.encoder, "runtime", "torch")}
        if self.config.use_dynamics:
            runtimes |= {getattr(m, "runtime", "torch") for m in self.models.values()}
        return 2 if runtimes == {"onnx"} else 1

    def extractor(self) -> FeatureExtractor:
        """The frame → features pass of :meth:`step`: this monitor's encoder and geometry
        settings (rebuilt when either changes), the benchmark's own extractor."""
        name, geo = self.config.encoder, GeometrySettings.of(self.config)
        ex = self._extractor
        stale = ex is None or ex.geo is not self.geometry or ex.geometry != geo
        if stale or ex.encoders.get(name) is not self.encoder:
            ex = FeatureExtractor(self.cell, {name: self.encoder}, geo, cell_geometry=self.geometry)
            self._extractor = ex
        return ex

    def _step(self, frame: Frame) -> dict[str, InterventionSignal]:
        """One tick: the frame's features (:meth:`extractor`), then eqs. 2–9 per arm. With
        :meth:`lanes` = 2 the work runs on two lanes, each an ONNX Runtime session of one
        thread (ORT releases the GIL): the top view (and, where wrists are encoded at full
        size, one wrist) on a worker thread while this thread encodes the other wrist views and
        draws both arms' S_t and P_t; then the two arms' F_θ run one per lane. Same numbers as
        the sequential path (which call runs where, not what is computed); stage timings are
        then wall time of the phases, the geometry's own time kept as ``geometry_beside``."""
        if frame.top is None:
            return {
                arm: self._failsafe(frame, arm, "camera 'top' returned no frame; holding both arms")
                for arm in ARMS
            }
        ex = self.extractor()
        problems = {arm: ex.arm_problem(frame, arm) for arm in ARMS}
        ok_arms = [arm for arm in ARMS if problems[arm] is None]
        wrists = [frame.wrist[arm] for arm in ok_arms]
        lanes = self.lanes()
        name = self.config.encoder
        t0 = time.perf_counter()
        if lanes > 1:
            # balance the lanes by pixels: full-size wrists split as top + one wrist | the
            # other; smaller wrists as top | both wrists (beside the maps either way)
            j = 0 if self.encoder.wrist_size < self.encoder.input_size else len(wrists) // 2

            def rest() -> tuple[np.ndarray, tuple]:
                zw = ex.latents([], wrists[j:], threads=1)[1][name]
                t1 = time.perf_counter()
                maps = self._maps(frame, ok_arms)
                self.timings["geometry_beside"] += time.perf_counter() - t1
                return zw, maps

            (zt, zw_first), (zw_rest, (S, P_arm)) = _beside(
                lambda: ex.latents([frame.top], wrists[:j], threads=1), rest
            )
            z_top, z_wrists = zt[name][0], np.concatenate([zw_first[name], zw_rest])
            self.timings["encode"] += time.perf_counter() - t0
            self.timings["geometry"] += 0.0  # drawn beside the encoder: no time of its own
        else:
            zt, zw = ex.latents([frame.top], wrists)
            z_top, z_wrists = zt[name][0], zw[name]
            t1 = time.perf_counter()
            self.timings["encode"] += t1 - t0
            S, P_arm = self._maps(frame, ok_arms)
            self.timings["geometry"] += time.perf_counter() - t1
        z_top = z_top.astype(np.float32)
        z_wrist = {arm: z_wrists[k].astype(np.float32) for k, arm in enumerate(ok_arms)}

        # joint-state history: both arms' q (NaN arms keep their last good value)
        q_now = []
        for arm in ARMS:
            st = frame.arms.get(arm)
            if st is not None and st.finite():
                q_now.append(st.q)
            elif self._states:
                q_now.append(self._states[-1][ARMS.index(arm) * 7 : (ARMS.index(arm) + 1) * 7])
            else:
                q_now.append(np.zeros(7))
        self._push(self._states, np.concatenate(q_now).astype(np.float32))

        actions = {
            arm: frame.policy[arm].chunk[frame.policy[arm].chunk_step].astype(np.float32)
            for arm in ok_arms
        }
        preds = self._predict_arms(
            {arm: (z_top, z_wrist[arm], actions[arm]) for arm in ok_arms}, lanes
        )
        out: dict[str, InterventionSignal] = {}
        for arm in ARMS:
            if problems[arm] is not None:
                out[arm] = self._failsafe(frame, arm, f"{problems[arm]}; holding arm '{arm}'")
                self._arm[arm].latch.reset()
                continue
            st, pol = frame.arms[arm], frame.policy[arm]
            out[arm] = self._arm_step(
                arm,
                z_top,
                S,
                P_arm.get(arm),
                q=st.q,
                tau=st.tau,
                policy_id=pol.policy_id,
                paused=bool(pol.paused),
                pred=preds[arm],
            )
        return out

    def _maps(
        self, frame: Frame, ok_arms: list[str]
    ) -> tuple[np.ndarray, dict[str, np.ndarray | None]]:
        """Both arms' combined self-motion support S_t (eq. 4; the peer's motion is self-motion
        too) and each arm's corridor P_t (eq. 5; None: the no-corridor ablation), from the
        extractor's maps. S_t is drawn also where it is not used (the no-self-motion
        ablation), as from stored features."""
        ex = self.extractor()
        S_arm: dict[str, np.ndarray] = {}
        P_arm: dict[str, np.ndarray | None] = {}
        for arm in ok_arms:
            S_arm[arm], P_arm[arm] = ex.arm_maps(frame, arm, corridor=self.config.use_corridor)
        S_arm = self._withhold_stalled(S_arm, {arm: frame.arms[arm].tau for arm in S_arm})
        return self._combined_S(S_arm), P_arm

    def _predict_arms(
        self, inputs: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]], lanes: int = 1
    ) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Push each arm's tick (top latent, wrist latent, action) into its histories and
        predict ``(μ_t, log σ_t)`` (eq. 2) — on two lanes at once when ``lanes`` > 1 and two
        arms are predicted. Without dynamics (the persistence ablation) the prediction is the
        last belief with unit scale."""
        for arm, (z_top, z_wrist, action) in inputs.items():
            st = self._arm[arm]
            if not st.b_hist:
                self._push(st.b_hist, z_top)
            self._push(st.zw_hist, z_wrist)
            self._push(st.actions, action)
        t0 = time.perf_counter()
        if not self.config.use_dynamics:
            out = {}
            for arm in inputs:
                mu = self._arm[arm].b_hist[-1]
                out[arm] = (mu, np.zeros_like(mu))
            return out
        arms = list(inputs)
        if lanes > 1 and len(arms) == 2:
            first, second = _beside(
                lambda: self._predict(arms[0], self._arm[arms[0]], threads=1),
                lambda: self._predict(arms[1], self._arm[arms[1]], threads=1),
            )
            out = {arms[0]: first, arms[1]: second}
        else:
            out = {arm: self._predict(arm, self._arm[arm]) for arm in arms}
        self.timings["dynamics"] += time.perf_counter() - t0
        return out

    @staticmethod
    def _push(hist: deque, value: np.ndarray) -> None:
        """Append; the first value after a reset fills the whole history (arms start at rest)."""
        if not hist:
            for _ in range(hist.maxlen):
                hist.append(value)
        else:
            hist.append(value)

    def _predict(
        self, arm: str, st: _ArmState, threads: int | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        model = self.models[arm]
        inputs = [np.stack(h) for h in (st.b_hist, st.zw_hist, self._states, st.actions)]
        memo = self.memo
        if memo is not None:
            hit = memo.get(self.memo_scope, arm, inputs)
            if hit is not None:
                return hit
        with torch.inference_mode():  # per thread: a lane enters it too
            b, zw, s, a = (torch.from_numpy(x)[None] for x in inputs)
            mu, log_sigma = model(b, zw, s, a, threads=threads)
        out = mu[0].numpy(), log_sigma[0].numpy()
        if memo is not None:
            memo.put(self.memo_scope, arm, inputs, *out)
        return out

    def _arm_step(
        self,
        arm: str,
        z_top: np.ndarray,
        S: np.ndarray,
        P: np.ndarray | None,
        *,
        q: np.ndarray,
        tau: np.ndarray,
        policy_id: str,
        pred: tuple[np.ndarray, np.ndarray],
        paused: bool = False,
    ) -> InterventionSignal:
        """Eqs. 3–4 and 6–9 for one arm, from its prediction ``pred`` = ``(μ_t, log σ_t)``
        (:meth:`_predict_arms`, eq. 2); ``P`` is its corridor (None: the whole ROI, the
        no-corridor ablation). ``paused``: the arm's policy is held (re-settling applies)."""
        cfg = self.config
        st = self._arm[arm]
        cal = self.calibration[arm]
        mu, log_sigma = pred
        t1 = time.perf_counter()
        e = innovation(z_top, mu, log_sigma)
        psi_map = psi(e, cal.eta, cal.s_eta)
        S_use = S if cfg.use_self_motion else np.zeros_like(S)
        X = external_evidence(psi_map, S_use)
        settled = self._settled(st, z_top, paused)
        # the occlusion hold: the evidence region under the robot itself cannot be seen
        ref = st.latch.region_rise if st.latch.y else st.region_mem
        occluded = bool(
            cfg.use_latch
            and ref is not None
            and ref.any()
            and float(np.mean(S_use[ref])) >= cfg.occlusion_s
        )
        uncertain = self._uncertain(st, ref, log_sigma)
        if cfg.use_belief:
            fill = mu if cfg.belief_fill == "prediction" else st.b_hist[-1]
            # what the robot shows over the evidence region is not learned under S while a
            # rise hidden by it is counted (the occlusion hold): it comes back as evidence
            # when the robot moves off
            keep = (
                cfg.use_latch
                and ref is not None
                and occluded
                and not st.latch.y
                and st.latch.count_on > 0
                and cfg.occlusion_keeps
            )
            S_write = np.where(ref, 0.0, S_use) if keep or uncertain else S_use
            # the uncertain-prediction hold: what it discounts is not learned either (α = 0)
            psi_write = np.where(ref, 1.0, psi_map) if uncertain else psi_map
            b, _alpha = belief_update(z_top, fill, psi_write, S_write, settled)
        else:
            b = z_top
        st.b_hist.append(np.asarray(b, dtype=np.float32))

        if P is None or not cfg.use_corridor:
            P = self.roi.astype(np.float32)
        t3 = time.perf_counter()
        R, rho = corridor_evidence(X, P)
        st.R_bar = ema(st.R_bar, R, cfg.lam)
        if st.departed and settled is not None:
            # where the counted event has gone, R̄ follows the evidence that is there now, not
            # its EMA of the event (nor does the occlusion hold keep the region it left)
            st.R_bar = np.where(settled, R, st.R_bar)
            st.region_mem = None
        if cfg.use_latch:
            # the contact hold: would the frame be active without the self-motion discount?
            covered = corridor_evidence(psi_map, P)[1] >= cfg.latch.rho_on
            rise = st.latch.region_rise
            region_x = (
                float(np.mean(X[rise])) if st.latch.y and rise is not None and rise.any() else None
            )
            ls = st.latch.update(
                st.R_bar,
                rho,
                q,
                tau,
                occluded=occluded,
                covered=covered,
                region_x=region_x,
                uncertain=uncertain,
                departed=st.departed,
            )
            y, region = ls.y, ls.region
            latch = LatchStatus(
                ls.count_on, ls.count_off, cfg.latch.n_on, cfg.latch.n_off, ls.gated
            )
        else:
            y = bool(rho >= cfg.latch.rho_on)
            region = st.R_bar >= cfg.latch.patch_on
            latch = LatchStatus(int(y), int(not y))
        # where the evidence has been localised during the rise being counted (for occlusion):
        # the union over the run, so the robot covering it bit by bit is still seen as covering
        now = st.R_bar >= cfg.latch.patch_on
        counting = cfg.use_latch and (st.latch.count_on > 0 or st.latch.y)
        if counting and st.region_mem is not None:
            st.region_mem = st.region_mem | now
        else:
            st.region_mem = now if now.any() else None
        a = audit(P, st.R_bar, cfg.latch.patch_on)
        self.timings["evidence"] += (t3 - t1) + (time.perf_counter() - t3)
        return InterventionSignal(
            arm=arm,
            y=bool(y),
            rho=float(rho),
            policy_id=policy_id,
            q=q,
            tau=tau,
            region=region,
            box=self._box(region),
            e=np.asarray(e, dtype=np.float32),
            X=np.asarray(X, dtype=np.float32),
            S=np.asarray(S_use, dtype=np.float32),
            P=np.asarray(P, dtype=np.float32),
            R_bar=np.asarray(st.R_bar, dtype=np.float32),
            tau_innov=cal.eta,
            overlap_fraction=float(a["overlap_fraction"]),
            overlap_count=int(a["overlap_count"]),
            corridor_count=int(a["corridor_count"]),
            score=float(rho),
            monitor=self.name,
            latch=latch,
            threshold=cfg.latch.rho_on,
        )

    def _uncertain(self, st: _ArmState, ref: np.ndarray | None, log_sigma: np.ndarray) -> bool:
        """The uncertain-prediction hold (``PatchConfig.sigma_hides``): has F_θ's σ over the
        evidence region ``ref`` grown to ``sigma_hides`` × its lowest since the count began?"""
        cfg = self.config
        counting = st.latch.count_on > 0 and not st.latch.y  # the rise side only
        if not (cfg.use_latch and cfg.sigma_hides > 0 and counting and ref is not None):
            st.sigma_low = None
            return False
        if not ref.any():
            return False
        sigma = float(np.exp(np.asarray(log_sigma, np.float64)).mean(axis=0)[ref].mean())
        if not np.isfinite(sigma):
            return True  # a prediction that is no number cannot tell either
        st.sigma_low = sigma if st.sigma_low is None else min(st.sigma_low, sigma)
        return sigma >= cfg.sigma_hides * st.sigma_low

    def _settled(self, st: _ArmState, z_top: np.ndarray, paused: bool) -> np.ndarray | None:
        """Track the event's change from the pre-event belief and return the patches that have
        re-settled (see ``PatchConfig.settle_kappa``), or None where re-settling does not apply.

        The reference ``bg`` is the belief b_{t−1} of the last tick on which the latch was idle
        (y down, no active frame counted); ``change_event`` is the per-patch maximum of
        :func:`~monitor.equations.latent_change` from it over the ticks that localised the
        event, up to and including the rise — frozen from then on, so what happens during an
        intervention (a hand reaching in) does not become the yardstick."""
        cfg = self.config
        if not (cfg.use_belief and cfg.use_latch and cfg.settle_kappa > 0):
            return None
        latch = st.latch
        st.departed = False
        if st.recent is None:
            st.recent = deque(maxlen=max(1, cfg.settle_rest_ticks) + 1)
        st.recent.append(np.array(z_top, dtype=np.float32))  # a copy: never a reused buffer
        if (not latch.y and latch.count_on == 0) or st.bg is None:
            st.bg = np.array(st.b_hist[-1], dtype=np.float32)
            st.change_event = np.zeros(self.grid.shape, np.float64)
        change = latent_change(z_top, st.bg)
        if not latch.y:
            st.change_event = np.maximum(st.change_event, change)
            if cfg.settle_rising and latch.count_on > 0 and st.region_mem is not None:
                # the rise side: once the counted event has gone, what it left is context,
                # and the latch does not count its afterglow (presence, not afterglow)
                gone = event_departed(change, st.change_event, cfg.settle_kappa, st.region_mem)
                st.departed = bool(gone.any())
                return gone
            return None
        if not paused:
            return None
        core = latch.region_rise
        at_rest = np.zeros(self.grid.shape, bool)
        if core is not None and core.any() and len(st.recent) == st.recent.maxlen:
            peak = float(st.change_event[core].max())
            at_rest = latent_change(z_top, st.recent[0]) <= cfg.settle_rest * peak
        return settled_patches(
            change, st.change_event, cfg.settle_kappa, core=core, at_rest=at_rest
        )

    def _box(self, region: np.ndarray | None) -> tuple[float, float, float, float] | None:
        if region is None or not np.any(region):
            return None
        return self.grid.box(region)

    # ------------------------------------------------------------------ checkpoints
    def save(self, path: Path, extra: dict | None = None) -> None:
        """Write a weights-only checkpoint (atomically)."""
        extra = self.extra if extra is None else extra
        blob = {
            "format": CHECKPOINT_FORMAT,
            "cell": self.cell.to_dict(),
            "config": self.config.to_dict(),
            "encoder": self.encoder.spec().to_dict(),
            "models": {
                arm: {"config": m.config.to_dict(), "state_dict": m.state_dict()}
                for arm, m in self.models.items()
            },
            "calibration": {arm: asdict(c) for arm, c in self.calibration.items()},
            "extra": extra or {},
        }
        save_blob(blob, Path(path))

    @staticmethod
    def from_checkpoint(
        path: Path,
        cell: CellConfig | None = None,
        *,
        encoder_weights: Path | None = None,
        **config_changes,
    ) -> PatchMonitor:
        """Load a PATCH checkpoint (``torch.load(weights_only=True)``: no code is unpickled);
        ``config_changes`` override its settings (ablations)."""
        path = Path(path)
        blob = read_blob(path)
        if blob.get("format") != CHECKPOINT_FORMAT:
            raise CheckpointError(
                f"{path} is not a PATCH checkpoint (format {CHECKPOINT_FORMAT!r} expected, "
                f"found {blob.get('format')!r})"
            )
        return _from_blob(blob, path, cell=cell, encoder_weights=encoder_weights, **config_changes)


@register_format(CHECKPOINT_FORMAT)
def _from_blob(
    blob: dict,
    path: Path,
    *,
    cell: CellConfig | None = None,
    encoder_weights: Path | None = None,
    **config_changes,
) -> PatchMonitor:
    try:
        cell = cell or CellConfig.from_dict(blob["cell"])
        config = PatchConfig.from_dict(blob["config"])
        if config_changes:
            latch = config_changes.get("latch")
            if isinstance(latch, dict):  # a partial latch change (ablation rows)
                config_changes = {**config_changes, "latch": replace(config.latch, **latch)}
            config = replace(config, **config_changes)
        encoder = encoder_from_spec(blob["encoder"], weights=encoder_weights)
        models = {}
        for arm, m in blob["models"].items():
            net = LatentDynamics(DynamicsConfig.from_dict(m["config"]))
            net.load_state_dict(m["state_dict"])
            models[arm] = net
        calibration = {arm: Calibration(**c) for arm, c in blob["calibration"].items()}
    except (KeyError, TypeError, RuntimeError) as exc:
        raise CheckpointError(f"{path} is a damaged PATCH checkpoint ({exc})") from None
    missing = [a for a in ARMS if a not in models or a not in calibration]
    if missing:
        raise CheckpointError(f"{path} has no model or calibration for arm(s) {missing}")
    mon = PatchMonitor(cell, config, encoder, models, calibration)
    mon.extra = blob.get("extra", {})
    return mon


def fit_patch(
    dataset: Any,
    out: Path | str | None = None,
    *,
    config: PatchConfig | None = None,
    training: TrainingConfig | None = None,
    effort_gate: float | None = None,
    cache_dir: Path | None = None,
    resume: bool = False,
    progress: bool = True,
    threads: int | None = None,
    init_from: Path | str | None = None,
    on_progress: Callable[[str, int, int, str], None] | None = None,
    cancelled: Callable[[], bool] | None = None,
    **changes: Any,
) -> tuple[PatchMonitor, dict]:
    """Fit PATCH on D_train, no labels: F_θ per arm (:func:`~monitor.training.train_dynamics`),
    η = the ``config.percentile`` of its training residuals and s_η their validation scale
    (:func:`~monitor.equations.calibrate`), the stall / contact gate from D_train's largest
    effort (:meth:`PatchConfig.fitted`). The one fitting entry: ``patchmon train``, the
    offline benchmark and :meth:`PatchMonitor.fit` call it. Returns (monitor, summary).

    ``dataset``: a :class:`~patchmon.dataset.Dataset` or its folder. ``out``: the checkpoint
    to write (the per-arm training checkpoints live beside it until the end, so ``resume``
    continues an interrupted fit). ``training`` (default :class:`TrainingConfig` at
    ``config.stride``), with ``changes`` to its fields (``epochs=2``, ``dynamics="paper"``).
    ``effort_gate`` (N·m): keep this gate instead of the fitted one (both are noted in the
    checkpoint's ``extra``). ``cache_dir``: the latent cache (default under the dataset);
    ``threads``: torch threads for the fit. ``init_from``: a PATCH checkpoint whose per-arm F_θ
    weights the fit starts from (fine-tuning; its F_θ shape and encoder must be this fit's).
    ``on_progress`` and ``cancelled``: :func:`~monitor.training.train_dynamics`'s."""
    cfg = config or PatchConfig()
    tc = (training or TrainingConfig(stride=cfg.stride)).with_changes(**changes)
    if effort_gate is not None and not (math.isfinite(effort_gate) and effort_gate > 0):
        raise ConfigError(f"effort_gate must be a positive N·m value, got {effort_gate!r}")
    t0 = time.perf_counter()
    ds = as_dataset(dataset)
    out = Path(out) if out is not None else None
    work = out.with_name(out.stem + ".work") if out else Path(tempfile.mkdtemp(prefix="patch-fit-"))
    work.mkdir(parents=True, exist_ok=True)
    weights = Path(cfg.encoder_weights) if cfg.encoder_weights else None
    models, calibration, arms = {}, {}, {}
    parent = read_blob(Path(init_from)) if init_from is not None else None
    if parent is not None and parent.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{init_from} is not a PATCH checkpoint to fine-tune from")
    for arm in ARMS:
        init = None
        if parent is not None:
            try:
                init = {**parent["models"][arm], "encoder": parent["encoder"]}
            except (KeyError, TypeError):
                raise CheckpointError(f"{init_from} has no F_θ for arm {arm!r}") from None
        s = train_dynamics(
            ds.root,
            work / f"dynamics.{arm}.pt",
            arm=arm,
            training=tc,
            encoder_name=cfg.encoder,
            encoder_weights=weights,
            resume=resume,
            cache_dir=cache_dir,
            progress=progress,
            threads=threads,
            init_state=init,
            on_progress=on_progress,
            cancelled=cancelled,
        )
        models[arm], _ = load_dynamics(work / f"dynamics.{arm}.pt", arm)
        eta, s_eta = calibrate(s.train_residuals, s.val_residuals, percentile=cfg.percentile)
        calibration[arm] = Calibration(eta, s_eta)
        arms[arm] = {
            "epochs": s.epochs,
            "history": s.history,
            "initial_val_nll": s.initial_val_nll,
            "n_train_windows": s.n_train_windows,
            "n_val_windows": s.n_val_windows,
            "eta": eta,
            "s_eta": s_eta,
            "frames_encoded": s.frames_encoded,
            "wall_seconds": s.wall_seconds,
            "effort_max": s.effort_max,
        }
    peaks = [v["effort_max"] for v in arms.values() if math.isfinite(v["effort_max"])]
    effort = max(peaks) if peaks else float("nan")
    summary = {
        "data": str(ds.root),
        "dynamics": tc.dynamics.to_dict(),
        "stride": tc.stride,
        "arms": arms,
        "wall_seconds": time.perf_counter() - t0,
        "effort_max": effort,
    }
    if init_from is not None:
        summary["init_from"] = str(init_from)
    cfg = replace(cfg, stride=tc.stride, rate_hz=ds.cell.rate_hz / tc.stride).fitted(effort)
    extra: dict[str, Any] = {"train_summary": summary}
    if effort_gate is not None:
        extra["effort_gate_note"] = (
            f"stall / contact gate set to {effort_gate:g} N·m (the fit on D_train gave "
            f"{cfg.latch.effort_gate:g})"
        )
        cfg = replace(cfg, latch=replace(cfg.latch, effort_gate=float(effort_gate)))
    encoder = make_monitor_encoder(cfg.encoder, weights=weights)
    monitor = PatchMonitor(ds.cell, cfg, encoder, models, calibration)
    monitor.extra = extra
    if out is not None:
        monitor.save(out)
    shutil.rmtree(work, ignore_errors=True)
    return monitor, summary
