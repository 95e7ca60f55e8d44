"""SimCell: the simulated two-Piper cell as a driver, plus its scripted policies and scenario.

One :class:`EpisodeConfig` fully determines an episode (same seed → same episode). The cell
produces the same streams as the real rig: top image, one fisheye wrist image per arm, q, τ
and gripper effort per arm at 30 Hz of sim time; it also owns the episode's scripted
policies (``policies``) and the ground truth the scenario reports (``truth``).

``run_episode`` is the autopilot loop used by ``patchmon sim record`` and the dataset builder:
read → policies step → (record) → send. The live executor (router issue) replaces the
autopilot with monitor + router in that loop.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field

import numpy as np

from drivers.base import Cell, Observation, register_driver
from drivers.sim.appearance import APPEARANCES, make_appearance
from drivers.sim.policies import ScriptedChunkPolicy
from drivers.sim.scenarios import SCENARIOS, Scenario
from drivers.sim.scene import SceneSpec
from drivers.sim.tasks import TASK_ARM, TASK_CLASSES, apply_placement, random_placement
from drivers.sim.world import SimWorld
from patchmon.cell import DEFAULT_CELL, CellConfig, load_cell
from patchmon.contracts import ARMS, Frame, FrameTruth, PolicyContext
from patchmon.policy import HoldPolicy

log = logging.getLogger(__name__)

TASK_CHOICES = ("towel", "cup_rack", "both")


@dataclass
class EpisodeConfig:
    task: str = "both"
    scenario: str = "C1"
    seed: int = 0
    seconds: float = 13.0
    appearance: str = "train"
    target_arm: str | None = None
    variant: str | None = None
    render: bool = True
    cell_path: str = str(DEFAULT_CELL)
    replan_every: int = 10
    n_samples: int = 4

    def __post_init__(self) -> None:
        if self.task not in TASK_CHOICES:
            raise ValueError(f"task must be one of {TASK_CHOICES}, got {self.task!r}")
        if self.scenario not in SCENARIOS:
            raise ValueError(f"scenario must be one of {SCENARIOS}, got {self.scenario!r}")
        if self.appearance not in APPEARANCES:
            raise ValueError(f"appearance must be one of {APPEARANCES}, got {self.appearance!r}")
        if self.scenario == "rack" and self.task == "towel":
            raise ValueError("the 'rack' scenario needs the cup_rack task (task cup_rack or both)")
        if not self.seconds > 0:
            raise ValueError("seconds must be positive")

    @property
    def tasks(self) -> tuple[str, ...]:
        return ("cup_rack", "towel") if self.task == "both" else (self.task,)


class SimCell(Cell):
    """The simulated cell for one episode."""

    def __init__(self, cfg: EpisodeConfig, cell: CellConfig | None = None) -> None:
        self.cfg = cfg
        self.cell = cell or load_cell(cfg.cell_path)
        rng = np.random.default_rng(cfg.seed)
        self._rng_scene, self._rng_task, self._rng_scen = (
            np.random.default_rng(s) for s in rng.integers(0, 2**31, 3)
        )
        spec = SceneSpec(self.cell, appearance=make_appearance(cfg.appearance, self._rng_scene))
        apply_placement(spec, random_placement(self._rng_scene))
        active = tuple(TASK_ARM[t] for t in cfg.tasks)
        self.scenario = Scenario(
            cfg.scenario,
            self._rng_scen,
            appearance=cfg.appearance,
            target_arm=cfg.target_arm,
            variant=cfg.variant,
            active_arms=active,
        )
        self.scenario.add_bodies(spec)
        self.world = SimWorld(spec, render=cfg.render)
        for arm in ARMS:
            self.world.set_arm_q(arm, self.cell.arms[arm].home_q)
        self.kins = {arm: self.cell.arms[arm].kinematics() for arm in ARMS}
        self.top_camera = self.cell.top_camera()
        self.seq = 0
        # let objects settle on the table before the clock starts
        for _ in range(6):
            self.world.step_frame()
        self.world.data.time = 0.0
        self.tasks = {TASK_ARM[t]: TASK_CLASSES[t](self.world, self._rng_task) for t in cfg.tasks}
        self.policies: dict[str, ScriptedChunkPolicy | HoldPolicy] = {}
        for arm in ARMS:
            task = self.tasks.get(arm)
            if task is None:
                self.policies[arm] = HoldPolicy(arm, self.cell.arms[arm].home_q)
            else:
                self.policies[arm] = ScriptedChunkPolicy(
                    arm,
                    task.policy_id,
                    task.segments,
                    self.kins[arm],
                    rate_hz=self.cell.rate_hz,
                    replan_every=cfg.replan_every,
                    n_samples=cfg.n_samples,
                    seed=int(self._rng_task.integers(2**31)),
                )
            self.policies[arm].reset(self.world.arm_state(arm))
        self._scenario_ready = False
        self._success_time: dict[str, float | None] = {arm: None for arm in self.tasks}

    # ------------------------------------------------------------------ driver API
    def read(self) -> Observation:
        w = self.world
        render = self.cfg.render
        return Observation(
            seq=self.seq,
            t=w.time,
            top=w.render_top() if render else None,
            wrist={arm: (w.render_wrist(arm) if render else None) for arm in ARMS},
            arms={arm: w.arm_state(arm) for arm in ARMS},
        )

    def send(self, actions: Mapping[str, np.ndarray]) -> None:
        for arm, a in actions.items():
            self.world.command(arm, a)
        if self._scenario_ready:
            self.scenario.update(self.world.time)
        self.world.update_pinch()
        self.world.step_frame()
        self.seq += 1
        for arm, task in self.tasks.items():
            if self._success_time[arm] is None and task.success():
                self._success_time[arm] = self.world.time

    def disconnect(self) -> None:
        self.world.close()

    # ------------------------------------------------------------------ episode helpers
    def prepare_scenario(self) -> None:
        """Plan the disturbance once the policies have planned (after their first step)."""
        if not self._scenario_ready:
            pols = {a: p for a, p in self.policies.items() if isinstance(p, ScriptedChunkPolicy)}
            self.scenario.setup(self.world, pols, self.kins)
            self._scenario_ready = True

    def phases(self) -> dict[str, str]:
        return {
            a: (p.phase if isinstance(p, ScriptedChunkPolicy) else "idle")
            for a, p in self.policies.items()
        }

    def success(self) -> dict[str, bool]:
        """Task success right now (physical state), per arm with a task."""
        return {arm: task.success() for arm, task in self.tasks.items()}

    def truth(self, contexts: Mapping[str, PolicyContext]) -> FrameTruth:
        return self.scenario.truth(
            self.world.time,
            dict(contexts),
            self.phases(),
            self.success(),
            self.top_camera,
            self.cell.corridor_tolerance,
        )

    @property
    def all_done(self) -> bool:
        return all(p.done for p in self.policies.values())


register_driver("sim")(SimCell)


@dataclass
class EpisodeResult:
    config: dict
    n_frames: int
    sim_seconds: float
    wall_seconds: float
    success: dict[str, bool]
    scenario: dict
    policy_stats: dict[str, dict] = field(default_factory=dict)
    ever_in_corridor: dict[str, bool] = field(default_factory=dict)

    @property
    def fps(self) -> float:
        return self.n_frames / self.wall_seconds if self.wall_seconds > 0 else float("nan")


FrameSink = Callable[[Frame, FrameTruth], None]


def run_episode(
    cfg: EpisodeConfig,
    sink: FrameSink | None = None,
    *,
    stop_when_done: bool = False,
    progress: Callable[[int, int], None] | None = None,
) -> EpisodeResult:
    """Run one autopilot episode; every frame (and its ground truth) goes to ``sink``."""
    t_wall = time.perf_counter()
    n_total = int(round(cfg.seconds * 30.0))
    ever = {arm: False for arm in ARMS}
    with SimCell(cfg) as sim:
        n_total = int(round(cfg.seconds * sim.cell.rate_hz))
        done_at = None
        for k in range(n_total):
            obs = sim.read()
            ctx = {arm: sim.policies[arm].step(obs.arms[arm]) for arm in ARMS}
            sim.prepare_scenario()
            frame = Frame(obs.seq, obs.t, obs.top, obs.wrist, obs.arms, ctx)
            truth = sim.truth(ctx)
            for arm in ARMS:
                ever[arm] |= truth.arms[arm].in_corridor
            if sink is not None:
                sink(frame, truth)
            sim.send({arm: c.chunk[c.chunk_step] for arm, c in ctx.items()})
            if progress is not None:
                progress(k + 1, n_total)
            if stop_when_done and sim.all_done:
                done_at = done_at if done_at is not None else k
                if k - done_at >= 15:
                    break
        success = sim.success()
        stats = {
            a: asdict(p.stats)
            for a, p in sim.policies.items()
            if isinstance(p, ScriptedChunkPolicy)
        }
        result = EpisodeResult(
            config=asdict(cfg),
            n_frames=k + 1,
            sim_seconds=sim.world.time,
            wall_seconds=time.perf_counter() - t_wall,
            success=success,
            scenario=sim.scenario.plan.describe(),
            policy_stats=stats,
            ever_in_corridor=ever,
        )
    return result


def episode_path_name(cfg: EpisodeConfig) -> str:
    tgt = f"_{cfg.target_arm}" if cfg.target_arm else ""
    return f"{cfg.task}_{cfg.scenario}{tgt}_{cfg.appearance}_s{cfg.seed:05d}.mcap"


__all__ = ["EpisodeConfig", "EpisodeResult", "SimCell", "run_episode", "episode_path_name"]
