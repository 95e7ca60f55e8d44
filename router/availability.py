"""Robot availability A_t^robot for PATCH-Router (paper eq. 10; rule table, line 4).

The executor knows what each robot is doing; it reports it once per tick as a
:class:`RobotState`. :func:`free` is the paper's ``free(r)``: the robot is not already executing
an intervention, is not in a policy transition, and its gripper is empty — its gripper effort is
at most the threshold (0.4 in the paper) and it is not holding a task object.

The router adds what it knows itself (a robot that is the actor of a skill run it started is
busy, whatever the executor reported); see :class:`router.Router`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from patchmon.contracts import ArmState

GRIPPER_THRESHOLD = 0.4
"""Gripper effort (N) above which a gripper counts as holding something (paper, appendix)."""


@dataclass(frozen=True)
class RobotState:
    """What the executor knows about one robot at this tick.

    ``executing_intervention``: the robot is running a recovery skill (its own or for its
    peer). ``in_transition``: a policy switch, pause or resume is in progress. ``gripper_effort``
    (N): the gripper's squeezing force (``ArmState.gripper_effort``); NaN (a broken reading)
    makes the robot not free. ``holding_object``: the task object is in hand (from the task or
    policy phase, or the simulator), independent of the effort reading.
    """

    executing_intervention: bool = False
    in_transition: bool = False
    gripper_effort: float = 0.0
    holding_object: bool = False

    @classmethod
    def from_arm(
        cls,
        arm: ArmState,
        *,
        executing_intervention: bool = False,
        in_transition: bool = False,
        holding_object: bool = False,
    ) -> RobotState:
        """The state of a robot whose proprioception is ``arm`` (gripper effort read from it)."""
        return cls(
            executing_intervention=executing_intervention,
            in_transition=in_transition,
            gripper_effort=float(arm.gripper_effort),
            holding_object=holding_object,
        )


def free(robot: RobotState | None, *, gripper_threshold: float = GRIPPER_THRESHOLD) -> bool:
    """``free(r)`` of the rule table, line 4. An unknown robot (None) is not free."""
    if robot is None:
        return False
    effort = float(robot.gripper_effort)
    return (
        not robot.executing_intervention
        and not robot.in_transition
        and math.isfinite(effort)
        and effort <= gripper_threshold
        and not robot.holding_object
    )


def why_not_free(robot: RobotState | None, *, gripper_threshold: float = GRIPPER_THRESHOLD) -> str:
    """Why :func:`free` is False, as a short phrase ("" when the robot is free)."""
    if robot is None:
        return "no availability reported"
    reasons = []
    if robot.executing_intervention:
        reasons.append("executing an intervention")
    if robot.in_transition:
        reasons.append("in a policy transition")
    effort = float(robot.gripper_effort)
    if not math.isfinite(effort):
        reasons.append("gripper effort unknown")
    elif effort > gripper_threshold:
        reasons.append(f"gripper effort {effort:.2f} N > {gripper_threshold:g} N")
    if robot.holding_object:
        reasons.append("holding the task object")
    return ", ".join(reasons)


__all__ = ["GRIPPER_THRESHOLD", "RobotState", "free", "why_not_free"]
