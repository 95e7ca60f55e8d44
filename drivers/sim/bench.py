"""Benchmarks of the simulated cell (scripts that print figures; not tests).

- ``policy_success``: clean-episode success rate of each scripted policy over N randomised
  episodes (the issue asks for >= 95% of 30).
- ``frame_speed``: frames per second of wall time generating frames with all three cameras
  rendered (physics + 3 renders + fisheye remap), optionally including MCAP recording.
"""

from __future__ import annotations

import platform
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from drivers.sim.dataset import record_episode
from drivers.sim.episode import EpisodeConfig, run_episode


@dataclass
class SuccessReport:
    n: int
    successes: dict[str, int]
    failures: dict[str, list[int]] = field(default_factory=dict)
    wall_seconds: float = 0.0

    def rate(self, arm: str) -> float:
        return self.successes[arm] / self.n if self.n else float("nan")


def policy_success(
    n: int = 30,
    seed0: int = 0,
    seconds: float = 13.0,
    progress: Callable[[int, int], None] | None = None,
) -> SuccessReport:
    t0 = time.perf_counter()
    succ = {"left": 0, "right": 0}
    fails: dict[str, list[int]] = {"left": [], "right": []}
    for i in range(n):
        seed = seed0 + i
        r = run_episode(EpisodeConfig(scenario="C1", seed=seed, seconds=seconds, render=False))
        for arm in succ:
            if r.success.get(arm):
                succ[arm] += 1
            else:
                fails[arm].append(seed)
        if progress:
            progress(i + 1, n)
    return SuccessReport(n, succ, fails, time.perf_counter() - t0)


@dataclass
class SpeedReport:
    frames: int
    wall_seconds: float
    record: bool
    image_format: str

    @property
    def fps(self) -> float:
        return self.frames / self.wall_seconds


def frame_speed(
    seconds: float = 10.0, seed: int = 0, record: bool = False, image_format: str = "jpeg"
) -> SpeedReport:
    """Wall-clock frame rate of one rendered C1 episode (optionally written to MCAP)."""
    import tempfile
    from pathlib import Path

    cfg = EpisodeConfig(scenario="C1", seed=seed, seconds=seconds, render=True)
    t0 = time.perf_counter()
    if record:
        with tempfile.TemporaryDirectory() as d:
            r = record_episode(cfg, Path(d) / "speed.mcap", image_format=image_format)
    else:
        r = run_episode(cfg)
    return SpeedReport(r.n_frames, time.perf_counter() - t0, record, image_format)


def machine() -> str:
    import os

    cpu = platform.processor() or platform.machine()
    return f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}"
