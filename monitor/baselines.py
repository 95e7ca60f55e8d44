"""The scalar baseline monitors of Table 1 (paper Sec. 4.1, appendix "Baseline Implementation
Details"), on the shared per-tick features of :mod:`monitor.features`.

Each baseline is a :class:`~monitor.base.Monitor` (:class:`Baseline`): ``fit(dataset, clean)``
(or ``fit_features(train, clean)`` on precomputed features) fits its models on D_train and sets
its operating point on D_clean only; ``freeze()`` fixes it; ``operating_point()`` is what
:class:`~monitor.bench.metrics.FrozenThresholds` checks. ``step(frame)`` / ``step_features``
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
- **FIPER-style**: observation support (RND on the observation embedding, an MLP pair) AND
  action-chunk reliability (ACE: the entropy of the TCP endpoints of the sampled chunks binned
  on a 2 cm grid), each summed over the last ``w`` ticks; each normalised by the 0.95-quantile
  of its maxima over the D_clean rollouts; alarm when both normalised scores exceed 1.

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
"""Operating points: this quantile of the per-rollout maxima over D_clean."""
BASELINE_FORMAT = "patchmon.baseline/1"


class BaselineError(PatchmonError, RuntimeError):
    pass


# --------------------------------------------------------------------------- inputs


@dataclass(frozen=True)
class Inputs:
    """The per-tick arrays the baselines read, for T ticks (an episode, or one live tick):
    ``z_top`` (T, C, h, w), ``z_wrist`` (T, 2, C, h, w), ``chunk`` (T, 2, H, 7),
    ``chunk_step`` (T, 2), ``q`` (T, 2, 7), ``ends`` (T, 2, K, 3), ``valid`` (T,)."""

    z_top: np.ndarray
    z_wrist: np.ndarray
    chunk: np.ndarray
    chunk_step: np.ndarray
    q: np.ndarray
    ends: np.ndarray
    valid: np.ndarray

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
        )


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


def ace(ep: Any, cell_m: float = 0.02) -> np.ndarray:
    """FIPER's action-chunk entropy per tick and arm ``(T, 2)``: the Shannon entropy (nats) of
    the sampled chunks' TCP endpoints binned on a ``cell_m`` grid (NaN endpoints skipped)."""
    ends = np.asarray(_inputs(ep).ends, np.float64)  # (T, 2, K, 3)
    T, n, K, _ = ends.shape
    out = np.zeros((T, n))
    for t in range(T):
        for i in range(n):
            pts = ends[t, i]
            pts = pts[np.isfinite(pts).all(axis=1)]
            if len(pts) == 0:
                out[t, i] = np.nan
                continue
            _, counts = np.unique(
                np.floor(pts / cell_m).astype(np.int64), axis=0, return_counts=True
            )
            p = counts / counts.sum()
            out[t, i] = float(-(p * np.log(p)).sum())
    return out


def window_sum(x: np.ndarray, w: int) -> np.ndarray:
    """Causal sum over the last ``w`` ticks along axis 0 (fewer at the start), NaN as 0.
    Computed as differences of the running sum — :class:`RunningWindowSum` is the streaming
    form with the same arithmetic."""
    c = np.cumsum(np.nan_to_num(x), axis=0)
    out = c.copy()
    out[w:] = c[w:] - c[:-w]
    return out


class RunningWindowSum:
    """:func:`window_sum` one tick at a time: the running sum ``c_t`` and ``c_t − c_{t−w}``
    (the same floating-point operations as the batch form, so equal to the bit)."""

    def __init__(self, w: int) -> None:
        self.w = int(w)
        self.reset()

    def reset(self) -> None:
        self._c: np.ndarray | None = None
        self._hist: deque = deque(maxlen=self.w + 1)

    def push(self, x: np.ndarray) -> np.ndarray:
        x = np.nan_to_num(np.asarray(x, np.float64))
        self._c = x.copy() if self._c is None else self._c + x
        self._hist.append(self._c)
        if len(self._hist) > self.w:
            return self._c - self._hist[0]
        return self._c.copy()


def clean_threshold(maxima: Sequence[float], q: float = CLEAN_QUANTILE) -> float:
    m = np.asarray([v for v in maxima if np.isfinite(v)], np.float64)
    if m.size == 0:
        raise BaselineError("no clean rollout to set the operating point from (D_clean empty?)")
    return float(np.quantile(m, q))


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
        store = FeatureStore(cache, cell, tuple(self.encoders), stride=options.get("stride", 2))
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
            "settings": self._settings(),
            "cell": self.cell.to_dict() if self.cell is not None else None,
            "state": self._state(),
            "frozen": self.frozen,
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


class FIPERStyle(Baseline):
    """Observation RND AND action-chunk entropy, windowed, clean-quantile normalised."""

    name = "fiper"
    title = "FIPER-style"
    clean_calib = True
    _C_IN = 2560

    def __init__(self, window: int = 15, cfg: RNDConfig | None = None, ace_cell_m: float = 0.02):
        super().__init__()
        self.window = int(window)
        self.context_ticks = self.window
        self.cfg = cfg or RNDConfig(epochs=20)
        self.ace_cell_m = ace_cell_m
        self.rnd: RND | None = None
        self.tau_obs: dict[str, float] = {}
        self.tau_ace: dict[str, float] = {}
        self._win_o = RunningWindowSum(self.window)
        self._win_a = RunningWindowSum(self.window)

    def fit_features(self, train, clean, cell=None) -> dict:
        self._check_unfrozen()
        self.cell = cell or self.cell
        X = np.concatenate(
            [obs_embedding(e, self.encoder)[_valid_mask(e)].reshape(-1, 2560) for e in train]
        )
        self.rnd = _rnd_mlp(X.shape[1], self.cfg)
        losses = self.rnd.fit(X)
        raw = [self._raw(e) for e in clean]
        for i, arm in enumerate(ARMS):
            self.tau_obs[arm] = clean_threshold([np.nanmax(o[:, i]) for o, _ in raw])
            self.tau_ace[arm] = clean_threshold([np.nanmax(a[:, i]) for _, a in raw])
        return {
            "n_train": len(X),
            "loss_first": losses[0],
            "loss_last": losses[-1],
            "tau_obs": dict(self.tau_obs),
            "tau_ace": dict(self.tau_ace),
        }

    def operating_point(self) -> dict:
        return {"tau_obs": dict(self.tau_obs), "tau_ace": dict(self.tau_ace), "w": self.window}

    def threshold_of(self, arm: str) -> float:
        return 1.0

    def _tick_raw(self, ep) -> tuple[np.ndarray, np.ndarray]:
        """Unwindowed per-tick (obs RND error, ACE), each ``(T, 2)``."""
        emb = obs_embedding(ep, self.encoder)
        T = len(emb)
        return self.rnd.error(emb.reshape(T * 2, -1)).reshape(T, 2), ace(ep, self.ace_cell_m)

    def _raw(self, ep) -> tuple[np.ndarray, np.ndarray]:
        o, a = self._tick_raw(ep)
        return window_sum(o, self.window), window_sum(a, self.window)

    def _normalise(self, o: np.ndarray, a: np.ndarray) -> np.ndarray:
        """``min(o/τ_o, a/τ_a)``: > 1 exactly when both normalised scores exceed 1."""
        to = np.array([self.tau_obs[x] for x in ARMS])
        ta = np.array([max(self.tau_ace[x], 1e-9) for x in ARMS])
        return np.minimum(o / to[None], a / ta[None])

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

    def _settings(self) -> dict:
        return {"window": self.window, "cfg": asdict(self.cfg), "ace_cell_m": self.ace_cell_m}

    def _state(self) -> dict:
        return {"rnd": self.rnd.state(), "tau_obs": self.tau_obs, "tau_ace": self.tau_ace}

    def _load_state(self, st: dict) -> None:
        self.rnd = _rnd_mlp(self._C_IN, self.cfg)
        self.rnd.load_state(st["rnd"])
        self.tau_obs, self.tau_ace = dict(st["tau_obs"]), dict(st["tau_ace"])


BASELINES: dict[str, type[Baseline]] = {"pca-kmeans": PCAKMeans, "rnd-a": RNDA, "fiper": FIPERStyle}


@register_format(BASELINE_FORMAT)
def _load_baseline(blob: dict, path: Path) -> Baseline:
    name = blob.get("name")
    cls = BASELINES.get(name)
    if cls is None:
        raise CheckpointError(f"{path}: unknown baseline {name!r}; known: {sorted(BASELINES)}")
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
    if blob.get("frozen"):
        mon.freeze()
    return mon


__all__ = [
    "BASELINES",
    "CLEAN_QUANTILE",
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
    "action_input",
    "clean_threshold",
    "obs_embedding",
    "window_sum",
]
