"""The real LeRobot ``RobotClient`` (lerobot 0.6.1, unchanged) with the stand-in bimanual robot
(``SimLeRobot``) → ``patchmon proxy`` (a subprocess: PATCH, the router, the recording) → the
real LeRobot ``PolicyServer`` with a tiny untrained bimanual ACT (14 values, cameras top /
wrist_left / wrist_right). The same client runs once straight against the server, once through
the proxy: both execute their actions, the proxy's session is recorded, and the latency the
proxy adds per chunk is measured (the proxy's own count: its ``GetActions`` time beyond the
upstream's), and the client's actions per second both ways.

RobotClient builds its robot with ``make_robot_from_config``; this file registers a
``RobotConfig`` subclass (``type="patchmon_sim_proxy"``) and makes that function build a
``SimLeRobot`` for it, as tests/interop/test_standard_server.py does.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import pytest
from lerobot.robots.config import RobotConfig

from drivers.sim.episode import EpisodeConfig
from drivers.sim.lerobot_robot import SimLeRobot

ROOT = Path(__file__).resolve().parents[2]
RUN_ACTIONS = 90
"""Actions each run waits for (3 s of the cell at 30 Hz)."""
RUN_DEADLINE_S = 240.0
PROXY_START_TIMEOUT_S = 180.0


@RobotConfig.register_subclass("patchmon_sim_proxy")
@dataclass(kw_only=True)
class ProxySimConfig(RobotConfig):
    """The stand-in bimanual robot (``--robot.type=patchmon_sim_proxy``)."""

    scenario: str = "C1"
    seed: int = 1


@pytest.fixture
def robot_client(monkeypatch, tmp_path):
    monkeypatch.chdir(tmp_path)  # lerobot's loggers write logs/ into the working directory
    from lerobot.async_inference import robot_client as rc

    built: list[SimLeRobot] = []
    original = rc.make_robot_from_config

    def make(config):
        if not isinstance(config, ProxySimConfig):
            return original(config)
        robot = SimLeRobot(EpisodeConfig(task="both", scenario=config.scenario, seed=config.seed))
        built.append(robot)
        return robot

    monkeypatch.setattr(rc, "make_robot_from_config", make)
    return rc, built


class _TimedStub:
    """The client's stub, counting its non-empty ``GetActions`` answers (chunks received)."""

    def __init__(self, stub) -> None:
        self._stub = stub
        self.round_trips: list[float] = []

    def __getattr__(self, name):
        return getattr(self._stub, name)

    def GetActions(self, request, *a, **kw):  # noqa: N802
        t0 = time.perf_counter()
        reply = self._stub.GetActions(request, *a, **kw)
        if reply.data:
            self.round_trips.append(time.perf_counter() - t0)
        return reply


def _run(rc, built, address: str, act_path: Path) -> dict:
    """One RobotClient run as lerobot's ``async_client`` runs it, until RUN_ACTIONS actions."""
    from lerobot.async_inference.configs import RobotClientConfig

    cfg = RobotClientConfig(
        policy_type="act",
        pretrained_name_or_path=str(act_path),
        robot=ProxySimConfig(),
        actions_per_chunk=10,
        server_address=address,
        chunk_size_threshold=0.5,
        aggregate_fn_name="weighted_average",
        fps=30,
    )
    client = rc.RobotClient(cfg)
    timed = _TimedStub(client.stub)
    client.stub = timed
    robot = built[-1]
    q0 = robot.joint_positions()
    if not client.start():
        client.stop()
        return {"started": False}
    receiver = threading.Thread(target=client.receive_actions, daemon=True)
    control = threading.Thread(target=client.control_loop, kwargs={"task": ""}, daemon=True)
    receiver.start()
    control.start()
    t0 = time.monotonic()
    first = None
    while robot.actions_sent < RUN_ACTIONS and time.monotonic() - t0 < RUN_DEADLINE_S:
        if first is None and robot.actions_sent:
            first = (time.monotonic(), robot.actions_sent)
        time.sleep(0.05)
    t1, n = time.monotonic(), robot.actions_sent
    q1 = robot.joint_positions()
    client.shutdown_event.set()
    control.join(timeout=30)
    receiver.join(timeout=30)
    client.stop()
    return {
        "started": True,
        "actions": n,
        "chunks": len(timed.round_trips),
        "rate": (n - first[1]) / (t1 - first[0]) if first and t1 > first[0] else 0.0,
        "moved": {a: float(abs(q1[a] - q0[a]).max()) for a in q0},
    }


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start_proxy(upstream: str, record: Path, log: Path):
    import grpc

    port = _free_port()
    env = {
        **os.environ,
        "MUJOCO_GL": "egl",
        "PATCHMON_THREADS": "1",
        "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]),
    }
    args = [
        sys.executable, "-m", "backend.cli", "proxy", "--listen", f"127.0.0.1:{port}",
        "--upstream", upstream, "--record", str(record), "--decide-timeout", "5",
    ]  # fmt: skip
    out = log.open("w")
    proc = subprocess.Popen(args, cwd=ROOT, env=env, stdout=out, stderr=subprocess.STDOUT)
    address = f"127.0.0.1:{port}"
    with grpc.insecure_channel(address) as ch:
        grpc.channel_ready_future(ch).result(timeout=PROXY_START_TIMEOUT_S)
    return proc, address


def test_the_real_robot_client_runs_through_patchmon_proxy_to_the_real_policy_server(
    tiny_act_bimanual, start_policy_server, robot_client, interop_figure, tmp_path
):
    from patchmon.recording import RecordingReader

    rc, built = robot_client
    server = start_policy_server()
    direct = _run(rc, built, server.address, tiny_act_bimanual.path)
    assert direct["started"] and direct["actions"] >= RUN_ACTIONS, (direct, server.log()[-3000:])

    record = tmp_path / "proxy.mcap"
    log = tmp_path / "proxy.log"
    proc, address = _start_proxy(server.address, record, log)
    try:
        proxied = _run(rc, built, address, tiny_act_bimanual.path)
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    text = log.read_text()
    assert proxied["started"], text[-3000:]
    assert proxied["actions"] >= RUN_ACTIONS, (proxied, text[-3000:], server.log()[-3000:])
    assert proxied["moved"]["left"] > 1e-3 and proxied["moved"]["right"] > 1e-3, proxied
    assert proc.returncode == 0, text[-3000:]
    m = re.search(
        r"(\d+) chunks \((\d+) answered fail-safe, too late\); \d+ ticks; router events: \d+; "
        r"added per chunk: ([\d.]+) ms median, ([\d.]+) ms p95",
        text,
    )
    assert m, text[-3000:]
    chunks, late = int(m.group(1)), int(m.group(2))
    median, p95 = float(m.group(3)), float(m.group(4))
    assert chunks >= proxied["chunks"] > 0
    frames = list(RecordingReader(record).frames(images=False))
    assert len(frames) == chunks - late  # a chunk answered too late is no tick
    interop_figure(
        "real RobotClient -> patchmon proxy -> real PolicyServer (tiny bimanual ACT): actions "
        "executed",
        proxied["actions"],
        "actions",
        chunks=chunks,
    )
    interop_figure("patchmon proxy: latency added per chunk (median)", round(median, 1), "ms")
    interop_figure("patchmon proxy: latency added per chunk (p95)", round(p95, 1), "ms")
    interop_figure(
        "real RobotClient actions executed per second, through the proxy (direct in detail)",
        round(proxied["rate"], 1),
        "actions/s",
        direct=round(direct["rate"], 1),
    )
