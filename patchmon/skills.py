"""Recovery skills: the libraries L^self and L^peer of PATCH-Router (paper eq. 10) and the
human intervention, as one small interface the router asks and the executor runs.

A skill *says* which evidence regions it can clear and for which robot
(:meth:`RecoverySkill.can_clear`); the router asks the library (a registry), it hard-codes no
skill. Where it can, the executor *starts* it (:meth:`RecoverySkill.start`) and steps the
returned :class:`SkillRun` once per control tick until it is done; an arm actor's run answers
each tick with the :class:`~patchmon.contracts.PolicyContext` whose row ``chunk[chunk_step]`` is
the arm's next joint target (like a policy); a human run moves the world itself and answers
``None``.

Implementations live beside the driver that can execute them (``drivers.sim.skills`` for the
simulated cell: scripted, using the simulator's object poses, and they move the obstacle
physically). :class:`OperatorClears` is the one skill every driver can run: the human
intervention of a cell with no simulated human, where an approval is the operator's word. The
router and the executor only see this interface.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from typing import Literal, Protocol, runtime_checkable

from patchmon.contracts import ArmState, PolicyContext
from patchmon.errors import ConfigError

SkillMode = Literal["self_recovery", "peer_robot_int", "human_int"]
SKILL_MODES: tuple[str, ...] = ("self_recovery", "peer_robot_int", "human_int")
HUMAN = "human"
"""The actor id of a human intervention."""


@dataclass(frozen=True)
class Target:
    """Where an intervention must act.

    ``arm``: the blocked arm (whose corridor holds the evidence). ``box``: the evidence region
    K_t in top-image pixels ``(x0, y0, x1, y1)`` (from :class:`InterventionSignal`), or None
    when the monitor localised nothing. ``point``: the same place on the table plane in world
    metres ``(x, y, z)`` when the executor could back-project the box (None otherwise).
    """

    arm: str
    box: tuple[float, float, float, float] | None
    point: tuple[float, float, float] | None = None


@runtime_checkable
class SkillRun(Protocol):
    """One execution of a skill, stepped by the executor once per control tick."""

    skill: str
    actor: str
    """``"left"`` / ``"right"`` (the arm it commands) or ``"human"``."""

    def step(self, state: ArmState | None) -> PolicyContext | None:
        """Advance one tick. An arm actor gets its current state and returns its context (the
        action is ``chunk[chunk_step]``); a human run gets None and returns None."""

    @property
    def done(self) -> bool:
        """Finished (successfully or not): the actor is back where it started."""

    @property
    def ok(self) -> bool:
        """Finished and believes it cleared the target (the monitor still decides release)."""

    @property
    def reason(self) -> str:
        """Why it failed or gave up (empty while running or when ok)."""


@runtime_checkable
class RecoverySkill(Protocol):
    """A recovery skill of a library: who can run it, what it can clear, and how to start it."""

    name: str
    mode: str
    """One of :data:`SKILL_MODES`: ``self_recovery`` (the blocked arm clears its own corridor),
    ``peer_robot_int`` (the other arm clears it), ``human_int`` (a person, after approval)."""

    def can_clear(self, actor: str, target: Target) -> bool:
        """Whether ``actor`` can clear ``target`` with this skill now (reach, object, kind)."""

    def start(self, actor: str, target: Target, state: ArmState | None) -> SkillRun:
        """Begin an execution (``state``: the actor arm's state; None for a human)."""


class SkillLibrary:
    """A registry of recovery skills (L^self, L^peer and the human one), asked by mode."""

    def __init__(self, skills: Iterable[RecoverySkill] = ()) -> None:
        self._skills: dict[str, RecoverySkill] = {}
        for s in skills:
            self.add(s)

    def add(self, skill: RecoverySkill) -> None:
        if skill.mode not in SKILL_MODES:
            raise ConfigError(
                f"skill {skill.name!r} has mode {skill.mode!r}; expected one of {SKILL_MODES}"
            )
        if skill.name in self._skills:
            raise ConfigError(f"a skill named {skill.name!r} is already in the library")
        self._skills[skill.name] = skill

    def __iter__(self) -> Iterator[RecoverySkill]:
        return iter(self._skills.values())

    def __len__(self) -> int:
        return len(self._skills)

    def get(self, name: str) -> RecoverySkill:
        try:
            return self._skills[name]
        except KeyError:
            raise ConfigError(
                f"no skill {name!r} in the library; known: {sorted(self._skills)}"
            ) from None

    def find(self, mode: str, actor: str, target: Target) -> RecoverySkill | None:
        """The first skill of ``mode`` (in registration order) that ``actor`` can use to clear
        ``target``, or None."""
        for s in self._skills.values():
            if s.mode == mode and s.can_clear(actor, target):
                return s
        return None


class _OperatorCleared:
    """An approval as a finished human run: ok, nothing left for the executor to step."""

    skill = "operator"
    actor = HUMAN
    done = True
    ok = True
    reason = ""

    def step(self, state: ArmState | None) -> None:
        return None


class OperatorClears:
    """The human intervention where no simulated human exists (a rig, the LeRobot proxy):
    approving it is the operator's word that the region is (being) cleared. Its run is finished
    at once; the arm then holds until the monitor reports the region clear for the router's
    release window and resumes — the monitor, not the approval, decides release."""

    name = "operator"
    mode = "human_int"

    def can_clear(self, actor: str, target: Target) -> bool:
        return actor == HUMAN

    def start(self, actor: str, target: Target, state: ArmState | None) -> SkillRun:
        return _OperatorCleared()


__all__ = [
    "HUMAN",
    "SKILL_MODES",
    "OperatorClears",
    "RecoverySkill",
    "SkillLibrary",
    "SkillMode",
    "SkillRun",
    "Target",
]
