"""A simulated episode: the world (:class:`SimCell`), its scripted policies, the autopilot loop.

The policies live above the driver. :func:`make_policies` creates them beside the world, from
its task objects and kinematics; whoever runs the loop steps them. :func:`run_episode` is the
autopilot loop used by ``patchmon sim record`` and the dataset builder::

    read → policies step → (first tick) prepare_scenario → Frame + truth → sink → send

The live executor (``backend/``) runs the same loop with monitor and router in it, and may hold
a policy, resume it, or swap in a recovery skill.

One :class:`EpisodeConfig` fully determines an episode (same seed → same episode): the world's
settings (:class:`~drivers.sim.config_sim_cell.SimCellConfig`) plus the policies'. Its
``policy`` says who acts: ``scripted`` (the experts, built here) or ``learned`` (the ACT-style
policies, built by a :class:`PolicyFactory` from above this layer —
``backend.runtime.policy_kinds``; this layer does not import them). The kind is part of the
config, so every recording and manifest says which policy ran.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field
from typing import Protocol

from drivers.sim.config_sim_cell import SimCellConfig
from drivers.sim.policies import ScriptedChunkPolicy
from drivers.sim.sim_cell import SimCell
from patchmon.contracts import ARMS, Frame, FrameTruth
from patchmon.errors import ConfigError
from patchmon.policy import ChunkPolicy, HoldPolicy, observe_images

POLICY_KINDS = ("scripted", "learned")
"""The kinds of policy an episode can run (``EpisodeConfig.policy``)."""


class PolicyFactory(Protocol):
    """Builds an episode's policies of one kind on a connected cell (call right after
    ``cell.connect()``), one per arm, reset at the arms' current state. Picklable, so dataset
    workers can build their own; ``describe()`` goes into recordings (which checkpoints ran)."""

    kind: str

    def __call__(
        self, cell: SimCell, *, replan_every: int = 10, n_samples: int = 4
    ) -> dict[str, ChunkPolicy]: ...

    def describe(self) -> dict: ...


@dataclass
class EpisodeConfig(SimCellConfig):
    """A whole simulated episode: the world's settings and the scripted policies' settings.

    Usable as the ``sim`` driver's config (it is a :class:`SimCellConfig`).
    """

    replan_every: int = 10
    """Ticks between re-plans (the executed row of a chunk walks 0..replan_every-1)."""
    n_samples: int = 4
    """Alternative chunks drawn at each re-plan (the spread a generative policy shows)."""
    policy: str = "scripted"
    """Who acts: ``scripted`` (the tasks' experts) or ``learned`` (ACT-style, trained on the
    experts' demonstrations; needs its :class:`PolicyFactory`)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.policy not in POLICY_KINDS:
            raise ConfigError(f"policy must be one of {POLICY_KINDS}, got {self.policy!r}")
        if isinstance(self.replan_every, bool) or not isinstance(self.replan_every, int):
            raise ConfigError(f"replan_every must be a whole number ≥ 1, got {self.replan_every!r}")
        if self.replan_every < 1:
            raise ConfigError(f"replan_every must be ≥ 1 tick, got {self.replan_every}")
        if isinstance(self.n_samples, bool) or not isinstance(self.n_samples, int):
            raise ConfigError(f"n_samples must be a whole number ≥ 0, got {self.n_samples!r}")
        if self.n_samples < 0:
            raise ConfigError(f"n_samples must be ≥ 0, got {self.n_samples}")


def make_policies(
    cell: SimCell, *, replan_every: int = 10, n_samples: int = 4
) -> dict[str, ChunkPolicy]:
    """The episode's scripted policies, one per arm, reset at the arms' current state: the
    task's expert (:meth:`SimCell.expert`) for an arm with a task, a :class:`HoldPolicy` at
    home for the other. Call right after ``cell.connect()``."""
    states = cell.arm_states()
    policies: dict[str, ChunkPolicy] = {}
    for arm in ARMS:
        if arm in cell.tasks:
            pol: ChunkPolicy = cell.expert(arm, replan_every=replan_every, n_samples=n_samples)
        else:
            pol = HoldPolicy(arm, cell.cell.arms[arm].home_q)
        pol.reset(states[arm])
        policies[arm] = pol
    return policies


def episode_policies(
    cell: SimCell, cfg: EpisodeConfig, factory: PolicyFactory | None = None
) -> dict[str, ChunkPolicy]:
    """The policies of ``cfg.policy`` on a connected cell: the scripted experts, or what
    ``factory`` (of that kind) builds. A learned episode without its factory, or a factory of
    another kind, is a :class:`ConfigError` (an episode never runs another policy than its
    config — and so its recording — says)."""
    if factory is not None and factory.kind != cfg.policy:
        raise ConfigError(
            f"the episode runs the {cfg.policy} policy but was given a factory of "
            f"{factory.kind!r} policies"
        )
    if cfg.policy == "scripted":
        return make_policies(cell, replan_every=cfg.replan_every, n_samples=cfg.n_samples)
    if factory is None:
        raise ConfigError(
            f"the episode runs the {cfg.policy} policy: give its factory "
            "(backend.runtime.policy_kinds.policy_factory)"
        )
    return factory(cell, replan_every=cfg.replan_every, n_samples=cfg.n_samples)


def policy_phases(policies: Mapping[str, ChunkPolicy]) -> dict[str, str]:
    """Each arm's task phase (a scripted policy's segment name; ``idle`` for any other)."""
    return {
        a: (p.phase if isinstance(p, ScriptedChunkPolicy) else "idle") for a, p in policies.items()
    }


def tasks_done(policies: Mapping[str, ChunkPolicy], truth: FrameTruth | None) -> bool:
    """Whether every arm is done: a scripted expert (or a hold) says so itself; a learned or
    remote policy never announces the end of its task, so its arm is done while the world says
    its task succeeded (``truth``; without truth it is never done)."""
    return all(
        p.done
        or (
            not isinstance(p, ScriptedChunkPolicy)
            and truth is not None
            and truth.arms[a].task_success
        )
        for a, p in policies.items()
    )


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
    policy: dict = field(default_factory=dict)
    """Who acted (:func:`policy_record`)."""

    @property
    def fps(self) -> float:
        return self.n_frames / self.wall_seconds if self.wall_seconds > 0 else float("nan")


FrameSink = Callable[[Frame, FrameTruth], None]
"""Receives every frame and, beside it, its ground truth."""


def run_episode(
    cfg: EpisodeConfig,
    sink: FrameSink | None = None,
    *,
    stop_when_done: bool = False,
    progress: Callable[[int, int], None] | None = None,
    policies: PolicyFactory | None = None,
) -> EpisodeResult:
    """Run one autopilot episode; every frame (and, beside it, its ground truth) goes to
        ``sink``. With ``stop_when_done`` the episode ends 15 frames after every arm is done
    (:func:`tasks_done`).
        ``policies``: the factory of a ``learned`` episode (:func:`episode_policies`)."""
    t_wall = time.perf_counter()
    ever = {arm: False for arm in ARMS}
    factory = policies
    with SimCell(cfg) as sim:
        policies = episode_policies(sim, cfg, factory)
        n_total = sim.n_frames
        done_at = None
        k = -1
        for k in range(n_total):
            obs = sim.read()
            observe_images(policies, obs)
            ctx = {arm: policies[arm].step(obs.arms[arm]) for arm in ARMS}
            sim.prepare_scenario(policies)
            frame = Frame(obs.seq, obs.t, obs.top, obs.wrist, obs.arms, ctx)
            truth = sim.truth(ctx, policy_phases(policies))
            for arm in ARMS:
                ever[arm] |= truth.arms[arm].in_corridor
            if sink is not None:
                sink(frame, truth)
            sim.send({arm: c.chunk[c.chunk_step] for arm, c in ctx.items()})
            if progress is not None:
                progress(k + 1, n_total)
            if stop_when_done and tasks_done(policies, truth):
                done_at = done_at if done_at is not None else k
                if k - done_at >= 15:
                    break
        result = EpisodeResult(
            config=asdict(cfg),
            n_frames=k + 1,
            sim_seconds=sim.time,
            wall_seconds=time.perf_counter() - t_wall,
            success=sim.success(),
            scenario=sim.scenario.plan.describe(),
            policy_stats={
                a: asdict(p.stats)
                for a, p in policies.items()
                if isinstance(p, ScriptedChunkPolicy)
            },
            ever_in_corridor=ever,
            policy=policy_record(cfg, policies, factory),
        )
    return result


def policy_record(
    cfg: EpisodeConfig,
    policies: Mapping[str, ChunkPolicy],
    factory: PolicyFactory | None = None,
) -> dict:
    """What a recording says about who acted: the kind, each arm's policy id and, for a
    factory-built kind, what it describes (checkpoints and their digests, settings)."""
    rec = {"kind": cfg.policy, "ids": {a: p.policy_id for a, p in policies.items()}}
    if factory is not None:
        rec.update(factory.describe())
    return rec


def episode_path_name(cfg: EpisodeConfig) -> str:
    """The file name of an episode's recording (unique per config within a split)."""
    tgt = f"_{cfg.target_arm}" if cfg.target_arm else ""
    kind = "" if cfg.policy == "scripted" else f"_{cfg.policy}"
    return f"{cfg.task}_{cfg.scenario}{tgt}_{cfg.appearance}{kind}_s{cfg.seed:05d}.mcap"


__all__ = [
    "POLICY_KINDS",
    "EpisodeConfig",
    "EpisodeResult",
    "FrameSink",
    "PolicyFactory",
    "episode_path_name",
    "episode_policies",
    "make_policies",
    "policy_record",
    "tasks_done",
    "policy_phases",
    "run_episode",
]
