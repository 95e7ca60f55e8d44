"""``patchmon bench speed``: where a monitor's per-tick time goes on this CPU (a benchmark).

Frames come from the caller (a recording, or a short simulated episode the CLI records), so
this module needs no simulator. Any :class:`~monitor.base.Monitor` can be timed; PATCH also
reports its stages (encode / dynamics / corridor + S / evidence + latch).
"""

from __future__ import annotations

import os
import platform
import time
from collections.abc import Sequence
from pathlib import Path

import torch

from monitor.base import Monitor
from monitor.dynamics import DynamicsConfig, LatentDynamics
from monitor.encoders import make_encoder
from monitor.patch import Calibration, PatchConfig, PatchMonitor
from patchmon.cell import CellConfig
from patchmon.contracts import ARMS, Frame
from patchmon.recording import RecordingError, RecordingReader

STAGES = ("encode", "dynamics", "geometry", "evidence")


def machine() -> str:
    """A one-line description of this machine (for benchmark reports)."""
    cpu = platform.processor() or platform.machine()
    return f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}"


def frames_from_recording(path: Path, n: int, stride: int = 1) -> list[Frame]:
    """The first ``n`` monitor frames (every ``stride``-th recorded frame) of a recording."""
    out: list[Frame] = []
    for rf in RecordingReader(path).frames(every=stride):
        out.append(rf.frame)
        if len(out) >= n:
            break
    if not out:
        raise RecordingError(f"{path} has no intact frame to time the monitor on")
    return out


def time_monitor(mon: Monitor, frames: Sequence[Frame], warmup: int = 5) -> dict[str, float]:
    """Mean milliseconds per monitor tick (both arms) in total and, where the monitor records
    them (PATCH's ``timings``), per stage."""
    if len(frames) <= warmup:
        raise ValueError(f"need more than {warmup} frames to time a monitor, got {len(frames)}")
    mon.reset()
    for f in frames[:warmup]:
        mon.step(f)
    timings = getattr(mon, "timings", None)
    if timings is not None:
        timings.clear()
    t0 = time.perf_counter()
    for f in frames[warmup:]:
        mon.step(f)
    total = time.perf_counter() - t0
    n = len(frames) - warmup
    out = {k: 1e3 * timings.get(k, 0.0) / n for k in STAGES} if timings is not None else {}
    out["total"] = 1e3 * total / n
    return out


def untrained_patch(cell: CellConfig, dynamics: DynamicsConfig) -> PatchMonitor:
    """A PATCH monitor with randomly initialised F_θ (same cost as a trained one)."""
    models = {arm: LatentDynamics(dynamics) for arm in ARMS}
    cal = {arm: Calibration(1.0, 0.5) for arm in ARMS}
    return PatchMonitor(cell, PatchConfig(), make_encoder("effnet"), models, cal)


def speed_report(
    frames: Sequence[Frame],
    cell: CellConfig,
    *,
    ckpt: Path | None = None,
    monitors: Sequence[tuple[str, Monitor]] = (),
    threads: int = 2,
) -> list[str]:
    """Lines of a per-stage timing table for the paper-sized and light PATCH, the checkpoint
    ``ckpt`` and any other ``monitors``, on ``frames``."""
    torch.set_num_threads(threads)
    lines = [f"machine: {machine()}, torch threads {torch.get_num_threads()}"]
    lines.append(f"{'model':<34}" + "".join(f"{s:>10}" for s in (*STAGES, "total", "Hz")))
    mons: list[tuple[str, Monitor]] = [
        ("paper dynamics (256 wide, 4 res)", untrained_patch(cell, DynamicsConfig.paper())),
        ("light dynamics (128 wide, 2 res)", untrained_patch(cell, DynamicsConfig.light())),
    ]
    if ckpt is not None:
        mons.append((f"checkpoint {Path(ckpt).name}", PatchMonitor.from_checkpoint(ckpt)))
    mons.extend(monitors)
    for name, mon in mons:
        t = time_monitor(mon, frames)
        lines.append(
            f"{name:<34}"
            + "".join(f"{t[s]:>10.1f}" if s in t else f"{'-':>10}" for s in (*STAGES, "total"))
            + f"{1e3 / t['total']:>10.1f}"
        )
    lines.append("(ms per monitor tick, both arms; encode = top + 2 wrist images in one batch)")
    return lines


__all__ = ["frames_from_recording", "machine", "speed_report", "time_monitor", "untrained_patch"]
