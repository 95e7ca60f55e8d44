"""The executor: one loop per cell — driver → policies → monitor → router → commands.

Per control tick (the cell's rate, 30 Hz)::

    obs = cell.read()
    report finished skill runs / approvals to the router
    contexts: running arms step their policy, an arm acting in a skill run steps the run,
              a held arm reports its policy's preserved context
    frame = Frame(obs, contexts) → recorder (+ ground truth beside it, simulator only)
    every ``monitor_stride``-th tick: signals = monitor.step(frame);
              decisions = router.step(signals, robots, library, now=frame.t)
    apply decisions: pause (hold keeps the arm at its current joint targets, grasp kept; an
              arm that lags its targets by more than ``HOLD_LAG_RAD`` stops where it is),
              resume the same policy object without reset, start / stop skill runs
    cell.send(actions)

Nothing moves on an undecided tick: a driver read error, a policy exception or a monitor
error (the monitor itself returns fail-safe signals) holds every affected arm with its reason,
and the router latches the hold until the monitor reports the region clear again.

Two pacing modes: **batch** (as fast as possible, deterministic: same seed → same session;
the monitor runs in the loop) and **realtime** (paced at the cell's rate on the executor's
clock, :data:`~patchmon.clock.SYSTEM_CLOCK` unless a test passes a simulated one; the
monitor runs in its own thread on the newest frame, the control loop never waits for it, and
the router uses the newest signal — one older than the router's ``max_signal_age_s`` is a
fail-safe hold, and so is having none yet: every arm holds, "waiting for the monitor", until
the monitor's first signals arrive and the router releases them).

Everything the loop sees and decides goes to the session's MCAP recording (when a
:class:`~patchmon.recording.RecordingWriter` is given): frames and truth as usual, per monitor
tick ``/monitor/<arm>`` (ρ, y, box, region mask, fail-safe, latch, audit fields, the maps
quantised to 0–255) and per tick ``/router/<arm>`` (the decision and the events of the tick).
An exception still finishes the file; a live session's writer also hands what it wrote to the
OS every :data:`~patchmon.recording.FLUSH_EVERY_S` of session time, so a killed process loses
at most that much plus a tick, and :func:`~patchmon.recording.recover` (run at the dashboard's
start for a session its dead process left running) gives the file its summary back.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np

from drivers.base import Cell, Observation
from monitor.base import Monitor, failsafe_frame
from patchmon.camera import table_point
from patchmon.cell import CellConfig
from patchmon.clock import SYSTEM_CLOCK, Clock
from patchmon.contracts import (
    ARM_JOINTS,
    ARMS,
    Decision,
    Frame,
    FrameTruth,
    InterventionSignal,
    PolicyContext,
)
from patchmon.errors import ConfigError, PatchmonError
from patchmon.policy import ChunkPolicy, observe_images
from patchmon.recording import RecordingWriter, decision_json, signal_json
from patchmon.settings import DEFAULTS
from patchmon.skills import HUMAN, SkillLibrary, SkillRun
from router import RobotState, Router, RouterConfig, RouterEvent

log = logging.getLogger(__name__)

WAITING_FOR_MONITOR = "waiting for the monitor's first signal"
"""Real-time pacing: the fail-safe reason every arm holds for until the monitor has answered."""

HOLD_LAG_RAD = 0.05
"""A held arm's joint targets stay within this of where its joints are (rad): an arm that lagged
its last targets (a fast move, a policy's jump) stops where it is instead of going on to them;
within it, the targets are kept as sent (an arm that tracks them is held exactly there)."""

TruthFn = Callable[[Mapping[str, PolicyContext]], FrameTruth | None]


class ExecutorError(PatchmonError, RuntimeError):
    """The session cannot go on (the driver can neither read nor hold the arms)."""


@dataclass
class ExecutorConfig:
    """How the loop runs. ``approve_after_s``: a pending human intervention is approved
    automatically after this many seconds of session time (batch studies; None: only
    :meth:`Executor.approve` approves — the dashboard's button)."""

    monitor_stride: int = DEFAULTS.monitor_stride
    realtime: bool = False
    approve_after_s: float | None = None
    record_maps: bool = True
    paced: bool = False
    """Batch mode only: still no faster than the cell's rate (on the executor's clock). The
    simulated cell in the dashboard runs this way — the monitor sees exactly the frames it sees
    in the benchmarks (every ``monitor_stride``-th) and the world waits for it when the CPU is
    short, which a simulator may do and a real rig may not (real rigs use ``realtime``)."""
    monitor_nice: int = 5
    """Real-time pacing: the monitor thread's CPU priority below the control loop's (Linux
    ``nice`` increment of that thread; 0 keeps it equal). On a busy machine the scheduler then
    gives the control loop its ticks first and the monitor the rest."""

    def __post_init__(self) -> None:
        if self.monitor_stride < 1:
            raise ConfigError(f"monitor_stride must be ≥ 1, got {self.monitor_stride}")
        if self.approve_after_s is not None and not self.approve_after_s >= 0:
            raise ConfigError(f"approve_after_s must be ≥ 0 s, got {self.approve_after_s}")


@dataclass
class Fault:
    """Something that went wrong at a tick and what the loop did about it."""

    t: float
    seq: int
    arm: str | None
    kind: str
    """``driver``, ``policy``, ``skill`` or ``monitor``."""
    message: str


@dataclass
class TickResult:
    """One control tick: the frame, the actions sent, this tick's decisions and (on monitor
    ticks) the new signals and the router's events."""

    frame: Frame
    actions: dict[str, np.ndarray]
    decisions: dict[str, Decision]
    signals: dict[str, InterventionSignal] | None = None
    events: tuple[RouterEvent, ...] = ()
    faults: list[Fault] = field(default_factory=list)
    truth: FrameTruth | None = None
    problems: Mapping[str, str] = field(default_factory=dict)
    """Per sensor, why its data is missing this tick (the driver's words, ``Observation``)."""


@dataclass
class _ActiveRun:
    run_id: int
    run: SkillRun
    reported: bool = False
    last_ctx: PolicyContext | None = None
    failed: str = ""
    """Set when stepping the run raised: it is reported as failed and no longer stepped."""


def router_config(cell: CellConfig, **overrides: Any) -> RouterConfig:
    """The router's configuration for ``cell`` (each arm's gripper effort that means holding)."""
    return RouterConfig(
        gripper_thresholds={a: cell.arms[a].holding_effort for a in ARMS}, **overrides
    )


def _hold_target(last: np.ndarray | None, q) -> np.ndarray:
    """What a held arm is sent: its last targets, each arm joint within ``HOLD_LAG_RAD`` of
    where the joint is (the gripper's target as sent: a grasp is kept); its joints where no
    target was sent yet. Unreadable joints (NaN) leave the last targets as they were."""
    q = np.asarray(q, np.float64)
    if last is None:
        return q.copy()
    hold = np.array(last, np.float64)
    n = min(ARM_JOINTS, len(hold), len(q))  # the arm joints; then the gripper
    if np.all(np.isfinite(q[:n])):
        hold[:n] = q[:n] + np.clip(hold[:n] - q[:n], -HOLD_LAG_RAD, HOLD_LAG_RAD)
    return hold


def _hold_context(policy_id: str, q: np.ndarray, horizon: int = 100) -> PolicyContext:
    return PolicyContext(
        policy_id, np.tile(np.asarray(q, np.float64), (horizon, 1)), 0, paused=True
    )


class Executor:
    """The closed loop for one cell (see the module docstring).

    ``cell`` must be connected; ``policies`` are reset and stepped by the executor only;
    ``truth`` (simulator only) gives the ground truth beside each frame; ``holding`` says
    whether an arm holds a task object (for the router's ``free(r)``); ``library`` the
    recovery skills the router may select; ``clock`` what realtime and paced runs keep time
    by (give the cell's clock when the cell has one).
    """

    def __init__(
        self,
        cell: Cell,
        policies: Mapping[str, ChunkPolicy],
        monitor: Monitor,
        *,
        router: Router | None = None,
        library: SkillLibrary | None = None,
        config: ExecutorConfig | None = None,
        recorder: RecordingWriter | None = None,
        truth: TruthFn | None = None,
        holding: Callable[[str], bool] | None = None,
        on_tick: Callable[[TickResult], None] | None = None,
        before_frame: Callable[[Mapping[str, PolicyContext]], None] | None = None,
        clock: Clock = SYSTEM_CLOCK,
    ) -> None:
        missing = [a for a in ARMS if a not in policies]
        if missing:
            raise ConfigError(f"the executor needs a policy for every arm; missing {missing}")
        self.cell = cell
        self.policies = dict(policies)
        self.monitor = monitor
        self.config = config or ExecutorConfig()
        cc = cell.cell
        self.router = router or Router(router_config(cc))
        self.library = library or SkillLibrary()
        self.recorder = recorder
        self.truth_fn = truth
        self.holding = holding
        self.on_tick = on_tick
        self.before_frame = before_frame
        """Called with the tick's contexts before the frame is built (the simulator plans its
        disturbance from the policies' first plans here)."""
        self.clock = clock
        self.top_camera = cc.top_camera()
        self.table_z = float(cc.workspace.z)
        self.decisions: dict[str, Decision] = {a: Decision(a, "run") for a in ARMS}
        self.signals: dict[str, InterventionSignal] = {}
        self.faults: list[Fault] = []
        self.events: list[RouterEvent] = []
        self.n_ticks = 0
        self.monitor_seconds = 0.0
        """Wall time spent in ``monitor.step`` (batch mode), over ``monitor_ticks`` calls."""
        self.monitor_ticks = 0
        self._runs: dict[int, _ActiveRun] = {}
        self._last_action: dict[str, np.ndarray] = {}
        self._held: dict[str, np.ndarray] = {}
        """Each held arm's target, fixed on the hold's first tick."""
        self._pending_since: dict[str, float] = {}
        self._approvals: list[tuple[str, bool, str]] = []
        self._lock = threading.Lock()
        self._worker: _MonitorWorker | None = None
        self._last_obs: Observation | None = None
        self._driver_fault_kind: str | None = None
        self._last_seq: int | None = None
        self.monitor.reset()

    # ------------------------------------------------------------------ operator actions
    def approve(self, arm: str) -> None:
        """Approve the pending human intervention of ``arm`` (takes effect next tick)."""
        with self._lock:
            self._approvals.append((arm, True, ""))

    def deny(self, arm: str, reason: str = "denied by the operator") -> None:
        with self._lock:
            self._approvals.append((arm, False, reason))

    # ------------------------------------------------------------------ the loop
    def run(
        self,
        n_ticks: int,
        *,
        stop: Callable[[TickResult], bool] | None = None,
    ) -> list[TickResult]:
        """Run up to ``n_ticks`` control ticks (``stop(tick)`` True ends early)."""
        period = 1.0 / float(self.cell.cell.rate_hz)
        if self.config.realtime and self._worker is None:
            self._worker = _MonitorWorker(self.monitor, nice=self.config.monitor_nice)
            self._worker.start()
        out: list[TickResult] = []
        clock = self.clock
        try:
            t_next = clock.monotonic()
            for _ in range(int(n_ticks)):
                res = self.tick()
                out.append(res)
                if stop is not None and stop(res):
                    break
                if self.config.realtime or self.config.paced:
                    t_next += period
                    delay = t_next - clock.monotonic()
                    if delay > 0:
                        clock.sleep(delay)
                    else:
                        t_next = clock.monotonic()  # late: do not try to catch up
        finally:
            if self._worker is not None:
                self._worker.stop()
                self._worker = None
        return out

    def tick(self) -> TickResult:
        """One control tick (see the module docstring)."""
        faults: list[Fault] = []
        try:
            obs = self.cell.read()
        except Exception as exc:  # the driver could not read: hold everything we can
            return self._driver_fault(exc)
        if self._last_seq is not None and obs.seq <= self._last_seq:
            # ticks the driver could not read took seq numbers of their own (their holds are
            # recorded): keep every tick's seq unique and increasing
            obs = replace(obs, seq=self._last_seq + 1)
        self._last_seq = obs.seq
        self._last_obs = obs
        self._driver_fault_kind = None
        observe_images(self.policies, obs)
        self._report_to_router(obs.t)

        # 1. contexts (the active chunk of every arm at this tick)
        contexts: dict[str, PolicyContext] = {}
        policy_failed: dict[str, str] = {}
        for arm in ARMS:
            st = obs.arms[arm]
            d = self.decisions[arm]
            active = self._actor_run(arm, d)
            try:
                if active is not None:
                    ctx = active.run.step(st)
                    active.last_ctx = ctx
                elif d.mode == "run":
                    ctx = self.policies[arm].step(st)
                else:
                    ctx = self.policies[arm].context()
            except Exception as exc:
                kind = "skill" if active is not None else "policy"
                if active is not None:
                    active.failed = f"skill failed: {exc}"
                msg = f"{kind} of arm '{arm}' failed: {exc}; holding it"
                log.exception(msg)
                faults.append(Fault(obs.t, obs.seq, arm, kind, msg))
                policy_failed[arm] = msg
                ctx = self._safe_context(arm, st.q)
            contexts[arm] = ctx
        for r in self._runs.values():  # human runs move the world themselves
            if r.run.actor == HUMAN and not (r.run.done or r.reported or r.failed):
                try:
                    r.run.step(None)
                except Exception as exc:
                    r.failed = f"human intervention failed: {exc}"
                    faults.append(Fault(obs.t, obs.seq, None, "skill", r.failed))

        if self.before_frame is not None:
            self.before_frame(contexts)
        frame = Frame(obs.seq, obs.t, obs.top, obs.wrist, obs.arms, contexts)
        truth = self.truth_fn(contexts) if self.truth_fn is not None else None

        # 2. monitor + router
        signals = None
        events: tuple[RouterEvent, ...] = ()
        if self.config.realtime:
            assert self._worker is not None
            if obs.seq % self.config.monitor_stride == 0:
                self._worker.submit(frame)
            new = self._worker.latest()
            if new is not None and (not self.signals or self._newer(new)):
                signals = new
        elif obs.seq % self.config.monitor_stride == 0 or not self.signals:
            t0 = time.perf_counter()
            signals = self.monitor.step(frame)
            self.monitor_seconds += time.perf_counter() - t0
            self.monitor_ticks += 1
        stale = self._stale(obs.t)
        if signals is not None or policy_failed or stale:
            use = dict(signals) if signals is not None else dict(self.signals)
            if not use:  # real time: the monitor has not answered yet
                use = failsafe_frame(frame, WAITING_FOR_MONITOR, monitor=self.monitor.name)
            if signals is not None:
                self.signals = dict(signals)
            for arm, msg in policy_failed.items():
                use[arm] = failsafe_frame(frame, msg, monitor=self.monitor.name)[arm]
            decisions = self.router.step(
                use,
                self._robots(obs),
                self.library,
                now=obs.t,
                contexts=contexts,
                points=self._points(use),
            )
            events = self.router.events
            self.events.extend(events)
            self._apply(decisions, obs)
        if faults:
            self.faults.extend(faults)

        # 3. actions
        actions = {arm: self._action(arm, obs, contexts) for arm in ARMS}
        res = TickResult(
            frame, actions, dict(self.decisions), signals, events, faults, truth, obs.problems
        )
        self._record(res)
        try:
            self.cell.send(actions)
        except Exception as exc:
            raise ExecutorError(f"the driver refused the commands: {exc}") from exc
        self._last_action = {a: np.asarray(v, np.float64).copy() for a, v in actions.items()}
        self.n_ticks += 1
        if self.on_tick is not None:
            self.on_tick(res)
        return res

    # ------------------------------------------------------------------ internals
    def _newer(self, sigs: Mapping[str, InterventionSignal]) -> bool:
        old = next(iter(self.signals.values()))
        return next(iter(sigs.values())).seq > old.seq

    def _stale(self, now: float) -> bool:
        """Whether the newest signal is too old to act on. In real time no signal yet counts
        as stale (fail safe); batch mode runs the monitor on the first tick, so it has one."""
        if not self.signals:
            return self.config.realtime
        age = self.router.config.max_signal_age_s
        if age is None:
            return False
        t = next(iter(self.signals.values())).t
        return not (math.isfinite(t) and now - t <= age)

    def _actor_run(self, arm: str, d: Decision) -> _ActiveRun | None:
        rid = d.extras.get("run_id")
        if rid is None or d.actor != arm:
            return None
        r = self._runs.get(int(rid))
        if r is None or r.reported or r.failed or r.run.done:
            return None
        return r

    def _safe_context(self, arm: str, q: np.ndarray) -> PolicyContext:
        try:
            return self.policies[arm].context()
        except Exception:
            return _hold_context(getattr(self.policies[arm], "policy_id", ""), q)

    def _report_to_router(self, now: float) -> None:
        for rid, r in self._runs.items():
            if r.reported:
                continue
            if r.run.done or r.failed:
                ok = bool(r.run.ok) and not r.failed
                self.router.skill_finished(rid, ok=ok, reason=r.failed or r.run.reason)
                r.reported = True
        with self._lock:
            approvals, self._approvals = self._approvals, []
        for arm, yes, reason in approvals:
            if yes:
                self.router.approve(arm)
            else:
                self.router.deny(arm, reason)
        after = self.config.approve_after_s
        if after is not None:
            for arm, since in list(self._pending_since.items()):
                if now - since >= after:
                    self.router.approve(arm)
                    del self._pending_since[arm]

    def _robots(self, obs: Observation) -> dict[str, RobotState]:
        out = {}
        for arm in ARMS:
            busy = any(not r.reported and r.run.actor == arm for r in self._runs.values())
            holding = bool(self.holding(arm)) if self.holding is not None else False
            out[arm] = RobotState.from_arm(
                obs.arms[arm], executing_intervention=busy, holding_object=holding
            )
        return out

    def _points(self, sigs: Mapping[str, InterventionSignal]) -> dict[str, tuple]:
        pts = {}
        for arm, s in sigs.items():
            if s.box is not None:
                with contextlib.suppress(ValueError):
                    pts[arm] = table_point(self.top_camera, s.box, self.table_z)
        return pts

    def _apply(self, decisions: Mapping[str, Decision], obs: Observation) -> None:
        named = set()
        for arm in ARMS:
            d = decisions[arm]
            pol = self.policies[arm]
            rid = d.extras.get("run_id")
            if rid is not None:
                named.add(int(rid))
            if d.mode == "run":
                if d.extras.get("resume") and pol.paused:
                    pol.resume(obs.arms[arm])
            elif not pol.paused:
                pol.pause()
            if d.mode == "human_int":
                approval = d.extras.get("approval")
                if approval == "pending":
                    self._pending_since.setdefault(arm, obs.t)
                else:
                    self._pending_since.pop(arm, None)
                if approval == "approved" and rid is not None and int(rid) not in self._runs:
                    self._start(int(rid), d, HUMAN, None)
            else:
                self._pending_since.pop(arm, None)
            if rid is not None and d.actor == arm and int(rid) not in self._runs:
                self._start(int(rid), d, arm, obs.arms[arm])
            self.decisions[arm] = d
        for rid, r in self._runs.items():  # cancelled: no decision names it any more
            if not r.reported and rid not in named:
                self.router.skill_finished(rid, ok=False, reason="cancelled")
                r.reported = True

    def _start(self, rid: int, d: Decision, actor: str, state) -> None:
        info = self.router.run(rid)
        if d.skill is None or info is None:
            if actor == HUMAN:
                return  # no simulated human for this target: the operator reports "done"
            self.router.skill_finished(rid, ok=False, reason="no skill to start")
            return
        try:
            run = self.library.get(d.skill).start(actor, info.target, state)
        except Exception as exc:
            msg = f"skill {d.skill!r} could not start: {exc}"
            log.exception(msg)
            self.faults.append(Fault(math.nan, -1, d.arm, "skill", msg))
            self.router.skill_finished(rid, ok=False, reason=msg)
            return
        self._runs[rid] = _ActiveRun(rid, run)

    def _action(
        self, arm: str, obs: Observation, contexts: Mapping[str, PolicyContext]
    ) -> np.ndarray:
        """The arm's action this tick. A hold's target is fixed on its first tick
        (:func:`_hold_target`) and sent again while the hold lasts, so it never creeps."""
        action, holds = self._next_action(arm, obs, contexts)
        if not holds:
            self._held.pop(arm, None)
            return action
        if arm not in self._held:
            self._held[arm] = _hold_target(self._last_action.get(arm), obs.arms[arm].q)
        return self._held[arm]

    def _next_action(
        self, arm: str, obs: Observation, contexts: Mapping[str, PolicyContext]
    ) -> tuple[np.ndarray | None, bool]:
        """``(action, False)``, or ``(None, True)`` where the arm holds."""
        d = self.decisions[arm]
        st = obs.arms[arm]
        hold = (None, True)
        active = self._actor_run(arm, d)
        if active is not None:
            ctx = active.last_ctx
            if ctx is None or ctx is not contexts.get(arm):  # started this tick
                try:
                    ctx = active.run.step(st)
                    active.last_ctx = ctx
                except Exception as exc:
                    active.failed = f"skill failed: {exc}"
                    return hold
            if ctx is None:
                return hold
            return np.asarray(ctx.chunk[ctx.chunk_step], np.float64), False
        if d.mode != "run":
            return hold
        pol = self.policies[arm]
        ctx = contexts.get(arm)
        if ctx is None or ctx.paused or pol.paused:
            try:
                ctx = pol.step(st)  # resumed this tick
            except Exception:
                return hold
        row = np.asarray(ctx.chunk[ctx.chunk_step], np.float64)
        return (row, False) if np.all(np.isfinite(row)) else hold

    def _driver_fault(self, exc: Exception) -> TickResult:
        msg = f"the driver could not read the cell: {exc}; holding both arms"
        kind = type(exc).__name__
        if self._driver_fault_kind != kind:  # once per streak, not at the control rate
            log.error(msg)
            self._driver_fault_kind = kind
        else:
            log.debug(msg)
        last = self._last_obs
        t = last.t + 1.0 / self.cell.cell.rate_hz if last is not None else 0.0
        seq = self._last_seq + 1 if self._last_seq is not None else 0
        self._last_seq = seq
        fault = Fault(t, seq, None, "driver", msg)
        self.faults.append(fault)
        sigs = failsafe_frame(None, msg, monitor=self.monitor.name)
        sigs = {a: _with_time(s, seq, t) for a, s in sigs.items()}
        robots = {a: RobotState() for a in ARMS}
        self.decisions = dict(self.router.step(sigs, robots, self.library, now=t))
        self.events.extend(self.router.events)
        if not self._last_action:
            raise ExecutorError(msg) from exc
        try:
            self.cell.send(dict(self._last_action))
        except Exception as exc2:
            raise ExecutorError(f"{msg}; and the hold could not be sent: {exc2}") from exc2
        self.signals = dict(sigs)
        frame = Frame(seq, t, None, {}, {}, {})
        res = TickResult(
            frame, dict(self._last_action), dict(self.decisions), sigs, self.router.events, [fault]
        )
        self._record_decisions(res)
        self.n_ticks += 1
        if self.on_tick is not None:
            self.on_tick(res)
        return res

    def _record(self, res: TickResult) -> None:
        if self.recorder is None:
            return
        self.recorder.write(res.frame, res.truth, signals=res.signals)
        self._record_decisions(res)

    def _record_decisions(self, res: TickResult) -> None:
        """The tick's monitor signals and router decisions (a driver-fault tick has no frame
        to record, but its hold and its reason are)."""
        rec = self.recorder
        if rec is None:
            return
        f = res.frame
        if res.signals is not None:
            for arm, s in res.signals.items():
                rec.write_json(
                    f"/monitor/{arm}",
                    "patchmon.InterventionSignal",
                    signal_json(s, maps=self.config.record_maps),
                    t=f.t,
                    seq=f.seq,
                )
        for arm in ARMS:
            evs = [_event_json(e) for e in res.events if e.arm == arm]
            rec.write_json(
                f"/router/{arm}",
                "patchmon.Decision",
                {
                    "decision": decision_json(res.decisions[arm]),
                    "events": evs,
                    "faults": [asdict(x) for x in res.faults if x.arm in (arm, None)],
                },
                t=f.t,
                seq=f.seq,
            )

    def close(self) -> None:
        if self._worker is not None:
            self._worker.stop()
            self._worker = None


def _with_time(s: InterventionSignal, seq: int, t: float) -> InterventionSignal:
    return replace(s, seq=seq, t=t)


class _MonitorWorker:
    """The monitor in its own thread for real-time pacing: it always works on the newest
    submitted frame (older ones are dropped) and publishes the newest signals."""

    def __init__(self, monitor: Monitor, nice: int = 0) -> None:
        self.monitor = monitor
        self.nice = int(nice)
        self.native_id: int | None = None
        self._frame: Frame | None = None
        self._signals: dict[str, InterventionSignal] | None = None
        self._cv = threading.Condition()
        self._stop = False
        self._thread = threading.Thread(target=self._loop, name="patchmon-monitor", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def submit(self, frame: Frame) -> None:
        with self._cv:
            self._frame = frame
            self._cv.notify()

    def latest(self) -> dict[str, InterventionSignal] | None:
        with self._cv:
            s, self._signals = self._signals, None
            return s

    def stop(self) -> None:
        with self._cv:
            self._stop = True
            self._cv.notify()
        self._thread.join(timeout=5.0)

    def _loop(self) -> None:
        self.native_id = threading.get_native_id()
        if self.nice > 0 and hasattr(os, "setpriority"):
            try:  # Linux: a thread is a task; this lowers only the monitor thread
                base = os.getpriority(os.PRIO_PROCESS, self.native_id)
                os.setpriority(os.PRIO_PROCESS, self.native_id, min(19, base + self.nice))
            except OSError as exc:
                log.warning("could not lower the monitor thread's priority: %s", exc)
        while True:
            with self._cv:
                while self._frame is None and not self._stop:
                    self._cv.wait()
                if self._stop:
                    return
                frame, self._frame = self._frame, None
            sigs = self.monitor.step(frame)  # never raises (fail-safe signals)
            with self._cv:
                self._signals = sigs


# --------------------------------------------------------------------------- JSON forms


def _event_json(e: RouterEvent) -> dict[str, Any]:
    d = asdict(e)
    d["box"] = list(e.box) if e.box is not None else None
    for k in ("rho",):
        v = d.get(k)
        if isinstance(v, float) and not math.isfinite(v):
            d[k] = None
    return d


__all__ = [
    "Executor",
    "ExecutorConfig",
    "ExecutorError",
    "Fault",
    "TickResult",
    "WAITING_FOR_MONITOR",
    "router_config",
]
