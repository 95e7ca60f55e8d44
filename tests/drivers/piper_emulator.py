"""An emulated AgileX Piper on the far end of a python-can ``virtual`` channel (tests only).

It stands in for the physical arm (the one thing that cannot run here): a thread that, at
``rate_hz``, answers with the feedback frames the firmware sends — arm status 0x2A1, joint
feedback 0x2A5–0x2A7 (0.001°), gripper feedback 0x2A8 (0.001 mm, 0.001 N·m), motor high-speed
info 0x251–0x256 (speed, current, position) and, every tenth cycle, low-speed info 0x261–0x266
(with the motor-enable bit) — moves its joints toward the targets it receives, and records
every frame it receives, decoded.

Encoding and decoding are written here from the protocol's byte layout (big-endian integers),
independently of ``piper_sdk``'s parser, so the driver's tests check the SDK path against an
independent reading of the protocol.

Faults on demand: :meth:`go_silent` (no feedback), :meth:`send_malformed` (wrong lengths,
impossible values, garbage IDs), :meth:`send_error_frames` (CAN error frames).

Time: the emulated arm sends at ``rate_hz`` of real time (it stands in for a device), while its
delays (``enable_delay_s``, ``resume_delay_s``) and the stamps of what it receives are on its
``clock`` — the driver's simulated clock in the tests, so a delay is exactly as long as the
driver sees it. :func:`settle_bus` and :func:`clock_running` keep a test in step with the bus
and move simulated time while the driver waits.
"""

from __future__ import annotations

import contextlib
import math
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import can
import numpy as np

from patchmon.clock import SYSTEM_CLOCK, Clock, SimulatedClock

MILLIDEG_PER_RAD = 180_000.0 / math.pi
COEFF_1_3, COEFF_4_6 = 1.18125, 0.95844
"""The firmware's current → torque coefficients (the effort the SDK reports, per joint)."""


def i32(v: int) -> bytes:
    return int(v).to_bytes(4, "big", signed=True)


def i16(v: int) -> bytes:
    return int(v).to_bytes(2, "big", signed=True)


def u16(v: int) -> bytes:
    return int(v).to_bytes(2, "big", signed=False)


def s32(b: bytes) -> int:
    return int.from_bytes(b, "big", signed=True)


@dataclass
class Received:
    """One command frame the emulated arm received."""

    t: float
    can_id: int
    data: bytes
    kind: str
    """``enable``, ``disable``, ``mode``, ``joint``, ``gripper``, ``estop``, ``resume``, or
    ``other``."""
    values: dict = field(default_factory=dict)


class PiperEmulator:
    """One emulated Piper on virtual CAN channel ``channel`` (a context manager)."""

    def __init__(
        self,
        channel: str,
        *,
        rate_hz: float = 200.0,
        q0: np.ndarray | None = None,
        gripper0: float = 0.03,
        joint_speed: float = 2.0,
        enable_delay_s: float = 0.0,
        resume_delay_s: float = 0.0,
        clock: Clock = SYSTEM_CLOCK,
    ) -> None:
        self.channel = channel
        self.clock = clock
        self.rate_hz = rate_hz
        self.q = np.array([0.0, 0.5, -0.9, 0.0, 1.2, 0.0] if q0 is None else q0, np.float64)
        self.gripper = float(gripper0)
        self.target_q = self.q.copy()
        self.target_gripper = self.gripper
        self.joint_speed = joint_speed
        self.enable_delay_s = enable_delay_s
        self.resume_delay_s = resume_delay_s
        """How long the firmware takes to leave e-stop after a resume (it keeps reporting the
        e-stop, and its motors' old enable bits, until then)."""
        self.tau = np.zeros(6)
        """Joint torques (N·m) the emulator reports, through the motor current."""
        self.gripper_effort_raw = 0
        """Gripper effort in the protocol's 0.001 units."""
        self.enabled = False
        self.ctrl_mode = 0x00
        self.arm_status = 0x00
        self.silent = False
        self.high_speed = True
        """Send the motors' high-speed frames 0x251–0x256 (False: only those stop)."""
        self.received: list[Received] = []
        self._lock = threading.Lock()
        self._cycle_done = threading.Condition()
        """Held while a cycle publishes; notified when one ends (see :meth:`next_cycle`)."""
        self.cycles = 0
        """Cycles completed."""
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._enable_at: float | None = None
        self._resume_at: float | None = None
        self._bus: can.BusABC | None = None
        self._cycle = 0

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> PiperEmulator:
        self._bus = can.Bus(interface="virtual", channel=self.channel, receive_own_messages=False)
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=f"emu-{self.channel}", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self._bus is not None:
            self._bus.shutdown()
            self._bus = None

    def __enter__(self) -> PiperEmulator:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ------------------------------------------------------------------ faults
    def go_silent(self, silent: bool = True) -> None:
        """Stop (or resume) sending feedback; commands are still received and recorded. Once
        this returns no feedback frame follows (none is half sent)."""
        with self._cycle_done:
            self.silent = silent

    def stop_high_speed(self) -> None:
        """Stop sending the high-speed frames only (no half-sent cycle follows)."""
        with self._cycle_done:
            self.high_speed = False

    def next_cycle(self, timeout: float = 10.0) -> None:
        """Return once a whole cycle (receive, move, publish) ran after this call."""
        with self._cycle_done:
            target = self.cycles + 2  # the cycle running now may have started before the call
            ok = self._cycle_done.wait_for(lambda: self.cycles >= target, timeout)
        assert ok, f"the emulated arm on {self.channel} ran no cycle in {timeout} s"

    def send_marker(self) -> None:
        """One frame with an ID the Piper does not send: the driver counts it ``unknown``."""
        self._send(can.Message(arbitration_id=0x7F1, data=b"\x00", is_extended_id=False))

    def send_malformed(self) -> int:
        """Send one of each kind of bad frame; returns how many are malformed feedback frames
        (the garbage-ID frame is not feedback)."""
        bad = [
            can.Message(arbitration_id=0x2A5, data=i32(1000)[:3], is_extended_id=False),
            can.Message(arbitration_id=0x2A8, data=b"\x01\x02", is_extended_id=False),
            can.Message(arbitration_id=0x2A6, data=i32(2**31 - 1) + i32(5), is_extended_id=False),
            can.Message(arbitration_id=0x2A8, data=i32(-(10**8)) + bytes(4), is_extended_id=False),
            can.Message(arbitration_id=0x251, data=b"\xff" * 5, is_extended_id=False),
        ]
        garbage = can.Message(arbitration_id=0x7F3, data=b"\xde\xad\xbe\xef", is_extended_id=False)
        for m in [*bad, garbage]:
            self._send(m)
        return len(bad)

    def send_error_frames(self, n: int = 3) -> None:
        for _ in range(n):
            self._send(can.Message(is_error_frame=True, arbitration_id=0x4, is_extended_id=False))

    # ------------------------------------------------------------------ queries
    def commands(self, kind: str) -> list[Received]:
        with self._lock:
            return [r for r in self.received if r.kind == kind]

    def kinds(self) -> list[str]:
        """The kinds of the received frames in order, consecutive repeats collapsed."""
        with self._lock:
            out: list[str] = []
            for r in self.received:
                if not out or out[-1] != r.kind:
                    out.append(r.kind)
            return out

    def clear(self) -> None:
        with self._lock:
            self.received.clear()

    # ------------------------------------------------------------------ the arm
    def _run(self) -> None:
        period = 1.0 / self.rate_hz
        t_next = time.perf_counter()
        while not self._stop.is_set():
            assert self._bus is not None
            with self._cycle_done:
                while True:
                    msg = self._bus.recv(timeout=0)
                    if msg is None:
                        break
                    self._handle(msg)
                now = self.clock.monotonic()
                if self._enable_at is not None and now >= self._enable_at:
                    self.enabled, self._enable_at = True, None
                if self._resume_at is not None and now >= self._resume_at:
                    self.arm_status, self.enabled, self._resume_at = 0x00, False, None
                self._move(period)
                if not self.silent:
                    self._publish()
                self._cycle += 1
                self.cycles += 1
                self._cycle_done.notify_all()
            # the device's own rate, in real time (a stop ends the wait at once)
            t_next += period
            delay = t_next - time.perf_counter()
            if delay > 0:
                self._stop.wait(delay)
            else:
                t_next = time.perf_counter()

    def _handle(self, msg: can.Message) -> None:
        d, cid = bytes(msg.data), msg.arbitration_id
        kind, values = "other", {}
        if cid == 0x471 and len(d) >= 2:
            values = {"motor": d[0], "flag": d[1]}
            if d[1] == 0x02:
                kind = "enable"
                if not self.enabled and self._enable_at is None:
                    self._enable_at = self.clock.monotonic() + self.enable_delay_s
            elif d[1] == 0x01:
                kind, self.enabled = "disable", False
        elif cid == 0x151 and len(d) >= 4:
            kind = "mode"
            values = {"ctrl_mode": d[0], "move_mode": d[1], "speed": d[2], "mit": d[3]}
            self.ctrl_mode = d[0]
        elif cid in (0x155, 0x156, 0x157) and len(d) == 8:
            kind = "joint"
            i = (cid - 0x155) * 2
            a, b = s32(d[:4]) / MILLIDEG_PER_RAD, s32(d[4:]) / MILLIDEG_PER_RAD
            values = {"index": i, "q": (a, b)}
            if self.enabled and self.ctrl_mode == 0x01 and self.arm_status == 0x00:
                self.target_q[i], self.target_q[i + 1] = a, b
        elif cid == 0x159 and len(d) == 8:
            kind = "gripper"
            stroke = s32(d[:4]) / 1e6
            values = {"opening": stroke, "effort": int.from_bytes(d[4:6], "big"), "code": d[6]}
            if self.enabled and d[6] in (0x01, 0x03) and self.arm_status == 0x00:
                self.target_gripper = stroke
        elif cid == 0x150 and len(d) >= 1:
            if d[0] == 0x01:
                kind, self.arm_status = "estop", 0x01
            elif d[0] == 0x02:
                kind = "resume"
                if self.arm_status != 0x00 and self._resume_at is None:
                    self._resume_at = self.clock.monotonic() + self.resume_delay_s
        with self._lock:
            self.received.append(Received(self.clock.monotonic(), cid, d, kind, values))

    def _move(self, dt: float) -> None:
        if not self.enabled or self.arm_status != 0x00:
            return
        step = self.joint_speed * dt
        self.q += np.clip(self.target_q - self.q, -step, step)
        self.gripper += float(np.clip(self.target_gripper - self.gripper, -0.1 * dt, 0.1 * dt))

    def _publish(self) -> None:
        raw = [round(v * MILLIDEG_PER_RAD) for v in self.q]
        moving = int(np.any(np.abs(self.target_q - self.q) > 1e-4))
        status = bytes([self.ctrl_mode, self.arm_status, 0x01, 0x00, moving, 0x00]) + u16(0)
        frames = [(0x2A1, status)]
        frames += [(0x2A5 + k, i32(raw[2 * k]) + i32(raw[2 * k + 1])) for k in range(3)]
        g_status = 0x40 if self.enabled else 0x00
        stroke = i32(round(self.gripper * 1e6))
        frames.append((0x2A8, stroke + i16(self.gripper_effort_raw) + bytes([g_status, 0])))
        for j in range(6 if self.high_speed else 0):
            coeff = COEFF_1_3 if j < 3 else COEFF_4_6
            current = round(self.tau[j] * 1000.0 / coeff)  # 0.001 A
            frames.append((0x251 + j, i16(0) + i16(current) + i32(round(self.q[j]))))
        if self._cycle % 10 == 0:
            foc = 0x40 if self.enabled else 0x00
            for j in range(6):
                frames.append((0x261 + j, u16(240) + i16(30) + bytes([35, foc]) + u16(100)))
        for cid, data in frames:
            self._send(can.Message(arbitration_id=cid, data=data, is_extended_id=False))

    def _send(self, msg: can.Message) -> None:
        if self._bus is not None:
            with contextlib.suppress(can.CanError):
                self._bus.send(msg)


# --------------------------------------------------------------------------- test helpers


def wait_for(cond: Callable[[], bool], timeout: float = 10.0) -> bool:
    """Poll ``cond`` until it holds or ``timeout`` seconds of real time passed (a wait for the
    emulator's and the driver's threads over the bus, not a timing rule)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.002)
    return cond()


def bus_synced(emu: PiperEmulator, *arms, timeout: float = 10.0) -> bool:
    """Whether each of ``arms`` (``PiperArm``) read every frame ``emu`` sent before this call
    and one whole feedback cycle sent after it (none while silent) within ``timeout`` — so on
    a simulated clock its feedback is stamped with the clock's time now. False when a bus was
    closed or reopened meanwhile (a reconnect)."""
    emu.next_cycle(timeout)
    before = [a.counters.unknown for a in arms]
    emu.send_marker()
    return wait_for(
        lambda: all(a.counters.unknown > n for a, n in zip(arms, before, strict=True)), timeout
    )


def settle_bus(emu: PiperEmulator, *arms, timeout: float = 10.0) -> None:
    """:func:`bus_synced`, which must succeed."""
    assert bus_synced(emu, *arms, timeout=timeout), (
        f"the driver did not read the emulated arm's frames on {emu.channel} in {timeout} s"
    )


@contextlib.contextmanager
def clock_running(
    clock: SimulatedClock, step: float, sync: Callable[[], bool] | None = None
) -> Iterator[SimulatedClock]:
    """While the body runs, move ``clock`` on by ``step`` each time the threads waiting on it
    are blocked there and ``sync()`` (e.g. :func:`bus_synced`) says the driver has read all the
    emulated arm did: simulated time passes only while nothing else is under way, so the
    driver's timeouts run out at their simulated time however slow the machine is."""
    stop = threading.Event()

    def run() -> None:
        while not stop.is_set():
            try:
                clock.settle(threads=1, timeout=0.05)
                if sync is not None:
                    if not sync():
                        continue
                    clock.settle(threads=1, timeout=0.05)
            except TimeoutError:
                continue
            clock.advance(step)

    thread = threading.Thread(target=run, name="clock-running", daemon=True)
    thread.start()
    try:
        yield clock
    finally:
        stop.set()
        thread.join(timeout=30.0)
