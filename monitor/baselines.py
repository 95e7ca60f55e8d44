"""The scalar baseline monitors of Table 1 (paper Sec. 4.1, appendix "Baseline Implementation
Details"), on the shared per-tick features of :mod:`monitor.features`.

Each baseline is a :class:`~monitor.base.Monitor` (:class:`Baseline`): ``fit(dataset, clean)``
(or ``fit_features(train, clean)`` on precomputed features) fits its models on D_train and sets
its operating point on D_clean only; ``freeze()`` fixes it; ``operating_point()`` is what
:class:`~backend.bench.metrics.FrozenThresholds` checks. ``step(frame)`` / ``step_features``
score one tick with streaming state (the windowed sums of FIPER-style are running sums);
``run_features`` scores a whole episode at once with the same arithmetic (tested equal to
stepping) and **causally** (every tick's score uses that tick and earlier ticks only — tested
by scoring prefixes). A tick the features mark invalid (missing camera, NaN state) gives
``y = True``: a monitor that cannot decide holds.

- **PCA-kmeans** (Sirius-Fleet / FIPER's observation-OOD family): the observation embedding
  of an arm's tick (the top latent average-pooled to 4×4 and that arm's wrist latent pooled to
  2×2, 2,560-d) → standardise → PCA (32) → k-means (16 centres) fitted on D_train; score = the
  distance to the nearest centre.
- **RND-A** (ReDiffuser / FIPER's RND on actions): a fixed random Conv1d target network and a
  trained Conv1d predictor over the action-conditioned input — the next 50 chunk rows from the
  executed step, relative to the arm's current joint state, and that state; score = the
  predictor's squared error.
- **FIPER-style** (Römer et al. 2025): observation support (RND on
  the policy's own observation embedding where the policy gives one, else on the shared
  embedding above, an MLP pair) AND action-chunk reliability (ACE: the entropy, in bits, of the
  sampled chunks' TCP endpoints binned on FIPER's grid — a cell of 3 % of each axis's range
  over D_clean, anchored per tick at the samples' own minimum, so agreeing samples collapse
  into one cell), each summed over the last ``w`` ticks. Each leg's threshold is FIPER's
  conformal one: the ``⌈(n+1)(1−α)⌉``-th smallest of the ``n`` per-rollout maxima over D_clean
  (+∞ when ``n`` is too small for α: the leg cannot alarm). Alarm when both exceed their
  thresholds, strictly. ACE is kept in integer micro-bits and summed exactly, so a constant
  signal has one windowed value and can never cross a threshold set from it.

Operating points of PCA-kmeans and RND-A: the 0.95-quantile of the per-rollout maxima of the
score over D_clean (one maximum per clean episode and arm) — the same clean-rollout rule FIPER
uses — so each alarms on about 5 % of clean rollouts at some instant.
"""

from __future__ import annotations

import logging
import math
from abc import abstractmethod
from collections import deque
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from sklearn.cluster import KMeans
from sklearn.decomposition import PCA
from sklearn.metrics.pairwise import euclidean_distances
from torch import nn

from monitor.base import (
    ArmResult,
    Monitor,
    Signals,
    failsafe_signal,
    register_format,
    save_blob,
    stamp,
)
from monitor.features import EpisodeFeatures, FeatureStore, TickFeatures
from patchmon.cell import CellConfig
from patchmon.contracts import ARMS, InterventionSignal
from patchmon.dataset import as_dataset
from patchmon.errors import CheckpointError, FrozenError, PatchmonError

log = logging.getLogger(__name__)

CLEAN_QUANTILE = 0.95
"""Operating points of PCA-kmeans and RND-A: this quantile of the per-rollout maxima over
D_clean."""
CONFORMAL_ALPHA = 0.05
"""FIPER-style's miscoverage α (1 − :data:`CLEAN_QUANTILE`): a leg alarms on a new clean
rollout with probability ≤ α."""
FIPER_SAMPLES = 256
"""Chunks FIPER samples per observation for ACE (its released task configs: batch 256).
ACE here runs on what the recording holds: the scripted cell's 4 samples
(``EpisodeConfig.n_samples``), the learned policy's 256 MC-dropout endpoints
(``PolicyContext.sample_ends``), at most ``monitor.features.N_ENDS`` − 1 = 256."""
ACE_CELL_FACTOR = 0.03
"""FIPER's ACE cell: this fraction of each axis's range of the calibration endpoints."""
ACE_QUANTUM = 1e-6
"""ACE is stored as whole multiples of this (bits), so its windowed sums are exact."""
BASELINE_FORMAT = "patchmon.baseline/1"


class BaselineError(PatchmonError, RuntimeError):
    pass


# --------------------------------------------------------------------------- inputs


@dataclass(frozen=True)
class Inputs:
    """The per-tick arrays the baselines read, for T ticks (an episode, or one live tick):
    ``z_top`` (T, C, h, w), ``z_wrist`` (T, 2, C, h, w), ``chunk`` (T, 2, H, 7),
    ``chunk_step`` (T, 2), ``q`` (T, 2, 7), ``ends`` (T, 2, K, 3), ``valid`` (T,);
    ``policy_emb`` (T, 2, D) or None: the policy's own observation embedding, the input
    FIPER's RND reads. The hook for a learned policy: features that carry a ``policy_emb``
    attribute fill it; the scripted policy has none, so it stays None."""

    z_top: np.ndarray
    z_wrist: np.ndarray
    chunk: np.ndarray
    chunk_step: np.ndarray
    q: np.ndarray
    ends: np.ndarray
    valid: np.ndarray
    policy_emb: np.ndarray | None = None

    @classmethod
    def of(cls, ep: EpisodeFeatures | TickFeatures, encoder: str = "effnet") -> Inputs:
        if isinstance(ep, TickFeatures):
            return cls(
                z_top=np.asarray(ep.z_top[encoder])[None],
                z_wrist=np.asarray(ep.z_wrist[encoder])[None],
                chunk=np.asarray(ep.chunk)[None],
                chunk_step=np.asarray(ep.chunk_step)[None],
                q=np.asarray(ep.q)[None],
                ends=np.asarray(ep.ends)[None],
                valid=np.array([ep.valid]),
                policy_emb=_policy_emb(ep, single=True),
            )
        lat = ep.latents[encoder]
        base = ep.base
        return cls(
            z_top=lat.z_top,
            z_wrist=lat.z_wrist,
            chunk=ep.chunk,
            chunk_step=base.chunk_step,
            q=base.q,
            ends=ep.ends,
            valid=np.asarray(ep.valid, bool),
            policy_emb=_policy_emb(ep),
        )


def _policy_emb(ep: Any, single: bool = False) -> np.ndarray | None:
    emb = getattr(ep, "policy_emb", None)
    if emb is None:
        return None
    emb = np.asarray(emb, np.float32)
    return emb[None] if single else emb


def _inputs(x: Any, encoder: str = "effnet") -> Inputs:
    return x if isinstance(x, Inputs) else Inputs.of(x, encoder)


def obs_embedding(ep: Any, encoder: str = "effnet") -> np.ndarray:
    """``(T, 2, 2560)`` float32: top latent pooled 4×4 (128·16) ‖ the arm's wrist latent
    pooled 2×2 (128·4) — the global observation embedding of the scalar baselines."""
    x = _inputs(ep, encoder)
    zt = np.asarray(x.z_top, np.float32)  # (T, C, 16, 16)
    zw = np.asarray(x.z_wrist, np.float32)  # (T, 2, C, 16, 16)
    T, C, h, w = zt.shape
    top = zt.reshape(T, C, 4, h // 4, 4, w // 4).mean(axis=(3, 5)).reshape(T, -1)
    wr = zw.reshape(T, 2, C, 2, h // 2, 2, w // 2).mean(axis=(4, 6)).reshape(T, 2, -1)
    return np.concatenate([np.repeat(top[:, None], 2, axis=1), wr], axis=2)


ACTION_STEPS = 50


def action_input(ep: Any) -> np.ndarray:
    """``(T, 2, 14, ACTION_STEPS)`` float32: the next 50 chunk rows from the executed step
    (padded with the last row) minus the current joint state, and the joint state."""
    x = _inputs(ep)
    chunk = np.asarray(x.chunk, np.float32)  # (T, 2, H, 7)
    T, n, H, D = chunk.shape
    step = np.clip(np.asarray(x.chunk_step), 0, H - 1)
    idx = np.minimum(step[:, :, None] + np.arange(ACTION_STEPS)[None, None], H - 1)
    rows = np.take_along_axis(chunk, idx[..., None], axis=2)  # (T, 2, 50, 7)
    q = np.nan_to_num(np.asarray(x.q, np.float32))[:, :, None, :]
    rel = rows - q
    out = np.concatenate([rel, np.broadcast_to(q, rel.shape)], axis=3)
    return np.ascontiguousarray(out.transpose(0, 1, 3, 2))


def ace_cell_size(episodes: Sequence[Any], factor: float = ACE_CELL_FACTOR) -> np.ndarray:
    """FIPER's ACE cell per arm ``(2, 3)`` (m, ARMS order): ``factor`` × each axis's range of
    that arm's finite endpoints over ``episodes`` (D_clean); an axis with no range takes the
    arm's largest range. Per arm because each arm runs its own policy in its own workspace
    (pooled, the arms' x ranges would double the cell).

    Why FIPER's rule and not a fixed 2 cm: the cell scales with where the policy works, and on
    D_clean of the scripted cell it is ~1 cm, below the samples' usual spread (~1.5 cm from
    their mean), so spread samples stay apart and agreeing ones (closer than a cell) collapse."""
    ends = [np.asarray(_inputs(e).ends, np.float64) for e in episodes]
    cells: dict[int, np.ndarray] = {}
    for i in range(len(ARMS)):
        pts = np.concatenate([e[:, i].reshape(-1, 3) for e in ends]) if ends else np.zeros((0, 3))
        pts = pts[np.isfinite(pts).all(axis=1)]
        rng = pts.max(axis=0) - pts.min(axis=0) if len(pts) else np.zeros(3)
        if rng.max() > 0:
            cells[i] = factor * np.where(rng > 0, rng, rng.max())
    if not cells:
        raise BaselineError(
            "no spread of sampled-chunk endpoints in D_clean to size the ACE grid from: record "
            "the clean episodes with policy samples (EpisodeConfig.n_samples > 0)"
        )
    widest = np.max(np.stack(list(cells.values())), axis=0)
    for i, arm in enumerate(ARMS):
        if i not in cells:  # an arm that never moved (it held): its ACE is 0 on any grid
            log.warning("ACE grid: the %s arm's endpoints never move in D_clean", arm)
            cells[i] = widest
    return np.stack([cells[i] for i in range(len(ARMS))])


def _entropy_bits(pts: np.ndarray, cell: np.ndarray) -> float:
    """Shannon entropy (bits) of ``pts`` (N, 3) binned on a grid of ``cell`` anchored at their
    minimum less 1 % of their spread (FIPER's per-state limits). Counts are sorted first, so
    one multiset of counts gives one float whatever order the cells come in."""
    lo = pts.min(axis=0)
    origin = lo - 0.01 * (pts.max(axis=0) - lo)
    idx = np.floor((pts - origin) / cell).astype(np.int64)
    _, counts = np.unique(idx, axis=0, return_counts=True)
    if len(counts) < 2:
        return 0.0
    p = np.sort(counts) / len(pts)
    return float(-(p * np.log2(p)).sum())


def ace(ep: Any, cell: float | np.ndarray) -> np.ndarray:
    """FIPER's action-chunk entropy per tick and arm ``(T, 2)`` (bits): the entropy of the
    chunks' TCP endpoints (NaN ones skipped; NaN where none) on a grid of ``cell`` (m: a
    scalar, per axis ``(3,)`` or per arm and axis ``(2, 3)``) anchored at that tick's samples
    (:func:`_entropy_bits`).

    FIPER averages the entropy over the chunk's horizon steps; the feature cache keeps only the
    endpoints (last rows), so this is its last-step term."""
    ends = np.asarray(_inputs(ep).ends, np.float64)  # (T, 2, K, 3)
    cell = np.broadcast_to(np.asarray(cell, np.float64), (ends.shape[1], 3))
    if not (cell > 0).all():
        raise BaselineError(f"ACE cell must be positive, got {cell.tolist()}")
    T, n, K, _ = ends.shape
    out = np.full((T, n), np.nan)
    for t in range(T):
        for i in range(n):
            pts = ends[t, i]
            pts = pts[np.isfinite(pts).all(axis=1)]
            if len(pts):
                out[t, i] = _entropy_bits(pts, cell[i])
    return out


def quantise(x: np.ndarray, quantum: float = ACE_QUANTUM) -> np.ndarray:
    """``x`` as int64 multiples of ``quantum`` (NaN → 0, as the window sums count it), so
    sums of it are exact and a repeated value sums to the same integer every time."""
    return np.rint(np.nan_to_num(np.asarray(x, np.float64)) / quantum).astype(np.int64)


def window_sum(x: np.ndarray, w: int) -> np.ndarray:
    """Causal sum over the last ``w`` ticks along axis 0 (fewer at the start), NaN as 0.

    Each tick's sum adds its window oldest first (never a difference of running sums, whose
    round-off grows with t and made a constant float land ±1e-13 around its own threshold).
    Integer input sums exactly. :class:`RunningWindowSum` does the same additions one tick at
    a time, so the two agree to the bit."""
    x = np.asarray(x)
    x = np.nan_to_num(x.astype(np.float64)) if x.dtype.kind == "f" else x
    out = np.zeros_like(x)
    T = len(x)
    for lag in range(min(w, T) - 1, -1, -1):  # oldest first (an episode may be shorter)
        out[lag:] += x[: T - lag]
    return out


class RunningWindowSum:
    """:func:`window_sum` one tick at a time: the last ``w`` values, added oldest first."""

    def __init__(self, w: int) -> None:
        self.w = int(w)
        self.reset()

    def reset(self) -> None:
        self._hist: deque = deque(maxlen=self.w)

    def push(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x)
        x = np.nan_to_num(x.astype(np.float64)) if x.dtype.kind == "f" else x
        self._hist.append(x)
        out = np.zeros_like(x)
        for v in self._hist:  # oldest first, as the batch form
            out += v
        return out


def clean_threshold(maxima: Sequence[float], q: float = CLEAN_QUANTILE) -> float:
    m = np.asarray([v for v in maxima if np.isfinite(v)], np.float64)
    if m.size == 0:
        raise BaselineError("no clean rollout to set the operating point from (D_clean empty?)")
    return float(np.quantile(m, q))


def conformal_rank(n: int, alpha: float) -> int:
    """``⌈(n+1)(1−α)⌉``: the rank (1-based, ascending) of the calibration maximum that bounds a
    new clean rollout's maximum with probability ≥ 1−α (split conformal prediction). Above
    ``n`` when ``n < 1/α − 1``: no calibration value is high enough."""
    if not 0.0 < alpha < 1.0:
        raise BaselineError(f"alpha must be in (0, 1), got {alpha}")
    return math.ceil(round((n + 1) * (1.0 - alpha), 9))


def conformal_threshold(maxima: Sequence[float], alpha: float = CONFORMAL_ALPHA) -> float:
    """FIPER's threshold: the :func:`conformal_rank`-th smallest of the per-rollout maxima
    (NaN skipped), or +∞ when the rank exceeds their number (the leg then never alarms).
    Alarms are strict (``score > threshold``), so the calibration rollout that attains it does
    not alarm."""
    m = np.sort(np.asarray([v for v in maxima if np.isfinite(v)], np.float64))
    if m.size == 0:
        raise BaselineError("no clean rollout to set the operating point from (D_clean empty?)")
    k = conformal_rank(m.size, alpha)
    return float(m[k - 1]) if k <= m.size else math.inf


def _valid_mask(ep: Any) -> np.ndarray:
    return np.asarray(_inputs(ep).valid, bool)


# --------------------------------------------------------------------------- the base


class Baseline(Monitor):
    """A scalar baseline: a per-tick score ``(T, 2)`` and a frozen operating point.

    Subclasses give :meth:`fit_features`, :meth:`scores` (an episode at once, causal),
    :meth:`decide` and, when the score keeps state across ticks, :meth:`_stream_scores`
    (default: the per-tick score is :meth:`scores` of that tick alone)."""

    context_ticks: int = 1
    """How many past ticks (this one included) a tick's score depends on."""
    checkpoint_version: int = 1
    """Bumped when a saved monitor of this class would score differently after a change; a
    checkpoint of another version is refused (re-fit it)."""
    version_note: str = ""

    def __init__(self) -> None:
        super().__init__()

    @property
    def encoder(self) -> str:
        return self.encoders[0]

    # ---------------------------------------------------------------- fitting
    def fit(self, dataset: Any, clean: Any = None, **options: Any) -> dict:
        """Fit on the ``train`` split of ``dataset`` and calibrate on ``clean`` (a dataset, or
        by default the same dataset's ``clean`` split). ``options``: ``cache_dir``,
        ``workers``, ``progress`` of the feature pass."""
        self._check_unfrozen()
        ds = as_dataset(dataset)
        cds = as_dataset(clean) if clean is not None else ds
        cell = ds.cell
        cache = options.get("cache_dir") or ds.root / ".bench_cache"
        store = FeatureStore(
            cache,
            cell,
            tuple(self.encoders),
            stride=options.get("stride", 2),
            wrist_size=self.wrist_size,
        )
        tr = ds.paths("train", require=True)
        cl = cds.paths("clean", require=self.clean_calib)
        store.ensure(tr + cl, workers=options.get("workers", 1), progress=options.get("progress"))
        return self.fit_features([store.load(p) for p in tr], [store.load(p) for p in cl], cell)

    @abstractmethod
    def fit_features(
        self, train: Sequence[Any], clean: Sequence[Any], cell: CellConfig | None = None
    ) -> dict:
        """Fit on D_train features, set the operating point on D_clean features."""

    @abstractmethod
    def scores(self, ep: Any) -> np.ndarray:
        """Causal per-tick scores ``(T, 2)`` (arms in ARMS order; NaN on invalid ticks)."""

    @abstractmethod
    def decide(self, scores: np.ndarray) -> np.ndarray:
        """Per-tick alarms ``(T, 2)`` from :meth:`scores` (the frozen operating point)."""

    def threshold_of(self, arm: str) -> float:
        return math.nan

    # ---------------------------------------------------------------- stepping
    def reset(self) -> None:
        pass

    def _stream_scores(self, tf: TickFeatures) -> np.ndarray:
        return self.scores(tf)[0]

    def step_features(self, tf: TickFeatures) -> Signals:
        try:
            s = np.asarray(self._stream_scores(tf), np.float64)
            if not tf.valid:
                s = np.full(len(ARMS), np.nan)
            bad = ~np.isfinite(s)
            y = self.decide(s[None])[0] | bad
            if not tf.valid:
                reason = f"{tf.reason or 'incomplete tick'}; holding"
            else:
                reason = f"{self.name} score is not finite; holding" if bad.any() else ""
            return {
                arm: InterventionSignal(
                    arm=arm,
                    y=bool(y[i]),
                    rho=float(s[i]),
                    policy_id=tf.policy_id[i],
                    q=np.asarray(tf.q[i], np.float64),
                    tau=np.asarray(tf.tau[i], np.float64),
                    failsafe=bool(bad[i]),
                    reason=reason if bad[i] else "",
                    score=float(s[i]),
                    monitor=self.name,
                    threshold=self.threshold_of(arm),
                    seq=int(tf.seq),
                    t=float(tf.t),
                )
                for i, arm in enumerate(ARMS)
            }
        except Exception as exc:  # a monitor that cannot decide holds, never crashes the loop
            log.exception("%s failed on tick %s", self.name, getattr(tf, "seq", "?"))
            sigs = {
                arm: failsafe_signal(arm, f"{self.name} error: {exc}; holding", monitor=self.name)
                for arm in ARMS
            }
            return stamp(sigs, getattr(tf, "seq", -1), getattr(tf, "t", math.nan), self.name)

    def run_features(self, ep: EpisodeFeatures) -> dict[str, ArmResult]:
        """The batch fast path: every tick's score at once (tested equal to stepping)."""
        s = self.scores(ep)
        y = self.decide(s)
        invalid = ~np.asarray(ep.valid, bool) | ~np.isfinite(s).all(axis=1)
        y = y | invalid[:, None]  # cannot decide → hold
        return {arm: (y[:, i].astype(bool), s[:, i].astype(float)) for i, arm in enumerate(ARMS)}

    # ---------------------------------------------------------------- persistence
    @abstractmethod
    def _state(self) -> dict:
        """The fitted parameters as plain data and tensors (a weights-only checkpoint)."""

    @abstractmethod
    def _load_state(self, state: dict) -> None: ...

    def _settings(self) -> dict:
        return {}

    def save(self, path: Path) -> None:
        blob = {
            "format": BASELINE_FORMAT,
            "name": self.name,
            "version": self.checkpoint_version,
            "settings": self._settings(),
            "cell": self.cell.to_dict() if self.cell is not None else None,
            "state": self._state(),
            "frozen": self.frozen,
            "wrist_size": self.wrist_size,
        }
        save_blob(blob, Path(path))


def _t(a: Any) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(np.asarray(a)))


def _n(t: Any) -> np.ndarray:
    return t.numpy() if isinstance(t, torch.Tensor) else np.asarray(t)


# --------------------------------------------------------------------------- PCA-kmeans


class PCAKMeans(Baseline):
    """Observation OOD: distance to the nearest k-means centre in a PCA space of the embedding.

    Fitted with scikit-learn; scored from the fitted arrays with scikit-learn's own arithmetic
    (standardise, project on the principal axes, Euclidean distance to each centre), so a saved
    monitor is a few arrays (no pickled estimator) and scores like the fitted one."""

    name = "pca-kmeans"
    title = "PCA-kmeans"
    clean_calib = True

    def __init__(self, n_components: int = 32, k: int = 16, seed: int = 0) -> None:
        super().__init__()
        self.n_components, self.k, self.seed = n_components, k, seed
        self.mean = self.std = None
        self.pca_mean = self.components = self.centers = None
        self.threshold: float | None = None

    def _project(self, emb: np.ndarray) -> np.ndarray:
        """Standardise and project on the principal axes: scikit-learn's ``PCA.transform``
        arithmetic on the stored arrays (so a loaded monitor scores to the bit)."""
        z = (np.asarray(emb, np.float32) - self.mean) / self.std
        p = z @ self.components.T
        p -= self.pca_mean.reshape(1, -1) @ self.components.T
        return p

    def _distance(self, emb: np.ndarray) -> np.ndarray:
        return euclidean_distances(self._project(emb), self.centers).min(axis=1)

    def fit_features(self, train, clean, cell=None) -> dict:
        self._check_unfrozen()
        self.cell = cell or self.cell
        X = np.concatenate(
            [obs_embedding(e, self.encoder)[_valid_mask(e)].reshape(-1, 2560) for e in train]
        )
        self.mean, self.std = X.mean(0), X.std(0) + 1e-6
        pca = PCA(self.n_components, random_state=self.seed).fit((X - self.mean) / self.std)
        self.pca_mean, self.components = pca.mean_, pca.components_
        km = KMeans(self.k, n_init=4, random_state=self.seed).fit(self._project(X))
        self.centers = km.cluster_centers_
        maxima = [np.nanmax(self.scores(e)[:, i]) for e in clean for i in range(len(ARMS))]
        self.threshold = clean_threshold(maxima)
        return {"n_train": len(X), "threshold": self.threshold}

    def operating_point(self) -> dict:
        return {"threshold": self.threshold, "k": self.k, "n_components": self.n_components}

    def threshold_of(self, arm: str) -> float:
        return float(self.threshold) if self.threshold is not None else math.nan

    def scores(self, ep) -> np.ndarray:
        emb = obs_embedding(ep, self.encoder)
        T = len(emb)
        d = self._distance(emb.reshape(T * 2, -1)).reshape(T, 2)
        d[~_valid_mask(ep)] = np.nan
        return d

    def decide(self, scores: np.ndarray) -> np.ndarray:
        return np.nan_to_num(scores, nan=np.inf) > self.threshold

    def _settings(self) -> dict:
        return {"n_components": self.n_components, "k": self.k, "seed": self.seed}

    def _state(self) -> dict:
        return {
            "mean": _t(self.mean),
            "std": _t(self.std),
            "pca_mean": _t(self.pca_mean),
            "components": _t(self.components),
            "centers": _t(self.centers),
            "threshold": self.threshold,
        }

    def _load_state(self, st: dict) -> None:
        for k in ("mean", "std", "pca_mean", "components", "centers"):
            setattr(self, k, _n(st[k]))
        self.threshold = st["threshold"]


# --------------------------------------------------------------------------- RND


class _Conv1dNet(nn.Module):
    def __init__(self, c_in: int, out: int, width: int, depth: int) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        c = c_in
        for k in range(depth):
            layers += [nn.Conv1d(c, width, 5, stride=2 if k else 1, padding=2), nn.ReLU()]
            c = width
        self.body = nn.Sequential(*layers, nn.AdaptiveAvgPool1d(1), nn.Flatten())
        self.head = nn.Linear(width, out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.body(x))


def _mlp(c_in: int, out: int, width: int, depth: int) -> nn.Module:
    layers: list[nn.Module] = []
    c = c_in
    for _ in range(depth):
        layers += [nn.Linear(c, width), nn.ReLU()]
        c = width
    return nn.Sequential(*layers, nn.Linear(c, out))


@dataclass
class RNDConfig:
    out: int = 64
    epochs: int = 30
    batch: int = 128
    lr: float = 1e-3
    seed: int = 0


class RND:
    """Random network distillation on fixed-size inputs: a frozen random target and a trained
    predictor; ``error(x)`` is the per-sample mean squared error."""

    def __init__(self, target: nn.Module, predictor: nn.Module, cfg: RNDConfig) -> None:
        self.target, self.predictor, self.cfg = target.eval(), predictor, cfg
        self.target.requires_grad_(False)
        self.mean = self.std = None

    def fit(self, X: np.ndarray) -> list[float]:
        cfg = self.cfg
        axes = (0, 2) if X.ndim == 3 else (0,)
        self.mean = X.mean(axis=axes, keepdims=True)[0]
        self.std = X.std(axis=axes, keepdims=True)[0] + 1e-3
        xt = torch.from_numpy(((X - self.mean) / self.std).astype(np.float32))
        with torch.no_grad():
            yt = self.target(xt)
        opt = torch.optim.Adam(self.predictor.parameters(), lr=cfg.lr)
        rng = np.random.default_rng(cfg.seed)
        losses = []
        self.predictor.train()
        for _ in range(cfg.epochs):
            perm = rng.permutation(len(xt))
            tot = 0.0
            for i in range(0, len(perm), cfg.batch):
                b = torch.from_numpy(perm[i : i + cfg.batch])
                loss = ((self.predictor(xt[b]) - yt[b]) ** 2).mean()
                opt.zero_grad()
                loss.backward()
                opt.step()
                tot += loss.item() * len(b)
            losses.append(tot / len(perm))
        self.predictor.eval()
        return losses

    def error(self, X: np.ndarray) -> np.ndarray:
        x = torch.from_numpy(((X - self.mean) / self.std).astype(np.float32))
        with torch.inference_mode():
            return ((self.predictor(x) - self.target(x)) ** 2).mean(dim=1).numpy()

    def state(self) -> dict:
        return {
            "target": self.target.state_dict(),
            "predictor": self.predictor.state_dict(),
            "mean": _t(self.mean),
            "std": _t(self.std),
        }

    def load_state(self, st: dict) -> None:
        self.target.load_state_dict(st["target"])
        self.predictor.load_state_dict(st["predictor"])
        self.predictor.eval()
        self.mean, self.std = _n(st["mean"]), _n(st["std"])


def _rnd_conv(c_in: int, cfg: RNDConfig) -> RND:
    torch.manual_seed(cfg.seed)
    target = _Conv1dNet(c_in, cfg.out, 64, 3)
    predictor = _Conv1dNet(c_in, cfg.out, 96, 4)
    return RND(target, predictor, cfg)


def _rnd_mlp(c_in: int, cfg: RNDConfig) -> RND:
    torch.manual_seed(cfg.seed)
    return RND(_mlp(c_in, cfg.out, 256, 1), _mlp(c_in, cfg.out, 512, 2), cfg)


class RNDA(Baseline):
    """RND-A: one action-conditioned RND per arm (its policy's chunks)."""

    name = "rnd-a"
    title = "RND-A"
    clean_calib = True
    _C_IN = 14

    def __init__(self, cfg: RNDConfig | None = None) -> None:
        super().__init__()
        self.cfg = cfg or RNDConfig()
        self.rnd: dict[str, RND] = {}
        self.threshold: dict[str, float] = {}

    def fit_features(self, train, clean, cell=None) -> dict:
        self._check_unfrozen()
        self.cell = cell or self.cell
        info = {}
        for i, arm in enumerate(ARMS):
            X = np.concatenate([action_input(e)[_valid_mask(e), i] for e in train])
            self.rnd[arm] = _rnd_conv(X.shape[1], self.cfg)
            losses = self.rnd[arm].fit(X)
            info[arm] = {"n_train": len(X), "loss_first": losses[0], "loss_last": losses[-1]}
        for i, arm in enumerate(ARMS):
            self.threshold[arm] = clean_threshold([np.nanmax(self.scores(e)[:, i]) for e in clean])
            info[arm]["threshold"] = self.threshold[arm]
        return info

    def operating_point(self) -> dict:
        return {"threshold": dict(self.threshold)}

    def threshold_of(self, arm: str) -> float:
        return float(self.threshold.get(arm, math.nan))

    def scores(self, ep) -> np.ndarray:
        x = action_input(ep)
        s = np.stack([self.rnd[arm].error(x[:, i]) for i, arm in enumerate(ARMS)], axis=1)
        s[~_valid_mask(ep)] = np.nan
        return s

    def decide(self, scores: np.ndarray) -> np.ndarray:
        th = np.array([self.threshold[a] for a in ARMS])
        return np.nan_to_num(scores, nan=np.inf) > th[None]

    def _settings(self) -> dict:
        return {"cfg": asdict(self.cfg)}

    def _state(self) -> dict:
        return {"rnd": {a: r.state() for a, r in self.rnd.items()}, "threshold": self.threshold}

    def _load_state(self, st: dict) -> None:
        for arm, r in st["rnd"].items():
            self.rnd[arm] = _rnd_conv(self._C_IN, self.cfg)
            self.rnd[arm].load_state(r)
        self.threshold = dict(st["threshold"])


# --------------------------------------------------------------------------- FIPER-style


def _chunks_per_tick(episodes: Sequence[Any]) -> int:
    """The median number of chunk endpoints ACE sees per valid tick (FIPER: 256)."""
    n = [
        np.isfinite(np.asarray(_inputs(e).ends)).all(axis=-1).sum(axis=-1)[_valid_mask(e)]
        for e in episodes
    ]
    n = np.concatenate(n) if n else np.zeros(0)
    return int(np.median(n)) if n.size else 0


def _ratio(x: np.ndarray, tau: np.ndarray) -> np.ndarray:
    """``x / τ`` per arm, with ``x ≤ τ`` never above 1 (so never an alarm): an infinite τ gives
    0, a zero τ gives 0 for ``x ≤ 0`` and +∞ above. For finite positive τ, ``x ≤ τ`` implies
    ``x / τ ≤ 1`` in IEEE arithmetic (correct rounding is monotone and τ/τ = 1)."""
    x = np.asarray(x, np.float64)
    tau = np.broadcast_to(np.asarray(tau, np.float64), x.shape)
    with np.errstate(divide="ignore", invalid="ignore"):
        r = x / tau
    r = np.where(np.isinf(tau), 0.0, r)
    r = np.where(tau == 0, np.where(x > 0, np.inf, 0.0), r)
    return r


class FIPERStyle(Baseline):
    """FIPER (Römer et al. 2025): observation RND AND action-chunk entropy, each summed over a
    window of ``w`` ticks and thresholded conformally on D_clean (see the module docstring).

    ``score`` is ``min(o/τ_o, a/τ_a)`` and a tick alarms when it is > 1: both legs strictly
    above their thresholds. The ACE leg is integer (:data:`ACE_QUANTUM` bits), so its window
    sums, maxima and threshold are exact."""

    name = "fiper"
    title = "FIPER-style"
    clean_calib = True
    checkpoint_version = 2
    version_note = (
        "version 1 binned ACE on a fixed 2 cm grid, summed floats by running differences and "
        "took a plain 0.95-quantile"
    )
    _C_IN = 2560

    def __init__(
        self,
        window: int = 15,
        cfg: RNDConfig | None = None,
        alpha: float = CONFORMAL_ALPHA,
        ace_cell_factor: float = ACE_CELL_FACTOR,
    ):
        super().__init__()
        self.window = int(window)
        self.context_ticks = self.window
        self.cfg = cfg or RNDConfig(epochs=20)
        self.alpha = float(alpha)
        conformal_rank(1, self.alpha)  # validates α
        self.ace_cell_factor = float(ace_cell_factor)
        self.rnd: RND | None = None
        self.obs_source: str = "encoder"
        """``"policy"``: RND reads the policy's own embedding (``policy_emb``); ``"encoder"``:
        the shared embedding of :func:`obs_embedding` (the scripted policy has none)."""
        self.c_in = self._C_IN
        self.ace_cell: np.ndarray | None = None
        self.tau_obs: dict[str, float] = {}
        self.tau_ace: dict[str, int | float] = {}
        self._win_o = RunningWindowSum(self.window)
        self._win_a = RunningWindowSum(self.window)

    # ---------------------------------------------------------------- the two legs
    def obs_input(self, ep: Any) -> np.ndarray:
        """``(T, 2, D)``: what the observation RND reads (:attr:`obs_source`)."""
        x = _inputs(ep, self.encoder)
        if self.obs_source == "policy":
            if x.policy_emb is None and isinstance(ep, TickFeatures):
                # a live tick where no arm's actor is the learned policy (a recovery skill
                # drives it): nothing to read — NaN, which the window sums count as 0
                return np.full((1, len(ARMS), self.c_in), np.nan, np.float32)
            if x.policy_emb is None:
                raise BaselineError(
                    "this FIPER-style monitor was fitted on the policy's own observation "
                    "embedding, and these features carry none (policy_emb): score it on "
                    "recordings of the same learned policy, or re-fit it"
                )
            return np.asarray(x.policy_emb, np.float32)
        return obs_embedding(x, self.encoder)

    def _tick_raw(self, ep) -> tuple[np.ndarray, np.ndarray]:
        """Unwindowed per-tick legs ``(T, 2)`` each: the obs RND error (float) and ACE
        (int64 multiples of :data:`ACE_QUANTUM` bits)."""
        emb = self.obs_input(ep)
        T = len(emb)
        o = self.rnd.error(emb.reshape(T * 2, -1)).reshape(T, 2).astype(np.float64)
        return o, quantise(ace(ep, self.ace_cell))

    def _raw(self, ep) -> tuple[np.ndarray, np.ndarray]:
        o, a = self._tick_raw(ep)
        return window_sum(o, self.window), window_sum(a, self.window)

    # ---------------------------------------------------------------- fitting
    def fit_features(self, train, clean, cell=None) -> dict:
        self._check_unfrozen()
        self.cell = cell or self.cell
        has = [_inputs(e, self.encoder).policy_emb is not None for e in list(train) + list(clean)]
        if any(has) and not all(has):
            raise BaselineError(
                "some D_train/D_clean episodes carry the policy's embedding (policy_emb) and "
                "some do not: record every episode with the same policy"
            )
        self.obs_source = "policy" if has and all(has) else "encoder"
        embs = [self.obs_input(e) for e in train]
        X = np.concatenate(
            [x[_valid_mask(e)].reshape(-1, x.shape[-1]) for x, e in zip(embs, train, strict=True)]
        )
        del embs
        self.c_in = int(X.shape[1])
        self.rnd = _rnd_mlp(self.c_in, self.cfg)
        losses = self.rnd.fit(X)
        self.ace_cell = ace_cell_size(clean, self.ace_cell_factor)
        raw = [self._raw(e) for e in clean]
        valid = [_valid_mask(e) for e in clean]
        info: dict[str, Any] = {
            "n_train": len(X),
            "loss_first": losses[0],
            "loss_last": losses[-1],
            "obs_source": self.obs_source,
            "ace_cell_m": self.ace_cell.tolist(),
            "ace_chunks_per_tick": _chunks_per_tick(clean),
            "fiper_chunks_per_tick": FIPER_SAMPLES,
            "alpha": self.alpha,
        }
        for i, arm in enumerate(ARMS):
            mo = [float(o[v, i].max()) for (o, _), v in zip(raw, valid, strict=True) if v.any()]
            ma = [int(a[v, i].max()) for (_, a), v in zip(raw, valid, strict=True) if v.any()]
            self.tau_obs[arm] = conformal_threshold(mo, self.alpha)
            t_a = conformal_threshold(ma, self.alpha)
            self.tau_ace[arm] = int(t_a) if math.isfinite(t_a) else math.inf
            k = conformal_rank(len(ma), self.alpha)
            info[arm] = {
                "n_clean": len(ma),
                "rank": k,
                "tau_obs": self.tau_obs[arm],
                "tau_ace_bits": self.tau_ace[arm] * ACE_QUANTUM,
            }
            if k > len(ma):
                log.warning(
                    "FIPER-style (%s arm): %d clean rollouts cannot bound α = %.3g (rank %d > "
                    "%d); its thresholds are +inf and it will not alarm. Record at least %d "
                    "D_clean episodes, or raise α.",
                    arm,
                    len(ma),
                    self.alpha,
                    k,
                    len(ma),
                    math.ceil(1.0 / self.alpha - 1.0 - 1e-9),
                )
        return info

    def operating_point(self) -> dict:
        return {
            "tau_obs": dict(self.tau_obs),
            "tau_ace": dict(self.tau_ace),
            "w": self.window,
            "alpha": self.alpha,
            "ace_cell": None if self.ace_cell is None else self.ace_cell.tolist(),
        }

    def threshold_of(self, arm: str) -> float:
        return 1.0

    # ---------------------------------------------------------------- scoring
    def _normalise(self, o: np.ndarray, a: np.ndarray) -> np.ndarray:
        """``min(o/τ_o, a/τ_a)`` (:func:`_ratio`): > 1 exactly when both legs exceed."""
        to = np.array([self.tau_obs[x] for x in ARMS], np.float64)
        ta = np.array([self.tau_ace[x] for x in ARMS], np.float64)
        return np.minimum(_ratio(o, to[None]), _ratio(a, ta[None]))

    def scores(self, ep) -> np.ndarray:
        s = self._normalise(*self._raw(ep))
        s[~_valid_mask(ep)] = np.nan
        return s

    def reset(self) -> None:
        self._win_o.reset()
        self._win_a.reset()

    def _stream_scores(self, tf: TickFeatures) -> np.ndarray:
        o, a = self._tick_raw(tf)
        return self._normalise(self._win_o.push(o[0])[None], self._win_a.push(a[0])[None])[0]

    def decide(self, scores: np.ndarray) -> np.ndarray:
        return np.nan_to_num(scores, nan=np.inf) > 1.0

    # ---------------------------------------------------------------- persistence
    def _settings(self) -> dict:
        return {
            "window": self.window,
            "cfg": asdict(self.cfg),
            "alpha": self.alpha,
            "ace_cell_factor": self.ace_cell_factor,
        }

    def _state(self) -> dict:
        return {
            "rnd": self.rnd.state(),
            "obs_source": self.obs_source,
            "c_in": self.c_in,
            "ace_cell": self.ace_cell.tolist(),
            "tau_obs": dict(self.tau_obs),
            "tau_ace": dict(self.tau_ace),
        }

    def _load_state(self, st: dict) -> None:
        self.obs_source, self.c_in = str(st["obs_source"]), int(st["c_in"])
        self.rnd = _rnd_mlp(self.c_in, self.cfg)
        self.rnd.load_state(st["rnd"])
        self.ace_cell = np.asarray(st["ace_cell"], np.float64)
        self.tau_obs, self.tau_ace = dict(st["tau_obs"]), dict(st["tau_ace"])


BASELINES: dict[str, type[Baseline]] = {"pca-kmeans": PCAKMeans, "rnd-a": RNDA, "fiper": FIPERStyle}


@register_format(BASELINE_FORMAT)
def _load_baseline(blob: dict, path: Path) -> Baseline:
    name = blob.get("name")
    cls = BASELINES.get(name)
    if cls is None:
        raise CheckpointError(f"{path}: unknown baseline {name!r}; known: {sorted(BASELINES)}")
    version = int(blob.get("version", 1))
    if version != cls.checkpoint_version:
        raise CheckpointError(
            f"{path}: a {name} checkpoint of version {version}, and this patchmon scores "
            f"{name} version {cls.checkpoint_version} ({cls.version_note}); re-fit it: delete "
            f"{path} and rerun (the closed-loop bench and `bench offline` then fit it again)"
        )
    settings = dict(blob.get("settings") or {})
    if "cfg" in settings:
        settings["cfg"] = RNDConfig(**settings["cfg"])
    try:
        mon = cls(**settings)
        mon._load_state(blob["state"])
    except (KeyError, TypeError, RuntimeError) as exc:
        raise CheckpointError(f"{path}: a damaged {name} checkpoint ({exc})") from None
    if blob.get("cell") is not None:
        mon.cell = CellConfig.from_dict(blob["cell"])
    mon.wrist_size = int(blob.get("wrist_size", 256))  # saved before it was a setting: 256
    if blob.get("frozen"):
        mon.freeze()
    return mon


__all__ = [
    "ACE_CELL_FACTOR",
    "ACE_QUANTUM",
    "BASELINES",
    "CLEAN_QUANTILE",
    "CONFORMAL_ALPHA",
    "FIPER_SAMPLES",
    "Baseline",
    "BaselineError",
    "FIPERStyle",
    "FrozenError",
    "Inputs",
    "PCAKMeans",
    "RND",
    "RNDA",
    "RNDConfig",
    "RunningWindowSum",
    "ace",
    "ace_cell_size",
    "action_input",
    "clean_threshold",
    "conformal_rank",
    "conformal_threshold",
    "obs_embedding",
    "quantise",
    "window_sum",
]
