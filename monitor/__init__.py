"""PATCH and the baselines, behind one monitor interface (:class:`Monitor`).

    from monitor import load_monitor, make_monitor
    mon = make_monitor("patch")          # the shipped checkpoint for the simulated cell
    mon.reset(); signals = mon.step(frame)   # {arm: InterventionSignal}

Public names are re-exported here; the modules hold the implementation (``equations`` the
paper's formulas, ``geometry`` corridor and self-motion, ``encoders``, ``dynamics``,
``training`` the fitting (:func:`fit_patch` its entry), ``features`` the shared per-tick
features).
"""

from __future__ import annotations

from pathlib import Path

from monitor.base import (
    Monitor,
    MonitorError,
    MonitorSpec,
    NullMonitor,
    load_monitor,
    signal_row,
)
from monitor.baselines import BASELINES, RNDA, Baseline, FIPERStyle, PCAKMeans
from monitor.patch import PatchConfig, PatchMonitor, fit_patch
from monitor.replay import ReplayResult, evidence_trace, replay
from monitor.training import DYNAMICS_PRESETS, TrainingConfig
from patchmon.cell import CellConfig
from patchmon.errors import ConfigError

DEFAULT_CHECKPOINT = Path(__file__).resolve().parent / "checkpoints" / "patch_sim_default.pt"
"""The PATCH checkpoint shipped for the simulated cell."""

MONITOR_NAMES: tuple[str, ...] = ("patch", *BASELINES, "none")


def make_monitor(
    name: str, *, checkpoint: Path | str | None = None, cell: CellConfig | None = None
) -> Monitor:
    """A ready monitor by name: ``patch`` (``checkpoint``, default the shipped one), a fitted
    baseline (``pca-kmeans``, ``rnd-a``, ``fiper``: its ``checkpoint`` is required) or
    ``none``."""
    if name == "none":
        return NullMonitor(cell)
    if name == "patch":
        return PatchMonitor.from_checkpoint(Path(checkpoint or DEFAULT_CHECKPOINT), cell)
    if name in BASELINES:
        if checkpoint is None:
            raise ConfigError(
                f"monitor {name!r} needs a fitted checkpoint (fit it with `patchmon bench "
                "offline` or Monitor.fit, then save it)"
            )
        mon = load_monitor(checkpoint)
        if mon.name != name:
            raise ConfigError(f"{checkpoint} holds monitor {mon.name!r}, not {name!r}")
        if cell is not None:
            mon.cell = cell
        return mon
    raise ConfigError(f"unknown monitor {name!r}; choose one of {', '.join(MONITOR_NAMES)}")


__all__ = [
    "BASELINES",
    "DEFAULT_CHECKPOINT",
    "DYNAMICS_PRESETS",
    "MONITOR_NAMES",
    "RNDA",
    "Baseline",
    "FIPERStyle",
    "Monitor",
    "MonitorError",
    "MonitorSpec",
    "NullMonitor",
    "PCAKMeans",
    "PatchConfig",
    "PatchMonitor",
    "ReplayResult",
    "TrainingConfig",
    "evidence_trace",
    "fit_patch",
    "load_monitor",
    "make_monitor",
    "replay",
    "signal_row",
]
