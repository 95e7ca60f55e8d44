"""The live service on a rig (``live_source("piper", cell_path=...)``, what ``patchmon serve
--driver piper --cell CELL.toml`` runs), end to end on this machine: two emulated Pipers on
python-can's virtual bus (a physical arm cannot run here: ``tests/drivers/piper_emulator.py``),
the cameras read by OpenCV from real video files, the left arm's chunks from ``patchmon policy
serve``'s gRPC server over a real loopback socket, the real executor, router, SQLite store and MCAP
recorder. Only the arms are emulated.
"""

from __future__ import annotations

import importlib.util
import itertools
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from backend.runtime.live import LiveConfig, LiveService
from backend.serve import live_source
from drivers.piper.session import PiperSource
from drivers.sim.episode import EpisodeConfig
from patchmon.cell import DEFAULT_CELL
from patchmon.contracts import ARMS
from patchmon.errors import ConfigError
from patchmon.recording import RecordingReader
from policies.lerobot import SIM_POLICY_TYPE
from policies.lerobot.config import remote_policies_from_mapping
from policies.lerobot.sim_server import serve, sim_policy_uri

ROOT = Path(__file__).resolve().parents[3]


def _emulator_class():
    name = "piper_emulator"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(
            name, ROOT / "tests" / "drivers" / "piper_emulator.py"
        )
        mod = importlib.util.module_from_spec(spec)
        sys.modules[name] = mod
        spec.loader.exec_module(mod)
    return sys.modules[name].PiperEmulator


_ids = itertools.count()
EPISODE = EpisodeConfig(task="both", scenario="C1", seed=3, render=False)


def _video(path: Path, size: tuple[int, int], n: int = 20) -> None:
    w, h = size
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"FFV1"), 30.0, (w, h))
    assert out.isOpened(), "OpenCV cannot write FFV1 here"
    for k in range(n):
        out.write(np.full((h, w, 3), 40 + 5 * k, np.uint8))
    out.release()


def wait_for(cond, timeout: float) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.02)
    return bool(cond())


@pytest.fixture
def rig(tmp_path):
    """A rig cell file (channels of two started emulators, video-file cameras, [piper],
    [policy.left] on a running sim policy server) and the emulators. The emulators, cameras,
    policy server and live loop share this one process (the virtual bus is in-process), so the
    watchdog has room for a loaded machine."""
    n = next(_ids)
    channels = {a: f"live-rig-{n}-{a}" for a in ARMS}
    Emu = _emulator_class()
    q0 = np.array([0.0, 0.5, -0.9, 0.0, 1.2, 0.0])
    emus = {a: Emu(channels[a], q0=q0.copy(), joint_speed=3.0).start() for a in ARMS}
    server, port, servicer = serve("127.0.0.1", 0)
    text = DEFAULT_CELL.read_text()
    for name, size in {"top": (64, 48), "wrist_left": (32, 24), "wrist_right": (32, 24)}.items():
        _video(tmp_path / f"{name}.avi", size)
        text = text.replace(f"[cameras.{name}]\n", f'[cameras.{name}]\nsource = "{name}.avi"\n')
    for a in ARMS:
        text = text.replace(f'can_channel = "can_{a}"', f'can_channel = "{channels[a]}"')
    text += (
        "\n[capture]\nloop_video = true\ntolerance_s = 0.5\n\n"
        '[piper]\ninterface = "virtual"\nwatchdog_s = 1.5\n'
        # the connect (and an operator's reconnect) waits on the wall clock for the emulated
        # motors to report enabled: room for a loaded machine (5 s timed out once in 4 runs)
        "connect_timeout_s = 15.0\n\n[policy.left]\n"
        f'server = "127.0.0.1:{port}"\npolicy_type = "{SIM_POLICY_TYPE}"\n'
        f'pretrained_name_or_path = "{sim_policy_uri(EPISODE, "left")}"\n'
        "timeout_s = 3.0\nconnect_timeout_s = 10.0\ncameras = {}\n"
    )
    path = tmp_path / "rig.toml"
    path.write_text(text)
    yield path, emus
    server.stop(0)
    servicer.close()
    for e in emus.values():
        e.stop()


def test_a_rig_session_runs_faults_and_reconnects(rig, tmp_path, empty_store):
    path, emus = rig
    live = LiveService(
        empty_store,
        tmp_path / "data",
        LiveConfig(source=live_source("piper", cell_path=path), monitor="none"),
    )
    try:
        live.start()
        # the remote policy drives the left arm (the emulator receives changing targets);
        # the right arm has no policy and is held where it stands
        assert wait_for(lambda: live.status()["ticks"] > 30, 30.0), live.status()
        assert wait_for(
            lambda: (
                np.linalg.norm(emus["left"].q - np.array([0.0, 0.5, -0.9, 0.0, 1.2, 0.0])) > 0.02
            ),
            15.0,
        ), "the left arm never moved under its remote policy"
        st = live.status()
        assert st["driver"] == "piper" and st["error"] == ""
        assert st["arm_faults"] == {"left": None, "right": None}
        assert st["sensor_problems"] == {}
        assert all(st["arms"][a]["mode"] == "run" for a in ARMS), st["arms"]
        assert np.allclose(emus["right"].q, [0.0, 0.5, -0.9, 0.0, 1.2, 0.0], atol=1e-3)
        with pytest.raises(ConfigError, match="inject"):
            live.inject("C4", "right")

        # the left arm goes silent: the watchdog latches a fault, both arms are held
        emus["left"].go_silent()
        assert wait_for(lambda: live.status()["arm_faults"].get("left"), 5.0)
        assert wait_for(
            lambda: all(live.status()["arms"][a]["mode"] == "hold" for a in ARMS), 5.0
        ), live.status()["arms"]
        time.sleep(0.5)  # many faulted ticks
        # feedback is back, but the fault stays latched until an operator reconnects
        emus["left"].go_silent(False)
        time.sleep(0.5)
        assert live.status()["arm_faults"]["left"]
        st = live.reconnect("left", user={"id": None, "username": "olga"})
        assert st["arm_faults"]["left"] is None
        assert wait_for(
            lambda: all(live.status()["arms"][a]["mode"] == "run" for a in ARMS), 10.0
        ), live.status()["arms"]
        sid = live.status()["session_id"]
    finally:
        live.stop()
    session = empty_store.get_session(sid)
    assert session["status"] == "ended" and session["driver"] == "piper"
    faults = empty_store.list_events(sid, kind="fault")
    # a fault that lasted many ticks is one event, not one per tick
    assert 1 <= len(faults) <= 2, faults
    assert "no joint/gripper feedback" in faults[0]["data"]["message"]
    assert empty_store.list_events(sid, kind="reconnect")
    rec = RecordingReader(session["recording"])
    assert rec.meta["source"] == "piper"
    frames = list(rec.frames(images=False))
    assert len(frames) > 30 and all(set(f.frame.arms) == set(ARMS) for f in frames)
    seqs = [f.frame.seq for f in frames]
    assert seqs == sorted(set(seqs))  # the fault ticks took seq numbers of their own


def test_a_rig_without_arms_fails_at_start_with_the_missing_interface():
    """`patchmon serve --driver piper` on this machine (no CAN adapter): one clear line naming
    the interface, exit code 2, no traceback, before anything is created."""
    out = subprocess.run(
        [sys.executable, "-m", "backend.cli", "serve", "--driver", "piper", "--port", "8797"],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=ROOT,
        env={"PATH": "/usr/bin:/bin", "PATCHMON_DATA_DIR": "/nonexistent/patchmon-data"},
    )
    assert out.returncode == 2, out
    assert "can_left" in out.stderr and "does not exist" in out.stderr
    assert "Traceback" not in out.stderr + out.stdout
    assert not Path("/nonexistent/patchmon-data").exists()


def test_policy_tables_are_checked():
    specs = remote_policies_from_mapping(
        {"policy": {"left": {"server": "h:1", "policy_type": "act", "replan_every": 5}}}
    )
    assert specs["left"].server == "h:1" and specs["left"].options.replan_every == 5
    with pytest.raises(ConfigError, match="did you mean 'server'"):
        remote_policies_from_mapping({"policy": {"left": {"sever": "h:1"}}})
    with pytest.raises(ConfigError, match="names no arm"):
        remote_policies_from_mapping({"policy": {"middle": {"server": "h:1"}}})
    with pytest.raises(ConfigError, match="host:port"):
        remote_policies_from_mapping({"policy": {"left": {"server": "nowhere"}}})
    with pytest.raises(ConfigError, match="replan_every"):
        remote_policies_from_mapping({"policy": {"left": {"server": "h:1", "replan_every": 0}}})


def test_the_rig_source_and_its_checks():
    src = live_source("piper")
    assert isinstance(src, PiperSource) and src.cell_file == DEFAULT_CELL
    assert src.arms_reconnect and not src.waits_for_monitor
    assert LiveConfig(source=src).driver == "piper"
    with pytest.raises(ConfigError, match="does not exist"):
        live_source("piper", cell_path=Path("/nonexistent/rig.toml"))
    with pytest.raises(ConfigError, match="does not exist"):
        PiperSource(Path("/nonexistent/rig.toml"))
    with pytest.raises(ConfigError, match="real rig"):
        live_source("sim", cell_path=DEFAULT_CELL)


def test_the_reconnect_route(dash_factory, store, tmp_path, rig):
    """POST /api/live/reconnect on the real live service: operators only, 422 off a rig, 409
    with no rig session, and on a running rig session it reconnects (audited)."""
    path, emus = rig
    sim = dash_factory(live=LiveService(store, tmp_path / "sim", LiveConfig()))
    r = sim.client("olga").post("/api/live/reconnect", json={"arm": "left"})
    assert r.status_code == 422 and "only a rig" in r.json()["detail"]

    live = LiveService(
        store,
        tmp_path / "rig",
        LiveConfig(source=live_source("piper", cell_path=path), monitor="none"),
    )
    d = dash_factory(live=live)
    olga, vera = d.client("olga"), d.client("vera")
    assert vera.post("/api/live/reconnect", json={}).status_code == 403
    r = olga.post("/api/live/reconnect", json={})
    assert r.status_code == 409 and "no rig session" in r.json()["detail"]
    assert olga.post("/api/live/reconnect", json={"arm": "middle"}).status_code == 422
    assert olga.post("/api/live/reconnect", json={"arm": "left", "x": 1}).status_code == 422
    try:
        live.start()
        assert wait_for(lambda: live.status()["ticks"] > 5, 30.0), live.status()
        emus["right"].go_silent()
        assert wait_for(lambda: live.status()["arm_faults"].get("right"), 5.0)
        emus["right"].go_silent(False)
        r = olga.post("/api/live/reconnect", json={"arm": "right"})
        assert r.status_code == 200, r.json()
        assert r.json()["arm_faults"]["right"] is None
    finally:
        live.stop()
    audit = [a for a in store.list_audit() if a["action"] == "reconnect"]
    assert audit and audit[0]["detail"]["arm"] == "right"
