"""The scalar baseline monitors of Table 1 (paper Sec. 4.1, appendix "Baseline Implementation
Details"), on the shared per-tick features of :mod:`monitor.features`.

Each baseline is an :class:`EpisodeMonitor`: ``fit(train, clean)`` fits its models on D_train
features and sets its operating point on D_clean features only; ``freeze()`` fixes it;
``operating_point()`` is what :class:`~monitor.bench.metrics.FrozenThresholds` checks; ``run``
scores one episode **causally** (every tick's score uses that tick and earlier ticks only —
tested by scoring prefixes) and returns per arm ``(y, score)``. A tick the features mark
invalid (missing camera, NaN state) gives ``y = True``: a monitor that cannot decide holds.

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
from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from monitor.patch import FrozenError
from patchmon.contracts import ARMS
from patchmon.errors import PatchmonError

log = logging.getLogger(__name__)

CLEAN_QUANTILE = 0.95
"""Operating points: this quantile of the per-rollout maxima over D_clean."""


class BaselineError(PatchmonError, RuntimeError):
    pass


ArmResult = tuple[np.ndarray, np.ndarray]
"""(y (T,) bool, score (T,) float) of one arm over one episode."""


class EpisodeMonitor(ABC):
    """A monitor of the offline benchmark, run over one episode's features at a time."""

    name: str = ""
    clean_calib: bool = False
    encoder: str = "effnet"
    context_ticks: int = 1
    """How many past ticks (this one included) a tick's score depends on."""

    def __init__(self) -> None:
        self._frozen = False

    @abstractmethod
    def fit(self, train: Sequence[Any], clean: Sequence[Any]) -> dict: ...

    @abstractmethod
    def operating_point(self) -> dict: ...

    @abstractmethod
    def scores(self, ep) -> np.ndarray:
        """Causal per-tick scores ``(T, 2)`` (arms in ARMS order; NaN on invalid ticks)."""

    @abstractmethod
    def decide(self, scores: np.ndarray) -> np.ndarray:
        """Per-tick alarms ``(T, 2)`` from :meth:`scores` (the frozen operating point)."""

    def freeze(self) -> None:
        self._frozen = True

    @property
    def frozen(self) -> bool:
        return self._frozen

    def _check_unfrozen(self) -> None:
        if self._frozen:
            raise FrozenError(f"{self.name} is frozen for scoring; it cannot be re-fitted")

    def run(self, ep) -> dict[str, ArmResult]:
        s = self.scores(ep)
        y = self.decide(s)
        invalid = ~np.asarray(ep.valid, bool) | ~np.isfinite(s).all(axis=1)
        y = y | invalid[:, None]  # cannot decide → hold
        return {arm: (y[:, i].astype(bool), s[:, i].astype(float)) for i, arm in enumerate(ARMS)}


# --------------------------------------------------------------------------- inputs


def obs_embedding(ep, encoder: str = "effnet") -> np.ndarray:
    """``(T, 2, 2560)`` float32: top latent pooled 4×4 (128·16) ‖ the arm's wrist latent
    pooled 2×2 (128·4) — the global observation embedding of the scalar baselines."""
    lat = ep.latents[encoder]
    zt = np.asarray(lat.z_top, np.float32)  # (T, C, 16, 16)
    zw = np.asarray(lat.z_wrist, np.float32)  # (T, 2, C, 16, 16)
    T, C, h, w = zt.shape
    top = zt.reshape(T, C, 4, h // 4, 4, w // 4).mean(axis=(3, 5)).reshape(T, -1)
    wr = zw.reshape(T, 2, C, 2, h // 2, 2, w // 2).mean(axis=(4, 6)).reshape(T, 2, -1)
    return np.concatenate([np.repeat(top[:, None], 2, axis=1), wr], axis=2)


ACTION_STEPS = 50


def action_input(ep) -> np.ndarray:
    """``(T, 2, 14, ACTION_STEPS)`` float32: the next 50 chunk rows from the executed step
    (padded with the last row) minus the current joint state, and the joint state."""
    base = ep.base
    chunk = np.asarray(ep.chunk, np.float32)  # (T, 2, H, 7)
    T, n, H, D = chunk.shape
    step = np.clip(np.asarray(base.chunk_step), 0, H - 1)
    idx = np.minimum(step[:, :, None] + np.arange(ACTION_STEPS)[None, None], H - 1)
    rows = np.take_along_axis(chunk, idx[..., None], axis=2)  # (T, 2, 50, 7)
    q = np.nan_to_num(np.asarray(base.q, np.float32))[:, :, None, :]
    rel = rows - q
    x = np.concatenate([rel, np.broadcast_to(q, rel.shape)], axis=3)
    return np.ascontiguousarray(x.transpose(0, 1, 3, 2))


def ace(ep, cell_m: float = 0.02) -> np.ndarray:
    """FIPER's action-chunk entropy per tick and arm ``(T, 2)``: the Shannon entropy (nats) of
    the sampled chunks' TCP endpoints binned on a ``cell_m`` grid (NaN endpoints skipped)."""
    ends = np.asarray(ep.ends, np.float64)  # (T, 2, K, 3)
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
    """Causal sum over the last ``w`` ticks along axis 0 (fewer at the start)."""
    c = np.cumsum(np.nan_to_num(x), axis=0)
    out = c.copy()
    out[w:] = c[w:] - c[:-w]
    return out


def clean_threshold(maxima: Sequence[float], q: float = CLEAN_QUANTILE) -> float:
    m = np.asarray([v for v in maxima if np.isfinite(v)], np.float64)
    if m.size == 0:
        raise BaselineError("no clean rollout to set the operating point from (D_clean empty?)")
    return float(np.quantile(m, q))


def _valid_mask(ep) -> np.ndarray:
    return np.asarray(ep.valid, bool)


# --------------------------------------------------------------------------- PCA-kmeans


class PCAKMeans(EpisodeMonitor):
    name = "PCA-kmeans"
    clean_calib = True

    def __init__(self, n_components: int = 32, k: int = 16, seed: int = 0) -> None:
        super().__init__()
        self.n_components, self.k, self.seed = n_components, k, seed
        self.mean = self.std = None
        self.pca = self.km = None
        self.threshold: float | None = None

    def _project(self, emb: np.ndarray) -> np.ndarray:
        return self.pca.transform((emb - self.mean) / self.std)

    def fit(self, train, clean) -> dict:
        from sklearn.cluster import KMeans
        from sklearn.decomposition import PCA

        self._check_unfrozen()
        X = np.concatenate(
            [obs_embedding(e, self.encoder)[_valid_mask(e)].reshape(-1, 2560) for e in train]
        )
        self.mean, self.std = X.mean(0), X.std(0) + 1e-6
        self.pca = PCA(self.n_components, random_state=self.seed).fit((X - self.mean) / self.std)
        self.km = KMeans(self.k, n_init=4, random_state=self.seed).fit(self._project(X))
        maxima = [np.nanmax(self.scores(e)[:, i]) for e in clean for i in range(len(ARMS))]
        self.threshold = clean_threshold(maxima)
        return {"n_train": len(X), "threshold": self.threshold}

    def operating_point(self) -> dict:
        return {"threshold": self.threshold, "k": self.k, "n_components": self.n_components}

    def scores(self, ep) -> np.ndarray:
        emb = obs_embedding(ep, self.encoder)
        T = len(emb)
        d = self.km.transform(self._project(emb.reshape(T * 2, -1))).min(axis=1).reshape(T, 2)
        d[~_valid_mask(ep)] = np.nan
        return d

    def decide(self, scores: np.ndarray) -> np.ndarray:
        return np.nan_to_num(scores, nan=np.inf) > self.threshold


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


def _rnd_conv(c_in: int, cfg: RNDConfig) -> RND:
    torch.manual_seed(cfg.seed)
    target = _Conv1dNet(c_in, cfg.out, 64, 3)
    predictor = _Conv1dNet(c_in, cfg.out, 96, 4)
    return RND(target, predictor, cfg)


def _rnd_mlp(c_in: int, cfg: RNDConfig) -> RND:
    torch.manual_seed(cfg.seed)
    return RND(_mlp(c_in, cfg.out, 256, 1), _mlp(c_in, cfg.out, 512, 2), cfg)


class RNDA(EpisodeMonitor):
    """RND-A: one action-conditioned RND per arm (its policy's chunks)."""

    name = "RND-A"
    clean_calib = True

    def __init__(self, cfg: RNDConfig | None = None) -> None:
        super().__init__()
        self.cfg = cfg or RNDConfig()
        self.rnd: dict[str, RND] = {}
        self.threshold: dict[str, float] = {}

    def fit(self, train, clean) -> dict:
        self._check_unfrozen()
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

    def scores(self, ep) -> np.ndarray:
        x = action_input(ep)
        s = np.stack([self.rnd[arm].error(x[:, i]) for i, arm in enumerate(ARMS)], axis=1)
        s[~_valid_mask(ep)] = np.nan
        return s

    def decide(self, scores: np.ndarray) -> np.ndarray:
        th = np.array([self.threshold[a] for a in ARMS])
        return np.nan_to_num(scores, nan=np.inf) > th[None]


# --------------------------------------------------------------------------- FIPER-style


class FIPERStyle(EpisodeMonitor):
    """Observation RND AND action-chunk entropy, windowed, clean-quantile normalised."""

    name = "FIPER-style"
    clean_calib = True

    def __init__(self, window: int = 15, cfg: RNDConfig | None = None, ace_cell_m: float = 0.02):
        super().__init__()
        self.window = int(window)
        self.context_ticks = self.window
        self.cfg = cfg or RNDConfig(epochs=20)
        self.ace_cell_m = ace_cell_m
        self.rnd: RND | None = None
        self.tau_obs: dict[str, float] = {}
        self.tau_ace: dict[str, float] = {}

    def fit(self, train, clean) -> dict:
        self._check_unfrozen()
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

    def _raw(self, ep) -> tuple[np.ndarray, np.ndarray]:
        emb = obs_embedding(ep, self.encoder)
        T = len(emb)
        o = self.rnd.error(emb.reshape(T * 2, -1)).reshape(T, 2)
        a = ace(ep, self.ace_cell_m)
        return window_sum(o, self.window), window_sum(a, self.window)

    def scores(self, ep) -> np.ndarray:
        """``min(o/τ_o, a/τ_a)``: > 1 exactly when both normalised scores exceed 1."""
        o, a = self._raw(ep)
        to = np.array([self.tau_obs[x] for x in ARMS])
        ta = np.array([max(self.tau_ace[x], 1e-9) for x in ARMS])
        s = np.minimum(o / to[None], a / ta[None])
        s[~_valid_mask(ep)] = np.nan
        return s

    def decide(self, scores: np.ndarray) -> np.ndarray:
        return np.nan_to_num(scores, nan=np.inf) > 1.0


# --------------------------------------------------------------------------- live


def episode_from_ticks(ticks: Sequence[Any], encoders: Sequence[str]):
    """Stack per-tick :class:`~monitor.features.TickFeatures` into an
    :class:`~monitor.features.EpisodeFeatures` (what :meth:`EpisodeMonitor.run` reads)."""
    from monitor.features import EpisodeFeatures, stack_common
    from monitor.training import CacheEntry

    n = len(ticks)
    common = stack_common(ticks)
    latents = {
        e: CacheEntry(
            source="live",
            z_top=np.stack([t.z_top[e] for t in ticks]),
            z_wrist=np.stack([t.z_wrist[e] for t in ticks]),
            **common,
        )
        for e in encoders
    }
    H = max(t.chunk.shape[1] for t in ticks)
    chunk = np.zeros((n, 2, H, ticks[0].chunk.shape[2]), np.float32)
    for k, t in enumerate(ticks):
        chunk[k, :, : t.chunk.shape[1]] = t.chunk
    return EpisodeFeatures(
        source="live",
        latents=latents,
        S=np.stack([t.S for t in ticks]),
        P=np.stack([t.P for t in ticks]),
        effort=np.stack([t.effort for t in ticks]),
        chunk=chunk,
        ends=np.stack([t.ends for t in ticks]),
        gt_class=np.full((n, 2), "", dtype="<U4"),
        gt_present=np.zeros((n, 2), bool),
        gt_in_corridor=np.zeros((n, 2), bool),
    )


class StreamingMonitor:
    """A fitted, frozen baseline behind the live monitor interface: ``reset()`` and
    ``step(frame) -> {arm: InterventionSignal}``. Each frame goes through the
    :class:`~monitor.features.FeatureExtractor`; the last ``context_ticks`` ticks are scored
    with the same code as the offline benchmark, so a live tick gets the decision the benchmark
    gives it. A frame that cannot be scored holds (fail-safe, with the reason)."""

    def __init__(self, monitor: EpisodeMonitor, extractor) -> None:
        from collections import deque

        if not monitor.frozen:
            raise BaselineError(f"{monitor.name}: freeze the fitted monitor before running it live")
        self.monitor = monitor
        self.extractor = extractor
        self.name = monitor.name
        self._buf: deque = deque(maxlen=max(1, int(monitor.context_ticks)))

    def reset(self) -> None:
        self._buf.clear()

    def step(self, frame) -> dict:
        from patchmon.contracts import InterventionSignal

        try:
            tf = self.extractor.extract(frame)
            self._buf.append(tf)
            res = self.monitor.run(episode_from_ticks(list(self._buf), [self.monitor.encoder]))
            reason = "" if tf.valid else f"{tf.reason}; holding"
            out = {}
            for i, arm in enumerate(ARMS):
                y, sc = res[arm]
                out[arm] = InterventionSignal(
                    arm=arm,
                    y=bool(y[-1]),
                    rho=float(sc[-1]),
                    policy_id=tf.policy_id[i],
                    q=tf.q[i],
                    tau=tf.tau[i],
                    failsafe=not tf.valid,
                    reason=reason,
                    score=float(sc[-1]),
                )
            return out
        except Exception as exc:  # a monitor that cannot decide holds, never crashes the loop
            log.exception("%s failed on frame %s", self.name, getattr(frame, "seq", "?"))
            return {
                arm: InterventionSignal(
                    arm=arm,
                    y=True,
                    rho=float("nan"),
                    policy_id="",
                    q=np.full(7, np.nan),
                    tau=np.full(7, np.nan),
                    failsafe=True,
                    reason=f"{self.name} error: {exc}",
                )
                for arm in ARMS
            }


BASELINES = {"pca-kmeans": PCAKMeans, "rnd-a": RNDA, "fiper": FIPERStyle}

__all__ = [
    "BASELINES",
    "CLEAN_QUANTILE",
    "EpisodeMonitor",
    "FIPERStyle",
    "PCAKMeans",
    "RND",
    "RNDA",
    "RNDConfig",
    "StreamingMonitor",
    "ace",
    "action_input",
    "clean_threshold",
    "episode_from_ticks",
    "obs_embedding",
    "window_sum",
]
