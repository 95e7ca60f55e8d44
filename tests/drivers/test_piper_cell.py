"""PiperCell (driver ``piper``): both arms through ``make_driver``, and the real executor
(``backend.runtime.executor``) running it against two emulated Pipers on python-can's virtual bus.

Only the arms are emulated (``piper_emulator.PiperEmulator``; a physical Piper cannot run
here); the driver, ``piper_sdk``, python-can, the executor and the router are the real ones.
The cell runs on a simulated clock (its watchdogs, timeouts, observation times and cameras),
so only the time a test gives it passes; see ``tests/drivers/test_piper.py``.
"""

from __future__ import annotations

import importlib.util
import itertools
import logging
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from backend.runtime.executor import Executor
from drivers import make_driver
from drivers.piper import ArmFaultError, CanInterfaceError, PiperCell, PiperConfig
from monitor.base import NullMonitor
from patchmon.cell import DEFAULT_CELL
from patchmon.clock import SimulatedClock
from patchmon.contracts import ARMS
from patchmon.errors import DriverError
from patchmon.policy import HoldPolicy


def _load_emulator():
    if "piper_emulator" in sys.modules:
        return sys.modules["piper_emulator"]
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
FAST = {"interface": "virtual", "connect_timeout_s": 1.0, "watchdog_s": 0.3}
"""Simulated seconds."""


@pytest.fixture
def channels(request) -> dict[str, str]:
    n = next(_ids)
    return {a: f"piper-cell-{n}-{a}-{request.node.name}" for a in ARMS}


@pytest.fixture
def clock() -> SimulatedClock:
    return SimulatedClock()


@pytest.fixture
def emulators(channels, clock):
    emus = {
        "left": PiperEmulator(
            channels["left"], q0=np.array([0.1, 0.5, -0.9, 0.0, 1.2, 0.0]), clock=clock
        ),
        "right": PiperEmulator(
            channels["right"], q0=np.array([-0.1, 0.6, -1.0, 0.0, 1.1, 0.2]), clock=clock
        ),
    }
    for e in emus.values():
        e.start()
    yield emus
    for e in emus.values():
        e.stop()


def make_cell(clock: SimulatedClock, **settings) -> PiperCell:
    """The ``piper`` driver from the registry's config, on ``clock``."""
    return PiperCell(make_driver("piper", **{**FAST, **settings}).config, clock=clock)


def settle_cell(cell: PiperCell, emulators) -> None:
    """Each arm has read what its emulated Piper sent (and one fresh feedback cycle)."""
    for arm in ARMS:
        settle_bus(emulators[arm], cell.arms_io[arm])


def test_make_driver_reads_and_sends_both_arms(channels, emulators, clock, caplog):
    made = make_driver("piper", channels=channels, **FAST)
    assert isinstance(made, PiperCell)
    assert made.cell.arms["left"].can_channel == "can_left"  # the TOML's; overridden here
    cell = PiperCell(made.config, clock=clock)
    with caplog.at_level(logging.WARNING, logger="drivers.piper.piper"), cell:
        settle_cell(cell, emulators)
        obs = cell.read()
        assert obs.top is None and obs.wrist == {"left": None, "right": None}
        for arm in ARMS:
            assert np.allclose(obs.arms[arm].q[:6], emulators[arm].q, atol=1e-4)
        cell.send({a: obs.arms[a].q for a in ARMS})
        obs2 = cell.read()
        assert obs2.seq == obs.seq + 1 and obs2.t >= obs.t
        assert cell.fault_reason() is None
        assert all(c.feedback > 0 and c.malformed == 0 for c in cell.counters().values())
    assert sum("no camera configured" in r.message for r in caplog.records) == 1  # once


def test_one_arm_failing_to_connect_names_it_and_leaves_the_other_safe(channels, clock):
    with PiperEmulator(channels["left"], clock=clock) as left:  # no right arm on the bus
        cell = make_cell(clock, channels=channels, connect_timeout_s=0.3)
        io = cell.arms_io["left"]
        with (
            clock_running(clock, 0.01, sync=lambda: bus_synced(left, io, timeout=0.5)),
            pytest.raises(DriverError) as err,
        ):
            cell.connect()
        msg = str(err.value)
        assert "'right'" in msg and channels["right"] in msg and "no feedback" in msg
        assert "left were left holding" in msg
        assert not cell.is_connected
        left.next_cycle()  # it has received all the driver sent
        assert left.enabled and "disable" not in left.kinds()  # left: enabled, holding
        assert left.kinds()[-1] == "gripper"


def test_missing_interface_on_a_rig_is_a_clear_error():
    cell = make_driver(
        "piper", interface="socketcan", channels={"left": "can_pm_gone_l", "right": "can_pm_gone_r"}
    )
    with pytest.raises(CanInterfaceError) as err:
        cell.connect()
    msg = str(err.value)
    assert "sudo ip link set can_pm_gone_l up type can" in msg
    assert "sudo ip link set can_pm_gone_r up type can" in msg  # both named at once
    assert not cell.is_connected


def test_a_faulted_arm_makes_read_raise_and_send_still_holds_the_other(channels, emulators, clock):
    with make_cell(clock, channels=channels) as cell:
        obs = cell.read()
        emulators["left"].go_silent()
        settle_cell(cell, emulators)
        clock.advance(0.45)
        settle_bus(emulators["right"], cell.arms_io["right"])  # right's feedback is fresh
        with pytest.raises(ArmFaultError) as err:
            cell.read()
        assert err.value.arm == "left" and channels["left"] in str(err.value)
        assert "left" in cell.fault_reason() and cell.faults()["right"] is None
        right = emulators["right"]
        right.clear()
        n_left = len(emulators["left"].commands("joint"))
        cell.send({a: obs.arms[a].q for a in ARMS})  # what the executor does on a fault
        assert wait_for(lambda: len(right.commands("joint")) >= 3)
        assert len(emulators["left"].commands("joint")) == n_left
        emulators["left"].go_silent(False)
        settle_cell(cell, emulators)
        with pytest.raises(ArmFaultError):
            cell.read()  # still latched
        cell.reconnect()
        assert cell.fault_reason() is None
        cell.read()


class _Clear(NullMonitor):
    """The no-monitor baseline, minus its camera check: this cell has no cameras, and the test
    is about the driver's fault path, not the monitor's."""

    def _step_frame(self, frame):
        return {
            a: self._clear(a, frame.policy[a].policy_id, frame.arms[a].q, frame.arms[a].tau)
            for a in ARMS
        }


def test_the_executor_holds_both_arms_when_an_arm_goes_silent(channels, emulators, clock):
    with make_cell(clock, channels=channels) as cell:
        obs = cell.read()
        goal = {
            "left": np.array([0.3, 0.6, -0.8, 0.1, 1.0, 0.1, 0.05]),
            "right": np.array([-0.3, 0.7, -0.9, 0.0, 1.0, 0.3, 0.02]),
        }
        pols = {a: HoldPolicy(a, goal[a]) for a in ARMS}
        ex = Executor(cell, pols, _Clear(cell.cell), clock=cell.clock)
        res = []
        for _ in range(8):
            res += ex.run(1)
            settle_cell(cell, emulators)  # the arms moved toward the new targets
        assert all(r.decisions[a].mode == "run" for r in res for a in ARMS)
        assert not ex.faults
        # the arms moved toward the policy's target, step-limited
        for a in ARMS:
            moved = res[-1].frame.arms[a].q - obs.arms[a].q
            assert np.linalg.norm(moved[:6]) > 0.01

        emulators["left"].go_silent()
        settle_cell(cell, emulators)
        clock.advance(0.45)
        settle_bus(emulators["right"], cell.arms_io["right"])  # right's feedback is fresh
        right = emulators["right"]
        right.clear()
        held = ex.run(4)
        for r in held:
            for a in ARMS:
                assert r.decisions[a].mode == "hold"
                assert "no joint/gripper feedback" in r.decisions[a].reason
        assert any(f.kind == "driver" and "'left'" in f.message for f in ex.faults)
        # the healthy arm keeps receiving its hold target
        assert wait_for(lambda: len(right.commands("joint")) >= 12)
        targets = [c.values["q"] for c in right.commands("joint") if c.values["index"] == 0]
        assert np.allclose(targets, targets[0])


def test_executor_with_the_none_monitor_fails_safe_without_cameras(channels, emulators, clock):
    with make_cell(clock, channels=channels) as cell:
        obs = cell.read()
        pols = {a: HoldPolicy(a, obs.arms[a].q) for a in ARMS}
        ex = Executor(cell, pols, NullMonitor(cell.cell))
        res = ex.run(3)
        assert all(r.decisions[a].mode == "hold" for r in res for a in ARMS)
        assert "camera" in res[-1].decisions["left"].reason
        # the tick says why, in the driver's words (the live status shows it to the operator)
        assert set(res[-1].problems) == {"top", "wrist_left", "wrist_right"}
        assert "no camera configured" in res[-1].problems["top"]


def _video(path: Path, size: tuple[int, int], n: int = 30) -> None:
    w, h = size
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"FFV1"), 30.0, (w, h))
    assert out.isOpened(), "OpenCV cannot write FFV1 here"
    for k in range(n):
        out.write(np.full((h, w, 3), 40 + 4 * k, np.uint8))
    out.release()


def test_a_rig_cell_toml_with_cameras_and_a_piper_table(tmp_path, channels, emulators, clock):
    """The whole rig from one cell TOML: [piper] settings, the arms' channels, and the cameras
    (real OpenCV capture of real video files through drivers.cameras.CameraRig)."""
    text = DEFAULT_CELL.read_text()
    sizes = {"top": (64, 48), "wrist_left": (32, 24), "wrist_right": (32, 24)}
    for name, size in sizes.items():
        _video(tmp_path / f"{name}.avi", size)
        text = text.replace(f"[cameras.{name}]\n", f'[cameras.{name}]\nsource = "{name}.avi"\n')
    for arm in ARMS:
        text = text.replace(f'can_channel = "can_{arm}"', f'can_channel = "{channels[arm]}"')
    text += '\n[capture]\nloop_video = true\n\n[piper]\ninterface = "virtual"\nwatchdog_s = 0.3\n'
    path = tmp_path / "rig.toml"
    path.write_text(text)
    cfg = PiperConfig.from_cell_toml(path, connect_timeout_s=1.0)
    assert cfg.cameras is not None and cfg.interface == "virtual" and cfg.channels is None
    assert isinstance(make_driver(cfg), PiperCell)
    with PiperCell(cfg, clock=clock) as cell:
        assert cell.channels == channels
        settle_cell(cell, emulators)
        obs = cell.read()  # connect returned once every camera delivered its first image
        assert obs.problems == {}
        assert obs.top.shape == (480, 640, 3) and obs.top.dtype == np.uint8
        assert all(obs.wrist[a].shape == (240, 320, 3) for a in ARMS)
        assert np.allclose(obs.arms["left"].q[:6], emulators["left"].q, atol=1e-4)
