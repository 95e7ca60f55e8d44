"""Benchmarks of the simulated cell (scripts that print figures; not tests).

- ``policy_success``: clean-episode success rate of each arm's policy over N randomised
  episodes (the scripted experts' target: ≥ 95 % of 30). By default the scripted experts run
  without rendering; given a ``policies`` factory (e.g. the learned ACT policies of
  ``policies.act.sim``, built by the backend) the cameras render and every policy that sees
  them gets its arm's images (``observe``) before each step, as the executor does.
- ``frame_speed``: frames per second of wall time generating frames with all three cameras
  rendered (physics + 3 renders + fisheye remap), optionally including MCAP recording.
"""

from __future__ import annotations

import platform
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

from drivers.sim.dataset import record_episode
from drivers.sim.episode import EpisodeConfig, run_episode
from drivers.sim.sim_cell import SimCell
from patchmon.policy import ChunkPolicy, observe_images

PolicyBuilder = Callable[[SimCell], Mapping[str, ChunkPolicy]]
"""Builds an episode's policies beside a connected cell, reset at its arms' states (a plain
callable; :class:`drivers.sim.episode.PolicyFactory` is the picklable, kind-tagged one that
recordings and datasets use)."""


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
    policies: PolicyBuilder | None = None,
    task: str = "both",
) -> SuccessReport:
    """Clean (C1) success per arm with a task over episodes ``seed0 … seed0 + n - 1``;
    ``policies``: who acts (default: the scripted experts); ``task``: which tasks run."""
    t0 = time.perf_counter()
    arms = EpisodeConfig(task=task, seconds=seconds).active_arms
    succ = {arm: 0 for arm in arms}
    fails: dict[str, list[int]] = {arm: [] for arm in arms}
    for i in range(n):
        cfg = EpisodeConfig(
            task=task, scenario="C1", seed=seed0 + i, seconds=seconds, render=policies is not None
        )
        success = run_episode(cfg).success if policies is None else _clean_episode(cfg, policies)
        for arm in succ:
            if success.get(arm):
                succ[arm] += 1
            else:
                fails[arm].append(cfg.seed)
        if progress:
            progress(i + 1, n)
    return SuccessReport(n, succ, fails, time.perf_counter() - t0)


def _clean_episode(cfg: EpisodeConfig, policies: PolicyBuilder) -> dict[str, bool]:
    """One rendered episode with the factory's policies; success per arm at its end."""
    with SimCell(cfg) as sim:
        pols = policies(sim)
        for _ in range(sim.n_frames):
            obs = sim.read()
            observe_images(pols, obs)
            ctx = {arm: pol.step(obs.arms[arm]) for arm, pol in pols.items()}
            sim.prepare_scenario(pols)
            sim.send({arm: c.chunk[c.chunk_step] for arm, c in ctx.items()})
        return sim.success()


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
