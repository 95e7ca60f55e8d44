"""Training F_θ on D_train, per arm, as :class:`TrainingConfig` says (every fit's defaults);
:func:`monitor.patch.fit_patch`, the one fitting entry, runs it for both arms and calibrates.

Pipeline (paper §3.2 and appendix "Offline Benchmark Protocol": D_train fits the latent dynamics
and PATCH's residual calibration; no labels are used):

1. :class:`LatentCache` encodes each recording of the manifest's ``train`` split once with a
   frozen encoder (:mod:`monitor.encoders`) and keeps per-episode latents on disk, keyed by the
   file's path, size and mtime, the encoder spec's hash and the frame stride. Training again
   (other epochs, the other arm, a resumed run) never re-encodes.
2. :func:`build_samples` cuts windows for one arm. In D_train there is no external innovation,
   so the belief equals the observed latent (``b = z``, eq. 6 with ``α = 1``).
3. :func:`train_dynamics` fits :class:`~monitor.dynamics.LatentDynamics` with Adam on the
   Gaussian NLL (eq. 3 averaged over patches), validates on held-out episodes each epoch,
   checkpoints each epoch, and finally computes the per-patch residuals ``e_t`` on the training
   and validation windows (:func:`residuals`) so the caller can calibrate ``η`` (a percentile of
   training residuals) and ``s_η`` (validation scale) for ψ (eq. 4).

Frame stride ``k`` (``stride``): the monitor may run below the 30 Hz camera rate (10–15 Hz
offline, ``k = 2..3``); only every k-th recorded frame is encoded and all histories (beliefs,
wrist latents, states, actions) are in these monitor ticks. Train and deploy with the same k
(the checkpoint records it).
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import logging
import math
import os
import shutil
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch
from tqdm.auto import tqdm

from monitor.distributed import (
    World,
    all_sum,
    any_rank,
    barrier,
    current_world,
    from_main,
    rank_shard,
)
from monitor.dynamics import DynamicsConfig, LatentDynamics
from monitor.encoders import DenseEncoder, EncoderSpec, make_monitor_encoder
from monitor.equations import innovation
from patchmon.contracts import ARMS, JOINT_DIM
from patchmon.dataset import episodes, load_manifest
from patchmon.errors import ConfigError, PatchmonError
from patchmon.recording import RecordingReader
from patchmon.settings import DEFAULTS

log = logging.getLogger(__name__)

CACHE_FORMAT = 1
CHECKPOINT_FORMAT = "patchmon.dynamics/1"
_ARRAYS = ("z_top", "z_wrist", "q", "tau", "action", "chunk_step", "policy_id", "seq", "t", "valid")


class TrainingError(PatchmonError, RuntimeError):
    """Training could not start or continue (no data, a checkpoint that does not match...)."""


class TrainingCancelled(PatchmonError):
    """The caller's ``cancelled()`` said stop: training ended at a batch (or an encoded batch of
    frames); the checkpoint of the last finished epoch stays, so ``resume`` continues it."""


ProgressFn = Callable[[str, int, int, str], None]
"""``(stage, done, total, message)``: where a fit is (``encode`` in frames, ``train <arm>`` in
batches over all epochs)."""


DYNAMICS_PRESETS = {"light": DynamicsConfig.light, "paper": DynamicsConfig.paper}
"""F_θ's shapes by name: ``light`` (CPU-sized) and ``paper`` (the appendix architecture)."""


@dataclass(frozen=True)
class TrainingConfig:
    """How F_θ is fitted on D_train: the one home of every fit's defaults."""

    epochs: int = 8
    batch_size: int = 32
    lr: float = 1e-3
    """Adam's learning rate."""
    stride: int = DEFAULTS.monitor_stride
    """Monitor ticks are every ``stride``-th camera frame; train and deploy alike."""
    seed: int = 0
    """Seeds the episode split, the batch order and F_θ's initial weights."""
    val_fraction: float = 0.1
    """Share of the D_train episodes held out to validate and to set s_η."""
    max_episodes: int | None = None
    """Use at most this many D_train episodes (None: all)."""
    dynamics: DynamicsConfig = field(
        default_factory=lambda: DynamicsConfig.light(log_sigma_min=-2.5)
    )
    """F_θ's shape; the floor of log σ at the simulated sensor-noise level."""

    def __post_init__(self) -> None:
        ok = (
            self.epochs >= 1
            and self.batch_size >= 1
            and self.lr > 0
            and self.stride >= 1
            and 0.0 <= self.val_fraction < 1.0
            and (self.max_episodes is None or self.max_episodes >= 1)
        )
        if not ok:
            raise ConfigError(
                "training needs epochs, batch_size, stride (and max_episodes) ≥ 1, lr > 0 and "
                f"val_fraction in [0, 1); got {self}"
            )

    def with_changes(self, **changes: Any) -> TrainingConfig:
        """These settings with ``changes`` (field names); ``dynamics`` may name a preset."""
        unknown = sorted(set(changes) - set(self.__dataclass_fields__))
        if unknown:
            raise TypeError(
                f"unknown training settings {unknown}; known: {sorted(self.__dataclass_fields__)}"
            )
        if isinstance(changes.get("dynamics"), str):
            changes["dynamics"] = dynamics_preset(changes["dynamics"])
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def dynamics_preset(name: str, **overrides: Any) -> DynamicsConfig:
    """The :data:`DYNAMICS_PRESETS` entry ``name`` with ``overrides``."""
    if name not in DYNAMICS_PRESETS:
        raise ConfigError(f"unknown dynamics {name!r}; choose one of {', '.join(DYNAMICS_PRESETS)}")
    return DYNAMICS_PRESETS[name](**overrides)


# --------------------------------------------------------------------------- latent cache


@dataclass
class CacheEntry:
    """The cached latents and proprioception of one episode at one stride (T monitor ticks).

    ``z_top`` (T, C, h, w) float16; ``z_wrist`` (T, 2, C, h, w) float16 (arms in
    :data:`~patchmon.contracts.ARMS` order); ``q``, ``tau`` (T, 2, 7) float32; ``action``
    (T, 2, 7) float32, the executed action ``chunk[chunk_step]``; ``chunk_step`` (T, 2) int32;
    ``policy_id`` (T, 2) str; ``seq`` (T,) int64; ``t`` (T,) float64; ``valid`` (T,) bool:
    every camera and both arms were there (latents of an invalid tick are zeros).
    """

    source: str
    z_top: npt.NDArray[np.float16]
    z_wrist: npt.NDArray[np.float16]
    q: npt.NDArray[np.float32]
    tau: npt.NDArray[np.float32]
    action: npt.NDArray[np.float32]
    chunk_step: npt.NDArray[np.int32]
    policy_id: npt.NDArray[np.str_]
    seq: npt.NDArray[np.int64]
    t: npt.NDArray[np.float64]
    valid: npt.NDArray[np.bool_]
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def n_frames(self) -> int:
        return len(self.seq)


class LatentCache:
    """Encodes recordings once and keeps their latents under ``cache_dir``.

    One folder per (episode file, encoder, stride): ``<stem>-<key>/`` with one ``.npy`` per
    array of :class:`CacheEntry` and ``meta.json``; written to a temporary folder and renamed,
    so an interrupted run never leaves a half entry. The key hashes the file's resolved path,
    size, mtime, the encoder spec hash and the stride: a re-recorded file, another encoder or
    another projection seed gets a new entry. ``frames_encoded``, ``hits`` and ``misses``
    count this object's work.
    """

    def __init__(
        self,
        cache_dir: Path | str,
        encoder: DenseEncoder,
        *,
        stride: int = 1,
        progress: bool = True,
        encode_batch: int = 16,
    ) -> None:
        if stride < 1:
            raise ValueError(f"stride must be ≥ 1, got {stride}")
        self.dir = Path(cache_dir)
        self.encoder = encoder
        self.spec: EncoderSpec = encoder.spec()
        self.stride = int(stride)
        self.progress = progress
        self.encode_batch = int(encode_batch)
        self.frames_encoded = 0
        self.hits = 0
        self.misses = 0
        self.on_frames: Callable[[int], None] | None = None
        """Called with the number of monitor ticks of each encoded batch (a caller's progress;
        it may raise to stop: nothing of a half-encoded recording is kept)."""

    def key(self, path: Path | str) -> str:
        p = Path(path).resolve()
        st = p.stat()
        text = (
            f"{p}|{st.st_size}|{st.st_mtime_ns}|{self.spec.digest()}"
            f"|stride={self.stride}|v{CACHE_FORMAT}"
        )
        return hashlib.sha256(text.encode()).hexdigest()[:20]

    def entry_dir(self, path: Path | str) -> Path:
        return self.dir / f"{Path(path).stem}-{self.key(path)}"

    def get(self, path: Path | str) -> CacheEntry:
        """The entry of one recording, encoding it first if it is not cached."""
        path = Path(path)
        d = self.entry_dir(path)
        if (d / "meta.json").is_file():
            try:
                entry = self._load(d)
                self.hits += 1
                return entry
            except (OSError, ValueError) as exc:
                log.warning("cache entry %s unreadable (%s); re-encoding", d, exc)
                shutil.rmtree(d, ignore_errors=True)
        self.misses += 1
        arrays, meta = self._encode(path)
        self._save(d, arrays, meta)
        return self._load(d)

    def entries(self, paths: Sequence[Path | str]) -> list[CacheEntry]:
        """Entries of many recordings, with a progress bar over episodes."""
        out = []
        bar = tqdm(paths, desc="latents", unit="ep", disable=not self.progress)
        for p in bar:
            bar.set_postfix_str(Path(p).name)
            out.append(self.get(p))
        bar.close()
        return out

    # ------------------------------------------------------------------ internals
    def _encode(self, path: Path) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        reader = RecordingReader(path)
        total = -(-reader.n_frames // self.stride)
        enc = self.encoder
        C, g = enc.channels, enc.grid
        rows: dict[str, list] = {k: [] for k in _ARRAYS if not k.startswith("z_")}
        z_top: list[np.ndarray] = []
        z_wrist: list[np.ndarray] = []
        pending: list[Any] = []

        def flush() -> None:
            if not pending:
                return
            ok = [f for f in pending if f is not None]
            zt = np.zeros((len(pending), C, g, g), np.float16)
            zw = np.zeros((len(pending), len(ARMS), C, g, g), np.float16)
            if ok:
                top = enc.encode([f.top for f in ok]).astype(np.float16)
                wrist = enc.encode_wrist([f.wrist[a] for f in ok for a in ARMS]).astype(np.float16)
                wrist = wrist.reshape(len(ok), len(ARMS), C, g, g)
                k = 0
                for i, f in enumerate(pending):
                    if f is not None:
                        zt[i], zw[i] = top[k], wrist[k]
                        k += 1
            self.frames_encoded += len(ok)
            z_top.append(zt)
            z_wrist.append(zw)
            bar.update(len(pending))
            if self.on_frames is not None:
                self.on_frames(len(pending))
            pending.clear()

        bar = tqdm(total=total, desc=path.name, unit="fr", leave=False, disable=not self.progress)
        for i, rec in enumerate(reader.frames()):
            if i % self.stride:
                continue
            fr = rec.frame
            q = np.full((len(ARMS), JOINT_DIM), np.nan, np.float32)
            tau = np.full_like(q, np.nan)
            act = np.full_like(q, np.nan)
            step = np.full(len(ARMS), -1, np.int32)
            pid = ["", ""]
            complete = fr.top is not None
            for a, arm in enumerate(ARMS):
                st, pol = fr.arms.get(arm), fr.policy.get(arm)
                if st is not None:
                    q[a], tau[a] = st.q, st.tau
                if pol is not None:
                    act[a], step[a], pid[a] = (
                        pol.chunk[pol.chunk_step],
                        pol.chunk_step,
                        pol.policy_id,
                    )
                complete &= st is not None and pol is not None and fr.wrist.get(arm) is not None
            rows["q"].append(q)
            rows["tau"].append(tau)
            rows["action"].append(act)
            rows["chunk_step"].append(step)
            rows["policy_id"].append(pid)
            rows["seq"].append(fr.seq)
            rows["t"].append(fr.t)
            rows["valid"].append(complete)
            pending.append(fr if complete else None)
            if len(pending) >= self.encode_batch:
                flush()
        flush()
        bar.close()
        if reader.error is not None:
            log.warning(
                "%s; using the %d ticks read before the damage", reader.error, len(rows["seq"])
            )
        n = len(rows["seq"])
        if n == 0:
            raise TrainingError(f"{path} holds no readable frame")
        arrays = {
            "z_top": np.concatenate(z_top),
            "z_wrist": np.concatenate(z_wrist),
            "q": np.stack(rows["q"]),
            "tau": np.stack(rows["tau"]),
            "action": np.stack(rows["action"]),
            "chunk_step": np.stack(rows["chunk_step"]),
            "policy_id": np.array(rows["policy_id"], dtype=np.str_).reshape(n, len(ARMS)),
            "seq": np.array(rows["seq"], np.int64),
            "t": np.array(rows["t"], np.float64),
            "valid": np.array(rows["valid"], bool),
        }
        meta = {
            "format": CACHE_FORMAT,
            "source": str(path.resolve()),
            "encoder": self.spec.to_dict(),
            "stride": self.stride,
            "n_frames": n,
            "arms": list(ARMS),
            "episode": reader.meta,
            "damaged": str(reader.error) if reader.error else None,
        }
        return arrays, meta

    def _save(self, d: Path, arrays: dict[str, np.ndarray], meta: dict[str, Any]) -> None:
        self.dir.mkdir(parents=True, exist_ok=True)
        tmp = d.with_name(f"{d.name}.part{os.getpid()}")
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir()
        for k, v in arrays.items():
            np.save(tmp / f"{k}.npy", v, allow_pickle=False)
        (tmp / "meta.json").write_text(json.dumps(meta, indent=1, default=str))
        shutil.rmtree(d, ignore_errors=True)
        os.replace(tmp, d)

    def _load(self, d: Path) -> CacheEntry:
        meta = json.loads((d / "meta.json").read_text())
        if meta.get("format") != CACHE_FORMAT:
            raise ValueError(f"cache format {meta.get('format')} != {CACHE_FORMAT}")
        arrays = {
            k: np.load(
                d / f"{k}.npy", mmap_mode="r" if k.startswith("z_") else None, allow_pickle=False
            )
            for k in _ARRAYS
        }
        return CacheEntry(source=meta["source"], meta=meta, **arrays)


# --------------------------------------------------------------------------- windows


@dataclass
class WindowSamples:
    """Training windows of one arm: ``index`` (N, 2) holds (entry, tick t) pairs.

    :meth:`batch` builds the inputs of :class:`~monitor.dynamics.LatentDynamics` for some of
    them (beliefs = observed latents, as in D_train) and the target ``z_t``.
    """

    entries: list[CacheEntry]
    arm: str
    L: int
    n_states: int
    n_actions: int
    index: npt.NDArray[np.int64]

    def __len__(self) -> int:
        return len(self.index)

    @property
    def arm_index(self) -> int:
        return ARMS.index(self.arm)

    def batch(self, rows: Iterable[int]) -> dict[str, torch.Tensor]:
        """``b_hist`` (B, L, C, h, w) = z_top[t-L..t-1]; ``zw_hist`` (B, L, C, h, w) =
        z_wrist[t-L+1..t, arm]; ``states`` (B, n_states, 14) = q[t-n_states+1..t] (left, right);
        ``actions`` (B, n_actions, 7) = action[t-n_actions+1..t, arm]; ``z`` (B, C, h, w)."""
        a = self.arm_index
        out: dict[str, list[np.ndarray]] = {
            k: [] for k in ("b_hist", "zw_hist", "states", "actions", "z")
        }
        for r in rows:
            e_i, t = self.index[r]
            e = self.entries[e_i]
            out["b_hist"].append(e.z_top[t - self.L : t])
            out["zw_hist"].append(e.z_wrist[t - self.L + 1 : t + 1, a])
            out["states"].append(e.q[t - self.n_states + 1 : t + 1].reshape(self.n_states, -1))
            out["actions"].append(e.action[t - self.n_actions + 1 : t + 1, a])
            out["z"].append(e.z_top[t])
        return {k: torch.from_numpy(np.stack(v).astype(np.float32)) for k, v in out.items()}

    def normalization_data(self) -> tuple[np.ndarray, np.ndarray]:
        """The (state, action) rows of every tick the windows use: ``(M, 14)``, ``(M, 7)``."""
        states, actions = [], []
        for e_i in np.unique(self.index[:, 0]):
            e = self.entries[e_i]
            ts = self.index[self.index[:, 0] == e_i, 1]
            span = max(self.L, self.n_states - 1, self.n_actions - 1)
            used = np.unique(np.concatenate([np.arange(t - span, t + 1) for t in ts]))
            states.append(e.q[used].reshape(len(used), -1))
            actions.append(e.action[used, self.arm_index])
        return np.concatenate(states), np.concatenate(actions)


def effort_max(entries: Sequence[CacheEntry], arm: str) -> float:
    """The largest effort measure (``max_j |τ_j|``, 6 arm joints, N·m; the latch's
    :func:`~monitor.equations.effort_measure` without a reference) of ``arm`` over the valid,
    finite ticks of ``entries``; NaN when there is none."""
    i = ARMS.index(arm)
    peaks = []
    for e in entries:
        tau = np.abs(np.asarray(e.tau, dtype=np.float64)[np.asarray(e.valid, bool), i, :6])
        tau = tau[np.isfinite(tau).all(axis=1)]
        if tau.size:
            peaks.append(float(tau.max()))
    return max(peaks) if peaks else float("nan")


def build_samples(
    cache_entries: Sequence[CacheEntry],
    arm: str,
    L: int = 4,
    *,
    n_states: int = 5,
    n_actions: int = 4,
) -> WindowSamples:
    """All windows of ``arm`` whose ticks ``t - max(L, n_states-1, n_actions-1) .. t`` are valid
    (every camera there, finite q and actions)."""
    if arm not in ARMS:
        raise ValueError(f"unknown arm {arm!r}; expected one of {ARMS}")
    span = max(L, n_states - 1, n_actions - 1)
    a = ARMS.index(arm)
    index = []
    for e_i, e in enumerate(cache_entries):
        ok = np.asarray(e.valid) & np.all(np.isfinite(e.q), axis=(1, 2))
        ok &= np.all(np.isfinite(e.action[:, a]), axis=1)
        # ok_win[t]: every tick of t-span..t is ok
        csum = np.concatenate([[0], np.cumsum(~ok)])
        for t in range(span, e.n_frames):
            if csum[t + 1] - csum[t - span] == 0:
                index.append((e_i, t))
    idx = np.array(index, dtype=np.int64).reshape(-1, 2)
    return WindowSamples(list(cache_entries), arm, L, n_states, n_actions, idx)


# --------------------------------------------------------------------------- eval


def _batches(n: int, batch_size: int) -> Iterable[np.ndarray]:
    for i in range(0, n, batch_size):
        yield np.arange(i, min(i + batch_size, n))


def _forward(
    model: LatentDynamics, b: dict[str, torch.Tensor]
) -> tuple[torch.Tensor, torch.Tensor]:
    return model(b["b_hist"], b["zw_hist"], b["states"], b["actions"])


def _on(b: dict[str, torch.Tensor], device: torch.device) -> dict[str, torch.Tensor]:
    """The batch ``b`` on ``device`` (the same tensors where they are already there)."""
    return {k: v.to(device) for k, v in b.items()}


def residuals(model: LatentDynamics, samples: WindowSamples, *, batch_size: int = 64) -> np.ndarray:
    """Per-patch innovation ``e_t`` (eq. 3) of every window: ``(N, h, w)`` float32."""
    g = model.config.grid
    out = np.empty((len(samples), g, g), np.float32)
    was_training = model.training
    model.eval()
    device = next(model.parameters()).device
    with torch.inference_mode():
        for rows in _batches(len(samples), batch_size):
            b = _on(samples.batch(rows), device)
            mu, log_sigma = _forward(model, b)
            out[rows] = innovation(b["z"], mu, log_sigma).cpu().numpy()
    model.train(was_training)
    return out


def mean_nll(model: LatentDynamics, samples: WindowSamples, *, batch_size: int = 64) -> float:
    """Mean per-element Gaussian NLL over all windows (the mean of their ``e_t``)."""
    if len(samples) == 0:
        return float("nan")
    return float(residuals(model, samples, batch_size=batch_size).mean(dtype=np.float64))


# --------------------------------------------------------------------------- training


@dataclass
class TrainSummary:
    """What :func:`train_dynamics` did. ``history``: one dict per epoch (``epoch``,
    ``train_nll``, ``val_nll``, ``seconds``, ``samples_per_s``)."""

    arm: str
    checkpoint: Path
    residuals_path: Path
    epochs: int
    history: list[dict[str, float]]
    wall_seconds: float
    n_train_windows: int
    n_val_windows: int
    train_episodes: list[str]
    val_episodes: list[str]
    encoder: dict[str, Any]
    stride: int
    initial_val_nll: float | None
    resumed_from_epoch: int
    frames_encoded: int
    cache_hits: int
    train_residuals: np.ndarray = field(repr=False)
    val_residuals: np.ndarray = field(repr=False)
    effort_max: float = float("nan")
    """The largest effort measure of this arm (``max_j |τ_j|`` over its 6 joints, N·m) on
    any valid tick of the D_train episodes used (train and validation); NaN if none. What a
    fitted PATCH sets its stall / contact gate from (``PatchConfig.effort_gate_margin``)."""
    step_losses: list[float] = field(default_factory=list, repr=False)
    """The training loss of each optimizer step this call ran (the mean NLL of the global
    batch, over every process when training across processes), in order."""
    world_size: int = 1
    """How many processes trained (:mod:`monitor.distributed`)."""

    @property
    def train_nll(self) -> list[float]:
        return [h["train_nll"] for h in self.history]

    @property
    def val_nll(self) -> list[float]:
        return [h["val_nll"] for h in self.history]

    def format(self) -> str:
        lines = [
            f"F_θ [{self.arm}] {self.encoder['name']}, stride {self.stride}: "
            f"{self.n_train_windows} train / {self.n_val_windows} val windows from "
            f"{len(self.train_episodes)} / {len(self.val_episodes)} episodes; "
            f"{self.epochs} epochs in {self.wall_seconds:.1f} s "
            f"(resumed at {self.resumed_from_epoch}; {self.frames_encoded} frames encoded, "
            f"{self.cache_hits} cached episodes)",
        ]
        if self.initial_val_nll is not None:
            lines.append(f"  val NLL before training (Δ = 0, σ = 1): {self.initial_val_nll:.4f}")
        for h in self.history:
            lines.append(
                f"  epoch {h['epoch']:3d}: train NLL {h['train_nll']:.4f}"
                f"  val NLL {h['val_nll']:.4f}"
                f"  ({h['seconds']:.1f} s, {h['samples_per_s']:.0f} samples/s)"
            )
        if len(self.train_residuals):
            p = np.percentile(self.train_residuals, [50, 99, 99.5])
            lines.append(f"  train e_t p50/p99/p99.5: {p[0]:.3f} / {p[1]:.3f} / {p[2]:.3f}")
        lines.append(f"  checkpoint {self.checkpoint}; residuals {self.residuals_path}")
        return "\n".join(lines)


def split_episodes(paths: list[str], val_fraction: float, seed: int) -> tuple[list[str], list[str]]:
    """Deterministic split by episode: a seeded permutation of the sorted paths."""
    n = len(paths)
    n_val = 0 if val_fraction <= 0 or n < 2 else min(n - 1, max(1, round(val_fraction * n)))
    perm = np.random.default_rng(seed).permutation(n)
    val = sorted(paths[i] for i in perm[:n_val])
    train = sorted(paths[i] for i in perm[n_val:])
    return train, val


def _atomic_save(obj: Any, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".part")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def residuals_path_for(out: Path) -> Path:
    """Where :func:`train_dynamics` writes the residuals of checkpoint ``out``."""
    return out.with_name(f"{out.stem}.residuals.npz")


def train_dynamics(
    train_dir: Path,
    out: Path,
    *,
    arm: str,
    training: TrainingConfig | None = None,
    encoder_name: str = "effnet",
    encoder_weights: Path | None = None,
    encoder_seed: int = 0,
    resume: bool = False,
    cache_dir: Path | None = None,
    progress: bool = True,
    threads: int | None = None,
    init_state: dict[str, Any] | None = None,
    on_progress: ProgressFn | None = None,
    cancelled: Callable[[], bool] | None = None,
) -> TrainSummary:
    """Fit F_θ for one arm on the ``train`` split of the dataset at ``train_dir``, as
    ``training`` says (default :class:`TrainingConfig`).

    ``init_state`` (fine-tuning): start from these weights instead of a seeded initialisation,
    ``{"config": DynamicsConfig dict, "state_dict": ..., "encoder": EncoderSpec dict}`` (a PATCH
    checkpoint's ``models[arm]`` plus its ``encoder``); its normalisation statistics are kept
    (the weights are relative to them). Its config must equal ``training.dynamics`` and its
    encoder this run's, else a :class:`TrainingError`. ``on_progress`` (:data:`ProgressFn`) is
    told each encoded batch and each training batch; ``cancelled()`` is asked at each of them
    and True raises :class:`TrainingCancelled` (the last finished epoch's checkpoint stays).

    Episodes are split into train/validation by a seeded permutation (``val_fraction`` of the
    episodes, at least one when there are two or more). Each epoch shuffles the training
    windows with ``numpy.random.default_rng([seed, epoch])``, so a resumed run visits the
    same batches as an uninterrupted one. The checkpoint ``out`` is rewritten after every
    epoch (model and optimizer state, config, encoder spec and projection, epoch, history,
    normalisation statistics); ``resume=True`` continues from it. After training, the
    residuals ``e_t`` of all train and validation windows go to ``<out stem>.residuals.npz``
    (``train``, ``val``: (N, 16, 16)) and into the summary. ``threads``: torch intra-op
    threads for this call (restored after); on a busy 2-core machine 1 is much faster than 2.

    Across processes (called in every rank of a group joined with
    :func:`monitor.distributed.process_group`, e.g. under ``torchrun``): rank 0 fills the latent
    cache while the others wait, then each reads it; every global batch of ``batch_size`` rows
    is split into disjoint per-rank shards (:func:`~monitor.distributed.rank_shard`) and the
    gradients are all-reduced (DistributedDataParallel), each rank's loss scaled so that the
    reduced gradient is the one of the whole batch: the loss curve is the 1-process one up to
    float error. Only rank 0 logs, reports progress and writes ``out`` (each epoch) and the
    residuals; a resumed run starts every rank from rank 0's checkpoint; a cancel on any rank
    stops all at the same batch. Another rank writes only its final checkpoint, and only where
    its ``out`` is not rank 0's (its caller loads the model from there).
    """
    world = current_world()
    if not world.main:
        progress, on_progress = False, None
    info = log.info if world.main else _quiet
    tc = training or TrainingConfig()
    cfg, stride, seed = tc.dynamics, tc.stride, tc.seed
    epochs, batch_size, lr = tc.epochs, tc.batch_size, tc.lr
    with _torch_threads(threads):
        t_start = time.perf_counter()
        train_dir, out = Path(train_dir), Path(out)
        manifest = load_manifest(train_dir)
        paths = sorted(e["path"] for e in episodes(manifest, "train"))
        if tc.max_episodes is not None:
            paths = paths[: tc.max_episodes]
        if not paths:
            raise TrainingError(
                f"{train_dir} has no episode in split 'train': build one with "
                f"`patchmon sim dataset --out {train_dir}`"
            )
        train_eps, val_eps = split_episodes(paths, tc.val_fraction, seed)
        if not val_eps and world.main:
            log.warning(
                "no validation episode (%d train episodes); val NLL will be NaN", len(paths)
            )

        encoder = make_monitor_encoder(encoder_name, weights=encoder_weights, seed=encoder_seed)
        if encoder.channels != cfg.channels or encoder.grid != cfg.grid:
            raise TrainingError(
                f"encoder gives ({encoder.channels}, {encoder.grid}, {encoder.grid}) latents "
                f"but the dynamics config expects ({cfg.channels}, {cfg.grid}, {cfg.grid})"
            )
        cache = LatentCache(
            cache_dir or train_dir / ".latent_cache", encoder, stride=stride, progress=progress
        )
        entries = _cached_entries(
            cache, [train_dir / p for p in train_eps + val_eps], world, on_progress, cancelled
        )
        n_tr = len(train_eps)
        kw = {"n_states": cfg.n_states, "n_actions": cfg.n_actions}
        train_s = build_samples(entries[:n_tr], arm, cfg.L, **kw)
        val_s = build_samples(entries[n_tr:], arm, cfg.L, **kw)
        if len(train_s) == 0:
            raise TrainingError(
                f"no training window for arm {arm!r}: episodes shorter than {cfg.L + 1} ticks at "
                f"stride {stride}?"
            )

        # all numpy randomness goes through seeded Generators (split, per-epoch shuffles)
        torch.manual_seed(seed)
        model = LatentDynamics(cfg)
        if world.device != "cpu":
            model = model.to(world.device)
        optimizer = torch.optim.Adam(model.parameters(), lr=lr)
        spec = encoder.spec()
        history: list[dict[str, float]] = []
        start_epoch = 0
        initial_val: float | None = None
        identity = {
            "arm": arm,
            "config": cfg.to_dict(),
            "encoder_digest": spec.digest(),
            "stride": stride,
            "seed": seed,
            "train_episodes": train_eps,
            "val_episodes": val_eps,
        }
        if init_state is not None:
            identity["init_digest"] = _check_init(init_state, cfg, spec)
        main_out = from_main(str(out.resolve()), world)
        ckpt = None
        if world.main and resume and out.exists():
            ckpt = torch.load(out, map_location="cpu", weights_only=True)
        ckpt = from_main(ckpt, world)
        if ckpt is not None:
            for k, v in {"init_digest": None, **identity}.items():
                if ckpt.get(k) != v:
                    raise TrainingError(
                        f"cannot resume from {out}: its {k} ({_short(ckpt.get(k))}) differs "
                        f"from this run's ({_short(v)}); train without resume or choose "
                        "another --out"
                    )
            model.load_state_dict(ckpt["model"])
            optimizer.load_state_dict(ckpt["optimizer"])
            for group in optimizer.param_groups:
                group["lr"] = lr
            history = list(ckpt["history"])
            start_epoch = int(ckpt["epoch"])
            initial_val = ckpt.get("initial_val_nll")
            info("resuming %s from epoch %d", main_out, start_epoch)
        else:
            if out.exists():
                info("%s exists; starting afresh (pass resume=True to continue it)", out)
            if init_state is not None:
                model.load_state_dict(init_state["state_dict"])
            else:
                model.set_normalization(*train_s.normalization_data())
            initial_val = mean_nll(model, val_s) if len(val_s) else None

        def checkpoint(
            epoch: int, extra: dict[str, Any] | None = None, *, final: bool = False
        ) -> None:
            if not world.main and not (final and str(out.resolve()) != main_out):
                return
            ckpt = {
                "format": CHECKPOINT_FORMAT,
                **identity,
                "model": model.state_dict(),
                "optimizer": optimizer.state_dict(),
                "encoder": spec.to_dict(),
                "projection": encoder.projection.clone(),
                "epoch": epoch,
                "epochs": epochs,
                "lr": lr,
                "batch_size": batch_size,
                "history": history,
                "initial_val_nll": initial_val,
                "normalization": model.normalization(),
                **(extra or {}),
            }
            if world.device != "cpu":
                ckpt["model"] = {k: v.cpu() for k, v in ckpt["model"].items()}
                ckpt["optimizer"] = _to_cpu(ckpt["optimizer"])
            _atomic_save(ckpt, out)

        model.train()
        net = _parallel(model, world)
        step_losses: list[float] = []
        n_batches = -(-len(train_s) // batch_size)
        for epoch in range(start_epoch, epochs):
            t0 = time.perf_counter()
            order = np.random.default_rng([seed, epoch]).permutation(len(train_s))
            total, count = 0.0, 0
            bar = tqdm(
                total=n_batches,
                desc=f"{arm} epoch {epoch + 1}/{epochs}",
                leave=False,
                disable=not progress,
            )
            for i in range(0, len(order), batch_size):
                stop = cancelled is not None and cancelled()
                if world.distributed:
                    stop = any_rank(stop, world)
                if stop:
                    bar.close()
                    raise TrainingCancelled(
                        f"{arm}: training cancelled in epoch {epoch + 1}/{epochs}; the checkpoint "
                        f"{out} holds {epoch} finished epoch(s)"
                    )
                rows = order[i : i + batch_size]
                if world.distributed:
                    loss, part = _shard_loss(net, train_s, rows, world)
                else:
                    b = train_s.batch(rows)
                    mu, log_sigma = _forward(model, b)
                    loss = innovation(b["z"], mu, log_sigma).mean()
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                optimizer.step()
                # the global batch's mean NLL (1 process: as it always was)
                value = all_sum([part], world)[0] if world.distributed else float(loss.detach())
                step_losses.append(value)
                total += value * len(rows)
                count += len(rows)
                bar.update(1)
                bar.set_postfix(nll=f"{total / count:.4f}")
                if on_progress is not None:
                    on_progress(
                        f"train {arm}",
                        epoch * n_batches + i // batch_size + 1,
                        epochs * n_batches,
                        f"epoch {epoch + 1}/{epochs}, NLL {total / count:.4f}",
                    )
            bar.close()
            train_time = time.perf_counter() - t0
            val = mean_nll(model, val_s)
            model.train()
            history.append(
                {
                    "epoch": epoch + 1,
                    "train_nll": total / count,
                    "val_nll": val,
                    "seconds": time.perf_counter() - t0,
                    "samples_per_s": count / max(train_time, 1e-9),
                }
            )
            h = history[-1]
            info(
                "%s epoch %d/%d: train NLL %.4f, val NLL %.4f (%.1f s)",
                arm,
                epoch + 1,
                epochs,
                h["train_nll"],
                val,
                h["seconds"],
            )
            checkpoint(epoch + 1)

        r_train = residuals(model, train_s)
        r_val = residuals(model, val_s)
        res_path = residuals_path_for(out)
        if world.main:
            res_path.parent.mkdir(parents=True, exist_ok=True)
            np.savez(
                res_path,
                train=r_train,
                val=r_val,
                train_index=train_s.index,
                val_index=val_s.index,
                train_episodes=np.array(train_eps, dtype=np.str_),
                val_episodes=np.array(val_eps, dtype=np.str_),
            )
        quant = {
            f"{name}_p{q}": float(np.percentile(r, q)) if len(r) else float("nan")
            for name, r in (("train", r_train), ("val", r_val))
            for q in (50, 99, 99.5)
        }
        checkpoint(max(start_epoch, epochs), {"residual_quantiles": quant}, final=True)
        barrier(world)  # rank 0's checkpoint is whole before any rank returns
        summary = TrainSummary(
            arm=arm,
            checkpoint=out,
            residuals_path=res_path,
            epochs=len(history),
            history=history,
            wall_seconds=time.perf_counter() - t_start,
            n_train_windows=len(train_s),
            n_val_windows=len(val_s),
            train_episodes=train_eps,
            val_episodes=val_eps,
            encoder=spec.to_dict(),
            stride=stride,
            initial_val_nll=initial_val,
            resumed_from_epoch=start_epoch,
            frames_encoded=cache.frames_encoded,
            cache_hits=cache.hits,
            train_residuals=r_train,
            val_residuals=r_val,
            effort_max=effort_max(entries, arm),
            step_losses=step_losses,
            world_size=world.size,
        )
        info("%s", summary.format())
        return summary


def _quiet(*_args: Any) -> None:
    """Where a rank other than 0 would log."""


def _parallel(model: LatentDynamics, world: World) -> torch.nn.Module:
    """``model`` for one process; across processes, ``model`` in DistributedDataParallel
    (which starts every rank from rank 0's weights and all-reduces the gradients). F_θ holds
    no per-batch statistic (GroupNorm normalises each sample on its own, no BatchNorm, no
    dropout), so a shard's forward equals the same rows' forward in the whole batch."""
    if not world.distributed:
        return model
    return torch.nn.parallel.DistributedDataParallel(
        model, device_ids=[world.local_rank] if world.device != "cpu" else None
    )


def _shard_loss(
    net: torch.nn.Module, samples: WindowSamples, rows: np.ndarray, world: World
) -> tuple[torch.Tensor, float]:
    """This rank's loss on its shard of the global batch ``rows``, and the shard's NLL sum
    divided by the batch's element count (summed over ranks: the batch's mean NLL).

    The loss is that share times the world size:
    DistributedDataParallel averages the ranks' gradients, so the reduced gradient is the one
    of the whole batch's mean NLL (eq. 3), also when shards differ in size."""
    shard = rank_shard(rows, world)
    b = _on(samples.batch(shard), torch.device(world.device))
    mu, log_sigma = net(b["b_hist"], b["zw_hist"], b["states"], b["actions"])
    e = innovation(b["z"], mu, log_sigma)
    share = e.sum() / (len(rows) * math.prod(e.shape[1:]))
    return share * world.size, float(share.detach())


def _to_cpu(obj: Any) -> Any:
    """``obj`` (nested dicts / lists of tensors, an optimizer's state) with tensors on CPU."""
    if isinstance(obj, torch.Tensor):
        return obj.cpu()
    if isinstance(obj, dict):
        return {k: _to_cpu(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return type(obj)(_to_cpu(v) for v in obj)
    return obj


def _cached_entries(
    cache: LatentCache,
    paths: Sequence[Path],
    world: World,
    on_progress: ProgressFn | None,
    cancelled: Callable[[], bool] | None,
) -> list[CacheEntry]:
    """The latents of ``paths``. Across processes rank 0 encodes what is missing while the
    others wait, then they read its cache; an error on rank 0 (a cancel, a broken recording) is
    raised on every rank."""

    def fill() -> list[CacheEntry]:
        if on_progress is not None or cancelled is not None:
            return _entries_reported(cache, paths, on_progress, cancelled)
        return cache.entries(paths)

    if not world.distributed:
        return fill()
    entries: list[CacheEntry] = []
    error: Exception | None = None
    if world.main:
        try:
            entries = fill()
        except Exception as exc:  # every rank must hear of it, not wait forever
            error = exc
    failure = from_main(None if error is None else (type(error).__name__, str(error)), world)
    if error is not None:
        raise error
    if failure is not None:
        kind = TrainingCancelled if failure[0] == "TrainingCancelled" else TrainingError
        raise kind(f"rank 0 could not build the latent cache: {failure[0]}: {failure[1]}")
    return entries if world.main else cache.entries(paths)


def _entries_reported(
    cache: LatentCache,
    paths: Sequence[Path],
    on_progress: ProgressFn | None,
    cancelled: Callable[[], bool] | None,
) -> list[CacheEntry]:
    """:meth:`LatentCache.entries` telling ``on_progress`` each encoded batch (in monitor ticks
    of all ``paths``) and stopping when ``cancelled()`` says so."""
    totals = [-(-RecordingReader(p).n_frames // cache.stride) for p in paths]
    done = 0

    def check() -> None:
        if cancelled is not None and cancelled():
            raise TrainingCancelled(f"encoding cancelled after {done} of {sum(totals)} frames")

    def frames(n: int) -> None:
        nonlocal done
        done += n
        if on_progress is not None:
            on_progress("encode", done, sum(totals), f"{Path(p).name}")
        check()

    out = []
    cache.on_frames = frames
    try:
        for p, n in zip(paths, totals, strict=True):
            check()
            before = cache.misses
            out.append(cache.get(p))
            if cache.misses == before:  # a cache hit: its ticks count as done at once
                frames(n)
    finally:
        cache.on_frames = None
    return out


def _state_digest(state_dict: dict[str, torch.Tensor]) -> str:
    h = hashlib.sha256()
    for k in sorted(state_dict):
        h.update(k.encode())
        h.update(state_dict[k].detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()[:20]


def _check_init(init_state: dict[str, Any], cfg: DynamicsConfig, spec: EncoderSpec) -> str:
    """Refuse an ``init_state`` of another F_θ shape or encoder; its weights' digest."""
    try:
        parent = DynamicsConfig.from_dict(init_state["config"])
        weights = init_state["state_dict"]
    except (KeyError, TypeError) as exc:
        raise TrainingError(
            f"the weights to start from lack {exc}; not a PATCH arm model"
        ) from None
    if parent != cfg:
        diff = {
            k: (v, cfg.to_dict().get(k))
            for k, v in parent.to_dict().items()
            if cfg.to_dict().get(k) != v
        }
        raise TrainingError(
            "cannot fine-tune: the parent's F_θ has another shape than this run's (parent, this "
            f"run: {_short(diff)}); train with the parent's dynamics config or from scratch"
        )
    enc = init_state.get("encoder")
    if enc is not None and EncoderSpec.from_dict(enc).digest() != spec.digest():
        raise TrainingError(
            f"cannot fine-tune: the parent was trained on {enc.get('name')!r} latents "
            f"({_short(enc)}), this run encodes with {spec.name!r} ({_short(spec.to_dict())})"
        )
    return _state_digest(weights)


@contextlib.contextmanager
def _torch_threads(n: int | None) -> Iterator[None]:
    """Run with ``n`` torch intra-op threads (None: leave as is), restoring the count after."""
    if n is None:
        yield
        return
    previous = torch.get_num_threads()
    torch.set_num_threads(int(n))
    try:
        yield
    finally:
        torch.set_num_threads(previous)


def _short(v: Any) -> str:
    s = repr(v)
    return s if len(s) < 80 else s[:77] + "..."


def load_dynamics(path: Path, arm: str | None = None) -> tuple[LatentDynamics, dict[str, Any]]:
    """Load a trained F_θ (eval mode) and its checkpoint dict; ``arm``: the arm it must have
    been trained for (None: any)."""
    ckpt = torch.load(Path(path), map_location="cpu", weights_only=True)
    if ckpt.get("format") != CHECKPOINT_FORMAT:
        raise TrainingError(f"{path} is not a {CHECKPOINT_FORMAT} checkpoint")
    if arm is not None and ckpt["arm"] != arm:
        raise TrainingError(f"{path} was trained for arm {ckpt['arm']!r}, not {arm!r}")
    model = LatentDynamics(DynamicsConfig.from_dict(ckpt["config"]))
    model.load_state_dict(ckpt["model"])
    return model.eval(), ckpt


__all__ = [
    "DYNAMICS_PRESETS",
    "CacheEntry",
    "LatentCache",
    "ProgressFn",
    "TrainSummary",
    "TrainingCancelled",
    "TrainingConfig",
    "TrainingError",
    "WindowSamples",
    "build_samples",
    "dynamics_preset",
    "load_dynamics",
    "mean_nll",
    "residuals",
    "residuals_path_for",
    "train_dynamics",
]
