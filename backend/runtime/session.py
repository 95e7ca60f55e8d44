"""Run a session: the one path from an open :class:`~drivers.session.Session` to its result.

The live dashboard, ``patchmon sim session`` and the closed-loop study all run their sessions
through :func:`run_session`: the session's cell, policies, skills and ground truth, the given
monitor, the router configured for the cell, the executor and (optionally) the session's MCAP
recording. A session ends when its caller's ``stop`` says so, when every arm's task has been
done for :data:`DONE_TICKS` calm ticks (both arms back in ``run``), or at its tick limit.

:func:`run_sim_session` opens one simulated episode through the sim source and runs it (what the
study runs per episode and the tests use to show each mode end to end).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from backend.runtime.executor import (
    Executor,
    ExecutorConfig,
    Fault,
    TickResult,
    router_config,
)
from drivers.session import Session
from monitor import PatchMonitor, make_monitor
from monitor.base import Monitor
from patchmon.cell import CellConfig
from patchmon.contracts import ARMS
from patchmon.errors import ConfigError
from patchmon.policy import ChunkPolicy
from patchmon.recording import RecordingWriter
from patchmon.skills import SkillLibrary
from router import Router, RouterConfig, RouterEvent

if TYPE_CHECKING:  # the simulator loads MuJoCo: only the sim's sessions import it
    from drivers.sim.episode import EpisodeConfig, PolicyFactory

DONE_TICKS = 15
"""Calm ticks with every task done that end a session (0.5 s at 30 Hz)."""

MonitorFactory = Callable[[Any, Mapping[str, ChunkPolicy]], Monitor]
"""Builds a session's monitor from its connected cell and its policies."""


def build_monitor(
    name: str,
    *,
    checkpoint: Path | str | None = None,
    cell: CellConfig | None = None,
    belief_fill: str | None = None,
) -> Monitor:
    """A monitor by name (:func:`monitor.make_monitor`) with PATCH's eq. 6 belief fill set
    where one is given (the other monitors have no belief to fill)."""
    mon = make_monitor(name, checkpoint=checkpoint, cell=cell)
    if belief_fill and isinstance(mon, PatchMonitor):
        mon = mon.with_config(belief_fill=belief_fill)
    return mon


@dataclass
class TickSummary:
    """What the closed-loop study needs of one control tick."""

    seq: int
    t: float
    mode: dict[str, str]
    y: dict[str, bool | None]
    """The monitor's trigger on monitor ticks (None between them)."""
    failsafe: dict[str, bool]
    present: dict[str, bool]
    in_corridor: dict[str, bool]
    success: dict[str, bool]


@dataclass
class SessionResult:
    config: dict[str, Any]
    monitor: str
    n_ticks: int
    cell_seconds: float
    """The cell's clock after the last tick."""
    wall_seconds: float
    monitor_ms: float
    success: dict[str, bool] | None
    """Each arm's task success at the end (None: the cell cannot tell)."""
    events: list[RouterEvent]
    faults: list[Fault]
    ticks: list[TickSummary] = field(default_factory=list)
    scenario: dict[str, Any] = field(default_factory=dict)
    end: str = ""
    """``completed``, ``timeout``, or the reason the caller's ``stop`` gave."""


def summarize_tick(res: TickResult) -> TickSummary:
    tr = res.truth
    return TickSummary(
        seq=res.frame.seq,
        t=res.frame.t,
        mode={a: res.decisions[a].mode for a in ARMS},
        y={a: (bool(res.signals[a].y) if res.signals else None) for a in ARMS},
        failsafe={a: (bool(res.signals[a].failsafe) if res.signals else False) for a in ARMS},
        present={a: bool(tr.arms[a].event_present) if tr else False for a in ARMS},
        in_corridor={a: bool(tr.arms[a].in_corridor) if tr else False for a in ARMS},
        success={a: bool(tr.arms[a].task_success) if tr else False for a in ARMS},
    )


def run_session(
    session: Session,
    monitor: Monitor,
    *,
    executor: ExecutorConfig | None = None,
    router: RouterConfig | None = None,
    record: Path | None = None,
    record_meta: Mapping[str, Any] | None = None,
    jpeg_quality: int = 90,
    stop: Callable[[TickResult], str | bool | None] | None = None,
    on_tick: Callable[[TickResult], None] | None = None,
    on_start: Callable[[Executor], None] | None = None,
    stop_when_done: bool = True,
    keep_ticks: bool = True,
) -> SessionResult:
    """Run ``session`` under ``monitor`` until it ends (see the module docstring).

    ``record``: the session's MCAP recording (its metadata: the session's, the monitor's name
    and ``record_meta``); ``stop(tick)``: a reason (or True) ends the session after that tick;
    ``on_start(executor)``: called before the first tick (the live service keeps the executor
    for approvals); ``keep_ticks``: keep a :class:`TickSummary` per tick in the result. The
    caller closes the session."""
    t0 = time.perf_counter()
    cell = session.cell
    cc = cell.cell
    writer = None
    try:
        if record is not None:
            meta = {**session.meta, "monitor": monitor.name, **(record_meta or {})}
            writer = RecordingWriter(Path(record), cc, meta, jpeg_quality=jpeg_quality)
        ex = Executor(
            cell,
            session.policies,
            monitor,
            router=Router(router or router_config(cc)),
            library=session.library,
            config=executor or ExecutorConfig(),
            recorder=writer,
            truth=session.truth,
            holding=session.holding,
            before_frame=session.before_frame,
            on_tick=on_tick,
            clock=session.clock,
        )
        if on_start is not None:
            on_start(ex)
        ticks: list[TickSummary] = []
        done_for = [0]
        end = ["timeout"]
        last_t = [0.0]

        def _stop(res: TickResult) -> bool:
            last_t[0] = res.frame.t
            if keep_ticks:
                ticks.append(summarize_tick(res))
            if stop is not None:
                why = stop(res)
                if why:
                    end[0] = why if isinstance(why, str) else "stopped"
                    return True
            if not (stop_when_done and session.ends_when_done):
                return False
            calm = all(d.mode == "run" for d in res.decisions.values())
            if calm and session.tasks_done(res.truth):
                done_for[0] += 1
                if done_for[0] >= DONE_TICKS:
                    end[0] = "completed"
                    return True
            else:
                done_for[0] = 0
            return False

        try:
            ex.run(session.max_ticks, stop=_stop)
        finally:
            ex.close()
        success = session.success.success() if session.success is not None else None
        return SessionResult(
            config=dict(session.config.__dict__) if session.config is not None else {},
            monitor=monitor.name,
            n_ticks=ex.n_ticks,
            cell_seconds=last_t[0] + 1.0 / float(cc.rate_hz) if ex.n_ticks else 0.0,
            wall_seconds=time.perf_counter() - t0,
            monitor_ms=1e3 * ex.monitor_seconds / max(ex.monitor_ticks, 1),
            success=success,
            events=list(ex.events),
            faults=list(ex.faults),
            ticks=ticks,
            scenario=session.describe() if session.describe is not None else {},
            end=end[0],
        )
    finally:
        if writer is not None:
            writer.close()


def run_sim_session(
    cfg: EpisodeConfig,
    monitor: Monitor | None,
    *,
    monitor_factory: MonitorFactory | None = None,
    executor: ExecutorConfig | None = None,
    router: RouterConfig | None = None,
    library: SkillLibrary | None = None,
    modes: Sequence[str] | None = None,
    record: Path | None = None,
    jpeg_quality: int = 90,
    stop_when_done: bool = True,
    on_tick: Callable[[TickResult], None] | None = None,
    policies: PolicyFactory | None = None,
) -> SessionResult:
    """Open the simulated episode ``cfg`` and run it under ``monitor`` (or the one
    ``monitor_factory`` builds from the connected cell and its policies). ``library``: the
    recovery skills (the sim's by default; an empty one allows only hold and an operator's
    "done"); ``modes`` keeps only the skills of those modes; ``policies``: the factory of a
    learned episode."""
    from drivers.sim.session import SimSource

    if (monitor is None) == (monitor_factory is None):
        raise ConfigError("give exactly one of monitor and monitor_factory")
    source = SimSource(
        cfg, policies=policies, modes=tuple(modes) if modes is not None else None, library=library
    )
    with source.open_episode(cfg) as session:
        if monitor is None:
            monitor = monitor_factory(session.cell, session.policies)
        return run_session(
            session,
            monitor,
            executor=executor,
            router=router,
            record=record,
            jpeg_quality=jpeg_quality,
            stop_when_done=stop_when_done,
            on_tick=on_tick,
        )


__all__ = [
    "DONE_TICKS",
    "MonitorFactory",
    "SessionResult",
    "TickSummary",
    "build_monitor",
    "router_config",
    "run_session",
    "run_sim_session",
    "summarize_tick",
]
