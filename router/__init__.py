"""PATCH-Router (paper Sec. 3.3, eq. 10, appendix table "rule-based interface"): intervention
signals + robot availability → one :class:`~patchmon.contracts.Decision` per arm.

A pure, deterministic state machine (no I/O, no clock of its own: time is the ``now`` of each
tick). It imports only the contracts, the errors and the skill interface (DESIGN.md).

Public names:

- :class:`Router` — ``step(signals, robots, library, *, now, contexts=None, points=None)``
  → ``{arm: Decision}``; the executor reports back with ``skill_finished(run_id, *, ok,
  reason="")``, ``approve(arm)``, ``deny(arm, reason="")``; inspect with ``state(arm)``,
  ``events``, ``decisions``, ``runs()``, ``run(run_id)``; ``reset()`` for a new session.
- :class:`RouterConfig` — gripper threshold (0.4 N), release window, escalation timeout,
  maximum signal age.
- :class:`RobotState` and :func:`free` — availability A_t^robot and ``free(r)`` (line 4).
- :class:`RouterEvent` — one per change of an arm's decision mode.
- :class:`RouterRun` — a selected skill run (``run_id`` links decisions and reports).
- :class:`RouterArmState` — the inspectable state of one arm.
- :class:`RouterError` — the router was called out of contract.

What the executor must call each tick, and how to apply each decision, is written in
:mod:`router.router`'s docstring (and :meth:`Router.step`'s).
"""

from .availability import GRIPPER_THRESHOLD, RobotState, free, why_not_free
from .config import RouterConfig
from .router import Router, RouterArmState, RouterError, RouterEvent, RouterRun

__all__ = [
    "GRIPPER_THRESHOLD",
    "RobotState",
    "Router",
    "RouterArmState",
    "RouterConfig",
    "RouterError",
    "RouterEvent",
    "RouterRun",
    "free",
    "why_not_free",
]
