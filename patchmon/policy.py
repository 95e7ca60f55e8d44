"""The chunked-policy interface the executor drives (ACT-style, paper Sec. 3.1).

A policy controls one arm. Every control tick the executor calls :meth:`ChunkPolicy.step`
with the arm's latest state; the policy answers with its active :class:`PolicyContext`, whose
row ``chunk[chunk_step]`` is the action to send now. The executor may :meth:`pause` a policy
(hold: the arm keeps its configuration, the policy's progress and chunk are preserved) and
later :meth:`resume` it without a reset — resumption continues the same task from where it
stopped, re-planning from the arm's state at that moment.

Implementations: the simulator's scripted policies (``drivers.sim.policies``) and, on a real
rig, a wrapper around a trained ACT checkpoint.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Protocol, runtime_checkable

import numpy as np

from patchmon.contracts import ArmState, ImageArray, PolicyContext
from patchmon.errors import PatchmonError


class PolicyError(PatchmonError, RuntimeError):
    """A policy was used out of order (stepped before :meth:`ChunkPolicy.reset`, asked for its
    context before its first step) or could not produce an action. The message names the policy
    and its arm and says which call to make first."""


@runtime_checkable
class ChunkPolicy(Protocol):
    policy_id: str
    arm: str

    def reset(self, state: ArmState) -> None:
        """Start the task from the beginning with the arm at ``state``."""

    def step(self, state: ArmState) -> PolicyContext:
        """Advance one control tick and return the active context (action = chunk[chunk_step])."""

    def pause(self) -> None:
        """Freeze progress; the preserved context is still reported by :meth:`context`."""

    def resume(self, state: ArmState) -> None:
        """Continue the preserved task from the arm's current state (no reset)."""

    def context(self) -> PolicyContext:
        """The current context without advancing (valid while paused)."""

    @property
    def paused(self) -> bool: ...

    @property
    def done(self) -> bool: ...


@runtime_checkable
class ObservesImages(Protocol):
    """A policy that sees the cameras (a learned or remote one): before each step it is handed
    its arm's images of the tick (``{"top": ..., "wrist": ...}``; None where a camera gave
    nothing). A scripted policy reads the world instead and has no ``observe``."""

    def observe(self, images: Mapping[str, ImageArray | None]) -> None: ...


@runtime_checkable
class ObservesCell(Protocol):
    """A policy that is handed the whole observation of a tick (every arm's state, every
    camera) before any arm is stepped: one policy driving several arms (``patchmon.joint``)."""

    def observe_cell(self, obs: Any) -> None: ...


def observe_images(policies: Mapping[str, ChunkPolicy], obs: Any) -> None:
    """Before the tick's steps: hand a policy that observes the cell the whole observation
    (``obs``: the driver's, with ``top``, ``wrist[arm]`` and ``arms[arm]``), and any other
    policy that sees the cameras its arm's images."""
    for arm, pol in policies.items():
        if isinstance(pol, ObservesCell):
            pol.observe_cell(obs)
        elif isinstance(pol, ObservesImages):
            pol.observe({"top": obs.top, "wrist": obs.wrist.get(arm)})


def current_context(
    ctx: PolicyContext | None,
    *,
    policy_id: str,
    arm: str,
    q0: np.ndarray | None,
    paused: bool,
    rows: int,
) -> PolicyContext:
    """A chunk policy's :meth:`ChunkPolicy.context` from its last context ``ctx``: that one with
    the ``paused`` flag of now, or — before its first chunk came (reset, but the first step
    failed) — ``rows`` rows of the state it was reset at (``q0``). Neither: a PolicyError."""
    if ctx is None:
        if q0 is None:
            raise PolicyError(
                f"policy {policy_id!r} ({arm} arm) has no chunk yet: reset(state) and "
                "step(state) it once before context()"
            )
        return PolicyContext(policy_id, np.tile(q0, (rows, 1)), 0, paused=paused)
    if ctx.paused != paused:
        return PolicyContext(ctx.policy_id, ctx.chunk, ctx.chunk_step, ctx.samples, paused)
    return ctx


class HoldPolicy:
    """Keeps an arm where it is: a constant chunk at a fixed configuration.

    Used for an arm with no task in an episode, and by the executor to hold an arm.
    """

    def __init__(self, arm: str, q: np.ndarray, policy_id: str = "idle", horizon: int = 100):
        self.arm = arm
        self.policy_id = policy_id
        self._horizon = horizon
        self._q = np.asarray(q, dtype=np.float64).copy()
        self._paused = False

    def _ctx(self) -> PolicyContext:
        return PolicyContext(
            self.policy_id, np.tile(self._q, (self._horizon, 1)), 0, paused=self._paused
        )

    def reset(self, state: ArmState) -> None:
        self._paused = False

    def step(self, state: ArmState) -> PolicyContext:
        return self._ctx()

    def pause(self) -> None:
        self._paused = True

    def resume(self, state: ArmState) -> None:
        self._paused = False

    def context(self) -> PolicyContext:
        return self._ctx()

    @property
    def paused(self) -> bool:
        return self._paused

    @property
    def done(self) -> bool:
        return True
