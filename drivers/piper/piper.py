"""PiperCell: the real two-Piper cell (registered as driver ``piper``).

Each arm is a :class:`~drivers.piper.arm.PiperArm` on its own CAN channel (the cell TOML's
``arms.<arm>.can_channel``, or ``PiperConfig.channels``); the cameras, when configured, are a
``drivers.cameras.CameraRig``. ``read()`` returns both arms' state and the newest camera images;
``send()`` clamps and sends each arm's target and returns at once — the pacing is the
executor's (``ExecutorConfig(realtime=True)`` on a rig).

Faults: when an arm is faulted (watchdog, bus error, failed send, emergency stop), ``read()``
raises :class:`~drivers.piper.arm.ArmFaultError` naming the arm, its channel and the time since
its last feedback, so the executor's driver-fault path holds both arms with that reason. While
faulted, ``send()`` still commands the healthy arm (the executor's hold: its last target) and
sends nothing to the faulted one. Only :meth:`PiperCell.reconnect` — an operator action —
clears a fault.

One ``clock`` for the whole cell (:data:`~patchmon.clock.SYSTEM_CLOCK` by default): the
observations' ``t``, the arms' watchdogs and timeouts, and the camera rig's stamps and
tolerance; give the executor the same clock (``Executor(..., clock=cell.clock)``).
"""

from __future__ import annotations

import logging

from drivers.base import Cell, Observation, register_driver
from drivers.cameras import CameraRig
from drivers.piper.arm import (
    ArmCounters,
    ArmFaultError,
    CanInterfaceError,
    JointLimits,
    PiperArm,
    check_can_interface,
)
from drivers.piper.config_piper import INTERFACES_CHECKED, PiperConfig
from patchmon.cell import CellConfig, load_cell
from patchmon.clock import SYSTEM_CLOCK, Clock
from patchmon.contracts import ARMS, FloatArray
from patchmon.errors import DriverError

log = logging.getLogger(__name__)

NO_CAMERA = {
    cam: "no camera configured (give each [cameras.<name>] of the cell file a source)"
    for cam in ("top", "wrist_left", "wrist_right")
}
"""The observation's problems when the cell file names no camera source."""


@register_driver("piper", PiperConfig)
class PiperCell(Cell):
    """Two Pipers (and optionally their cameras) as one cell (see the module docstring)."""

    config: PiperConfig

    def __init__(self, config: PiperConfig, *, clock: Clock = SYSTEM_CLOCK) -> None:
        super().__init__(config)
        self.clock = clock
        self.cell: CellConfig = load_cell(config.cell)
        """The cell's configuration (the executor and the live service read it)."""
        channels = {a: self.cell.arms[a].can_channel for a in ARMS}
        channels.update(config.channels or {})
        self.channels: dict[str, str] = channels
        if len(set(channels.values())) != len(channels):
            raise DriverError(
                f"piper: both arms are on the same CAN channel ({channels}); each Piper needs "
                "its own channel (set arms.<arm>.can_channel in the cell TOML)"
            )
        self.arms_io: dict[str, PiperArm] = {
            a: PiperArm(
                a, channels[a], JointLimits.from_urdf(self.cell.arms[a].urdf), config, clock=clock
            )
            for a in ARMS
        }
        self._rig: CameraRig | None = None
        self._seq = 0
        self._t0 = 0.0
        self._told_no_cameras = False
        self._told_skip: dict[str, str] = {}
        self._problems: dict[str, str] = {}

    # ------------------------------------------------------------------ device
    def preflight(self) -> None:
        """Check what can be checked without touching an arm: every arm's CAN interface exists,
        is up and runs at the bitrate (socketcan). Raises :class:`CanInterfaceError` naming each
        missing interface and how to bring it up (``patchmon serve`` calls it before starting)."""
        if self.config.interface in INTERFACES_CHECKED:  # every arm's interface, before any bus
            problems = []
            for arm, io in self.arms_io.items():
                try:
                    check_can_interface(io.channel, self.config.bitrate)
                except CanInterfaceError as exc:
                    problems.append(f"arm '{arm}': {exc}")
            if problems:
                raise CanInterfaceError("piper: " + "\n".join(problems))

    def _connect(self) -> None:
        self.preflight()
        done: list[PiperArm] = []
        for arm in ARMS:
            io = self.arms_io[arm]
            try:
                io.connect()
            except DriverError as exc:
                for other in done:
                    other.disconnect()  # holds and stays enabled (see PiperArm.disconnect)
                left = (
                    f"; arm(s) {', '.join(o.arm for o in done)} were left holding their position"
                    if done
                    else ""
                )
                raise DriverError(
                    f"piper: arm '{arm}' (CAN {io.channel}) did not connect: {exc}{left}"
                ) from exc
            done.append(io)
        if self.config.cameras is not None:
            rig = CameraRig(self.config.cameras, clock=self.clock)
            try:
                rig.connect()
            except Exception:
                for io in done:
                    io.disconnect()
                raise
            self._rig = rig
        self._seq, self._t0 = 0, self.clock.monotonic()
        self._told_skip = {}

    def _read(self) -> Observation:
        faults = [io for io in self.arms_io.values() if io.fault is not None]
        if faults:
            for io in faults:
                io.raise_if_faulted()  # the first faulted arm's ArmFaultError
        now = self.clock.monotonic()
        states = {a: self.arms_io[a].state() for a in ARMS}
        top, wrist = None, {a: None for a in ARMS}
        if self._rig is not None:
            r = self._rig.read(now)
            top, wrist = r.top, {a: r.wrist.get(a) for a in ARMS}
            # the camera rig logs each camera going missing and coming back once; here only
            # which cameras are missing is kept (the strings carry a growing duration)
            self._problems = dict(r.problems)
        elif not self._told_no_cameras:
            self._told_no_cameras = True
            log.warning(
                "piper cell: no camera configured (no camera sources in %s); observations have "
                "no images, so the monitor fails safe and holds the arms",
                self.config.cell,
            )
        problems = dict(self._problems) if self._rig is not None else dict(NO_CAMERA)
        obs = Observation(
            seq=self._seq, t=now - self._t0, top=top, wrist=wrist, arms=states, problems=problems
        )
        self._seq += 1
        return obs

    def _send(self, actions: dict[str, FloatArray]) -> None:
        for arm in ARMS:
            io = self.arms_io[arm]
            reason = io.fault
            if reason is not None:
                if self._told_skip.get(arm) != reason:
                    self._told_skip[arm] = reason
                    log.error("piper cell: nothing sent to faulted arm '%s': %s", arm, reason)
                continue
            try:
                io.command(actions[arm])
            except ArmFaultError as exc:  # faulted while sending; the next read() reports it
                log.error("piper cell: %s", exc)

    def _disconnect(self) -> None:
        errors = []
        for io in self.arms_io.values():
            try:
                io.disconnect()
            except Exception as exc:  # close the other arm and the cameras regardless
                errors.append(f"{io.arm}: {exc}")
        if self._rig is not None:
            try:
                self._rig.disconnect()
            finally:
                self._rig = None
        if errors:
            raise DriverError(f"piper: disconnect failed for {'; '.join(errors)}")

    # ------------------------------------------------------------------ operator actions
    def fault_reason(self) -> str | None:
        """Why the cell cannot run (each faulted arm with its reason), or None."""
        reasons = [f"{a}: {io.fault}" for a, io in self.arms_io.items() if io.fault is not None]
        return "; ".join(reasons) or None

    def faults(self) -> dict[str, str | None]:
        """Each arm's latched fault reason (None: healthy)."""
        return {a: io.fault for a, io in self.arms_io.items()}

    def reconnect(self, arm: str | None = None, *, resume_from_estop: bool = False) -> None:
        """Reconnect ``arm`` (default: every faulted arm): the operator's explicit recovery.
        The arm waits for fresh feedback, is enabled and holds where it is."""
        self.require_connected("reconnect()")
        if arm is not None and arm not in self.arms_io:
            raise DriverError(f"piper: no arm {arm!r}; the arms are {', '.join(ARMS)}")
        todo = [arm] if arm is not None else [a for a, io in self.arms_io.items() if io.fault]
        for a in todo:
            self.arms_io[a].reconnect(resume_from_estop=resume_from_estop)
            self._told_skip.pop(a, None)

    def hold(self) -> None:
        """Command every healthy arm to hold its measured position."""
        self.require_connected("hold()")
        for io in self.arms_io.values():
            if io.fault is None:
                io.hold()

    def estop(self) -> None:
        """Emergency stop both arms (latches a fault on each; see PiperArm.estop)."""
        self.require_connected("estop()")
        for io in self.arms_io.values():
            io.estop()

    def counters(self) -> dict[str, ArmCounters]:
        """Each arm's frame counters (frames, feedback, malformed, unknown, bus and send
        errors)."""
        return {a: io.counters for a, io in self.arms_io.items()}


__all__ = ["PiperCell"]
