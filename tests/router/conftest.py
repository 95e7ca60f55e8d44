"""Small builders for the router tests: signals, contexts, availability, and fake recovery
skills implementing the real :class:`patchmon.skills.RecoverySkill` interface."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from types import SimpleNamespace

import numpy as np
import pytest

from patchmon.contracts import ArmState, InterventionSignal, LatchStatus, PolicyContext
from patchmon.skills import HUMAN, RecoverySkill, SkillLibrary, Target
from router import RobotState

BOX = (100.0, 80.0, 140.0, 120.0)


@dataclass
class FakeRun:
    """A skill run that is done after ``ticks`` steps."""

    skill: str
    actor: str
    ticks: int = 3
    succeed: bool = True
    steps: int = 0

    def step(self, state: ArmState | None) -> PolicyContext | None:
        self.steps += 1
        if self.actor == HUMAN:
            return None
        return PolicyContext(f"skill:{self.skill}", np.zeros((4, 7)), min(self.steps, 3))

    @property
    def done(self) -> bool:
        return self.steps >= self.ticks

    @property
    def ok(self) -> bool:
        return self.done and self.succeed

    @property
    def reason(self) -> str:
        return "" if not self.done or self.succeed else "gave up"


@dataclass
class FakeSkill:
    """A recovery skill that ``actors`` can use on any target with a box (or on any target
    when ``needs_box`` is False)."""

    name: str
    mode: str
    actors: frozenset[str] = frozenset({"left", "right", HUMAN})
    needs_box: bool = True
    asked: list[tuple[str, Target]] = field(default_factory=list)

    def can_clear(self, actor: str, target: Target) -> bool:
        self.asked.append((actor, target))
        return actor in self.actors and (target.box is not None or not self.needs_box)

    def start(self, actor: str, target: Target, state: ArmState | None) -> FakeRun:
        return FakeRun(self.name, actor)


def sig(
    arm: str,
    y: bool = False,
    *,
    t: float,
    seq: int = 0,
    box: tuple[float, float, float, float] | None | str = "auto",
    failsafe: bool = False,
    reason: str = "",
    n_off: int | None = None,
    policy_id: str = "pick",
    rho: float | None = None,
) -> InterventionSignal:
    if box == "auto":
        box = BOX if y and not failsafe else None
    region = np.zeros((14, 14), dtype=bool)
    if box is not None:
        region[5:8, 6:9] = True
    return InterventionSignal(
        arm=arm,
        y=bool(y or failsafe),
        rho=(0.8 if y else 0.05) if rho is None else rho,
        policy_id=policy_id,
        q=np.full(7, 0.1),
        tau=np.full(7, 0.2),
        region=region,
        box=box,  # type: ignore[arg-type]
        failsafe=failsafe,
        reason=reason,
        seq=seq,
        t=t,
        monitor="fake",
        latch=None if n_off is None else LatchStatus(n_on=2, n_off=n_off),
    )


def ctx(policy_id: str = "pick", step: int = 0) -> PolicyContext:
    return PolicyContext(policy_id, np.zeros((20, 7)), step)


def robot(
    *,
    effort: float = 0.0,
    holding: bool = False,
    busy: bool = False,
    transition: bool = False,
) -> RobotState:
    return RobotState(
        executing_intervention=busy,
        in_transition=transition,
        gripper_effort=effort,
        holding_object=holding,
    )


def library(
    *,
    self_actors: Iterable[str] = ("left", "right"),
    peer_actors: Iterable[str] = ("left", "right"),
    human: bool = True,
) -> SkillLibrary:
    skills: list[RecoverySkill] = []
    if self_actors:
        skills.append(FakeSkill("nudge", "self_recovery", frozenset(self_actors)))
    if peer_actors:
        skills.append(FakeSkill("push_away", "peer_robot_int", frozenset(peer_actors)))
    if human:
        skills.append(FakeSkill("remove_by_hand", "human_int", frozenset({HUMAN}), False))
    return SkillLibrary(skills)


FREE = {"left": robot(), "right": robot()}


@pytest.fixture(scope="session")
def kit() -> SimpleNamespace:
    """The builders above, for tests (a session fixture, so hypothesis may use it)."""
    return SimpleNamespace(
        sig=sig, ctx=ctx, robot=robot, library=library, FREE=FREE, BOX=BOX, FakeSkill=FakeSkill
    )
