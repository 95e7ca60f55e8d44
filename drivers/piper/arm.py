"""PiperArm: one AgileX Piper on one CAN channel, through ``piper_sdk``'s ``C_PiperInterface_V2``.

What the SDK does here and what patchmon does itself:

- The SDK opens the bus (``CreateCanBus(channel, bustype=interface)``: it builds the python-can
  bus itself and takes no bus object, so the tests hand it python-can's ``virtual`` interface by
  name and put the emulated arm on the same virtual channel), encodes every command
  (``EnableArm``, ``MotionCtrl_2``, ``JointCtrl``, ``GripperCtrl``, ``MotionCtrl_1``) and decodes
  every feedback frame (``ParseCANFrame``; read back with ``GetArmJointMsgs``...).
- patchmon runs the receive loop (one thread per arm, ``recv`` with a short timeout) instead of
  the SDK's ``ConnectPort`` threads: the SDK's reader spins without pause on a failed bus and
  its rate-monitor thread is never stopped by ``DisconnectPort``. Ours checks every frame before
  the SDK sees it (error frames → ``bus_errors``; a feedback frame with the wrong length or an
  impossible value → ``malformed``, dropped; unknown IDs → ``unknown``), stamps the time of the
  last joint and gripper feedback for the watchdog, and stops on disconnect.
- The SDK's ``SendCanMessage`` reports a failed send only through its own log; patchmon wraps
  the SDK's CAN object's ``SendCanMessage`` on this instance to count failures
  (``send_errors``) and fault the arm.

Time: the feedback stamps, the watchdog, the connect timeout and the resend intervals are on
the arm's ``clock`` (:data:`~patchmon.clock.SYSTEM_CLOCK` unless a test passes a simulated one).

Safety model (docs/hardware.md): a fault (watchdog, bus error, failed send, emergency stop) is
latched; :meth:`PiperArm.state` and :meth:`PiperArm.command` then raise
:class:`ArmFaultError` until the operator calls :meth:`PiperArm.reconnect` — never
automatically. Targets are clamped to the URDF's joint limits and to a maximum step per tick.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import subprocess
import threading
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from piper_sdk import C_PiperInterface_V2, LogLevel

from drivers.piper.config_piper import INTERFACES_CHECKED, PiperConfig
from drivers.piper.units import (
    force_to_gripper_raw,
    opening_to_raw,
    rad_to_raw,
    raw_to_effort,
    raw_to_gripper_force,
    raw_to_opening,
    raw_to_rad,
)
from patchmon.clock import SYSTEM_CLOCK, Clock
from patchmon.contracts import ARM_JOINTS, JOINT_DIM, ArmState, FloatArray
from patchmon.errors import DriverError
from patchmon.kinematics import load_urdf

log = logging.getLogger(__name__)

# --------------------------------------------------------------------------- protocol IDs
JOINT_FEEDBACK_IDS = (0x2A5, 0x2A6, 0x2A7)
GRIPPER_FEEDBACK_ID = 0x2A8
STATUS_FEEDBACK_ID = 0x2A1
HIGH_SPEED_IDS = tuple(range(0x251, 0x257))
LOW_SPEED_IDS = tuple(range(0x261, 0x267))
END_POSE_IDS = (0x2A2, 0x2A3, 0x2A4)
EIGHT_BYTE_IDS = frozenset(
    (*JOINT_FEEDBACK_IDS, GRIPPER_FEEDBACK_ID, STATUS_FEEDBACK_ID)
    + HIGH_SPEED_IDS
    + LOW_SPEED_IDS
    + END_POSE_IDS
)
"""Feedback frames the firmware always sends with 8 data bytes."""
OTHER_FEEDBACK_IDS = frozenset((0x473, 0x476, 0x478, 0x47B, 0x47C, 0x47E, 0x4AF))
"""Replies to queries (limits, parameters, firmware version) the SDK decodes."""
COMMAND_IDS = frozenset(
    (*range(0x150, 0x160), 0x121, 0x422, 0x470, 0x471, 0x472, 0x474, 0x475, 0x477)
    + (0x479, 0x47A, 0x47D)
)
"""Commands (ours, echoed by a bus that loops frames back, or another master's): ignored."""
MAX_PLAUSIBLE_MILLIDEG = 360_000
"""A joint feedback beyond ±360° is not a joint angle: the frame is counted malformed."""
GRIPPER_PLAUSIBLE_UM = (-5_000, 150_000)
"""A gripper stroke outside −5…150 mm is not a stroke (the stock gripper opens 0–70 mm)."""

ESTOP_STATUS = 0x01
"""``arm_status`` of 0x2A1 while the firmware is in emergency stop."""
TEACH_MODE = 0x02
"""``ctrl_mode`` of 0x2A1 in drag-teach mode (the arm follows a hand, not the bus)."""
ENABLE_RESEND_S = 0.02
"""connect() sends the enable command again this often until the motors report enabled."""
RESUME_RESEND_S = 0.2
"""The e-stop resume is sent again this often until the arm reports it left e-stop (a frame
can be lost)."""


class ArmFaultError(DriverError):
    """An arm is faulted (no feedback within the watchdog, a bus error, a failed send, an
    emergency stop); it stays faulted until an explicit ``reconnect()``."""

    def __init__(self, message: str, *, arm: str, channel: str, reason: str, age_s: float):
        super().__init__(message)
        self.arm, self.channel, self.reason, self.age_s = arm, channel, reason, age_s


class CanInterfaceError(DriverError):
    """The CAN interface of an arm is missing, down or at the wrong bitrate."""


@dataclass(frozen=True)
class JointLimits:
    """Position limits of the 7-vector (6 joints rad + gripper opening m), from the URDF."""

    lower: FloatArray
    upper: FloatArray

    @staticmethod
    def from_urdf(path: Path) -> JointLimits:
        """joint1…joint6 limits; the gripper's opening is joint7's travel plus joint8's (each
        finger takes half of the opening, patchmon.kinematics)."""
        desc = load_urdf(Path(path))
        joints = [desc.joint(f"joint{i}") for i in range(1, ARM_JOINTS + 1)]
        f1, f2 = desc.joint("joint7"), desc.joint("joint8")
        lower = [j.lower for j in joints] + [0.0]
        upper = [j.upper for j in joints] + [(f1.upper - f1.lower) + (f2.upper - f2.lower)]
        return JointLimits(np.asarray(lower, np.float64), np.asarray(upper, np.float64))

    def clamp(self, q: npt.ArrayLike) -> FloatArray:
        """``q`` (7,) clipped into the limits."""
        return np.clip(np.asarray(q, np.float64), self.lower, self.upper)


def step_limited(
    previous: FloatArray, target: FloatArray, max_joint_step: float, max_gripper_step: float
) -> FloatArray:
    """``target`` moved at most ``max_joint_step`` (rad, each joint) and ``max_gripper_step``
    (m) away from ``previous`` (7,)."""
    limit = np.full(JOINT_DIM, float(max_joint_step))
    limit[ARM_JOINTS] = float(max_gripper_step)
    return previous + np.clip(target - previous, -limit, limit)


@dataclass(frozen=True)
class ArmCounters:
    """What the receive loop saw since connect (a snapshot)."""

    frames: int = 0
    """Every frame received."""
    feedback: int = 0
    """Feedback frames accepted and decoded."""
    malformed: int = 0
    """Feedback frames dropped: wrong length, impossible value, or the SDK could not decode."""
    unknown: int = 0
    """Frames with an ID the Piper does not send (ignored)."""
    bus_errors: int = 0
    """CAN error frames and receive failures."""
    send_errors: int = 0
    """Commands the bus refused."""


def check_can_interface(
    channel: str, bitrate: int, *, sys_net: Path = Path("/sys/class/net")
) -> None:
    """Raise :class:`CanInterfaceError` (with the commands to fix it) unless the Linux network
    interface ``channel`` exists, is up and (when ``ip`` can tell) runs at ``bitrate``."""
    dev = sys_net / channel
    how = (
        f"bring it up with `sudo ip link set {channel} up type can bitrate {bitrate}`, or with "
        f"AgileX's script from piper_sdk: `bash can_activate.sh {channel} {bitrate}`"
    )
    if not dev.exists():
        raise CanInterfaceError(
            f"CAN interface '{channel}' does not exist on this machine (no {dev}). Plug in the "
            f"arm's USB-CAN adapter and {how}. With two arms, name each adapter by its USB port "
            f"(piper_sdk's `bash find_all_can_port.sh` lists the ports, then "
            f"`bash can_activate.sh {channel} {bitrate} <usb-port>`) so that each name always "
            "means the same arm; or set the channel in the cell TOML (arms.<arm>.can_channel) "
            "or [piper] channels. `ip -br link` lists this machine's interfaces."
        )
    try:
        flags = int((dev / "flags").read_text().strip(), 16)
    except (OSError, ValueError):
        flags = None
    if flags is not None and not flags & 0x1:
        raise CanInterfaceError(f"CAN interface '{channel}' exists but is down: {how}")
    actual = _bitrate(channel)
    if actual is not None and actual != bitrate:
        raise CanInterfaceError(
            f"CAN interface '{channel}' runs at {actual} bit/s; the Piper needs {bitrate}: "
            f"`sudo ip link set {channel} down && sudo ip link set {channel} type can bitrate "
            f"{bitrate} && sudo ip link set {channel} up`"
        )


def _bitrate(channel: str) -> int | None:
    """The bitrate ``ip -details -json link show`` reports, or None when it cannot tell."""
    try:
        out = subprocess.run(
            ["ip", "-details", "-json", "link", "show", channel],
            capture_output=True,
            text=True,
            timeout=2.0,
            check=True,
        ).stdout
        info = json.loads(out)[0]["linkinfo"]["info_data"]["bittiming"]
        return int(info["bitrate"])
    except (OSError, subprocess.SubprocessError, ValueError, KeyError, IndexError, TypeError):
        log.debug("could not read the bitrate of %s with `ip`", channel)
        return None


class PiperArm:
    """One Piper on one CAN channel (see the module docstring).

    ``arm`` is the arm id (``left``/``right``), ``channel`` its CAN channel, ``limits`` its URDF
    limits. Use :meth:`connect`, then :meth:`state` / :meth:`command` per control tick.
    ``clock``: what the stamps, the watchdog and every timeout are on.
    """

    def __init__(
        self,
        arm: str,
        channel: str,
        limits: JointLimits,
        config: PiperConfig,
        *,
        clock: Clock = SYSTEM_CLOCK,
    ) -> None:
        self.arm, self.channel, self.limits, self.config = arm, channel, limits, config
        self.clock = clock
        self._sdk: Any = None
        self._can: Any = None
        self._reader: threading.Thread | None = None
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._fault: str | None = None
        self._connected = False
        self._target: FloatArray | None = None
        self._feedback = threading.Event()
        """Set by the receive loop on every accepted feedback frame (connect waits on it)."""
        self._reset_feedback()

    # ------------------------------------------------------------------ status
    @property
    def connected(self) -> bool:
        return self._connected

    @property
    def fault(self) -> str | None:
        """Why the arm is faulted (latched), or None. Evaluates the watchdog."""
        self._watchdog()
        return self._fault

    @property
    def counters(self) -> ArmCounters:
        with self._lock:
            return ArmCounters(**self._counts)

    @property
    def target(self) -> FloatArray | None:
        """The last target sent (7,), after clamping and step limiting."""
        return None if self._target is None else self._target.copy()

    def feedback_age(self, now: float | None = None) -> float:
        """Seconds since the oldest of the latest joint and gripper feedback frames (inf:
        none yet); ``now`` on the arm's clock (default: now)."""
        now = self.clock.monotonic() if now is None else now
        with self._lock:
            stamps = [*self._joint_t, self._gripper_t]
        return now - min(stamps)

    # ------------------------------------------------------------------ connection
    def connect(self, *, resume_from_estop: bool = False) -> None:
        """Open the bus, wait for feedback, enable the motors and hold the current position.

        Raises :class:`CanInterfaceError` (interface missing/down/wrong bitrate) or
        :class:`DriverError` (no feedback, motors not enabled, arm in emergency stop or teach
        mode) within ``connect_timeout_s``; the bus is closed again on failure.
        ``resume_from_estop``: an arm in emergency stop is resumed first (the firmware then
        cuts motor power for a moment — support the arm).
        """
        if self._connected:
            raise DriverError(f"arm '{self.arm}' on {self.channel} is already connected")
        cfg = self.config
        if cfg.interface in INTERFACES_CHECKED:
            check_can_interface(self.channel, cfg.bitrate)
        self._fault = None
        self._reset_feedback()
        self._open_bus()
        try:
            self._enable(resume_from_estop)
        except BaseException:
            self._close_bus()
            raise
        self._connected = True
        log.info("arm '%s' on %s: enabled, holding %s", self.arm, self.channel, self._target)

    def disconnect(self) -> None:
        """Leave the arm safe and close the bus (any number of times).

        Safe means: a healthy arm is commanded to hold where it is, and stays enabled holding
        that target (the firmware keeps its last position target; disabling would drop the arm).
        With ``disable_on_disconnect`` the motors are disabled after the hold (only for an arm
        resting on a support). A faulted arm gets no new command."""
        if self._sdk is None:
            return
        try:
            if self._connected and self._fault is None:
                with contextlib.suppress(DriverError):
                    self.hold()
                if self.config.disable_on_disconnect:
                    self._sdk.DisableArm(7)
                    self._sdk.GripperCtrl(0, 0, 0x00, 0)
        finally:
            self._connected = False
            self._close_bus()

    def reconnect(self, *, resume_from_estop: bool = False) -> None:
        """The operator's explicit recovery from a fault: close the bus, connect again (fresh
        feedback, enable, hold). Never called automatically."""
        log.warning(
            "arm '%s' on %s: reconnecting (operator action; fault was: %s)",
            self.arm,
            self.channel,
            self._fault,
        )
        self._connected = False
        self._close_bus()
        self.connect(resume_from_estop=resume_from_estop)

    # ------------------------------------------------------------------ I/O
    def state(self) -> ArmState:
        """The arm's proprioception now: q (6 joints rad + opening m), tau (N·m + N) and the
        gripper force (N). Efforts of a motor whose high-speed frame is older than the watchdog
        are NaN (unknown, so the monitor fails safe). Raises :class:`ArmFaultError`."""
        self.raise_if_faulted()
        sdk = self._sdk
        js = sdk.GetArmJointMsgs().joint_state
        gs = sdk.GetArmGripperMsgs().gripper_state
        hs = sdk.GetArmHighSpdInfoMsgs()
        raw_q = [js.joint_1, js.joint_2, js.joint_3, js.joint_4, js.joint_5, js.joint_6]
        raw_tau = [getattr(hs, f"motor_{i}").effort for i in range(1, ARM_JOINTS + 1)]
        q = np.empty(JOINT_DIM)
        q[:ARM_JOINTS] = raw_to_rad(raw_q)
        q[ARM_JOINTS] = raw_to_opening(gs.grippers_angle)
        force = raw_to_gripper_force(gs.grippers_effort, self.config.gripper_effort_factor)
        tau = np.empty(JOINT_DIM)
        tau[:ARM_JOINTS] = raw_to_effort(raw_tau, self.config.effort_factor)
        now = self.clock.monotonic()
        with self._lock:
            stale = [now - t > self.config.watchdog_s for t in self._high_t]
        tau[:ARM_JOINTS][np.asarray(stale)] = np.nan
        tau[ARM_JOINTS] = force
        return ArmState(q=q, tau=tau, gripper_effort=force)

    def command(self, q: npt.ArrayLike) -> FloatArray:
        """Send a 7-D position target (rad, m): clamped to the URDF limits, then moved at most
        ``max_joint_step_rad`` / ``max_gripper_step_m`` from the previous target. Returns the
        target sent. Raises :class:`ArmFaultError` (nothing sent) when faulted, and faults the
        arm when the bus refuses the command."""
        self.raise_if_faulted()
        want = np.asarray(q, np.float64)
        if want.shape != (JOINT_DIM,) or not np.all(np.isfinite(want)):
            raise DriverError(
                f"arm '{self.arm}': a target must be 7 finite numbers (6 joints rad + gripper "
                f"m), got {want.tolist()}; nothing was sent"
            )
        cfg = self.config
        prev = self._target if self._target is not None else self.limits.clamp(want)
        target = step_limited(
            prev, self.limits.clamp(want), cfg.max_joint_step_rad, cfg.max_gripper_step_m
        )
        self._send_target(target)
        return target.copy()

    def hold(self) -> FloatArray:
        """Command the measured position (clamped to the limits) and make it the target the
        next step starts from. Returns it. Raises :class:`ArmFaultError` when faulted."""
        q = self.limits.clamp(self.state().q)
        self._send_target(q)
        return q.copy()

    def estop(self) -> None:
        """Emergency stop: the firmware's quick stop (``MotionCtrl_1`` 0x01; the Piper then
        sinks slowly with its joints damped). Latches a fault; recovery is the operator's
        ``reconnect(resume_from_estop=True)`` with the arm supported."""
        if self._sdk is not None and self._can is not None:
            self._sdk.MotionCtrl_1(0x01, 0x00, 0x00)
        self._set_fault("emergency stop commanded")
        log.critical("arm '%s' on %s: EMERGENCY STOP sent", self.arm, self.channel)

    def raise_if_faulted(self) -> None:
        """Raise :class:`ArmFaultError` naming the arm, the channel, the reason and the time
        since the last feedback, if the arm is faulted (or not connected)."""
        if self._sdk is None or self._can is None:
            raise DriverError(f"arm '{self.arm}' on {self.channel} is not connected")
        reason = self.fault
        if reason is None:
            return
        age = self.feedback_age()
        age_txt = "no feedback yet" if math.isinf(age) else f"last feedback {age:.2f} s ago"
        raise ArmFaultError(
            f"arm '{self.arm}' (CAN {self.channel}) is faulted: {reason}; {age_txt}. Both arms "
            f"are held. Fix the cause, then reconnect the arm (an operator action: "
            f"PiperCell.reconnect('{self.arm}'))",
            arm=self.arm,
            channel=self.channel,
            reason=reason,
            age_s=age,
        )

    # ------------------------------------------------------------------ internals
    def _reset_feedback(self) -> None:
        with self._lock:
            self._joint_t = [-math.inf] * len(JOINT_FEEDBACK_IDS)
            self._gripper_t = -math.inf
            self._status_t = -math.inf
            self._status_n = 0
            self._high_t = [-math.inf] * ARM_JOINTS
            self._low_t = [-math.inf] * ARM_JOINTS
            self._counts = {k: 0 for k in ArmCounters.__dataclass_fields__}
            self._last_send_error = ""

    def _set_fault(self, reason: str) -> None:
        with self._lock:
            if self._fault is not None:
                return
            self._fault = reason
        log.error("arm '%s' on %s faulted: %s", self.arm, self.channel, reason)

    def _watchdog(self) -> None:
        if self._fault is not None or not self._connected:
            return
        age = self.feedback_age()
        if age > self.config.watchdog_s:
            self._set_fault(
                f"no joint/gripper feedback for {age:.2f} s (watchdog {self.config.watchdog_s} s)"
            )

    def _open_bus(self) -> None:
        cfg = self.config
        self._sdk = C_PiperInterface_V2(
            can_name=self.channel,
            judge_flag=False,
            can_auto_init=False,
            logger_level=LogLevel.WARNING,
        )
        try:
            with warnings.catch_warnings():  # the SDK passes python-can's deprecated `bustype`
                warnings.simplefilter("ignore", DeprecationWarning)
                self._sdk.CreateCanBus(
                    self.channel,
                    bustype=cfg.interface,
                    expected_bitrate=cfg.bitrate,
                    judge_flag=False,
                )
        except Exception as exc:  # the SDK turns every failure into ConnectionError
            raise DriverError(
                f"arm '{self.arm}': cannot open CAN channel {self.channel} "
                f"(interface {cfg.interface}): {exc}"
            ) from exc
        can_obj = self._sdk.GetCanBus()
        if can_obj is None or can_obj.recv_bus is None or can_obj.send_bus is None:
            raise DriverError(
                f"arm '{self.arm}': python-can could not open CAN channel {self.channel} "
                f"(interface {cfg.interface}); check the interface name and that no other "
                "program holds it"
            )
        can_obj.SendCanMessage = self._checked_send(can_obj.SendCanMessage, can_obj)
        self._can = can_obj
        self._stop.clear()
        self._reader = threading.Thread(
            target=self._read_loop, name=f"piper-{self.arm}-{self.channel}", daemon=True
        )
        self._reader.start()

    def _close_bus(self) -> None:
        self._stop.set()
        if self._reader is not None:
            self._reader.join(timeout=1.0)
            self._reader = None
        if self._can is not None:
            with contextlib.suppress(Exception):
                self._can.Close()
            self._can = None

    def _checked_send(self, send: Callable[..., Any], can_obj: Any) -> Callable[..., Any]:
        ok = can_obj.CAN_STATUS.SEND_MESSAGE_SUCCESS

        def checked(*args: Any, **kwargs: Any) -> Any:
            status = send(*args, **kwargs)
            if status != ok:
                with self._lock:
                    self._counts["send_errors"] += 1
                    self._last_send_error = str(status)
            return status

        return checked

    def _send_target(self, target: FloatArray) -> None:
        sdk, cfg = self._sdk, self.config
        with self._lock:
            errors_before = self._counts["send_errors"]
        sdk.MotionCtrl_2(0x01, 0x01, cfg.speed_percent, 0x00)  # CAN control, MOVE J, pos-vel
        sdk.JointCtrl(*rad_to_raw(target[:ARM_JOINTS]))
        sdk.GripperCtrl(
            abs(opening_to_raw(target[ARM_JOINTS])),
            force_to_gripper_raw(cfg.gripper_effort_nm),
            0x01,
            0x00,
        )
        with self._lock:
            failed = self._counts["send_errors"] - errors_before
            why = self._last_send_error
        if failed:
            self._set_fault(f"the CAN bus refused {failed} command frame(s) ({why})")
            self.raise_if_faulted()
        self._target = target.copy()

    def _wait_feedback(self, until: float) -> bool:
        """Wait for the next feedback frame until ``until`` (the arm's clock) at most; False
        when none came. Clear ``_feedback`` before checking what it waits for."""
        left = until - self.clock.monotonic()
        return left > 0 and self.clock.wait(self._feedback, left)

    def _enable(self, resume_from_estop: bool) -> None:
        cfg, sdk = self.config, self._sdk
        deadline = self.clock.monotonic() + cfg.connect_timeout_s
        while True:
            self._feedback.clear()
            if self._have_feedback():
                break
            if not self._wait_feedback(deadline):
                raise DriverError(
                    f"arm '{self.arm}': no feedback from the Piper on CAN {self.channel} within "
                    f"{cfg.connect_timeout_s} s. Is the arm powered on, its CAN cable on this "
                    f"adapter, and the channel the arm's (`candump {self.channel}` should show "
                    "frames 2A5-2A8)?"
                )
        status = sdk.GetArmStatus().arm_status
        if status.ctrl_mode == TEACH_MODE:
            raise DriverError(
                f"arm '{self.arm}' on {self.channel} is in drag-teach mode; leave teach mode "
                "(the teach button on the arm), then connect again"
            )
        if status.arm_status == ESTOP_STATUS:
            if not resume_from_estop:
                raise DriverError(
                    f"arm '{self.arm}' on {self.channel} is in emergency stop. Support the arm "
                    "by hand (resuming cuts motor power for a moment), then connect with "
                    "resume_from_estop=True (PiperCell.reconnect(arm, resume_from_estop=True))"
                )
            log.warning("arm '%s': resuming from emergency stop (motor power cycles)", self.arm)
            self._resume(deadline)
        q0 = self.limits.clamp(self._measured_q())
        resend = -math.inf
        while True:
            self._feedback.clear()
            if self._enabled():
                break
            now = self.clock.monotonic()
            if now >= deadline:
                raise DriverError(
                    f"arm '{self.arm}' on {self.channel}: the motors did not report enabled "
                    f"within {cfg.connect_timeout_s} s (low-speed feedback 261-266). Is the "
                    "arm's emergency-stop button released and its power supply on?"
                )
            if now >= resend:
                resend = now + ENABLE_RESEND_S
                sdk.EnableArm(7)
                sdk.GripperCtrl(
                    abs(opening_to_raw(q0[ARM_JOINTS])),
                    force_to_gripper_raw(cfg.gripper_effort_nm),
                    0x01,
                    0x00,
                )
            self._wait_feedback(min(deadline, resend))
        self._send_target(q0)

    def _resume(self, deadline: float) -> None:
        """Send the e-stop resume and wait until a status frame received after it says the arm
        left e-stop. Until then the motors' enable bits on the bus are the ones from before the
        power cycle, so they are forgotten here: enabling waits for fresh ones."""
        sdk = self._sdk
        resend = -math.inf
        seen = -1  # status frames received when the resume was last sent
        while True:
            self._feedback.clear()
            with self._lock:
                fresh = seen >= 0 and self._status_n > seen
            if fresh and sdk.GetArmStatus().arm_status.arm_status != ESTOP_STATUS:
                break
            now = self.clock.monotonic()
            if now >= deadline:
                raise DriverError(
                    f"arm '{self.arm}' on {self.channel} still reports emergency stop "
                    f"{self.config.connect_timeout_s} s after the resume. Is the arm's "
                    "emergency-stop button released?"
                )
            if now >= resend:
                resend = now + RESUME_RESEND_S
                with self._lock:
                    seen = self._status_n
                sdk.MotionCtrl_1(0x02, 0x00, 0x00)
            self._wait_feedback(min(deadline, resend))
        with self._lock:
            self._low_t = [-math.inf] * ARM_JOINTS

    def _have_feedback(self) -> bool:
        with self._lock:
            return all(t > -math.inf for t in (*self._joint_t, self._gripper_t, self._status_t))

    def _enabled(self) -> bool:
        with self._lock:
            seen = all(t > -math.inf for t in self._low_t)
        if not seen:
            return False
        low = self._sdk.GetArmLowSpdInfoMsgs()
        return all(
            getattr(low, f"motor_{i}").foc_status.driver_enable_status
            for i in range(1, ARM_JOINTS + 1)
        )

    def _measured_q(self) -> FloatArray:
        js = self._sdk.GetArmJointMsgs().joint_state
        gs = self._sdk.GetArmGripperMsgs().gripper_state
        raw = [js.joint_1, js.joint_2, js.joint_3, js.joint_4, js.joint_5, js.joint_6]
        q = np.empty(JOINT_DIM)
        q[:ARM_JOINTS] = raw_to_rad(raw)
        q[ARM_JOINTS] = raw_to_opening(gs.grippers_angle)
        return q

    def _read_loop(self) -> None:
        can_obj = self._can
        recv_bus, send_bus = can_obj.recv_bus, can_obj.send_bus
        drain = self.config.interface == "virtual" and send_bus is not recv_bus
        while not self._stop.is_set():
            if drain:  # a virtual send bus queues every frame and nobody reads it
                try:
                    while send_bus.recv(timeout=0) is not None:
                        pass
                except Exception:  # closed: sends fail and are counted where they happen
                    drain = False
            try:
                msg = recv_bus.recv(timeout=0.02)
            except Exception as exc:
                if self._stop.is_set():
                    return
                with self._lock:
                    self._counts["bus_errors"] += 1
                self._set_fault(f"CAN receive failed on {self.channel}: {exc}")
                return
            if msg is not None:
                self._on_frame(msg)

    def _on_frame(self, msg: Any) -> None:
        counts = self._counts
        with self._lock:
            counts["frames"] += 1
        if msg.is_error_frame:
            with self._lock:
                counts["bus_errors"] += 1
                n = counts["bus_errors"]
            if n == 1 or n % 100 == 0:
                log.warning(
                    "arm '%s' on %s: CAN error frame (%d so far)", self.arm, self.channel, n
                )
            return
        fid = msg.arbitration_id
        if msg.is_remote_frame or msg.is_extended_id or fid in COMMAND_IDS:
            return
        if fid not in EIGHT_BYTE_IDS and fid not in OTHER_FEEDBACK_IDS:
            with self._lock:
                counts["unknown"] += 1
            return
        data = bytes(msg.data)
        if fid in EIGHT_BYTE_IDS and (msg.dlc != 8 or len(data) != 8):
            self._malformed(fid, f"{len(data)} data bytes, expected 8")
            return
        if fid in JOINT_FEEDBACK_IDS:
            pair = (int.from_bytes(data[:4], "big", signed=True),)
            pair += (int.from_bytes(data[4:], "big", signed=True),)
            if any(abs(v) > MAX_PLAUSIBLE_MILLIDEG for v in pair):
                self._malformed(fid, f"joint angles {pair} (0.001 deg) are impossible")
                return
        if fid == GRIPPER_FEEDBACK_ID:
            stroke = int.from_bytes(data[:4], "big", signed=True)
            lo, hi = GRIPPER_PLAUSIBLE_UM
            if not lo <= stroke <= hi:
                self._malformed(fid, f"gripper stroke {stroke} (0.001 mm) is impossible")
                return
        try:
            self._sdk.ParseCANFrame(msg)
        except Exception as exc:  # the SDK's decoder raises plain ValueError on bad fields
            self._malformed(fid, f"the SDK could not decode it: {exc}")
            return
        now = self.clock.monotonic()
        with self._lock:
            counts["feedback"] += 1
            if fid in JOINT_FEEDBACK_IDS:
                self._joint_t[JOINT_FEEDBACK_IDS.index(fid)] = now
            elif fid == GRIPPER_FEEDBACK_ID:
                self._gripper_t = now
            elif fid == STATUS_FEEDBACK_ID:
                self._status_t = now
                self._status_n += 1
            elif fid in HIGH_SPEED_IDS:
                self._high_t[fid - HIGH_SPEED_IDS[0]] = now
            elif fid in LOW_SPEED_IDS:
                self._low_t[fid - LOW_SPEED_IDS[0]] = now
        self._feedback.set()

    def _malformed(self, fid: int, why: str) -> None:
        with self._lock:
            self._counts["malformed"] += 1
            n = self._counts["malformed"]
        if n == 1 or n % 100 == 0:
            log.warning(
                "arm '%s' on %s: ignored a malformed frame 0x%X: %s (%d so far)",
                self.arm,
                self.channel,
                fid,
                why,
                n,
            )


__all__ = [
    "ArmCounters",
    "ArmFaultError",
    "CanInterfaceError",
    "JointLimits",
    "PiperArm",
    "check_can_interface",
    "step_limited",
]
