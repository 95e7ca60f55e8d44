"""``patchmon bench speed``: where PATCH's per-frame time goes on this CPU (a benchmark)."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch

from monitor.dynamics import DynamicsConfig, LatentDynamics
from monitor.patch import Calibration, PatchConfig, PatchMonitor
from patchmon.cell import load_cell
from patchmon.contracts import ARMS

STAGES = ("encode", "dynamics", "geometry", "evidence")


def _frames(n: int):
    from drivers.sim.cell import EpisodeConfig, run_episode

    frames = []
    run_episode(
        EpisodeConfig(scenario="C4", seed=3, seconds=n / 30.0 + 0.1), lambda f, t: frames.append(f)
    )
    return frames[:n]


def time_monitor(mon: PatchMonitor, frames, warmup: int = 5) -> dict[str, float]:
    """Mean milliseconds per monitor tick (both arms) per stage, and in total."""
    mon.reset()
    for f in frames[:warmup]:
        mon.step(f)
    mon.timings.clear()
    t0 = time.perf_counter()
    for f in frames[warmup:]:
        mon.step(f)
    total = time.perf_counter() - t0
    n = len(frames) - warmup
    out = {k: 1e3 * mon.timings.get(k, 0.0) / n for k in STAGES}
    out["total"] = 1e3 * total / n
    return out


def speed_report(frames: int = 40, ckpt: Path | None = None) -> list[str]:
    from drivers.sim.bench import machine
    from monitor.encoders import make_encoder

    torch.set_num_threads(2)
    cell = load_cell()
    fr = _frames(frames + 5)
    enc = make_encoder("effnet")
    lines = [f"machine: {machine()}, torch threads {torch.get_num_threads()}"]
    lines.append(f"{'model':<34}" + "".join(f"{s:>10}" for s in (*STAGES, "total", "Hz")))
    rows = [
        ("paper dynamics (256 wide, 4 res)", DynamicsConfig.paper()),
        ("light dynamics (128 wide, 2 res)", DynamicsConfig.light()),
    ]
    mons = []
    for name, dc in rows:
        models = {arm: LatentDynamics(dc) for arm in ARMS}
        cal = {arm: Calibration(1.0, 0.5) for arm in ARMS}
        mons.append((name, PatchMonitor(cell, PatchConfig(), enc, models, cal)))
    if ckpt is not None:
        mons.append((f"checkpoint {Path(ckpt).name}", PatchMonitor.from_checkpoint(ckpt)))
    for name, mon in mons:
        t = time_monitor(mon, fr)
        lines.append(
            f"{name:<34}"
            + "".join(f"{t[s]:>10.1f}" for s in (*STAGES, "total"))
            + f"{1e3 / t['total']:>10.1f}"
        )
    lines.append("(ms per monitor tick, both arms; encode = top + 2 wrist images in one batch)")
    return lines


__all__ = ["speed_report", "time_monitor", "np"]
