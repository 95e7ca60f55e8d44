"""Retraining PATCH's F_θ on the base D_train plus sessions labelled clean.

Three steps, each usable alone (the ``train`` monitor job runs them in order):

- :func:`train_set` writes a dataset folder (:mod:`patchmon.dataset`) whose ``train`` split is
  the base dataset's ``train`` episodes and the new sessions' recordings, **by reference**: the
  manifest's ``path`` of each entry is the recording's absolute path (a manifest path is joined
  to the folder, and an absolute one stays as it is), so nothing is copied and the latent cache,
  keyed by a recording's resolved path, reuses the base dataset's latents. The folder then holds
  only ``manifest.json``; moving the recordings breaks it, as it would any dataset.
- :func:`estimate` says before a fit starts what it will cost: monitor ticks to encode (less the
  latent cache's hits), training windows, the bytes the cache grows by, and seconds, from a few
  real encoder frames of the first recording and a few real F_θ steps timed on this machine and
  scaled to the counts.
- :func:`retrain` fits through :func:`monitor.patch.fit_patch` with the parent's settings
  (encoder, stride, F_θ shape, the rules' settings, its stall / contact gate): ``finetune``
  starts F_θ from the parent's weights (fewer epochs, a lower learning rate), ``scratch`` from a
  seeded initialisation.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from patchmon.dataset import MANIFEST_VERSION, Dataset, write_manifest
from patchmon.errors import ConfigError, DatasetError
from patchmon.recording import RecordingError, RecordingReader

MODES = ("finetune", "scratch")
DEFAULT_EPOCHS = {"finetune": 3, "scratch": 8}
"""A fine-tune's F_θ starts near its optimum: a few epochs (scratch: TrainingConfig's 8)."""
DEFAULT_LR = {"finetune": 3e-4, "scratch": 1e-3}
"""A fine-tune's learning rate is a third of a fresh fit's (TrainingConfig's 1e-3)."""

Recording = Path | str | tuple[int, Path | str]
"""A new recording: its path, or ``(session id, path)``."""

ProgressFn = Callable[[str, int, int, str], None]


def _readable(path: Path, what: str) -> RecordingReader:
    try:
        reader = RecordingReader(path)
        if reader.n_frames == 0:
            raise RecordingError(path, "holds no frame")
    except RecordingError as exc:
        raise DatasetError(f"{what}: {exc}") from exc
    return reader


def train_set(
    base: Path | str | None, recordings: Sequence[Recording], out: Path | str
) -> dict[str, Any]:
    """Write the dataset folder ``out`` (its ``manifest.json``; the folder may exist, the
    manifest is replaced whole): split ``train`` = the ``train`` episodes of the dataset at
    ``base`` (None: none) + ``recordings``, all by absolute path. The same inputs give the same
    manifest, so a resumed fit finds the episodes it started on. Returns ``{path, n_base,
    n_new, base, episodes}``; a missing or empty recording is a :class:`DatasetError`."""
    out = Path(out)
    entries: list[dict[str, Any]] = []
    cell = None
    seed = None
    policy = None
    base_root = None
    if base is not None:
        ds = Dataset.open(base)
        base_root = str(ds.root.resolve())
        cell, seed, policy = ds.manifest.get("cell"), ds.seed, ds.manifest.get("policy")
        for e in ds.entries("train"):
            p = (ds.root / e["path"]).resolve()
            if not p.is_file():
                raise DatasetError(
                    f"base dataset {ds.root}: episode {e['path']} is missing ({p}); rebuild it or "
                    "train without a base"
                )
            entries.append({**e, "path": str(p), "split": "train", "from": "base"})
        if not entries:
            raise DatasetError(f"base dataset {ds.root} has no episode in split 'train'")
    n_base = len(entries)
    seen = {e["path"] for e in entries}
    for rec in recordings:
        sid, path = rec if isinstance(rec, tuple) else (None, rec)
        p = Path(path).resolve()
        what = f"session {sid}'s recording {p}" if sid is not None else f"recording {p}"
        reader = _readable(p, what)
        if str(p) in seen:
            raise DatasetError(f"{what} is given twice (or is in the base dataset already)")
        seen.add(str(p))
        cell = cell or reader.cell.to_dict()
        entries.append(
            {
                "path": str(p),
                "split": "train",
                "episode_id": f"session-{sid}" if sid is not None else p.stem,
                "session_id": sid,
                "n_frames": reader.n_frames,
                "from": "session",
            }
        )
    if not entries:
        raise DatasetError("nothing to train on: no base dataset and no new recording")
    manifest = {
        "version": MANIFEST_VERSION,
        "source": "retrain",
        "seed": seed,
        "cell": cell,
        "base": base_root,
        "splits": {"train": len(entries)},
        "episodes": entries,
    }
    if policy is not None:
        manifest["policy"] = policy
    out.mkdir(parents=True, exist_ok=True)
    write_manifest(out, manifest)
    return {
        "path": str(out),
        "n_base": n_base,
        "n_new": len(entries) - n_base,
        "base": base_root,
        "episodes": len(entries),
    }


# --------------------------------------------------------------------------- estimate

_RATES: dict[tuple, dict[str, float]] = {}
"""Measured rates by (encoder digest, F_θ shape, batch size, threads): measured once a process."""


def _training(parent: Any, mode: str, epochs: int | None, lr: float | None) -> Any:
    """The :class:`~monitor.training.TrainingConfig` of a retrain from monitor ``parent``."""
    from monitor.training import TrainingConfig

    if mode not in MODES:
        raise ConfigError(f"mode {mode!r} is not one of {', '.join(MODES)}")
    shapes = {arm: m.config for arm, m in parent.models.items()}
    if len(set(shapes.values())) != 1:
        raise ConfigError(f"the parent's arms have different F_θ shapes ({shapes}); train anew")
    epochs = DEFAULT_EPOCHS[mode] if epochs is None else int(epochs)
    lr = DEFAULT_LR[mode] if lr is None else float(lr)
    return TrainingConfig(
        epochs=epochs, lr=lr, stride=parent.config.stride, dynamics=next(iter(shapes.values()))
    )


def measure_rates(encoder: Any, first: Path, cfg: Any, batch_size: int, threads: int) -> dict:
    """Seconds per monitor tick to encode (the top view and both wrists of a real frame of
    ``first``) and per training window of F_θ (Adam steps on a batch), timed here."""
    import torch

    from monitor.dynamics import LatentDynamics
    from monitor.training import _torch_threads
    from patchmon.contracts import ARMS

    key = (encoder.spec().digest(), cfg, batch_size, threads)
    if key in _RATES:
        return _RATES[key]
    frames = []
    for rec in RecordingReader(first).frames():
        f = rec.frame
        if f.top is not None and all(f.wrist.get(a) is not None for a in ARMS):
            frames.append(f)
        if len(frames) == 2:
            break
    if not frames:
        raise DatasetError(f"{first} has no frame with every camera to time the encoder on")
    with _torch_threads(threads):
        encoder.encode([frames[0].top])  # warm-up
        t0 = time.perf_counter()
        encoder.encode([f.top for f in frames])
        encoder.encode_wrist([f.wrist[a] for f in frames for a in ARMS])
        encode_s = (time.perf_counter() - t0) / len(frames)

        torch.manual_seed(0)
        model = LatentDynamics(cfg)
        opt = torch.optim.Adam(model.parameters(), lr=1e-4)
        B, L, C, g = batch_size, cfg.L, cfg.channels, cfg.grid
        b_hist, zw = torch.randn(B, L, C, g, g), torch.randn(B, L, C, g, g)
        states = torch.randn(B, cfg.n_states, cfg.state_dim)
        actions = torch.randn(B, cfg.n_actions, cfg.action_dim)
        z = torch.randn(B, C, g, g)

        def step() -> None:
            mu, log_sigma = model(b_hist, zw, states, actions)
            loss = (((z - mu) * torch.exp(-log_sigma)) ** 2 + log_sigma).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()

        step()  # warm-up
        n = 3
        t0 = time.perf_counter()
        for _ in range(n):
            step()
        step_s = (time.perf_counter() - t0) / (n * B)
        with torch.inference_mode():
            t0 = time.perf_counter()
            model(b_hist, zw, states, actions)
            eval_s = (time.perf_counter() - t0) / B
    _RATES[key] = {
        "encode_s_per_tick": encode_s,
        "train_s_per_window": step_s,
        "eval_s_per_window": eval_s,
    }
    return _RATES[key]


def _cache_bytes_per_tick(channels: int, grid: int) -> int:
    """A :class:`~monitor.training.CacheEntry` tick on disk: float16 latents of the top view and
    both wrists, q / tau / action (2×7 float32 each), chunk_step, seq, t, valid and the two
    policy ids (a few characters each)."""
    return 3 * channels * grid * grid * 2 + 3 * 2 * 7 * 4 + 2 * 4 + 8 + 8 + 1 + 2 * 16 * 4


def estimate(
    train_dir: Path | str,
    *,
    parent: Path | str,
    mode: str = "finetune",
    epochs: int | None = None,
    lr: float | None = None,
    cache_dir: Path | str | None = None,
    threads: int = 1,
) -> dict[str, Any]:
    """What :func:`retrain` of ``parent`` on ``train_dir`` will cost, before it starts.

    Counts are the data's: recorded frames, monitor ticks (every ``stride``-th frame: each
    encodes the top view and both wrists) of each episode and those of episodes the latent
    cache lacks, windows per arm (each tick with a full history: ticks less
    the history span per episode, split into train / validation episodes as the fit splits
    them) and the bytes the cache grows by. Seconds are measured: a few real frames of the first
    episode encoded and a few F_θ Adam steps timed here with ``threads`` torch threads, scaled
    to the counts (both arms; validation each epoch and the residual pass after). A job runs
    niced beside the live cell, so it may take longer than this when the cell is busy."""
    from monitor.encoders import make_monitor_encoder
    from monitor.patch import PatchMonitor
    from monitor.training import LatentCache, split_episodes

    train_dir = Path(train_dir)
    ds = Dataset.open(train_dir)
    mon = PatchMonitor.from_checkpoint(Path(parent))
    tc = _training(mon, mode, epochs, lr)
    cfg = tc.dynamics
    paths = sorted(e["path"] for e in ds.entries("train"))
    if not paths:
        raise DatasetError(f"{train_dir} has no episode in split 'train'")
    weights = Path(mon.config.encoder_weights) if mon.config.encoder_weights else None
    encoder = make_monitor_encoder(mon.config.encoder, weights=weights)
    cache = LatentCache(cache_dir or train_dir / ".latent_cache", encoder, stride=tc.stride)
    span = max(cfg.L, cfg.n_states - 1, cfg.n_actions - 1)
    frames, ticks, windows, missing = {}, {}, {}, {}
    for p in paths:
        full = train_dir / p
        frames[p] = _readable(full, f"episode {p}").n_frames
        n = -(-frames[p] // tc.stride)
        ticks[p], windows[p] = n, max(0, n - span)
        missing[p] = not (cache.entry_dir(full) / "meta.json").is_file()
    train_eps, val_eps = split_episodes(paths, tc.val_fraction, tc.seed)
    n_train = sum(windows[p] for p in train_eps)
    n_val = sum(windows[p] for p in val_eps)
    to_encode = sum(ticks[p] for p in paths if missing[p])
    rates = measure_rates(encoder, train_dir / paths[0], cfg, tc.batch_size, threads)
    arms = len(mon.models)
    encode_s = to_encode * rates["encode_s_per_tick"]
    train_s = (
        arms
        * tc.epochs
        * (n_train * rates["train_s_per_window"] + n_val * rates["eval_s_per_window"])
    )
    train_s += arms * (n_train + n_val) * rates["eval_s_per_window"]  # the residual pass
    per_tick = _cache_bytes_per_tick(cfg.channels, cfg.grid)
    return {
        "mode": mode,
        "epochs": tc.epochs,
        "lr": tc.lr,
        "stride": tc.stride,
        "episodes": len(paths),
        "episodes_cached": sum(not m for m in missing.values()),
        "frames": sum(frames.values()),
        "ticks": sum(ticks.values()),
        "ticks_to_encode": to_encode,
        "windows_per_arm": n_train + n_val,
        "train_windows_per_arm": n_train,
        "val_windows_per_arm": n_val,
        "cache_bytes_new": to_encode * per_tick,
        "cache_bytes_total": sum(ticks.values()) * per_tick,
        "seconds": round(encode_s + train_s, 2),
        "seconds_by_stage": {"encode": round(encode_s, 2), "train": round(train_s, 2)},
        "measured": {
            **{k: float(f"{v:.3g}") for k, v in rates.items()},
            "threads": threads,
            "how": (
                f"{tc.batch_size}-window F_θ steps and real frames of {paths[0]} timed on this "
                "machine, scaled to the counts"
            ),
        },
    }


# --------------------------------------------------------------------------- retrain


def retrain(
    parent_ckpt: Path | str,
    train_dir: Path | str,
    out: Path | str,
    *,
    mode: str = "finetune",
    epochs: int | None = None,
    lr: float | None = None,
    progress: ProgressFn | None = None,
    cancelled: Callable[[], bool] | None = None,
    resume: bool = False,
    cache_dir: Path | str | None = None,
    threads: int = 1,
) -> tuple[Any, dict[str, Any]]:
    """Fit PATCH on ``train_dir`` (e.g. :func:`train_set`'s) with the settings of the
    checkpoint ``parent_ckpt`` and write ``out``; returns (monitor, summary).

    ``mode``: ``finetune`` (F_θ from the parent's weights; default :data:`DEFAULT_EPOCHS` and
    :data:`DEFAULT_LR`) or ``scratch``. The parent's stall / contact gate is kept (the
    checkpoint notes the one the new data would give). ``progress``, ``cancelled``: as
    :func:`~monitor.training.train_dynamics` takes them (a cancel raises
    :class:`~monitor.training.TrainingCancelled`); ``resume`` continues the fit of the same
    ``out`` from its last finished epoch."""
    from monitor.patch import PatchMonitor, fit_patch

    parent_ckpt = Path(parent_ckpt)
    parent = PatchMonitor.from_checkpoint(parent_ckpt)
    tc = _training(parent, mode, epochs, lr)
    gate = parent.config.latch.effort_gate
    monitor, summary = fit_patch(
        train_dir,
        out,
        config=parent.config,
        training=tc,
        effort_gate=gate if gate is not None and math.isfinite(gate) and gate > 0 else None,
        cache_dir=Path(cache_dir) if cache_dir is not None else None,
        resume=resume,
        progress=False,
        threads=threads,
        init_from=parent_ckpt if mode == "finetune" else None,
        on_progress=progress,
        cancelled=cancelled,
    )
    summary = {
        **summary,
        "mode": mode,
        "parent": str(parent_ckpt),
        "epochs": tc.epochs,
        "lr": tc.lr,
        "val_nll": {
            arm: [a["initial_val_nll"], a["history"][-1]["val_nll"] if a["history"] else None]
            for arm, a in summary["arms"].items()
        },
    }
    monitor.extra = {**monitor.extra, "train_summary": summary}
    monitor.save(Path(out))
    return monitor, summary


__all__ = [
    "DEFAULT_EPOCHS",
    "DEFAULT_LR",
    "MODES",
    "estimate",
    "measure_rates",
    "retrain",
    "train_set",
]
