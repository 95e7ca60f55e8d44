"""The Piper driver's arm layer (``drivers.piper.arm``) against an emulated Piper.

The real driver code and the real ``piper_sdk`` run on python-can's ``virtual`` bus; the only
stand-in is the arm itself (``piper_emulator.PiperEmulator``, our own encoding of the
protocol), because a physical Piper cannot run here. Each test uses its own virtual channel.

The driver and the emulated arm's delays run on a simulated clock: the watchdog, the connect
timeout and the resend intervals see only the time a test gives them (``clock.advance``, or
``clock_running`` while the driver waits), so a loaded machine cannot trip or stretch them;
``settle_bus`` waits until the driver has read what the emulated arm sent.
"""

from __future__ import annotations

import importlib.util
import itertools
import math
import sys
from pathlib import Path

import numpy as np
import pytest

from drivers.piper import (
    ArmFaultError,
    CanInterfaceError,
    JointLimits,
    PiperArm,
    PiperConfig,
    check_can_interface,
    step_limited,
)
from drivers.piper.units import (
    force_to_gripper_raw,
    opening_to_raw,
    rad_to_raw,
    raw_to_effort,
    raw_to_gripper_force,
    raw_to_opening,
    raw_to_rad,
)
from patchmon.cell import DEFAULT_CELL
from patchmon.clock import SimulatedClock
from patchmon.errors import ConfigError, DriverError
from patchmon.kinematics import PIPER_URDF, PiperKinematics


def _load_emulator():
    path = Path(__file__).with_name("piper_emulator.py")
    spec = importlib.util.spec_from_file_location("piper_emulator", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules["piper_emulator"] = mod
    spec.loader.exec_module(mod)
    return mod


emulator = _load_emulator()
PiperEmulator = emulator.PiperEmulator
wait_for, settle_bus = emulator.wait_for, emulator.settle_bus
bus_synced, clock_running = emulator.bus_synced, emulator.clock_running
_ids = itertools.count()
LIMITS = JointLimits.from_urdf(PIPER_URDF)


def fast_config(**kw) -> PiperConfig:
    """Small timeouts (simulated seconds) so a test that runs one out stays short."""
    settings = {"interface": "virtual", "connect_timeout_s": 1.0, "watchdog_s": 0.3, **kw}
    return PiperConfig(**settings)


@pytest.fixture
def channel(request) -> str:
    return f"piper-test-{next(_ids)}-{request.node.name}"


@pytest.fixture
def clock() -> SimulatedClock:
    return SimulatedClock()


def make_arm(channel: str, clock: SimulatedClock, **kw) -> PiperArm:
    return PiperArm("left", channel, LIMITS, fast_config(**kw), clock=clock)


@pytest.fixture
def rig(channel, clock):
    """An emulated arm and a connected PiperArm on one virtual channel, on ``clock``."""
    emu = PiperEmulator(channel, clock=clock).start()
    arm = make_arm(channel, clock)
    arm.connect()
    yield emu, arm
    arm.disconnect()
    emu.stop()


def joints_on_bus(emu) -> np.ndarray:
    """The 6 joint targets of the last JointCtrl the emulated arm received (after waiting for
    its three frames to arrive)."""
    assert wait_for(lambda: len(emu.commands("joint")) >= 3 and emu.commands("gripper"))
    last = {c.values["index"]: c.values["q"] for c in emu.commands("joint")[-3:]}
    return np.concatenate([last[0], last[2], last[4]])


# ----------------------------------------------------------------------------- units


def test_units_both_ways():
    q = np.array([0.0, 1.0, -math.pi / 2, 0.123456, -1.2, 2.0])
    raw = rad_to_raw(q)
    assert raw[1] == 57296  # 1 rad = 57295.78 millidegrees, rounded
    assert raw[2] == -90000
    assert np.allclose(raw_to_rad(raw), q, atol=1e-5)  # 0.001 deg = 1.7e-5 rad resolution
    assert opening_to_raw(0.07) == 70000  # 70 mm in 0.001 mm
    assert raw_to_opening(35000) == pytest.approx(0.035)
    assert np.allclose(raw_to_effort([1500, -250], factor=2.0), [3.0, -0.5])
    assert raw_to_gripper_force(800, factor=1.5) == pytest.approx(1.2)
    assert force_to_gripper_raw(1.0) == 1000
    assert force_to_gripper_raw(9.0) == 5000  # the SDK's range is 0-5


def test_limits_come_from_the_urdf():
    kin = PiperKinematics()  # Pinocchio's own reading of the same URDF
    assert np.allclose(LIMITS.lower[:6], kin.lower)
    assert np.allclose(LIMITS.upper[:6], kin.upper)
    assert LIMITS.lower[6] == 0.0 and LIMITS.upper[6] == pytest.approx(0.07)
    q = LIMITS.clamp([9, -9, 9, 0, 0, 0, 0.5])
    assert q[0] == pytest.approx(2.168) and q[1] == 0.0 and q[2] == 0.0 and q[6] == 0.07


def test_step_limit():
    prev = np.zeros(7)
    out = step_limited(prev, np.array([1.0, -1.0, 0.01, 0, 0, 0, 0.05]), 0.05, 0.005)
    assert np.allclose(out, [0.05, -0.05, 0.01, 0, 0, 0, 0.005])


# ----------------------------------------------------------------------------- config


def test_config_from_cell_toml(tmp_path):
    path = tmp_path / "rig.toml"
    path.write_text(DEFAULT_CELL.read_text() + "\n[piper]\nwatchdog_s = 0.5\neffort_factor = 1.3\n")
    cfg = PiperConfig.from_cell_toml(path, speed_percent=30)
    assert cfg.watchdog_s == 0.5 and cfg.effort_factor == 1.3 and cfg.speed_percent == 30
    assert cfg.cell == path and cfg.cameras is None  # the sim cell names no camera sources

    path.write_text(DEFAULT_CELL.read_text() + "\n[piper]\nwatchdog = 0.5\n")
    with pytest.raises(ConfigError) as err:
        PiperConfig.from_cell_toml(path)
    assert "watchdog" in str(err.value) and "watchdog_s" in str(err.value)  # lists valid keys
    with pytest.raises(ConfigError, match="speed_percent"):
        PiperConfig(speed_percent=0)
    with pytest.raises(ConfigError, match="unknown arm"):
        PiperConfig(channels={"middle": "can0"})
    with pytest.raises(ConfigError, match="watchdog_s"):
        PiperConfig(watchdog_s=-1)


# ----------------------------------------------------------------------------- connect


def test_enable_sequence_as_the_arm_sees_it(channel, clock):
    with PiperEmulator(channel, enable_delay_s=0.08, clock=clock) as emu:
        arm = make_arm(channel, clock, speed_percent=40, connect_timeout_s=30.0)
        with clock_running(clock, 0.01, sync=lambda: bus_synced(emu, arm, timeout=0.5)):
            arm.connect()
        try:
            assert wait_for(lambda: emu.commands("mode") and len(emu.commands("joint")) >= 3)
            kinds = emu.kinds()
            # enable (repeated every 20 ms until the motors report enabled), then mode, then
            # the hold
            assert kinds[0] == "enable"
            assert len(emu.commands("enable")) >= 4  # at 0, 0.02, 0.04, 0.06 s: enabled at 0.08
            first_mode = kinds.index("mode")
            assert "enable" not in kinds[first_mode:]
            mode = emu.commands("mode")[0].values
            assert mode == {"ctrl_mode": 0x01, "move_mode": 0x01, "speed": 40, "mit": 0x00}
            joint = [c.values for c in emu.commands("joint")]
            sent = {j["index"]: j["q"] for j in joint[:3]}
            held = np.concatenate([sent[0], sent[2], sent[4]])
            assert np.allclose(held, emu.q, atol=1e-4)  # it holds where it stands
            assert emu.enabled
        finally:
            arm.disconnect()


def test_no_feedback_within_the_timeout(channel, clock):
    arm = make_arm(channel, clock, connect_timeout_s=0.2)
    with (
        clock_running(clock, 0.01),
        pytest.raises(DriverError, match="no feedback from the Piper on CAN"),
    ):
        arm.connect()
    assert clock.monotonic() == pytest.approx(0.2, abs=0.011)  # it gave up at its timeout
    assert not arm.connected


def test_motors_that_never_enable(channel, clock):
    with PiperEmulator(channel, enable_delay_s=10.0, clock=clock) as emu:
        arm = make_arm(channel, clock, connect_timeout_s=0.3)
        with (
            clock_running(clock, 0.01, sync=lambda: bus_synced(emu, arm, timeout=0.5)),
            pytest.raises(DriverError, match="did not report enabled"),
        ):
            arm.connect()
        assert clock.monotonic() == pytest.approx(0.3, abs=0.011)
        emu.next_cycle()  # it has received all the driver sent
        assert len(emu.commands("enable")) >= 10  # sent again every 20 ms meanwhile


def test_missing_can_interface_is_a_clear_error(tmp_path):
    with pytest.raises(CanInterfaceError) as err:
        check_can_interface("can_patchmon_absent", 1_000_000)
    msg = str(err.value)
    assert "can_patchmon_absent" in msg and "does not exist" in msg
    assert "sudo ip link set can_patchmon_absent up type can bitrate 1000000" in msg
    assert "can_activate.sh" in msg and "USB port" in msg
    (tmp_path / "can_left").mkdir()
    (tmp_path / "can_left" / "flags").write_text("0x1002\n")  # IFF_UP clear
    with pytest.raises(CanInterfaceError, match="exists but is down"):
        check_can_interface("can_left", 1_000_000, sys_net=tmp_path)
    cfg = PiperConfig(interface="socketcan")
    arm = PiperArm("left", "can_patchmon_absent", LIMITS, cfg)
    with pytest.raises(CanInterfaceError):
        arm.connect()  # checked before the SDK is touched
    assert arm._sdk is None


# ----------------------------------------------------------------------------- state


def test_state_in_si_units_with_the_effort_factor(channel, clock):
    with PiperEmulator(channel, gripper0=0.042, clock=clock) as emu:
        emu.tau[:] = [1.0, -2.0, 0.5, 0.25, -0.1, 0.3]
        emu.gripper_effort_raw = 900
        arm = make_arm(channel, clock, effort_factor=2.0, gripper_effort_factor=1.5)
        arm.connect()
        try:
            settle_bus(emu, arm)
            st = arm.state()
            assert np.allclose(st.q[:6], emu.q, atol=2e-5)
            assert st.q[6] == pytest.approx(0.042, abs=1e-6)
            # the current quantises to 1 mA: 0.1 % of these torques
            assert np.allclose(st.tau[:6], 2.0 * emu.tau, rtol=2e-3, atol=2e-3)
            assert st.gripper_effort == pytest.approx(1.35)
            assert st.tau[6] == st.gripper_effort
        finally:
            arm.disconnect()


# ----------------------------------------------------------------------------- commands


def test_targets_are_clamped_to_the_urdf_and_step_limited(rig):
    emu, arm = rig
    start = arm.target
    emu.clear()
    sent = arm.command(np.array([5.0, 0.5, -0.9, 0.0, 1.2, 0.0, 0.5]))
    assert sent[0] == pytest.approx(start[0] + 0.05)  # max_joint_step_rad
    assert sent[6] == pytest.approx(start[6] + 0.005)  # max_gripper_step_m
    for _ in range(80):
        sent = arm.command(np.array([5.0, -1.0, 1.0, 0.0, 1.2, 0.0, 0.5]))
    assert sent[0] == pytest.approx(LIMITS.upper[0])
    assert sent[1] == 0.0 and sent[2] == 0.0  # joint2 >= 0, joint3 <= 0 in the URDF
    assert sent[6] == pytest.approx(0.07)
    emu.clear()
    arm.command(np.array([5.0, -1.0, 1.0, 0.0, 1.2, 0.0, 0.5]))
    on_bus = joints_on_bus(emu)
    assert np.allclose(on_bus, sent[:6], atol=2e-5)
    assert on_bus[0] == pytest.approx(LIMITS.upper[0], abs=2e-5)
    assert emu.commands("gripper")[-1].values["opening"] == pytest.approx(0.07)
    with pytest.raises(DriverError, match="finite"):
        arm.command(np.full(7, np.nan))


def test_the_arm_follows_and_hold_commands_where_it_is(rig):
    emu, arm = rig
    goal = np.array([0.2, 0.7, -0.7, 0.1, 1.0, 0.1, 0.05])
    for _ in range(30):  # step-limited: the target reaches the goal within a few commands
        arm.command(goal)
    assert np.allclose(arm.target, goal)
    assert wait_for(lambda: np.allclose(emu.q, goal[:6], atol=1e-3))
    settle_bus(emu, arm)  # the driver has read where the arm stands now
    emu.clear()
    held = arm.hold()
    assert np.allclose(held[:6], emu.q, atol=1e-4)
    assert np.allclose(joints_on_bus(emu), emu.q, atol=1e-4)
    # the next step starts from the held position
    nxt = arm.command(goal + 1.0)
    assert np.allclose(nxt[:6] - held[:6], np.minimum(0.05, LIMITS.upper[:6] - held[:6]))


def test_emergency_stop_latches_and_needs_an_explicit_resume(rig):
    emu, arm = rig
    arm.estop()
    assert wait_for(lambda: emu.commands("estop"))
    assert "emergency stop" in arm.fault
    with pytest.raises(ArmFaultError, match="emergency stop"):
        arm.state()
    with pytest.raises(ArmFaultError):
        arm.command(arm.target)
    with pytest.raises(DriverError, match="resume_from_estop=True"):
        arm.reconnect()  # the firmware still reports the e-stop
    arm.reconnect(resume_from_estop=True)
    assert arm.fault is None

    def resumed_then_enabled() -> bool:  # the emulator logs frames from its own thread
        kinds = emu.kinds()
        return "resume" in kinds and "enable" in kinds[kinds.index("resume") + 1 :]

    assert wait_for(resumed_then_enabled)
    arm.state()


def test_resume_waits_for_the_arm_to_leave_estop_before_enabling(channel, clock):
    """The firmware keeps reporting the e-stop, and its motors' old enable bits, for a while
    after the resume frame; the driver must not take those bits for the power-cycled motors'."""
    with PiperEmulator(channel, resume_delay_s=0.3, clock=clock) as emu:
        arm = make_arm(channel, clock)
        arm.connect()
        arm.estop()
        assert wait_for(lambda: emu.commands("estop"))
        with clock_running(clock, 0.05, sync=lambda: bus_synced(emu, arm, timeout=0.5)):
            arm.reconnect(resume_from_estop=True)
        assert arm.fault is None and emu.arm_status == 0x00
        assert emu.enabled, "connected to an arm whose motors were left disabled by the resume"
        resumed = min(r.t for r in emu.commands("resume"))
        assert [r for r in emu.commands("enable") if r.t > resumed + 0.25]
        arm.state()
        arm.disconnect()


def test_an_arm_that_never_leaves_estop_is_a_clear_error(channel, clock):
    with PiperEmulator(channel, resume_delay_s=60.0, clock=clock) as emu:
        arm = make_arm(channel, clock)
        arm.connect()
        arm.estop()
        assert wait_for(lambda: emu.commands("estop"))
        with (
            clock_running(clock, 0.05, sync=lambda: bus_synced(emu, arm, timeout=0.5)),
            pytest.raises(DriverError, match="still reports emergency stop"),
        ):
            arm.reconnect(resume_from_estop=True)
        emu.next_cycle()  # it has received all the driver sent
        assert len(emu.commands("resume")) >= 4, "a lost resume frame is sent again (every 0.2 s)"


# ----------------------------------------------------------------------------- faults


def test_watchdog_faults_and_only_reconnect_clears_it(rig, clock):
    emu, arm = rig
    arm.state()
    emu.go_silent()
    settle_bus(emu, arm)  # the last feedback is read: its age now counts from here
    clock.advance(0.29)
    arm.state()  # inside the watchdog (0.3 s)
    assert arm.fault is None
    clock.advance(0.02)
    with pytest.raises(ArmFaultError) as err:
        arm.state()
    e = err.value
    assert e.arm == "left" and e.channel == arm.channel
    assert e.age_s == pytest.approx(0.31)
    assert "no joint/gripper feedback for 0.31 s (watchdog 0.3 s)" in str(e)
    assert arm.channel in str(e)
    n_joint = len(emu.commands("joint"))
    with pytest.raises(ArmFaultError):
        arm.command(arm.target)
    assert len(emu.commands("joint")) == n_joint  # nothing sent to a faulted arm
    emu.go_silent(False)
    settle_bus(emu, arm)
    assert arm.feedback_age() == 0.0
    assert arm.fault is not None  # feedback is back, the fault stays (never automatic)
    arm.reconnect()
    assert arm.fault is None
    arm.state()


def test_efforts_without_fresh_motor_feedback_are_nan(rig, clock):
    """A motor's high-speed frame older than the watchdog: its effort is unknown (NaN, so the
    monitor fails safe); the joint feedback is fresh, so the arm is not faulted."""
    emu, arm = rig
    assert np.all(np.isfinite(arm.state().tau))
    emu.stop_high_speed()
    settle_bus(emu, arm)
    clock.advance(0.29)
    settle_bus(emu, arm)  # fresh joint and gripper feedback at the new time
    assert np.all(np.isfinite(arm.state().tau))
    clock.advance(0.02)
    settle_bus(emu, arm)
    st = arm.state()
    assert arm.fault is None and np.all(np.isfinite(st.q))
    assert np.all(np.isnan(st.tau[:6])) and np.isfinite(st.tau[6])


def test_malformed_frames_are_ignored_and_counted(rig):
    emu, arm = rig
    before = arm.counters
    q_before = arm.state().q
    n_bad = emu.send_malformed()
    assert wait_for(lambda: arm.counters.malformed - before.malformed == n_bad)
    settle_bus(emu, arm)
    c = arm.counters
    assert c.unknown - before.unknown == 2  # the garbage ID and settle_bus's marker
    assert arm.fault is None
    assert np.allclose(arm.state().q, q_before, atol=1e-4)  # the bad values never landed
    assert c.feedback > before.feedback  # good frames still flow


def test_bus_errors(rig):
    emu, arm = rig
    emu.send_error_frames(3)
    assert wait_for(lambda: arm.counters.bus_errors == 3)
    assert arm.fault is None  # error frames alone: counted, the watchdog guards the rest
    arm._can.send_bus.shutdown()  # the adapter's transmit side gone (a real bus object)
    with pytest.raises(ArmFaultError, match="refused"):
        arm.command(arm.target)
    assert arm.counters.send_errors >= 1


def test_receive_failure_faults_at_once(rig):
    emu, arm = rig
    arm._can.recv_bus.shutdown()  # the adapter unplugged under the receive loop
    assert wait_for(lambda: arm.fault is not None)  # the clock stands still: not the watchdog
    assert "CAN receive failed" in arm.fault
    assert arm.counters.bus_errors >= 1


def test_disconnect_leaves_the_arm_enabled_holding(channel, clock):
    with PiperEmulator(channel, clock=clock) as emu:
        arm = make_arm(channel, clock)
        arm.connect()
        arm.command(np.array([0.1, 0.6, -0.8, 0.0, 1.1, 0.0, 0.03]))
        settle_bus(emu, arm)
        emu.clear()
        arm.disconnect()
        arm.disconnect()  # any number of times
        on_bus = joints_on_bus(emu)
        emu.next_cycle()  # everything the driver sent has been received
        kinds = emu.kinds()
        assert "disable" not in kinds and "estop" not in kinds
        assert kinds[-1] == "gripper" and "joint" in kinds  # a hold was the last word
        assert emu.enabled
        assert wait_for(lambda: np.allclose(on_bus, emu.q, atol=2e-3))  # it holds there


def test_disconnect_can_disable_an_arm_on_its_rest(channel, clock):
    with PiperEmulator(channel, clock=clock) as emu:
        arm = make_arm(channel, clock, disable_on_disconnect=True)
        arm.connect()
        emu.clear()
        arm.disconnect()
        assert wait_for(lambda: not emu.enabled and emu.commands("gripper"))
        kinds = emu.kinds()
        assert kinds.index("joint") < kinds.index("disable")  # hold first, then disable
