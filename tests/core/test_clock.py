"""The clocks: the system clock passes through to ``time``; the simulated clock moves only
when advanced or slept on, and a thread waiting on it wakes exactly when its deadline is
passed (real threads, no real sleeping in the rules under test)."""

from __future__ import annotations

import threading
import time

import pytest

from patchmon.clock import SYSTEM_CLOCK, SimulatedClock


def test_the_system_clock_is_the_machines():
    a = SYSTEM_CLOCK.monotonic()
    assert abs(SYSTEM_CLOCK.time() - time.time()) < 60.0
    ev = threading.Event()
    assert SYSTEM_CLOCK.wait(ev, 0.0) is False
    ev.set()
    assert SYSTEM_CLOCK.wait(ev, 10.0) is True
    SYSTEM_CLOCK.sleep(0.0)
    assert SYSTEM_CLOCK.monotonic() >= a


def test_simulated_time_moves_only_when_advanced():
    clock = SimulatedClock(5.0, wall=1000.0)
    assert clock.monotonic() == 5.0 and clock.time() == 1000.0
    clock.advance(0.25)
    assert clock.monotonic() == 5.25 and clock.time() == 1000.25
    with pytest.raises(ValueError, match="forward only"):
        clock.advance(-1.0)
    clock.sleep(0.75)  # nobody else waits on it: returns at once
    assert clock.monotonic() == 6.0


def _waiter(clock: SimulatedClock, ev: threading.Event, timeout: float, out: list):
    t = threading.Thread(target=lambda: out.append(clock.wait(ev, timeout)), name="waiter")
    t.start()
    return t


def test_a_waiting_thread_wakes_when_its_deadline_is_passed_not_before():
    clock, ev, out = SimulatedClock(), threading.Event(), []
    t = _waiter(clock, ev, 1.0, out)
    clock.settle(threads=1)
    clock.advance(0.5)
    clock.settle()
    assert out == [] and t.is_alive()  # half way: still waiting
    clock.advance(0.5)
    t.join(timeout=30)
    assert out == [False] and clock.monotonic() == 1.0


def test_a_set_event_or_a_notified_condition_ends_the_wait_without_time_passing():
    clock, ev, out = SimulatedClock(), threading.Event(), []
    t = _waiter(clock, ev, 1.0, out)
    clock.settle(threads=1)
    ev.set()
    t.join(timeout=30)
    assert out == [True] and clock.monotonic() == 0.0

    cond, ready, got = threading.Condition(), [], []

    def on_condition():
        with cond:
            while not ready:
                if not clock.wait(cond, 1.0):
                    got.append("timeout")
                    return
            got.append("notified")

    t = threading.Thread(target=on_condition)
    t.start()
    clock.settle(threads=2)
    with cond:
        ready.append(1)
        cond.notify_all()
    t.join(timeout=30)
    assert got == ["notified"] and clock.monotonic() == 0.0
    assert SimulatedClock().wait(threading.Event(), 0.0) is False  # no time left: False


class _NotifiedWhileRetaking(threading.Condition):
    """A Condition whose first timed-out wait lets the notifier in before it returns: the
    predicate comes true and the notify reaches a waiter that has already timed out (the window
    in which threading's own wait re-takes the lock)."""

    def __init__(self, ready: list[int]):
        super().__init__()
        self.ready = ready

    def wait(self, timeout=None):
        if not self.ready:
            self.ready.append(1)
            self.notify_all()
            return False
        return super().wait(timeout)


def test_a_notify_lost_to_a_timed_out_poll_still_ends_a_condition_wait():
    """The camera's per-read hand-off hung a CI worker: the frame came in the window where the
    reader's poll had timed out, its notify was lost, and the simulated deadline never passed
    (the reader was the thread that advances the clock)."""
    clock, ready, got = SimulatedClock(), [], []
    cond = _NotifiedWhileRetaking(ready)

    def reader():
        with cond:
            while not ready:
                clock.wait(cond, 1.0)
            got.append("seen")

    t = threading.Thread(target=reader, daemon=True)  # the old clock left it blocked for good
    t.start()
    t.join(timeout=10)
    assert got == ["seen"] and clock.monotonic() == 0.0


def test_sleep_lets_a_periodic_thread_tick_exactly_once_per_period():
    clock, stop, ticks = SimulatedClock(), threading.Event(), []

    def loop():
        while not clock.wait(stop, 0.125):
            ticks.append(clock.monotonic())

    t = threading.Thread(target=loop, name="periodic")
    t.start()
    clock.settle(threads=1)
    for _ in range(8):
        clock.sleep(0.125)
        assert ticks[-1] == clock.monotonic()  # sleep returned after the thread caught up
    assert ticks == [0.125 * k for k in range(1, 9)]
    clock.sleep(1.0)  # one long jump: a late thread ticks once, as a real one would
    assert ticks[-1] == 2.0 and len(ticks) == 9
    stop.set()
    t.join(timeout=30)


def test_settle_names_a_thread_that_does_not_come_back_to_the_clock():
    clock, go, stop = SimulatedClock(), threading.Event(), threading.Event()

    def late_starter():
        go.wait(30)  # real work before it first waits on the clock
        clock.wait(stop, 1.0)
        go.clear()
        stop.wait(30)  # then blocked on something the clock cannot see

    t = threading.Thread(target=late_starter, name="late-starter")
    t.start()
    with pytest.raises(TimeoutError, match="0 of 1 thread"):
        clock.settle(threads=1, timeout=0.05)
    go.set()
    clock.settle(threads=1)
    clock.advance(1.0)
    with pytest.raises(TimeoutError, match="late-starter still running"):
        clock.settle(timeout=0.05)
    stop.set()
    t.join(timeout=30)
    clock.settle()  # an ended thread no longer counts
