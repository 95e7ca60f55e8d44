"""Sessions: one run of a cell, opened by the session source of its driver kind.

A :class:`SessionSource` (one per driver kind, registered beside that driver's config) opens a
connected cell together with everything that runs around it — the policies, the recovery
skills, ground truth where the world knows it, how long the session may run and what to record
about it — as one typed :class:`Session`. The backend runs every session the same way
(``backend.runtime.session``), whoever asked for it: the live dashboard, ``patchmon sim
session`` or the closed-loop study.

What only some cells can do is a small Protocol, checked with ``isinstance`` on the cell
(:class:`ReportsSuccess`, :class:`ListsSceneObjects`, :class:`ReportsArmFaults`,
:class:`Reconnects`); ground truth is the session's ``truth`` (None where nothing knows it).
"""

from __future__ import annotations

import importlib
import logging
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar, Protocol, TypeVar, runtime_checkable

from drivers.base import Cell
from patchmon.cell import CellConfig
from patchmon.clock import SYSTEM_CLOCK, Clock
from patchmon.contracts import FrameTruth, PolicyContext, SceneObject
from patchmon.errors import ConfigError, PatchmonError
from patchmon.policy import ChunkPolicy
from patchmon.skills import SkillLibrary

log = logging.getLogger(__name__)


# --------------------------------------------------------------------------- capabilities


class GroundTruth(Protocol):
    """The truth beside the current frame, given each arm's active policy context."""

    def __call__(self, contexts: Mapping[str, PolicyContext]) -> FrameTruth | None: ...


@runtime_checkable
class ReportsSuccess(Protocol):
    """A cell that can tell whether each arm's task has succeeded (the simulated world)."""

    def success(self) -> dict[str, bool]: ...


@runtime_checkable
class ListsSceneObjects(Protocol):
    """A cell that knows the objects of its scene, for the 3D view (the simulated world)."""

    def scene_objects(self) -> tuple[SceneObject, ...]: ...


@runtime_checkable
class ReportsArmFaults(Protocol):
    """A cell whose arms latch faults (watchdog, e-stop, bus errors): ``{arm: why or None}``."""

    def faults(self) -> dict[str, str | None]: ...


@runtime_checkable
class Reconnects(Protocol):
    """A cell whose faulted arms an operator may reconnect (``None``: every faulted arm)."""

    def reconnect(self, arm: str | None = None) -> None: ...


# --------------------------------------------------------------------------- the session


@dataclass
class Session:
    """A connected cell and what runs around it, for one run. Close it (or use ``with``):
    that closes the policies and disconnects the cell."""

    cell: Cell
    policies: dict[str, ChunkPolicy]
    name: str
    """A short name for files (``s7-C4``, ``replay-<stem>``, ``rig-<cell>``)."""
    max_ticks: int
    """The longest the session may run, in control ticks."""
    library: SkillLibrary = field(default_factory=SkillLibrary)
    """The recovery skills the router may select (empty: hold and an approved human only)."""
    episode: dict[str, Any] = field(default_factory=dict)
    """What the session database keeps about it (scenario, seed, recording, rig …)."""
    meta: dict[str, Any] = field(default_factory=dict)
    """The recording's episode metadata (source, episode, who acted)."""
    truth: GroundTruth | None = None
    holding: Callable[[str], bool] | None = None
    """Whether an arm holds a task object now (for the router's ``free(r)``)."""
    before_frame: Callable[[Mapping[str, PolicyContext]], None] | None = None
    """Called with each tick's contexts before its frame is built (the simulator plans its
    disturbance from the policies' first plans here)."""
    done: Callable[[FrameTruth | None], bool] | None = None
    """Whether every arm's task is done (None: every policy says it is done)."""
    ends_when_done: bool = True
    """False: the session runs until stopped (a rig)."""
    describe: Callable[[], dict[str, Any]] | None = None
    """What the session's disturbance was (the simulator's scenario plan), for results."""
    config: Any = None
    """The source's own configuration of this session (an ``EpisodeConfig`` for the sim)."""
    clock: Clock = SYSTEM_CLOCK
    """What real-time pacing keeps time by: the cell's own clock where it has one (a rig)."""

    def tasks_done(self, truth: FrameTruth | None) -> bool:
        if self.done is not None:
            return bool(self.done(truth))
        return all(p.done for p in self.policies.values())

    # capabilities of the cell ------------------------------------------------------------
    @property
    def success(self) -> ReportsSuccess | None:
        return self.cell if isinstance(self.cell, ReportsSuccess) else None

    @property
    def scene(self) -> ListsSceneObjects | None:
        return self.cell if isinstance(self.cell, ListsSceneObjects) else None

    @property
    def arm_faults(self) -> ReportsArmFaults | None:
        return self.cell if isinstance(self.cell, ReportsArmFaults) else None

    @property
    def reconnects(self) -> Reconnects | None:
        return self.cell if isinstance(self.cell, Reconnects) else None

    # lifetime ----------------------------------------------------------------------------
    def close(self) -> None:
        close_policies(self.policies)
        self.cell.disconnect()

    def __enter__(self) -> Session:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def close_policies(policies: Mapping[str, Any]) -> None:
    """Close every policy that holds a resource (a remote policy's connection); a failure is
    logged, never raised (the session is ending either way)."""
    for arm, p in policies.items():
        close = getattr(p, "close", None)
        if close is None:
            continue
        try:
            close()
        except Exception:
            log.warning("closing the %s policy failed", arm, exc_info=True)


# --------------------------------------------------------------------------- sources


class SourceClosed(PatchmonError):
    """Raised by :meth:`SessionSource.open` of a source that was closed while it waited for
    its next session (the proxy, stopped before a client came): no more sessions, no fault."""


class SessionSource(ABC):
    """Opens the sessions of one driver kind, one after another (the live service opens the
    next when one ends). Subclasses are dataclasses registered with :func:`register_source`."""

    kind: ClassVar[str] = ""
    waits_for_monitor: ClassVar[bool] = True
    """Whether the cell may wait for a slow monitor tick (a simulator or a recording may; a
    real rig may not: the runtime then runs the monitor beside the control loop)."""
    arms_reconnect: ClassVar[bool] = False
    """Whether its cells' faulted arms can be reconnected by an operator (a rig)."""

    @abstractmethod
    def open(self) -> Session:
        """The next session, connected (close it when done)."""

    @abstractmethod
    def cell_config(self) -> CellConfig:
        """The cell its sessions run (for the 3D view before a session is open)."""

    def preflight(self) -> None:  # noqa: B027 - optional: most sources have nothing to check
        """Check what can be checked before anything moves (raise a clear error)."""


@runtime_checkable
class TakesDisturbances(Protocol):
    """A source whose next session may carry a disturbance an operator chose (the sim)."""

    def plan_next(
        self,
        scenario: str,
        target_arm: str | None = None,
        variant: str | None = None,
        seed: int | None = None,
    ) -> dict[str, Any]: ...


SOURCES: dict[str, type[SessionSource]] = {}
"""Registered session sources by driver kind (filled as their modules are imported)."""

BUILTIN_SOURCES: dict[str, str] = {
    "sim": "drivers.sim.session",
    "replay": "drivers.replay.session",
    "piper": "drivers.piper.session",
    "lerobot-proxy": "policies.lerobot.proxy_source",
}
"""The module that registers each built-in source; imported on first use, so naming one loads
only that driver's dependencies (``replay`` never loads MuJoCo)."""

S = TypeVar("S", bound=type[SessionSource])


def register_source(kind: str) -> Callable[[S], S]:
    """Class decorator: register a :class:`SessionSource` under its driver kind."""

    def deco(cls: S) -> S:
        old = SOURCES.get(kind)
        if old is not None and old is not cls:
            raise ConfigError(
                f"a session source for {kind!r} is already registered by "
                f"{old.__module__}.{old.__qualname__}"
            )
        cls.kind = kind
        SOURCES[kind] = cls
        return cls

    return deco


def known_sources() -> list[str]:
    return sorted(set(SOURCES) | set(BUILTIN_SOURCES))


def source_class(kind: str) -> type[SessionSource]:
    """The source registered for ``kind`` (importing a built-in one on first use)."""
    if kind not in SOURCES and kind in BUILTIN_SOURCES:
        importlib.import_module(BUILTIN_SOURCES[kind])
    cls = SOURCES.get(kind)
    if cls is None:
        raise ConfigError(
            f"no session source for driver {kind!r}; choose one of: {', '.join(known_sources())}"
        )
    return cls


def make_source(kind: str, **settings: Any) -> SessionSource:
    """A source of driver ``kind`` with ``settings`` (its dataclass fields; a clear error for
    one it does not have)."""
    cls = source_class(kind)
    fields = getattr(cls, "__dataclass_fields__", {})
    unknown = sorted(set(settings) - set(fields))
    if unknown:
        raise ConfigError(
            f"the {kind} session source has no setting(s) {', '.join(unknown)}; "
            f"its settings are: {', '.join(fields)}"
        )
    return cls(**settings)


__all__ = [
    "BUILTIN_SOURCES",
    "SOURCES",
    "GroundTruth",
    "ListsSceneObjects",
    "Reconnects",
    "ReportsArmFaults",
    "ReportsSuccess",
    "Session",
    "SessionSource",
    "SourceClosed",
    "TakesDisturbances",
    "close_policies",
    "known_sources",
    "make_source",
    "register_source",
    "source_class",
]
