"""What the live cell shows: the newest snapshot, its subscribers and the status's rates.

:class:`StatusBoard` turns each executor tick into a :class:`~patchmon.contracts.LiveSnapshot`
(what the 3D view draws and ``GET /api/live`` reads), hands it to the subscribers (the live
view; called from the loop thread, so they must be cheap), and counts the loop's and the
monitor's rates over a window of wall time.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Mapping
from typing import Any

from backend.runtime.executor import TickResult
from patchmon.contracts import ARMS, InterventionSignal, LiveSnapshot, SceneObject

log = logging.getLogger(__name__)


class Rate:
    """Events per second over the last ``window_s`` of wall time (a count over a window, not a
    smoothed inverse interval, which reads low)."""

    def __init__(self, window_s: float = 3.0) -> None:
        self.window_s = window_s
        self._times: deque[float] = deque()

    def add(self, t: float) -> None:
        self._times.append(t)

    def hz(self, now: float) -> float:
        while self._times and now - self._times[0] > self.window_s:
            self._times.popleft()
        if len(self._times) < 2:
            return 0.0
        return (len(self._times) - 1) / max(self._times[-1] - self._times[0], 1e-9)


def num(x: float | None) -> float | None:
    """A finite float for JSON, or None."""
    return float(x) if x is not None and math.isfinite(float(x)) else None


def box(b: Iterable[float] | None) -> list[float] | None:
    return None if b is None else [float(x) for x in b]


class StatusBoard:
    """The newest snapshot and the rates (see the module docstring). ``clock``: the wall time
    of a snapshot and of the rates' window (``time.time`` by default)."""

    def __init__(self, clock: Callable[[], float] = time.time) -> None:
        self._clock = clock
        self._lock = threading.Lock()
        self._snapshot: LiveSnapshot | None = None
        self._subscribers: list[Callable[[LiveSnapshot], None]] = []
        self._loop = Rate()
        self._monitor = Rate()
        self.loop_hz = 0.0
        self.monitor_hz = 0.0
        self._mon_seq: int | None = None
        self.problems: dict[str, str] = {}

    # subscribers ----------------------------------------------------------------------
    def subscribe(self, fn: Callable[[LiveSnapshot], None]) -> None:
        with self._lock:
            self._subscribers.append(fn)

    def unsubscribe(self, fn: Callable[[LiveSnapshot], None]) -> None:
        with self._lock:
            if fn in self._subscribers:
                self._subscribers.remove(fn)

    # the newest tick ------------------------------------------------------------------
    @property
    def latest(self) -> LiveSnapshot | None:
        return self._snapshot

    @property
    def t(self) -> float:
        """The cell time of the newest snapshot (0 before the first)."""
        snap = self._snapshot
        return float(snap.t) if snap is not None else 0.0

    def publish(
        self,
        res: TickResult,
        signals: Mapping[str, InterventionSignal],
        *,
        session_id: int | None,
        episode: Mapping[str, Any],
        objects: tuple[SceneObject, ...] = (),
    ) -> LiveSnapshot:
        """The tick's snapshot (``signals``: each arm's newest, maybe from an earlier tick); a
        tick whose driver could not read shows the last view."""
        now = self._clock()
        self._loop.add(now)
        self.loop_hz = self._loop.hz(now)
        if signals:
            seq = next(iter(signals.values())).seq
            if seq != self._mon_seq:
                self._mon_seq = seq
                self._monitor.add(now)
        self.monitor_hz = self._monitor.hz(now)
        self.problems = dict(res.problems)
        frame = res.frame
        prev = self._snapshot
        if not frame.arms and prev is not None:
            frame = prev.frame
        snap = LiveSnapshot(
            seq=res.frame.seq,
            t=res.frame.t,
            wall=now,
            session_id=session_id,
            frame=frame,
            signals=dict(signals),
            decisions=dict(res.decisions),
            objects=objects,
            episode=dict(episode),
        )
        self._snapshot = snap
        return snap

    def notify(self, snap: LiveSnapshot) -> None:
        with self._lock:
            subs = list(self._subscribers)
        for fn in subs:
            try:
                fn(snap)
            except Exception:
                log.exception("a live-view subscriber failed")

    def arms(self, pending_of: Callable[[str], int | None]) -> dict[str, Any]:
        """Per arm what ``GET /api/live`` shows (``pending_of(arm)``: its pending
        intervention's id, if any)."""
        snap = self._snapshot
        out: dict[str, Any] = {}
        for arm in ARMS:
            s = snap.signals.get(arm) if snap else None
            d = snap.decisions.get(arm) if snap else None
            latch = s.latch if s is not None else None
            out[arm] = {
                "mode": d.mode if d else "run",
                "skill": d.skill if d else None,
                "actor": d.actor if d else None,
                "reason": (s.reason if s is not None and s.failsafe else (d.reason if d else "")),
                "rho": num(s.rho) if s is not None else None,
                "threshold": num(s.threshold) if s is not None else None,
                "y": bool(s.y) if s is not None else False,
                "failsafe": bool(s.failsafe) if s is not None else False,
                "box": box(s.box) if s is not None else None,
                "latch": None
                if latch is None
                else {
                    "count_on": int(latch.count_on),
                    "count_off": int(latch.count_off),
                    "n_on": int(latch.n_on),
                    "n_off": int(latch.n_off),
                },
                "approval": d.extras.get("approval") if d else None,
                "pending_intervention": pending_of(arm),
                "policy_step": int(snap.frame.policy[arm].chunk_step)
                if snap and arm in snap.frame.policy
                else None,
            }
        return out


__all__ = ["Rate", "StatusBoard", "box", "num"]
