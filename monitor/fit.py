"""Fitting PATCH on D_train: latent dynamics per arm, then the residual calibration (η, s_η).

:func:`train_patch` uses the ``train`` split only and no labels: F_θ is fitted per arm
(:func:`monitor.training.train_dynamics`, resumable, latents cached), η is the p99.5 of the
training residuals and s_η the validation residual scale (:func:`monitor.equations.calibrate`);
the largest effort either arm shows on D_train is kept too (the monitor's stall gate is set
from it).
It returns the fitted parts; :func:`monitor.patch.fit_patch` (what ``patchmon train`` runs)
and :meth:`monitor.patch.PatchMonitor.fit` put them into a monitor and its checkpoint. This
module knows nothing of the monitor class, so the two never import each other.
"""

from __future__ import annotations

import logging
import math
import shutil
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from monitor.dynamics import DynamicsConfig, LatentDynamics
from monitor.encoders import DenseEncoder, make_monitor_encoder
from monitor.equations import calibrate
from monitor.training import load_dynamics, train_dynamics
from patchmon.cell import CellConfig
from patchmon.contracts import ARMS
from patchmon.dataset import Dataset, as_dataset
from patchmon.settings import DEFAULTS

log = logging.getLogger(__name__)

DYNAMICS_PRESETS = {"light": DynamicsConfig.light, "paper": DynamicsConfig.paper}


@dataclass
class FitResult:
    """What :func:`train_patch` fitted: the encoder, F_θ and (η, s_η) per arm, the cell and
    stride of the data, and a summary. ``work_dir`` holds the per-arm training checkpoints
    (kept for ``resume`` until :meth:`cleanup`)."""

    cell: CellConfig
    encoder: DenseEncoder
    models: dict[str, LatentDynamics]
    calibration: dict[str, tuple[float, float]]
    dyn_config: DynamicsConfig
    stride: int
    summary: dict[str, Any]
    work_dir: Path
    effort_max: float = float("nan")
    """The largest effort measure of either arm on D_train (N·m; NaN: none seen)."""

    def cleanup(self) -> None:
        """Remove the per-arm training checkpoints (after the monitor is saved)."""
        shutil.rmtree(self.work_dir, ignore_errors=True)


def train_patch(
    dataset: Dataset | Path | str,
    *,
    encoder: str = "effnet",
    encoder_weights: str | Path | None = None,
    percentile: float = 99.5,
    dynamics: DynamicsConfig | None = None,
    epochs: int = 8,
    batch_size: int = 32,
    lr: float = 1e-3,
    stride: int = DEFAULTS.monitor_stride,
    seed: int = 0,
    resume: bool = False,
    max_episodes: int | None = None,
    cache_dir: Path | None = None,
    progress: bool = True,
    threads: int | None = None,
    work_dir: Path | None = None,
) -> FitResult:
    """Fit F_θ per arm on D_train and calibrate (η, s_η); see the module docstring."""
    t0 = time.perf_counter()
    ds = as_dataset(dataset)
    cell = ds.cell
    dyn = dynamics or DynamicsConfig.light()
    work = Path(work_dir) if work_dir else Path(tempfile.mkdtemp(prefix="patch-fit-"))
    work.mkdir(parents=True, exist_ok=True)
    weights = Path(encoder_weights) if encoder_weights else None
    models, calibration, summaries = {}, {}, {}
    for arm in ARMS:
        s = train_dynamics(
            ds.root,
            work / f"dynamics.{arm}.pt",
            arm=arm,
            config=dyn,
            encoder_name=encoder,
            encoder_weights=weights,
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
        eta, s_eta = calibrate(s.train_residuals, s.val_residuals, percentile=percentile)
        models[arm] = model
        calibration[arm] = (eta, s_eta)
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
            "effort_max": s.effort_max,
        }
    enc = make_monitor_encoder(encoder, weights=weights)
    summary = {
        "data": str(ds.root),
        "dynamics": dyn.to_dict(),
        "stride": stride,
        "arms": summaries,
        "wall_seconds": time.perf_counter() - t0,
    }
    peaks = [v["effort_max"] for v in summaries.values() if math.isfinite(v["effort_max"])]
    effort = max(peaks) if peaks else float("nan")
    summary["effort_max"] = effort
    return FitResult(cell, enc, models, calibration, dyn, stride, summary, work, effort)


__all__ = ["DYNAMICS_PRESETS", "FitResult", "train_patch"]
