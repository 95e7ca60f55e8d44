"""The simulated cell's session source: episode after episode of the MuJoCo two-Piper world.

Each session is one :class:`~drivers.sim.episode.EpisodeConfig`: the world, its policies (the
scripted experts, or the learned ones from their :class:`~drivers.sim.episode.PolicyFactory`),
the simulator's recovery skills and its ground truth. The first session takes the template's
seed and every later one the next; :meth:`SimSource.plan_next` puts an operator's disturbance
into the next one.
"""

from __future__ import annotations

import dataclasses
import threading
from dataclasses import dataclass, field
from typing import Any

from drivers.session import Session, SessionSource, register_source
from drivers.sim.config_sim_cell import TARGETED_SCENARIOS
from drivers.sim.dataset import policy_meta
from drivers.sim.episode import (
    EpisodeConfig,
    PolicyFactory,
    episode_policies,
    policy_phases,
    tasks_done,
)
from drivers.sim.sim_cell import SimCell
from drivers.sim.skills import sim_skill_library
from patchmon.cell import CellConfig, load_cell
from patchmon.contracts import ARMS
from patchmon.errors import ConfigError
from patchmon.skills import SkillLibrary


@register_source("sim")
@dataclass
class SimSource(SessionSource):
    """Sessions of the simulated cell. ``episode``: the template of every session (its seed is
    the first one's); ``policies``: the factory of a learned episode; ``modes``: which recovery
    sources the cell offers (``self_recovery``, ``peer_robot_int``, ``human_int``; None: all);
    ``library``: the recovery skills instead of the simulator's (an empty one: hold and an
    approved human only)."""

    episode: EpisodeConfig = field(default_factory=EpisodeConfig)
    policies: PolicyFactory | None = None
    modes: tuple[str, ...] | None = None
    library: SkillLibrary | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.episode, EpisodeConfig):
            raise ConfigError(
                f"the sim source takes an EpisodeConfig, got {type(self.episode).__name__}"
            )
        self._seed = int(self.episode.seed)
        self._next: dict[str, Any] | None = None
        self._lock = threading.Lock()

    @classmethod
    def of(
        cls,
        *,
        policies: PolicyFactory | None = None,
        modes: tuple[str, ...] | None = None,
        library: SkillLibrary | None = None,
        **episode: Any,
    ) -> SimSource:
        """A source whose template is ``EpisodeConfig(**episode)``."""
        return cls(EpisodeConfig(**episode), policies=policies, modes=modes, library=library)

    def cell_config(self) -> CellConfig:
        return load_cell(self.episode.cell_path)

    def plan_next(
        self,
        scenario: str,
        target_arm: str | None = None,
        variant: str | None = None,
        seed: int | None = None,
    ) -> dict[str, Any]:
        """Run the next session with ``scenario`` on ``target_arm`` (C3/C4: the blocked arm,
        default drawn by the seed) and ``variant``; ``seed``: that session's seed (later ones
        go on from it). Checked now: a bad plan is the caller's error."""
        if target_arm is not None and target_arm not in ARMS:
            raise ConfigError(f"arm must be one of {ARMS}, got {target_arm!r}")
        if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int) or seed < 0):
            raise ConfigError(f"seed must be a whole number ≥ 0, got {seed!r}")
        plan = {"scenario": scenario, "target_arm": target_arm, "variant": variant, "seed": seed}
        self._config(plan, self._seed, render=False)
        with self._lock:
            self._next = plan
        return dict(plan)

    def next_config(self) -> EpisodeConfig:
        """The next session's episode (consumes a planned disturbance and one seed)."""
        with self._lock:
            plan, self._next = self._next, None
            if plan is not None and plan.get("seed") is not None:
                self._seed = int(plan["seed"])
            seed = self._seed
            self._seed += 1
        return self._config(plan, seed)

    def _config(self, plan: dict[str, Any] | None, seed: int, **extra: Any) -> EpisodeConfig:
        if plan is None:
            return dataclasses.replace(self.episode, seed=seed, **extra)
        targeted = plan["scenario"] in TARGETED_SCENARIOS
        return dataclasses.replace(
            self.episode,
            scenario=plan["scenario"],
            seed=seed,
            target_arm=plan["target_arm"] if targeted else None,
            variant=plan["variant"] if targeted else None,
            **extra,
        )

    def open(self) -> Session:
        return self.open_episode(self.next_config())

    def open_episode(self, cfg: EpisodeConfig) -> Session:
        """The session of exactly ``cfg`` (the closed-loop study's matched episodes)."""
        cell = SimCell(cfg)
        cell.connect()
        try:
            policies = episode_policies(cell, cfg, self.policies)
            lib = self.library if self.library is not None else sim_skill_library(cell)
            if self.modes is not None:
                lib = SkillLibrary([sk for sk in lib if sk.mode in set(self.modes)])
        except BaseException:
            cell.disconnect()
            raise
        return Session(
            cell=cell,
            policies=policies,
            name=f"s{cfg.seed}-{cfg.scenario}",
            max_ticks=int(round(cfg.seconds * cell.cell.rate_hz)),
            library=lib,
            episode={
                "scenario": cfg.scenario,
                "target_arm": cfg.target_arm,
                "variant": cfg.variant,
                "seed": cfg.seed,
                "task": cfg.task,
                "seconds": cfg.seconds,
            },
            meta={
                "source": "sim",
                "episode": cfg.__dict__,
                "policy": policy_meta(cfg.policy, self.policies),
            },
            truth=lambda ctx: cell.truth(ctx, policy_phases(policies)),
            holding=cell.holding_object,
            before_frame=lambda ctx: cell.prepare_scenario(policies),
            # a learned policy never says it is done: the world's task success does
            done=lambda truth: tasks_done(policies, truth),
            describe=lambda: cell.scenario.plan.describe(),
            config=cfg,
        )


__all__ = ["SimSource"]
