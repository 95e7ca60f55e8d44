"""A closed-loop session on the simulated cell: world + policies (the scripted experts, or the
learned ones through their factory) + monitor + router + recovery skills, run by the
:class:`~backend.runtime.executor.Executor`.

:func:`run_sim_session` is what ``patchmon bench closed-loop`` runs per episode (batch pacing,
deterministic) and what the tests use to show each mode end to end.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from backend.runtime.executor import Executor, ExecutorConfig, Fault, TickResult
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
from monitor.base import Monitor
from patchmon.contracts import ARMS
from patchmon.errors import ConfigError
from patchmon.policy import ChunkPolicy
from patchmon.recording import RecordingWriter
from patchmon.skills import SkillLibrary
from router import Router, RouterConfig, RouterEvent


@dataclass
class TickSummary:
    """What the study needs of one control tick."""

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
    sim_seconds: float
    wall_seconds: float
    monitor_ms: float
    success: dict[str, bool]
    events: list[RouterEvent]
    faults: list[Fault]
    ticks: list[TickSummary] = field(default_factory=list)
    scenario: dict[str, Any] = field(default_factory=dict)


def _summary(res: TickResult) -> TickSummary:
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


def run_sim_session(
    cfg: EpisodeConfig,
    monitor: Monitor | None,
    *,
    monitor_factory: Callable[[SimCell, dict[str, ChunkPolicy]], Monitor] | None = None,
    executor: ExecutorConfig | None = None,
    router: RouterConfig | None = None,
    library: SkillLibrary | None = None,
    modes: Sequence[str] | None = None,
    record: Path | None = None,
    jpeg_quality: int = 90,
    stop_when_done: bool = True,
    on_tick=None,
    policies: PolicyFactory | None = None,
) -> SessionResult:
    """Run one simulated episode under ``monitor`` (or the one ``monitor_factory`` builds
    from the connected cell and its policies) and the router (``library``: the sim's recovery
    skills by default; pass an empty library to allow only hold and an operator's "done";
    ``modes`` keeps only the skills of those modes, e.g. no self-recovery). ``policies``: the
    factory of a ``learned`` episode. A scripted expert says when its task is done; a learned
    policy never does, so with ``stop_when_done`` its arm counts as done while the world says
    its task succeeded (the same 15 calm ticks end the session)."""
    if (monitor is None) == (monitor_factory is None):
        raise ConfigError("give exactly one of monitor and monitor_factory")
    t0 = time.perf_counter()
    cell = SimCell(cfg)
    cell.connect()
    writer = None
    try:
        factory = policies
        policies = episode_policies(cell, cfg, factory)
        lib = library if library is not None else sim_skill_library(cell)
        if modes is not None:  # which recovery sources this cell offers (L^self, L^peer, human)
            lib = SkillLibrary([sk for sk in lib if sk.mode in set(modes)])
        if monitor is None:
            monitor = monitor_factory(cell, policies)
        if record is not None:
            meta = {
                "source": "sim",
                "episode": cfg.__dict__,
                "policy": policy_meta(cfg.policy, factory),
                "monitor": monitor.name,
            }
            writer = RecordingWriter(Path(record), cell.cell, meta, jpeg_quality=jpeg_quality)
        cc = cell.cell
        rcfg = router or RouterConfig(
            gripper_thresholds={a: cc.arms[a].holding_effort for a in ARMS}
        )
        ex = Executor(
            cell,
            policies,
            monitor,
            router=Router(rcfg),
            library=lib,
            config=executor or ExecutorConfig(),
            recorder=writer,
            truth=lambda ctx: cell.truth(ctx, policy_phases(policies)),
            holding=cell.holding_object,
            before_frame=lambda ctx: cell.prepare_scenario(policies),
            on_tick=on_tick,
        )
        n_total = int(round(cfg.seconds * cc.rate_hz))
        ticks: list[TickSummary] = []
        done_at: list[int] = []

        def stop(res: TickResult) -> bool:
            ticks.append(_summary(res))
            if not stop_when_done:
                return False
            calm = all(d.mode == "run" for d in res.decisions.values())
            if calm and tasks_done(policies, res.truth):
                done_at.append(res.frame.seq)
                return len(done_at) >= 15
            done_at.clear()
            return False

        ex.run(n_total, stop=stop)
        success = cell.success()
        result = SessionResult(
            config=dict(cfg.__dict__),
            monitor=monitor.name,
            n_ticks=ex.n_ticks,
            sim_seconds=cell.time,
            wall_seconds=time.perf_counter() - t0,
            monitor_ms=1e3 * ex.monitor_seconds / max(ex.monitor_ticks, 1),
            success=success,
            events=list(ex.events),
            faults=list(ex.faults),
            ticks=ticks,
            scenario=cell.scenario.plan.describe(),
        )
    finally:
        if writer is not None:
            writer.close()
        cell.disconnect()
    return result


__all__ = ["SessionResult", "TickSummary", "run_sim_session"]
