"""The simulated world's settings (registered as driver ``sim`` with :class:`SimCell`).

Everything here is about the world: which task objects stand on the table, the scenario
(disturbance) and its target arm, the seed that randomises object poses, appearance and the
disturbance, the appearance split, whether cameras render, the cell file and the episode length.
The policies' own settings live in ``drivers.sim.episode.EpisodeConfig``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from drivers.base import DriverConfig
from drivers.sim.appearance import APPEARANCES
from drivers.sim.scenarios import SCENARIOS, STRESS_VARIANTS, VARIANTS
from drivers.sim.tasks import TASK_ARM
from patchmon.cell import DEFAULT_CELL, load_cell
from patchmon.contracts import ARMS
from patchmon.errors import ConfigError

TASK_CHOICES = ("towel", "cup_rack", "both")
TARGETED_SCENARIOS = ("C3", "C4")
"""Scenarios whose disturbance aims at one arm's corridor (``target_arm``)."""


def scenario_variants(scenario: str) -> tuple[str, ...]:
    """Every obstacle variant a scenario knows (over both appearances)."""
    out: list[str] = []
    for (name, _), options in VARIANTS.items():
        if name == scenario:
            out += [v for v in options if v not in out]
    return tuple(out + [v for v in STRESS_VARIANTS.get(scenario, ()) if v not in out])


@dataclass
class SimCellConfig(DriverConfig):
    """One simulated episode's world. The same config (seed included) gives the same world."""

    task: str = "both"
    """``cup_rack`` (left arm), ``towel`` (right arm) or ``both``."""
    scenario: str = "C1"
    """``C1`` clean, ``C2`` static change off-corridor, ``C3`` transient / ``C4`` persistent
    obstruction in the target arm's corridor, ``rack`` knocked down."""
    seed: int = 0
    seconds: float = 13.0
    """Episode length in sim seconds (at least one frame at the cell's rate)."""
    appearance: str = "train"
    target_arm: str | None = None
    """C3/C4: the arm whose corridor is obstructed (default: drawn from the seed)."""
    variant: str | None = None
    """Obstacle variant (C2: clutter, clutter_unseen, near; C3: hand, towel, foam; C4: hand,
    box, foam, object); default by seed (``near`` and ``object`` only by name)."""
    render: bool = True
    """Render the cameras (False: observations carry no images, only proprioception)."""
    cell_path: str = str(DEFAULT_CELL)

    def __post_init__(self) -> None:
        if self.task not in TASK_CHOICES:
            raise ConfigError(f"task must be one of {TASK_CHOICES}, got {self.task!r}")
        if self.scenario not in SCENARIOS:
            raise ConfigError(f"scenario must be one of {SCENARIOS}, got {self.scenario!r}")
        if self.appearance not in APPEARANCES:
            raise ConfigError(f"appearance must be one of {APPEARANCES}, got {self.appearance!r}")
        if self.scenario == "rack" and self.task == "towel":
            raise ConfigError("the 'rack' scenario needs the cup_rack task (task cup_rack or both)")
        if self.target_arm is not None and self.target_arm not in ARMS:
            raise ConfigError(f"target_arm must be one of {ARMS} or None, got {self.target_arm!r}")
        if self.scenario in TARGETED_SCENARIOS and self.target_arm is not None:
            active = self.active_arms
            if self.target_arm not in active:
                raise ConfigError(
                    f"target arm {self.target_arm!r} has no task in this episode "
                    f"(task {self.task!r} runs the {' and '.join(active)} arm); "
                    f"choose target_arm from {active}"
                )
        if self.scenario in (*TARGETED_SCENARIOS, "C2") and self.variant is not None:
            allowed = scenario_variants(self.scenario)
            if self.variant not in allowed:
                raise ConfigError(
                    f"variant must be one of {allowed} for scenario {self.scenario}, "
                    f"got {self.variant!r}"
                )
        s = self.seconds
        if isinstance(s, bool) or not isinstance(s, int | float) or not math.isfinite(s) or s <= 0:
            raise ConfigError(f"seconds must be a positive number of sim seconds, got {s!r}")
        rate = load_cell(self.cell_path).rate_hz
        if self.frames_at(rate) < 1:
            raise ConfigError(
                f"seconds={s:g} is shorter than one frame at {rate:g} Hz: "
                f"use at least {1.0 / rate:.3f} s"
            )

    @property
    def tasks(self) -> tuple[str, ...]:
        """The tasks of the episode, in the order the world builds them."""
        return ("cup_rack", "towel") if self.task == "both" else (self.task,)

    @property
    def active_arms(self) -> tuple[str, ...]:
        """The arms that have a task (the others hold still)."""
        return tuple(TASK_ARM[t] for t in self.tasks)

    def frames_at(self, rate_hz: float) -> int:
        """Frames in the episode at ``rate_hz``."""
        return int(round(self.seconds * rate_hz))


__all__ = ["TASK_CHOICES", "SimCellConfig", "scenario_variants"]
