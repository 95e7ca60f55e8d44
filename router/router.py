"""PATCH-Router: the hold / self / peer / human state machine (paper Sec. 3.3, eq. 10, and the
appendix table "PATCH-Router rule-based interface", lines 1–8).

Pure and deterministic: no I/O, no clock of its own. Time is the ``now`` the executor passes to
:meth:`Router.step` (the session clock of the tick, ``Frame.t``); signal age is measured
against it.

What the executor calls, every tick, in this order
-------------------------------------------------

1. **Report what happened since the last tick** (each returns True if it changed something,
   False if it was stale or did not apply — never raises for a late click):

   - :meth:`Router.skill_finished` ``(run_id, ok=run.ok, reason=run.reason)`` for every skill
     run it started that is now ``done``, *and* for every run it stopped because no decision
     names its ``run_id`` any more (a cancelled run; report ``ok=False, reason="cancelled"``).
     A run — cancelled or not — keeps its actor busy until it is reported finished.
   - :meth:`Router.approve` ``(arm)`` / :meth:`Router.deny` ``(arm, reason)`` when the operator
     answers a pending human intervention.

2. ``decisions = router.step(signals, robots, library, now=frame.t, contexts=frame.policy)``
   with one :class:`~patchmon.contracts.InterventionSignal` per arm (a missing arm holds),
   one :class:`~router.availability.RobotState` per arm, and the skill library.

3. **Apply each** :class:`~patchmon.contracts.Decision` ``d``:

   - ``run``: step the arm's policy. When ``d.extras.get("resume")`` is True the policy was
     paused: ``policy.resume(state)`` first — *never* ``reset`` (``d.extras["reset"]`` is
     False; ``d.resume_policy_id`` / ``d.resume_chunk_step`` name what is resumed).
   - any other mode: the arm's policy is paused (its context preserved; ``d.resume_*`` say
     which policy and chunk step will be resumed). The arm holds still, **unless** it is the
     actor of the run named by ``d.extras["run_id"]`` (``d.actor == d.arm``): then, if this
     ``run_id`` is new, start ``library.get(d.skill).start(d.arm, router.run(run_id).target,
     state)`` and step that run every tick.
   - ``peer_robot_int``: both arms get this mode with the same ``run_id``. The blocked arm's
     decision has ``actor`` = the peer (it holds); the peer's decision has ``actor`` = itself
     and ``extras["for_arm"]`` = the blocked arm (its own policy is paused while it runs the
     skill; it returns to ``run`` with ``resume`` once the run is reported finished).
   - ``human_int``: show ``d.target_box`` to the operator. ``extras["approval"]`` is
     ``"pending"`` (wait for approve/deny; nothing moves) or ``"approved"`` with a ``run_id``:
     start ``library.get(d.skill).start("human", target, None)`` when ``d.skill`` is set,
     otherwise wait for the operator's "done"; report either with :meth:`Router.skill_finished`.
     A denial turns the decision into ``hold`` with ``extras["approval"] == "denied"``.
   - ``hold``: hold; ``extras["failsafe"]`` is True when the monitor could not decide.
   - Stop every run of yours whose ``run_id`` no decision names (cancelled by a fail-safe or
     an escalation) and report it with :meth:`Router.skill_finished`.

4. Record :attr:`Router.events` (the transitions of this step).

Rules (rule table lines; arm ``i``, peer ``j``)
-----------------------------------------------

- 2: ``y = 0`` and nothing latched → ``run``. A latched arm returns to ``run`` only when the
  monitor reports the region clear for the release window (see :class:`~router.RouterConfig`)
  and no skill run for or by it is still going.
- 3: ``y = 1`` → ``hold`` (the trigger tick always answers ``hold``; the router stores the
  policy context the executor passed, and the signal's policy id, ``q``, ``tau`` and box).
- 4–7, from the next tick on while ``y = 1``: ``free(i)`` and a self skill can clear the
  region → ``self_recovery``; else ``free(j)`` (and ``j`` neither latched nor triggered nor
  busy) and a peer skill can → ``peer_robot_int``; else ``human_int`` (pending approval).
- 8: the selected mode stays latched until release. A run that finishes before release
  leaves the arm in ``hold`` (no automatic retry); ``escalate_after_s`` may escalate it
  (and a self/peer mode that lasts too long) to ``human_int``. A denial holds until release.
- Fail-safe (``failsafe=True``, missing signal, stale signal): ``hold``, latched like a
  trigger, with the reason; it cancels any run by or for the arm and never starts one.

One transition per arm per step: every change of an arm's decision mode is one
:class:`RouterEvent` in :attr:`Router.events`. Reports (:meth:`Router.skill_finished`,
:meth:`Router.approve`, :meth:`Router.deny`) take effect in the next step's decisions.

``Decision.extras`` (plain JSON values)
---------------------------------------

``latched`` (bool, always): the arm has its own latched intervention event.
``clear_ticks`` / ``release_window`` (int, while latched): progress toward release.
``run_id`` (int): the skill run this decision names (self, peer — on both arms' decisions —
or approved human). ``for_arm`` (str): on the peer actor's decision, the arm it serves.
``approval`` (``"pending"`` / ``"approved"`` / ``"denied"``): the human request's state.
``failsafe`` (bool): holding because the monitor could not decide (or no/stale signal).
``cancelled_run`` (int): a run this arm acts in was cancelled; stop it and report it.
``resume`` / ``reset`` (True / False): on the ``run`` decision that ends a hold or a peer run.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace

from patchmon.contracts import ARMS, Decision, InterventionSignal, PolicyContext, peer_of
from patchmon.errors import PatchmonError
from patchmon.skills import HUMAN, SkillLibrary, Target

from .availability import RobotState, free, why_not_free
from .config import RouterConfig

Box = tuple[float, float, float, float]
Point = tuple[float, float, float]

RUN = "run"
HOLD = "hold"
SELF = "self_recovery"
PEER = "peer_robot_int"
HUMAN_INT = "human_int"

_CLEAR = "clear"
_TRIGGERED = "triggered"
_FAILSAFE = "failsafe"
_MISSING = "missing"
_STALE = "stale"
_FAILSAFE_KINDS = (_FAILSAFE, _MISSING, _STALE)


class RouterError(PatchmonError, ValueError):
    """The router was called with inputs that break its contract (time going backwards, a
    signal filed under another arm's id, an unknown arm)."""


@dataclass(frozen=True)
class RouterEvent:
    """One transition of one arm's decision mode, with the signal that caused it."""

    t: float
    arm: str
    from_mode: str
    to_mode: str
    reason: str
    seq: int
    y: bool | None
    """The signal's ``y``; None when no signal arrived for the arm."""
    rho: float
    box: Box | None
    failsafe: bool
    """The signal failed safe, or it was missing or stale."""
    monitor: str
    skill: str | None = None
    actor: str | None = None
    run_id: int | None = None


@dataclass(frozen=True)
class RouterRun:
    """A skill run the router selected (self, peer, or an approved human intervention).

    ``actor``: the arm that moves, or ``"human"``; ``target_arm``: the blocked arm it serves;
    ``target``: what to pass to ``RecoverySkill.start``. ``cancelled``: the router no longer
    wants it (fail-safe or escalation); the executor must stop it and report it finished.
    """

    run_id: int
    skill: str | None
    mode: str
    actor: str
    target_arm: str
    target: Target
    started: float
    cancelled: bool = False
    cancel_reason: str = ""


@dataclass(frozen=True)
class RouterArmState:
    """A snapshot of one arm in the router (:meth:`Router.state`).

    ``mode`` / ``since``: the arm's last decision mode and the time it began. ``latched``: an
    intervention event of this arm is latched (triggered or failed safe, not yet released);
    then ``latched_mode`` is its mode, ``latched_since`` when it was triggered, ``target`` the
    latched evidence target, and ``preserved`` / ``policy_id`` / ``chunk_step`` / ``q`` /
    ``tau`` the state preserved at the trigger (the resume point). ``clear_ticks`` counts
    consecutive clear ticks toward ``release_window``. ``serving_for`` / ``serving_run``: this
    arm is the peer actor of a run for the other arm. ``cancelled_runs``: runs this arm acts in
    that were cancelled and not yet reported finished.
    """

    arm: str
    mode: str
    since: float
    reason: str
    latched: bool
    latched_mode: str | None = None
    latched_since: float | None = None
    trigger_seq: int | None = None
    target: Target | None = None
    preserved: PolicyContext | None = None
    policy_id: str | None = None
    chunk_step: int | None = None
    q: tuple[float, ...] | None = None
    tau: tuple[float, ...] | None = None
    clear_ticks: int = 0
    release_window: int = 1
    skill: str | None = None
    actor: str | None = None
    run_id: int | None = None
    approval: str | None = None
    exhausted: bool = False
    denied: bool = False
    failsafe: bool = False
    serving_for: str | None = None
    serving_run: int | None = None
    cancelled_runs: tuple[int, ...] = ()
    triggers: int = 0
    releases: int = 0


# --------------------------------------------------------------------------- internal state


@dataclass
class _Latch:
    mode: str
    since: float
    triggered_at: float
    trigger_seq: int
    policy_id: str | None
    preserved: PolicyContext | None
    q: tuple[float, ...]
    tau: tuple[float, ...]
    box: Box | None
    reason: str
    failsafe: bool = False
    target: Target | None = None
    skill: str | None = None
    actor: str | None = None
    run_id: int | None = None
    approval: str | None = None
    exhausted: bool = False
    denied: bool = False


@dataclass
class _Slot:
    mode: str = RUN
    since: float = float("nan")
    reason: str = ""
    latch: _Latch | None = None
    clear_ticks: int = 0
    release_window: int = 1
    actor_preserved: PolicyContext | None = None
    triggers: int = 0
    releases: int = 0


@dataclass
class _Tick:
    """Per-step scratch: what each arm's signal says and what changed."""

    kind: dict[str, str] = field(default_factory=dict)
    why: dict[str, str] = field(default_factory=dict)
    changed: set[str] = field(default_factory=set)
    resumed: dict[str, tuple[str | None, int | None, str]] = field(default_factory=dict)


def _ctx_fields(
    ctx: PolicyContext | None, fallback_id: str | None
) -> tuple[str | None, int | None]:
    if ctx is None:
        return fallback_id, None
    return ctx.policy_id, ctx.chunk_step


def _box(box: object) -> Box | None:
    if box is None:
        return None
    b = tuple(float(v) for v in box)  # type: ignore[union-attr]
    return (b[0], b[1], b[2], b[3])


class Router:
    """PATCH-Router for the two arms of the cell (see the module docstring for the executor's
    per-tick calls and the rules)."""

    def __init__(self, config: RouterConfig | None = None) -> None:
        self.config = config or RouterConfig()
        self._next_run = 1
        """Run ids keep increasing across :meth:`reset`, so a late report never matches."""
        self.reset()

    # ------------------------------------------------------------------ inspection

    def reset(self) -> None:
        """Forget every latch, run and counter (a new session). Run ids are not reused."""
        self._slots: dict[str, _Slot] = {arm: _Slot() for arm in ARMS}
        self._runs: dict[int, RouterRun] = {}
        self._now: float | None = None
        self._events: tuple[RouterEvent, ...] = ()
        self._decisions: dict[str, Decision] = {}

    @property
    def events(self) -> tuple[RouterEvent, ...]:
        """The transitions of the latest :meth:`step` (one per arm whose mode changed)."""
        return self._events

    @property
    def decisions(self) -> dict[str, Decision]:
        """The decisions of the latest :meth:`step`."""
        return dict(self._decisions)

    @property
    def now(self) -> float | None:
        """The ``now`` of the latest :meth:`step` (None before the first)."""
        return self._now

    def runs(self) -> tuple[RouterRun, ...]:
        """Every run not yet reported finished (including cancelled ones), by id."""
        return tuple(self._runs[k] for k in sorted(self._runs))

    def run(self, run_id: int) -> RouterRun | None:
        """The run ``run_id`` while it is not reported finished, else None."""
        return self._runs.get(run_id)

    def state(self, arm: str) -> RouterArmState:
        """A snapshot of ``arm`` in the router."""
        slot = self._slot(arm)
        latch = slot.latch
        serving = self._serving(arm)
        cancelled = tuple(r.run_id for r in self.runs() if r.cancelled and r.actor == arm)
        base = dict(
            arm=arm,
            mode=slot.mode,
            since=slot.since,
            reason=slot.reason,
            latched=latch is not None,
            clear_ticks=slot.clear_ticks,
            release_window=slot.release_window,
            serving_for=serving.target_arm if serving else None,
            serving_run=serving.run_id if serving else None,
            cancelled_runs=cancelled,
            triggers=slot.triggers,
            releases=slot.releases,
        )
        if latch is None:
            return RouterArmState(**base)  # type: ignore[arg-type]
        policy_id, chunk_step = _ctx_fields(latch.preserved, latch.policy_id)
        return RouterArmState(
            **base,  # type: ignore[arg-type]
            latched_mode=latch.mode,
            latched_since=latch.triggered_at,
            trigger_seq=latch.trigger_seq,
            target=latch.target,
            preserved=latch.preserved,
            policy_id=policy_id,
            chunk_step=chunk_step,
            q=latch.q,
            tau=latch.tau,
            skill=latch.skill,
            actor=latch.actor,
            run_id=latch.run_id,
            approval=latch.approval,
            exhausted=latch.exhausted,
            denied=latch.denied,
            failsafe=latch.failsafe,
        )

    # ------------------------------------------------------------------ executor reports

    def skill_finished(self, run_id: int, *, ok: bool, reason: str = "") -> bool:
        """The executor reports that run ``run_id`` is done (``ok``: it believes it cleared the
        target) or that it stopped a cancelled run. The actor is free again from the next step.
        If the served arm is still latched it goes to ``hold`` (latched, no automatic retry)
        until the monitor reports the region clear — ``ok`` does not release anything.
        Returns False for an unknown or already reported run."""
        run = self._runs.pop(run_id, None)
        if run is None:
            return False
        latch = self._slots[run.target_arm].latch
        if not run.cancelled and latch is not None and latch.run_id == run_id:
            outcome = "finished" if ok else f"failed ({reason or 'no reason given'})"
            who = HUMAN if run.actor == HUMAN else f"arm {run.actor!r}"
            latch.mode = HOLD
            latch.since = self._now if self._now is not None else latch.since
            latch.run_id = None
            latch.exhausted = True
            latch.reason = (
                f"{run.skill or 'intervention'} by {who} {outcome}; holding until the monitor "
                "reports the region cleared for the release window"
            )
        return True

    def approve(self, arm: str) -> bool:
        """The operator approved the pending human intervention for ``arm``: from the next step
        its decision is ``human_int`` with ``approval="approved"`` and a ``run_id``. Returns
        False (and changes nothing) when no human intervention is pending for ``arm``."""
        latch = self._slot(arm).latch
        if latch is None or latch.mode != HUMAN_INT or latch.approval != "pending":
            return False
        assert latch.target is not None
        latch.approval = "approved"
        latch.run_id = self._new_run(
            skill=latch.skill, mode=HUMAN_INT, actor=HUMAN, target_arm=arm, target=latch.target
        )
        latch.reason = "human intervention approved; waiting for the region to clear"
        return True

    def deny(self, arm: str, reason: str = "") -> bool:
        """The operator denied the pending human intervention for ``arm``: from the next step
        the arm is in ``hold`` (``extras["approval"] == "denied"``) until the monitor reports
        the region clear; it is not asked again for this event. Returns False when no human
        intervention is pending for ``arm``."""
        latch = self._slot(arm).latch
        if latch is None or latch.mode != HUMAN_INT or latch.approval != "pending":
            return False
        latch.mode = HOLD
        latch.since = self._now if self._now is not None else latch.since
        latch.approval = "denied"
        latch.denied = True
        latch.reason = (
            f"human intervention denied by the operator{': ' + reason if reason else ''}; "
            "holding until the monitor reports the region cleared"
        )
        return True

    # ------------------------------------------------------------------ the tick

    def step(
        self,
        signals: Mapping[str, InterventionSignal],
        robots: Mapping[str, RobotState],
        library: SkillLibrary,
        *,
        now: float,
        contexts: Mapping[str, PolicyContext] | None = None,
        points: Mapping[str, Point] | None = None,
    ) -> dict[str, Decision]:
        """Decide every arm for the tick at session time ``now`` (s).

        ``signals``: the monitor's signal per arm (an absent arm holds as a fail-safe).
        ``robots``: availability per arm (an absent arm is not free). ``library``: L^self,
        L^peer and the human skill. ``contexts``: the executor's current policy context per arm
        (``Frame.policy``); the one of the trigger tick is preserved as the resume point (when
        absent, the signal's ``policy_id`` is kept and the chunk step is unknown). ``points``:
        the world point of each arm's evidence box when the executor back-projected it
        (becomes ``Target.point``). Returns one decision per arm of ``ARMS``.
        """
        now = float(now)
        if not math.isfinite(now):
            raise RouterError(f"router step needs a finite session time, got now={now!r}")
        if self._now is not None and now < self._now:
            raise RouterError(
                f"router time went backwards: now={now} after {self._now}; pass Frame.t "
                "of each tick in order (reset() for a new session)"
            )
        for key, sig in signals.items():
            if key not in ARMS:
                raise RouterError(f"signal for unknown arm {key!r}; expected one of {ARMS}")
            if sig.arm != key:
                raise RouterError(f"signal filed under {key!r} is for arm {sig.arm!r}")
        for key in robots:
            if key not in ARMS:
                raise RouterError(f"availability for unknown arm {key!r}; expected one of {ARMS}")
        self._now = now
        contexts = contexts or {}
        points = points or {}
        tick = _Tick()
        for arm in ARMS:
            tick.kind[arm], tick.why[arm] = self._classify(arm, signals.get(arm), now)

        # fail-safe: hold, latched; cancel every run by or for the arm; start nothing
        for arm in ARMS:
            if tick.kind[arm] not in _FAILSAFE_KINDS:
                continue
            slot = self._slots[arm]
            slot.clear_ticks = 0
            why = tick.why[arm]
            self._cancel(lambda r, a=arm: a in (r.actor, r.target_arm), f"{arm}: {why}")
            if slot.latch is None:
                self._trigger(arm, signals.get(arm), now, contexts, why, failsafe=True)
            else:
                self._to_hold(slot.latch, why)
                slot.latch.failsafe = True

        # line 3 (trigger) and line 2 (clearance for the release window)
        for arm in ARMS:
            slot = self._slots[arm]
            kind = tick.kind[arm]
            if kind == _TRIGGERED:
                slot.clear_ticks = 0
                if slot.latch is None:
                    self._trigger(arm, signals[arm], now, contexts, "", failsafe=False)
                    tick.changed.add(arm)
                else:
                    latch = slot.latch
                    if latch.failsafe:
                        latch.failsafe = False
                        if latch.mode == HOLD:
                            latch.reason = (
                                f"monitor triggered again (rho={signals[arm].rho:.3g}) after a "
                                "fail-safe; holding"
                            )
                    box = _box(signals[arm].box)
                    if box is not None:
                        latch.box = box
            elif kind == _CLEAR and slot.latch is not None:
                slot.clear_ticks += 1
                slot.release_window = self._window(signals[arm])
                if slot.clear_ticks >= slot.release_window and not self._blocked(arm):
                    self._release(arm, tick)

        # line 8: an optional timeout escalates (never resumes)
        limit = self.config.escalate_after_s
        if limit is not None:
            for arm in ARMS:
                latch = self._slots[arm].latch
                if (
                    latch is None
                    or tick.kind[arm] != _TRIGGERED
                    or arm in tick.changed
                    or latch.denied
                    or self._serving(arm) is not None
                    or latch.mode not in (HOLD, SELF, PEER)
                    or (latch.mode == HOLD and not latch.exhausted)
                    or now - latch.since < limit
                ):
                    continue
                waited = now - latch.since
                self._cancel(
                    lambda r, a=arm: r.target_arm == a,
                    f"{arm}: escalated to a human after {waited:.1f} s",
                )
                self._select_human(
                    arm,
                    signals[arm],
                    library,
                    now,
                    points,
                    f"{latch.mode} did not clear the region within {limit:g} s; "
                    "escalated to a human intervention",
                )
                tick.changed.add(arm)

        # lines 4-7: select a source for a held, triggered arm (from the tick after the trigger)
        for arm in ARMS:
            latch = self._slots[arm].latch
            if (
                latch is None
                or latch.mode != HOLD
                or self._slots[arm].mode != HOLD
                or tick.kind[arm] != _TRIGGERED
                or arm in tick.changed
                or latch.exhausted
                or latch.denied
                or self._blocked(arm)
            ):
                continue
            self._select(arm, signals, robots, library, now, contexts, points, tick)

        decisions = {arm: self._decide(arm, tick) for arm in ARMS}
        events = []
        for arm in ARMS:
            slot = self._slots[arm]
            d = decisions[arm]
            if d.mode != slot.mode or math.isnan(slot.since):
                if d.mode != slot.mode:
                    events.append(
                        self._event(arm, slot.mode, d, signals.get(arm), now, tick.kind[arm])
                    )
                slot.mode, slot.since = d.mode, now
            slot.reason = d.reason
        self._events = tuple(events)
        self._decisions = decisions
        return dict(decisions)

    # ------------------------------------------------------------------ helpers

    def _slot(self, arm: str) -> _Slot:
        try:
            return self._slots[arm]
        except KeyError:
            raise RouterError(f"unknown arm {arm!r}; expected one of {ARMS}") from None

    def _classify(self, arm: str, sig: InterventionSignal | None, now: float) -> tuple[str, str]:
        if sig is None:
            return _MISSING, f"no intervention signal for arm {arm!r} this tick; holding"
        if sig.failsafe:
            return _FAILSAFE, (
                f"monitor failed safe for arm {arm!r}: {sig.reason or 'no reason given'}; holding"
            )
        age_limit = self.config.max_signal_age_s
        if age_limit is not None:
            t = float(sig.t)
            if not math.isfinite(t):
                return _STALE, (
                    f"signal for arm {arm!r} carries no time (t={sig.t}); cannot check its age, "
                    "holding"
                )
            if now - t > age_limit:
                return _STALE, (
                    f"signal for arm {arm!r} is {now - t:.2f} s old (frame {sig.seq}), more than "
                    f"{age_limit:g} s; holding"
                )
        if sig.y:
            return _TRIGGERED, ""
        return _CLEAR, ""

    def _window(self, sig: InterventionSignal) -> int:
        """Clear ticks needed to release: 1 if the monitor's latch already encodes the window."""
        if sig.latch is not None and sig.latch.n_off > 1:
            return 1
        return self.config.release_ticks

    def _serving(self, arm: str) -> RouterRun | None:
        """The live peer run in which ``arm`` is the actor for the other arm."""
        for r in self._runs.values():
            if not r.cancelled and r.actor == arm and r.target_arm != arm:
                return r
        return None

    def _busy(self, arm: str) -> bool:
        """``arm`` acts in a run not yet reported finished (cancelled or not)."""
        return any(r.actor == arm for r in self._runs.values())

    def _blocked(self, arm: str) -> bool:
        """A run by or for ``arm`` is not yet reported finished."""
        return any(arm in (r.actor, r.target_arm) for r in self._runs.values())

    def _new_run(
        self, *, skill: str | None, mode: str, actor: str, target_arm: str, target: Target
    ) -> int:
        run_id = self._next_run
        self._next_run += 1
        self._runs[run_id] = RouterRun(
            run_id=run_id,
            skill=skill,
            mode=mode,
            actor=actor,
            target_arm=target_arm,
            target=target,
            started=self._now if self._now is not None else float("nan"),
        )
        return run_id

    def _cancel(self, which: Callable[[RouterRun], bool], reason: str) -> None:
        """Cancel every live run for which ``which`` is true; its latch falls back to hold."""
        for run_id, r in sorted(self._runs.items()):
            if r.cancelled or not which(r):
                continue
            self._runs[run_id] = replace(r, cancelled=True, cancel_reason=reason)
            latch = self._slots[r.target_arm].latch
            if latch is not None and latch.run_id == run_id:
                self._to_hold(latch, f"{r.skill or r.mode} cancelled ({reason}); holding")

    def _to_hold(self, latch: _Latch, reason: str) -> None:
        """Back to plain hold (no run, no pending approval; a denial stays on record)."""
        if latch.mode != HOLD:
            latch.mode = HOLD
            latch.since = self._now if self._now is not None else latch.since
        latch.run_id = None
        if latch.approval != "denied":
            latch.approval = None
        latch.reason = reason

    def _trigger(
        self,
        arm: str,
        sig: InterventionSignal | None,
        now: float,
        contexts: Mapping[str, PolicyContext],
        why: str,
        *,
        failsafe: bool,
    ) -> None:
        """Line 3: latch a new intervention event of ``arm`` in hold and preserve its state."""
        slot = self._slots[arm]
        preserved = slot.actor_preserved or contexts.get(arm)
        policy_id = preserved.policy_id if preserved else (sig.policy_id if sig else None)
        q = tuple(float(v) for v in sig.q) if sig is not None else ()
        tau = tuple(float(v) for v in sig.tau) if sig is not None else ()
        reason = why or (
            f"monitor triggered (rho={sig.rho:.3g}); holding arm {arm!r} and preserving policy "
            f"{policy_id!r}"
            if sig is not None
            else "holding"
        )
        slot.latch = _Latch(
            mode=HOLD,
            since=now,
            triggered_at=now,
            trigger_seq=sig.seq if sig is not None else -1,
            policy_id=policy_id,
            preserved=preserved,
            q=q,
            tau=tau,
            box=_box(sig.box) if sig is not None and not failsafe else None,
            reason=reason,
            failsafe=failsafe,
        )
        slot.triggers += 1

    def _release(self, arm: str, tick: _Tick) -> None:
        """Line 2 / 8: the region cleared for the release window; resume without reset."""
        slot = self._slots[arm]
        latch = slot.latch
        assert latch is not None
        policy_id, chunk_step = _ctx_fields(latch.preserved, latch.policy_id)
        tick.resumed[arm] = (
            policy_id,
            chunk_step,
            f"monitor reports the region clear for {slot.clear_ticks} tick(s) "
            f"(window {slot.release_window}); resuming policy {policy_id!r} "
            f"at chunk step {chunk_step} without reset",
        )
        slot.latch = None
        slot.actor_preserved = None
        slot.releases += 1
        tick.changed.add(arm)

    def _target(self, arm: str, points: Mapping[str, Point]) -> Target:
        latch = self._slots[arm].latch
        assert latch is not None
        point = points.get(arm)
        return Target(
            arm=arm,
            box=latch.box,
            point=tuple(float(v) for v in point) if point is not None else None,  # type: ignore[arg-type]
        )

    def _select(
        self,
        arm: str,
        signals: Mapping[str, InterventionSignal],
        robots: Mapping[str, RobotState],
        library: SkillLibrary,
        now: float,
        contexts: Mapping[str, PolicyContext],
        points: Mapping[str, Point],
        tick: _Tick,
    ) -> None:
        """Lines 4–7 for a held, triggered arm ``arm`` (its peer ``j``)."""
        latch = self._slots[arm].latch
        assert latch is not None
        target = self._target(arm, points)
        latch.target = target
        cfg = self.config

        # line 5: self-recovery
        robot_i = robots.get(arm)
        self_free = free(robot_i, gripper_threshold=cfg.threshold(arm)) and not self._busy(arm)
        if self_free:
            skill = library.find(SELF, arm, target)
            if skill is not None:
                latch.mode, latch.since = SELF, now
                latch.skill, latch.actor = skill.name, arm
                latch.run_id = self._new_run(
                    skill=skill.name, mode=SELF, actor=arm, target_arm=arm, target=target
                )
                latch.reason = f"arm {arm!r} clears the region itself with {skill.name!r}"
                tick.changed.add(arm)
                return
        no_self = (
            "no self-recovery skill can clear the region"
            if self_free
            else f"arm {arm!r} not free ({why_not_free(robot_i, gripper_threshold=cfg.threshold(arm)) or 'busy'})"  # noqa: E501
        )

        # line 6: peer intervention
        j = peer_of(arm)
        robot_j = robots.get(j)
        slot_j = self._slots[j]
        if tick.kind[j] != _CLEAR:
            no_peer = f"peer {j!r} is triggered or has no valid signal"
        elif slot_j.latch is not None:
            no_peer = f"peer {j!r} has its own latched intervention"
        elif j in tick.changed or self._busy(j) or self._blocked(j):
            no_peer = f"peer {j!r} is busy with another intervention"
        elif not free(robot_j, gripper_threshold=cfg.threshold(j)):
            no_peer = (
                f"peer {j!r} not free ({why_not_free(robot_j, gripper_threshold=cfg.threshold(j))})"
            )
        else:
            skill = library.find(PEER, j, target)
            if skill is not None:
                latch.mode, latch.since = PEER, now
                latch.skill, latch.actor = skill.name, j
                latch.run_id = self._new_run(
                    skill=skill.name, mode=PEER, actor=j, target_arm=arm, target=target
                )
                latch.reason = (
                    f"{no_self}; peer {j!r} clears the region with {skill.name!r} while arm "
                    f"{arm!r} holds"
                )
                slot_j.actor_preserved = contexts.get(j)
                tick.changed.update((arm, j))
                return
            no_peer = "no peer skill can clear the region"

        # line 7: human
        self._select_human(
            arm,
            signals[arm],
            library,
            now,
            points,
            f"{no_self}; {no_peer}; asking for a human intervention",
        )
        tick.changed.add(arm)

    def _select_human(
        self,
        arm: str,
        sig: InterventionSignal,
        library: SkillLibrary,
        now: float,
        points: Mapping[str, Point],
        reason: str,
    ) -> None:
        latch = self._slots[arm].latch
        assert latch is not None
        target = self._target(arm, points)
        latch.target = target
        skill = library.find(HUMAN_INT, HUMAN, target)
        latch.mode, latch.since = HUMAN_INT, now
        latch.skill, latch.actor = (skill.name if skill else None), HUMAN
        latch.run_id = None
        latch.approval = "pending"
        latch.reason = reason + " (waiting for approval)"

    def _decide(self, arm: str, tick: _Tick) -> Decision:
        slot = self._slots[arm]
        latch = slot.latch
        kind = tick.kind[arm]
        extras: dict[str, object] = {"latched": latch is not None}
        cancelled = [r.run_id for r in self.runs() if r.cancelled and r.actor == arm]
        if cancelled:
            extras["cancelled_run"] = cancelled[0]
        if latch is not None:
            extras["clear_ticks"] = slot.clear_ticks
            extras["release_window"] = slot.release_window
        if latch is not None:
            resume_id, resume_step = _ctx_fields(latch.preserved, latch.policy_id)
        elif slot.actor_preserved is not None:
            resume_id, resume_step = _ctx_fields(slot.actor_preserved, None)
        else:
            resume_id = resume_step = None

        if kind in _FAILSAFE_KINDS:
            assert latch is not None
            extras["failsafe"] = True
            return Decision(
                arm,
                HOLD,
                resume_policy_id=resume_id,
                resume_chunk_step=resume_step,
                reason=tick.why[arm],
                extras=extras,
            )

        serving = self._serving(arm)
        if serving is not None:
            extras.update(run_id=serving.run_id, for_arm=serving.target_arm)
            why = f"paused; running {serving.skill!r} for arm {serving.target_arm!r}"
            if latch is not None:
                why += " (its own trigger is latched and waits for the run to end)"
            return Decision(
                arm,
                PEER,
                skill=serving.skill,
                actor=arm,
                target_box=serving.target.box,
                resume_policy_id=resume_id,
                resume_chunk_step=resume_step,
                reason=why,
                extras=extras,
            )

        if latch is not None:
            target_box = latch.target.box if latch.target is not None else latch.box
            if latch.failsafe:
                extras["failsafe"] = True
            if latch.approval is not None:
                extras["approval"] = latch.approval
            if latch.mode == HOLD:
                return Decision(
                    arm,
                    HOLD,
                    target_box=target_box,
                    resume_policy_id=resume_id,
                    resume_chunk_step=resume_step,
                    reason=latch.reason,
                    extras=extras,
                )
            if latch.run_id is not None:
                extras["run_id"] = latch.run_id
            return Decision(
                arm,
                latch.mode,
                skill=latch.skill,
                actor=latch.actor,
                target_box=target_box,
                resume_policy_id=resume_id,
                resume_chunk_step=resume_step,
                reason=latch.reason,
                extras=extras,
            )

        if cancelled:
            return Decision(
                arm,
                HOLD,
                resume_policy_id=resume_id,
                resume_chunk_step=resume_step,
                reason=f"holding until the executor reports cancelled run {cancelled[0]} stopped",
                extras=extras,
            )

        if arm in tick.resumed:
            policy_id, chunk_step, why = tick.resumed[arm]
            extras.update(resume=True, reset=False)
            return Decision(
                arm,
                RUN,
                resume_policy_id=policy_id,
                resume_chunk_step=chunk_step,
                reason=why,
                extras=extras,
            )

        if slot.mode != RUN:
            # back from serving a peer (or from waiting on a cancelled run): resume, no reset
            extras.update(resume=True, reset=False)
            slot.actor_preserved = None
            return Decision(
                arm,
                RUN,
                resume_policy_id=resume_id,
                resume_chunk_step=resume_step,
                reason=f"intervention for the peer is over; resuming policy {resume_id!r} "
                "without reset",
                extras=extras,
            )
        return Decision(
            arm, RUN, reason="monitor reports nothing; running the task policy", extras=extras
        )

    def _event(
        self,
        arm: str,
        from_mode: str,
        d: Decision,
        sig: InterventionSignal | None,
        now: float,
        kind: str,
    ) -> RouterEvent:
        run_id = d.extras.get("run_id")
        return RouterEvent(
            t=now,
            arm=arm,
            from_mode=from_mode,
            to_mode=d.mode,
            reason=d.reason,
            seq=sig.seq if sig is not None else -1,
            y=bool(sig.y) if sig is not None else None,
            rho=float(sig.rho) if sig is not None else float("nan"),
            box=_box(sig.box) if sig is not None else None,
            failsafe=kind in _FAILSAFE_KINDS,
            monitor=sig.monitor if sig is not None else "",
            skill=d.skill,
            actor=d.actor,
            run_id=run_id if isinstance(run_id, int) else None,
        )


__all__ = [
    "Router",
    "RouterArmState",
    "RouterError",
    "RouterEvent",
    "RouterRun",
]
