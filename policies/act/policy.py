"""The learned ACT-style policy at run time, and its checkpoint.

:class:`ACTPolicy` is a :class:`patchmon.policy.ChunkPolicy` like the scripted policies: every
``replan_every`` ticks (and on the first tick after a reset or a resume) it predicts a chunk of
``H`` = 100 joint-position targets from the newest images (:meth:`~ACTPolicy.observe`, which the
executor calls before each step) and the arm's state; in between the executor plays the chunk
open-loop. ``z = 0`` with dropout off gives the chunk. The ``n_samples`` alternatives the
FIPER-style baseline reads are ``z ~ N(0, I)`` decoded with the decoder's dropout on (MC
dropout, Gal & Ghahramani 2016): the trained CVAE's KL collapsed, so the prior alone gives no
spread, while MC dropout spreads with the scene (docs/act_policy.md; ``sample_dropout=False``:
prior-only samples). Paused, it reports its preserved context; the first step after
:meth:`~ACTPolicy.resume` re-plans. With ``ensemble`` = m (ACT's temporal ensembling, per
re-plan) a chunk is, row by row, the ``exp(-m·i)``-weighted mean of the earlier plans that
reach that tick (the oldest weighing most), so a re-plan refines the motion.

The frozen image encoder is given by whoever builds the policy (the backend:
``monitor.encoders.make_encoder("effnet")``). A checkpoint (``torch.save`` of plain tensors and
data, read with ``weights_only=True``) records that encoder and refuses another; it holds the
network's config and weights, the normalisation, the task, arm and policy id, a digest of the
weights (a damaged file is refused, never run) and the training record.
"""

from __future__ import annotations

import hashlib
import logging
from collections import OrderedDict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch

from patchmon.contracts import ArmState, ImageArray, PolicyContext
from patchmon.errors import CheckpointError
from patchmon.outputs import atomic_output
from patchmon.policy import PolicyError
from policies.act.demos import FeatureEncoder, pool_features
from policies.act.model import ACTConfig, ACTModel, DropoutMasks

log = logging.getLogger(__name__)

FORMAT = "patchmon.act_policy"
VERSION = 1
STD_FLOOR = 1e-3
"""Smallest standard deviation a normaliser divides by (a joint that never moved)."""
_ENCODER_FIELDS = ("name", "raw_channels", "weights_id")


# --------------------------------------------------------------------------- normalisation


@dataclass
class Normalizer:
    """Per-dimension mean/std of the joint state, the chunk targets and each view's feature
    channels, from the training demonstrations (stored with the checkpoint).

    ``relative``: the network predicts each chunk row relative to the joint state it plans from
    (``a_{t+r} − q_t``), so near rows are small corrections instead of a copy of ``q_t`` through
    the network — without it the rows about to be executed were ≈ 2.5 cm off at the TCP
    (docs/act_policy.md). The chunk it returns is absolute joint targets either way."""

    state_mean: torch.Tensor
    state_std: torch.Tensor
    action_mean: torch.Tensor
    action_std: torch.Tensor
    feat_mean: dict[str, torch.Tensor]
    feat_std: dict[str, torch.Tensor]
    relative: bool = True

    @classmethod
    def fit(
        cls,
        states: np.ndarray,
        chunks: np.ndarray,
        feats: Mapping[str, np.ndarray],
        *,
        relative: bool = True,
    ) -> Normalizer:
        """From ``states`` (N, 7), their demonstrated ``chunks`` (N, H, 7) and ``feats[view]``
        (N, C, g, g)."""

        def ms(x: np.ndarray, axis) -> tuple[torch.Tensor, torch.Tensor]:
            x = x.astype(np.float64)
            return (
                torch.from_numpy(x.mean(axis=axis)).float(),
                torch.from_numpy(np.maximum(x.std(axis=axis), STD_FLOOR)).float(),
            )

        sm, ss = ms(states, 0)
        targets = chunks - states[:, None, :] if relative else chunks
        am, as_ = ms(targets.reshape(-1, targets.shape[-1]), 0)
        fm, fs = {}, {}
        for view, f in feats.items():
            fm[view], fs[view] = ms(f, (0, 2, 3))
        return cls(sm, ss, am, as_, fm, fs, relative)

    def state(self, q: torch.Tensor) -> torch.Tensor:
        return (q - self.state_mean) / self.state_std

    def chunk(self, chunk: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
        """Raw chunks ``(B, H, 7)`` planned from raw states ``q`` ``(B, 7)`` → network targets."""
        if self.relative:
            chunk = chunk - q[:, None, :]
        return (chunk - self.action_mean) / self.action_std

    def unchunk(self, out: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
        """Network outputs ``(B, H, 7)`` → raw joint-position chunks (inverse of :meth:`chunk`)."""
        a = out * self.action_std + self.action_mean
        return a + q[:, None, :] if self.relative else a

    def feats(self, view: str, f: torch.Tensor) -> torch.Tensor:
        """``(B, C, g, g)`` features of ``view``, per channel standardised."""
        return (f - self.feat_mean[view][:, None, None]) / self.feat_std[view][:, None, None]

    def to_dict(self) -> dict[str, Any]:
        return {
            "state_mean": self.state_mean,
            "state_std": self.state_std,
            "action_mean": self.action_mean,
            "action_std": self.action_std,
            "feat_mean": dict(self.feat_mean),
            "feat_std": dict(self.feat_std),
            "relative": self.relative,
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Normalizer:
        return cls(
            d["state_mean"].float(),
            d["state_std"].float(),
            d["action_mean"].float(),
            d["action_std"].float(),
            {k: v.float() for k, v in d["feat_mean"].items()},
            {k: v.float() for k, v in d["feat_std"].items()},
            bool(d["relative"]),
        )


# --------------------------------------------------------------------------- checkpoint


@dataclass
class ACTCheckpoint:
    """A trained policy: which task/arm, its network, normalisation and encoder."""

    task: str
    arm: str
    policy_id: str
    config: ACTConfig
    model: ACTModel
    norm: Normalizer
    encoder: dict[str, Any]
    """The spec (``EncoderSpec.to_dict()``) of the frozen encoder the features came from."""
    grid: int
    meta: dict[str, Any] = field(default_factory=dict)
    """The training record: steps, batch size, losses, demos, wall and CPU seconds, load."""

    def blob(self) -> dict[str, Any]:
        state = {k: v.detach().clone() for k, v in self.model.state_dict().items()}
        return {
            "format": FORMAT,
            "version": VERSION,
            "task": self.task,
            "arm": self.arm,
            "policy_id": self.policy_id,
            "config": self.config.to_dict(),
            "model": state,
            "weights_sha256": weights_digest(state),
            "norm": self.norm.to_dict(),
            "encoder": dict(self.encoder),
            "grid": self.grid,
            "meta": dict(self.meta),
        }


def weights_digest(state: Mapping[str, torch.Tensor]) -> str:
    """sha256 over the weights' names, shapes and bytes (in name order)."""
    h = hashlib.sha256()
    for k in sorted(state):
        t = state[k].detach().contiguous().cpu()
        h.update(f"{k}:{tuple(t.shape)}:{t.dtype}".encode())
        h.update(t.numpy().tobytes())
    return h.hexdigest()


def save_checkpoint(ckpt: ACTCheckpoint, path: Path | str) -> Path:
    """Write the checkpoint whole (temporary name, then rename)."""
    path = Path(path)
    with atomic_output(path) as tmp:
        torch.save(ckpt.blob(), tmp)
    return path


def _damaged(path: Path, why: str) -> CheckpointError:
    return CheckpointError(
        f"{path} is a damaged ACT policy checkpoint ({why}); retrain it with `patchmon "
        "train-policy` or restore the shipped file (git checkout policies/act/checkpoints)"
    )


def load_checkpoint(path: Path | str) -> ACTCheckpoint:
    """Load and check a policy checkpoint (``weights_only``: no code is unpickled). A missing,
    foreign or damaged file raises :class:`~patchmon.errors.CheckpointError` naming the fix."""
    path = Path(path)
    if path.is_dir():
        raise CheckpointError(f"{path} is a directory, not an ACT policy checkpoint file")
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise CheckpointError(
            f"ACT policy checkpoint {path} not found; train one with `patchmon train-policy "
            "--task towel|cup_rack --data DIR --out CKPT`"
        ) from None
    except Exception as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise _damaged(path, f"unreadable: {first}") from None
    if not isinstance(blob, dict) or blob.get("format") != FORMAT:
        kind = blob.get("format") if isinstance(blob, dict) else type(blob).__name__
        raise CheckpointError(
            f"{path} is not an ACT policy checkpoint (format {kind!r}, expected {FORMAT!r}); "
            "give a .pt written by `patchmon train-policy`"
        )
    if blob.get("version") != VERSION:
        raise CheckpointError(
            f"{path} is ACT policy checkpoint version {blob.get('version')!r}; this patchmon "
            f"reads version {VERSION}: retrain it with `patchmon train-policy`"
        )
    try:
        state = blob["model"]
        if weights_digest(state) != blob["weights_sha256"]:
            raise _damaged(path, "its weights do not match their recorded sha256")
        cfg = ACTConfig.from_dict(blob["config"])
        model = ACTModel(cfg)
        model.load_state_dict(state, strict=True)
        model.eval()
        norm = Normalizer.from_dict(blob["norm"])
        for view in cfg.views:
            if norm.feat_mean[view].shape != (cfg.feat_channels,):
                raise _damaged(path, f"normaliser of view {view!r} does not fit the network")
        return ACTCheckpoint(
            task=str(blob["task"]),
            arm=str(blob["arm"]),
            policy_id=str(blob["policy_id"]),
            config=cfg,
            model=model,
            norm=norm,
            encoder=dict(blob["encoder"]),
            grid=int(blob["grid"]),
            meta=dict(blob.get("meta", {})),
        )
    except CheckpointError:
        raise
    except Exception as exc:  # a missing key, a wrong shape, a bad config value
        raise _damaged(path, f"{type(exc).__name__}: {exc}") from None


def check_encoder(ckpt: ACTCheckpoint, encoder: FeatureEncoder, where: str = "") -> None:
    """Refuse an encoder other than the one the checkpoint was trained on."""
    got = encoder.spec().to_dict()
    for k in _ENCODER_FIELDS:
        if got.get(k) != ckpt.encoder.get(k):
            raise CheckpointError(
                f"the ACT policy{where} was trained on encoder {ckpt.encoder.get('name')!r} "
                f"({k} {ckpt.encoder.get(k)!r}) but is given {got.get('name')!r} ({k} "
                f"{got.get(k)!r}): build the encoder the checkpoint names (make_encoder"
                f"({ckpt.encoder.get('kind')!r})) or retrain the policy"
            )


# --------------------------------------------------------------------------- features


class FeatureCache:
    """Pooled features of the newest images, shared by the policies of one cell: both arms see
    the same top image each tick, so it goes through the backbone once. Keyed by a digest of
    the pixels (a reused camera buffer with new content is a new image)."""

    def __init__(self, encoder: FeatureEncoder, grid: int, size: int = 6) -> None:
        self.encoder = encoder
        self.grid = grid
        self._size = size
        self._cache: OrderedDict[tuple, np.ndarray] = OrderedDict()

    @staticmethod
    def _key(img: np.ndarray) -> tuple:
        data = np.ascontiguousarray(img)
        return (data.shape, hashlib.blake2b(data.data, digest_size=16).digest())

    def features(self, images: Sequence[ImageArray]) -> npt.NDArray[np.float32]:
        """``(B, C, grid, grid)`` pooled features of ``images``."""
        keys = [self._key(img) for img in images]
        todo = [k for k, key in enumerate(keys) if key not in self._cache]
        if todo:
            raw = self.encoder.raw_features([images[k] for k in todo])
            for k, f in zip(todo, pool_features(raw, self.grid), strict=True):
                self._cache[keys[k]] = f
                while len(self._cache) > self._size:
                    self._cache.popitem(last=False)
        return np.stack([self._cache[key] for key in keys])


# --------------------------------------------------------------------------- the policy

ACE_DRAWS = 256
"""MC-dropout chunks drawn per re-plan for the action-chunk entropy, FIPER's own count (its
released task configs sample a batch of 256): their last rows are
:attr:`PolicyContext.sample_ends` (the first ``n_samples`` of them are also kept whole as
``samples``). 256 draws cost ≈ 150 ms per re-plan and arm on one core of this CPU with
:meth:`ACTModel.sample` (460 ms as 256 train-mode decodes; 16 draws: 9 ms)."""
EMBED_TOP_GRID = 2
"""The top view's tokens are average-pooled to this many per side for the embedding."""


def observation_embedding(memory: torch.Tensor, cfg: ACTConfig) -> np.ndarray:
    """The policy's own observation embedding (what FIPER's observation RND reads): its
    observation tokens (``ACTModel.memory``, ``(n, d)``: each view's ``grid²`` image tokens,
    then the state token) summarised as the top view's tokens average-pooled to
    :data:`EMBED_TOP_GRID` × :data:`EMBED_TOP_GRID`, every other view's mean token and the
    state token, concatenated: ``(EMBED_TOP_GRID² + len(views) − 1 + 1) · d`` floats (768 for
    the shipped network)."""
    g, d = cfg.grid, memory.shape[-1]
    parts = []
    for k, view in enumerate(cfg.views):
        tok = memory[k * g * g : (k + 1) * g * g]
        if view == "top" and g % EMBED_TOP_GRID == 0:
            b = g // EMBED_TOP_GRID
            grid = tok.reshape(EMBED_TOP_GRID, b, EMBED_TOP_GRID, b, d).mean(dim=(1, 3))
            parts.append(grid.reshape(-1))
        else:
            parts.append(tok.mean(dim=0))
    parts.append(memory[len(cfg.views) * g * g])
    return torch.cat(parts).float().numpy().copy()


class ACTPolicy:
    """A trained ACT-style policy for one arm (implements :class:`patchmon.policy.ChunkPolicy`
    and takes images through :meth:`observe`)."""

    def __init__(
        self,
        ckpt: ACTCheckpoint,
        features: FeatureCache | FeatureEncoder,
        *,
        arm: str | None = None,
        replan_every: int = 10,
        n_samples: int = 4,
        seed: int = 0,
        ensemble: float | None = None,
        sample_dropout: bool = True,
        ace_draws: int = ACE_DRAWS,
    ) -> None:
        if not isinstance(features, FeatureCache):
            features = FeatureCache(features, ckpt.grid)
        if features.grid != ckpt.grid:
            raise CheckpointError(
                f"the ACT policy {ckpt.policy_id!r} needs features pooled to {ckpt.grid}×"
                f"{ckpt.grid}, the feature cache gives {features.grid}×{features.grid}"
            )
        check_encoder(ckpt, features.encoder, f" {ckpt.policy_id!r}")
        if replan_every < 1 or replan_every > ckpt.config.horizon:
            raise PolicyError(
                f"replan_every must be 1…{ckpt.config.horizon} ticks, got {replan_every}"
            )
        if n_samples < 0:
            raise PolicyError(f"n_samples must be ≥ 0, got {n_samples}")
        if ace_draws < 0:
            raise PolicyError(f"ace_draws must be ≥ 0, got {ace_draws}")
        if ensemble is not None and not (np.isfinite(ensemble) and ensemble >= 0):
            raise PolicyError(f"ensemble must be a weight decay ≥ 0 (ACT: 0.01), got {ensemble}")
        ckpt.model.eval()  # no dropout at run time
        self.ckpt = ckpt
        self.arm = arm or ckpt.arm
        self.policy_id = ckpt.policy_id
        self.replan_every = int(replan_every)
        self.n_samples = int(n_samples)
        self.ensemble = None if ensemble is None else float(ensemble)
        self.sample_dropout = bool(sample_dropout)
        self.ace_draws = int(ace_draws)
        self._ends: np.ndarray | None = None
        self._plans: list[tuple[int, np.ndarray]] = []
        """Past chunks still reaching into the future, ``(tick planned, (H, 7))`` (ensembling)."""
        self._tick = 0
        self._features = features
        self._gen = torch.Generator().manual_seed(int(seed))
        self._images: dict[str, ImageArray | None] = {}
        self._reset_done = False
        self._paused = False
        self._ctx: PolicyContext | None = None
        self._since_replan = self.replan_every
        self.replans = 0
        self._emb: np.ndarray | None = None

    def _who(self) -> str:
        return f"ACT policy {self.policy_id!r} ({self.arm} arm)"

    # ------------------------------------------------------------------ images
    def observe(self, images: Mapping[str, ImageArray | None]) -> None:
        """The newest images, ``{"top": (H, W, 3) uint8 RGB, "wrist": this arm's view}``; call
        once per tick before :meth:`step`."""
        self._images = dict(images)

    # ------------------------------------------------------------------ lifecycle
    def reset(self, state: ArmState) -> None:
        """Start over: the next step plans from ``state`` (a learned policy keeps no task
        progress beyond its context; the scene in the images says where the task stands)."""
        self._reset_done = True
        self._paused = False
        self._ctx = None
        self._since_replan = self.replan_every
        self.replans = 0
        self._plans, self._tick = [], 0

    def pause(self) -> None:
        self._paused = True

    def resume(self, state: ArmState) -> None:
        """Continue from the arm's current state: the next step re-plans (no reset)."""
        if not self._paused:
            return
        self._paused = False
        self._since_replan = self.replan_every
        self._plans = []  # planned before the hold, from a scene that may have changed

    def context(self) -> PolicyContext:
        if self._ctx is None:
            raise PolicyError(
                f"{self._who()} has no context yet: call reset(state) and step(state) once "
                "before context()"
            )
        if self._ctx.paused != self._paused:
            self._ctx = replace(self._ctx, paused=self._paused)
        return self._ctx

    @property
    def paused(self) -> bool:
        return self._paused

    @property
    def done(self) -> bool:
        """A learned policy does not announce the end of its task: always False."""
        return False

    # ------------------------------------------------------------------ stepping
    def step(self, state: ArmState) -> PolicyContext:
        """One control tick: the active context (action = ``chunk[chunk_step]``), re-planned
        when due. Raises :class:`~patchmon.policy.PolicyError` (nothing advanced) on a
        non-finite state, a missing image or a non-finite prediction."""
        if not self._reset_done:
            raise PolicyError(
                f"{self._who()} was stepped before reset(state); reset it at the arm's current "
                "state first"
            )
        if self._paused:
            return self.context()
        if self._ctx is None or self._since_replan >= self.replan_every:
            chunk, samples = self.plan(state)
            if self.ensemble is not None:
                chunk = self._ensembled(chunk)
            self._ctx = PolicyContext(
                self.policy_id, chunk, 0, samples, embedding=self._emb, sample_ends=self._ends
            )
            self._since_replan = 1
            self.replans += 1
            self._tick += 1
            return self._ctx
        c = self._ctx
        self._ctx = replace(c, chunk_step=min(c.chunk_step + 1, len(c.chunk) - 1))
        self._since_replan += 1
        self._tick += 1
        return self._ctx

    def _ensembled(self, chunk: np.ndarray) -> np.ndarray:
        """ACT's temporal ensembling at re-plan granularity: each row of the chunk to play is
        the weighted mean of every stored plan's prediction for that tick, weights
        ``exp(-ensemble · i)`` with ``i = 0`` the oldest plan (ACT's convention: the older
        predictions dominate, so a re-plan refines the motion instead of restarting it)."""
        horizon = len(chunk)
        self._plans = [(t, c) for t, c in self._plans if self._tick - t < horizon]
        self._plans.append((self._tick, chunk))
        total = np.zeros_like(chunk)
        weight = np.zeros((horizon, 1))
        for i, (t, c) in enumerate(self._plans):
            lag = self._tick - t  # row `lag` of that plan is this tick's
            w = np.exp(-self.ensemble * i)
            total[: horizon - lag] += w * c[lag:]
            weight[: horizon - lag] += w
        return total / weight

    def plan(self, state: ArmState) -> tuple[np.ndarray, np.ndarray | None]:
        """The chunk (``z = 0``) ``(H, 7)`` and ``n_samples`` alternative chunks
        ``(N, H, 7)`` (None for 0) from the arm's state and the newest images; it also keeps
        the observation embedding and the last rows of ``max(n_samples, ace_draws)`` sampled
        chunks (none without samples) for the next context."""
        q = np.asarray(state.q, dtype=np.float64)
        if not np.all(np.isfinite(q)):
            raise PolicyError(
                f"{self._who()}: the arm's joint state is not finite ({q.round(4).tolist()}); "
                "no chunk is predicted from it — hold the arm and check its joint readings"
            )
        views = self.ckpt.config.views
        images = []
        for view in views:
            img = self._images.get(view)
            if img is None:
                raise PolicyError(
                    f"{self._who()} has no {view!r} image to plan from: call observe("
                    f"{{'top': ..., 'wrist': ...}}) before step (a missing image is a hold, "
                    "never a black frame)"
                )
            images.append(img)
        pooled = self._features.features(images)
        model, norm = self.ckpt.model, self.ckpt.norm
        with torch.inference_mode():
            f = {
                view: norm.feats(view, torch.from_numpy(pooled[k : k + 1]).float())
                for k, view in enumerate(views)
            }
            q_t = torch.from_numpy(q).float()[None]
            mem = model.memory(f, norm.state(q_t))
            self._emb = observation_embedding(mem[0], self.ckpt.config)
            outs = [model.decode(mem, torch.zeros(1, self.ckpt.config.latent))]
            draws = max(self.n_samples, self.ace_draws) if self.n_samples else 0
            if draws:
                outs.append(self._sampled(mem, draws))
            out = torch.cat(outs)
            out = norm.unchunk(out, q_t.expand(len(out), -1)).double().numpy()
        self._ends = out[1:, -1].copy() if draws else None
        out = out[: 1 + self.n_samples]
        if not np.all(np.isfinite(out)):
            raise PolicyError(
                f"{self._who()} predicted a non-finite chunk; the checkpoint or the features are "
                "broken — hold the arm and retrain or restore the checkpoint"
            )
        return out[0], (out[1:] if self.n_samples else None)

    def _sampled(self, mem: torch.Tensor, n: int) -> torch.Tensor:
        """``n`` decoder outputs from ``z ~ N(0, I)``, with the decoder's dropout on when
        :attr:`sample_dropout` (its masks drawn from a stream seeded by this policy's own
        generator, so an episode's samples repeat exactly and the global torch RNG is left as
        it was); :meth:`ACTModel.sample` shares the observation tokens across the draws."""
        model = self.ckpt.model
        z = torch.randn(n, self.ckpt.config.latent, generator=self._gen)
        if not self.sample_dropout:
            return model.sample(mem, z, None)
        seed = int(torch.randint(2**31 - 1, (1,), generator=self._gen))
        if model.obs_encoder is None:
            return model.sample(mem, z, DropoutMasks(self.ckpt.config.dropout, seed))
        # an observation encoder mixes z into every token: n full decodes, torch's dropout
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            model.train()
            try:
                return model.decode(mem.expand(n, -1, -1), z)
            finally:
                model.eval()


__all__ = [
    "ACE_DRAWS",
    "FORMAT",
    "ACTCheckpoint",
    "ACTPolicy",
    "FeatureCache",
    "Normalizer",
    "check_encoder",
    "observation_embedding",
    "load_checkpoint",
    "save_checkpoint",
    "weights_digest",
]
