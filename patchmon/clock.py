"""Time as a dependency: the clock a component with a timing rule reads and waits on.

Every component whose behaviour depends on elapsed time (the executor's pacing, the live
view's publish rate, the camera rig's frame-age tolerance, the Piper watchdog) takes a
``clock`` keyword, default :data:`SYSTEM_CLOCK`. A test passes a :class:`SimulatedClock`,
whose time moves only when the test says so, so a timing rule holds however busy the machine.

Two ways to let time pass: :meth:`Clock.sleep` (the caller's own time passes: a loop that
paces itself) and :meth:`Clock.wait` (wait at most ``timeout`` seconds for something another
thread does: an ``Event`` set, a ``Condition`` notified).
"""

from __future__ import annotations

import math
import threading
import time
from typing import Protocol

Waitable = threading.Event | threading.Condition
"""What :meth:`Clock.wait` waits on: an Event, or a Condition the caller holds."""


class Clock(Protocol):
    """Monotonic seconds for timing rules, wall seconds for timestamps, and waiting."""

    def monotonic(self) -> float:
        """Seconds on a clock that never goes back (deadlines, ages, periods)."""
        ...

    def time(self) -> float:
        """Seconds since the epoch (timestamps a person or another machine reads)."""
        ...

    def sleep(self, seconds: float) -> None:
        """Let ``seconds`` pass."""
        ...

    def wait(self, obj: Waitable, timeout: float | None) -> bool:
        """``obj.wait(timeout)`` measured on this clock: True when the Event is set or the
        Condition was notified, False once ``timeout`` seconds passed (None: no limit). A
        Condition's wait may also end (True) with no notify, as threading's may: its caller
        re-checks what it waits for."""
        ...


class SystemClock:
    """The machine's clocks (``time.monotonic``, ``time.time``, ``time.sleep``)."""

    def monotonic(self) -> float:
        return time.monotonic()

    def time(self) -> float:
        return time.time()

    def sleep(self, seconds: float) -> None:
        time.sleep(seconds)

    def wait(self, obj: Waitable, timeout: float | None) -> bool:
        return bool(obj.wait(timeout))

    def __repr__(self) -> str:
        return "SystemClock()"


SYSTEM_CLOCK = SystemClock()
"""The default clock of every component."""


class SimulatedClock:
    """A clock for tests: time moves only through :meth:`advance` or :meth:`sleep`.

    ``wait(obj, timeout)`` blocks until ``obj`` fires or the clock is moved past the deadline
    (another thread's ``advance``/``sleep``); a waiter looks at the simulated time every
    ``poll_s`` of real time (a Condition's waiter then returns True to re-check its predicate,
    as a notify that came while the poll re-took the lock is lost). ``sleep(s)`` moves the
    clock itself and returns once the other threads waiting on it have caught up
    (:meth:`settle`), so a loop that paces itself runs a simulated second in no real time and
    sees the same ticks on an idle or a busy machine.
    Thread-safe. ``start``: the first :meth:`monotonic`; ``wall``: the :meth:`time` there.
    """

    def __init__(self, start: float = 0.0, *, wall: float = 1.7e9, poll_s: float = 0.002):
        self._now = float(start)
        self._wall_offset = float(wall) - self._now
        self.poll_s = float(poll_s)
        self._lock = threading.Lock()
        self._waiting: dict[threading.Thread, tuple[Waitable, float]] = {}
        self._users: list[threading.Thread] = []

    def monotonic(self) -> float:
        with self._lock:
            return self._now

    def time(self) -> float:
        return self._wall_offset + self.monotonic()

    def advance(self, seconds: float) -> None:
        """Move the clock ``seconds`` (≥ 0) forward; waiters whose deadline passed wake."""
        if not seconds >= 0:
            raise ValueError(f"a clock moves forward only; got advance({seconds})")
        with self._lock:
            self._now += float(seconds)

    def sleep(self, seconds: float) -> None:
        """Move the clock ``seconds`` forward, then :meth:`settle`."""
        self.advance(seconds)
        self.settle()

    def wait(self, obj: Waitable, timeout: float | None) -> bool:
        me = threading.current_thread()
        with self._lock:
            deadline = math.inf if timeout is None else self._now + max(0.0, float(timeout))
            self._waiting[me] = (obj, deadline)
            if me not in self._users:
                self._users.append(me)
        try:
            while True:
                if obj.wait(self.poll_s):
                    return True
                if self.monotonic() >= deadline:
                    return False
                if isinstance(obj, threading.Condition):
                    # a notify that came while this poll's timeout re-took the lock is lost to
                    # it: hand back to the caller, who re-checks its predicate under the lock
                    return True
        finally:
            with self._lock:
                del self._waiting[me]

    def settle(self, threads: int = 0, timeout: float = 30.0) -> None:
        """Return once at least ``threads`` other threads have waited on this clock and every
        one of them still running is blocked in :meth:`wait` again (its Event unset, its
        deadline ahead): they have done all they can at the current simulated time. Raises
        ``TimeoutError`` after ``timeout`` seconds of real time."""
        me = threading.current_thread()
        end = time.monotonic() + timeout
        while True:
            busy = self._busy(me, threads)
            if busy is None:
                return
            if time.monotonic() > end:
                raise TimeoutError(
                    f"the simulated clock did not settle within {timeout:.0f} s of real time: "
                    f"{busy} still running"
                )
            time.sleep(self.poll_s / 2)

    def _busy(self, me: threading.Thread, threads: int) -> str | None:
        """Why the other threads have not settled (None when they have)."""
        with self._lock:
            users = [t for t in self._users if t is not me]
            if len(users) < threads:
                return f"{len(users)} of {threads} thread(s) waited on the clock so far;"
            now = self._now
            waiting = dict(self._waiting)
        running = []
        for t in users:
            if not t.is_alive():
                continue
            entry = waiting.get(t)
            if entry is None:
                running.append(t.name)
                continue
            obj, deadline = entry
            if deadline <= now or (isinstance(obj, threading.Event) and obj.is_set()):
                running.append(t.name)
        return ", ".join(running) if running else None

    def __repr__(self) -> str:
        return f"SimulatedClock(t={self.monotonic():.6f})"


__all__ = ["SYSTEM_CLOCK", "Clock", "SimulatedClock", "SystemClock", "Waitable"]
