"""Fitting PATCH on D_train: latent dynamics per arm, then the residual calibration (η, s_η).

``fit_patch`` is what ``patchmon train`` runs. It uses the ``train`` split only and no labels:
F_θ is fitted per arm (:func:`monitor.training.train_dynamics`, resumable, latents cached),
η is the p99.5 of the training residuals and s_η the validation residual scale
(:func:`monitor.equations.calibrate`); everything goes into one PATCH checkpoint with the
encoder spec and the monitor configuration.
"""

from __future__ import annotations

import logging
import time
from dataclasses import replace
from pathlib import Path

from monitor.dynamics import DynamicsConfig
from monitor.equations import calibrate
from monitor.patch import Calibration, PatchConfig, PatchMonitor
from monitor.training import load_dynamics, train_dynamics
from patchmon.cell import CellConfig
from patchmon.contracts import ARMS

log = logging.getLogger(__name__)

DYNAMICS_PRESETS = {"light": DynamicsConfig.light, "paper": DynamicsConfig.paper}


def fit_patch(
    data_dir: Path,
    out: Path,
    *,
    config: PatchConfig | None = None,
    dynamics: str | DynamicsConfig = "light",
    epochs: int = 8,
    batch_size: int = 32,
    lr: float = 1e-3,
    stride: int = 2,
    seed: int = 0,
    resume: bool = False,
    max_episodes: int | None = None,
    cache_dir: Path | None = None,
    progress: bool = True,
    threads: int | None = None,
) -> tuple[PatchMonitor, dict]:
    """Train and calibrate PATCH; write the checkpoint ``out``; return (monitor, summary)."""
    from monitor.encoders import make_encoder
    from patchmon.dataset import load_manifest

    t0 = time.perf_counter()
    data_dir, out = Path(data_dir), Path(out)
    manifest = load_manifest(data_dir)
    cell = CellConfig.from_dict(manifest["cell"])
    cfg = config or PatchConfig()
    dyn = DYNAMICS_PRESETS[dynamics]() if isinstance(dynamics, str) else dynamics
    work = out.with_name(out.stem + ".work")
    work.mkdir(parents=True, exist_ok=True)
    models, calibration, summaries = {}, {}, {}
    for arm in ARMS:
        s = train_dynamics(
            data_dir,
            work / f"dynamics.{arm}.pt",
            arm=arm,
            config=dyn,
            encoder_name=cfg.encoder,
            encoder_weights=Path(cfg.encoder_weights) if cfg.encoder_weights else None,
            epochs=epochs,
            batch_size=batch_size,
            lr=lr,
            seed=seed,
            resume=resume,
            cache_dir=cache_dir,
            stride=stride,
            max_episodes=max_episodes,
            progress=progress,
            threads=threads,
        )
        model, _ = load_dynamics(work / f"dynamics.{arm}.pt", arm)
        eta, s_eta = calibrate(s.train_residuals, s.val_residuals, percentile=cfg.percentile)
        models[arm] = model
        calibration[arm] = Calibration(eta, s_eta)
        summaries[arm] = {
            "epochs": s.epochs,
            "history": s.history,
            "initial_val_nll": s.initial_val_nll,
            "n_train_windows": s.n_train_windows,
            "n_val_windows": s.n_val_windows,
            "eta": eta,
            "s_eta": s_eta,
            "frames_encoded": s.frames_encoded,
            "wall_seconds": s.wall_seconds,
        }
    encoder = make_encoder(
        cfg.encoder, weights=Path(cfg.encoder_weights) if cfg.encoder_weights else None
    )
    cfg = replace(cfg, stride=stride, rate_hz=cell.rate_hz / stride)
    monitor = PatchMonitor(cell, cfg, encoder, models, calibration)
    summary = {
        "data": str(data_dir),
        "dynamics": dyn.to_dict(),
        "stride": stride,
        "arms": summaries,
        "wall_seconds": time.perf_counter() - t0,
    }
    monitor.save(out, extra={"train_summary": summary})
    return monitor, summary
