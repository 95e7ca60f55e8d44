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
import time
from pathlib import Path

import pytest

from tests.interop.conftest import free_port
from tests.interop.robot_clients import (
    RUN_ACTIONS,
    PatchmonSimConfig,
    robot_client_fixture,
    run_client,
)

ROOT = Path(__file__).resolve().parents[2]
robot_client = pytest.fixture(robot_client_fixture, name="robot_client")
RUN_DEADLINE_S = 240.0
PROXY_START_TIMEOUT_S = 180.0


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
    """One RobotClient run against ``address`` until RUN_ACTIONS actions; with the number of
    chunks it received."""
    from lerobot.async_inference.configs import RobotClientConfig

    cfg = RobotClientConfig(
        policy_type="act",
        pretrained_name_or_path=str(act_path),
        robot=PatchmonSimConfig(),
        actions_per_chunk=10,
        server_address=address,
        chunk_size_threshold=0.5,
        aggregate_fn_name="weighted_average",
        fps=30,
    )
    stubs: list[_TimedStub] = []
    out = run_client(
        rc, built, cfg, deadline_s=RUN_DEADLINE_S,
        wrap_stub=lambda stub: stubs.append(_TimedStub(stub)) or stubs[-1],
    )  # fmt: skip
    out["chunks"] = len(stubs[-1].round_trips) if stubs else 0
    return out


def _start_proxy(upstream: str, record: Path, log: Path):
    import grpc

    port = free_port()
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
        r"(\d+) chunks \((\d+) answered fail-safe, too late; (\d+) after the session ended\); "
        r"(\d+) ticks \((\d+) without a chunk\); router events: \d+; "
        r"added per chunk: ([\d.]+) ms median, ([\d.]+) ms p95",
        text,
    )
    assert m, text[-3000:]
    chunks, late, at_close, ticks, idle = (int(m.group(i)) for i in range(1, 6))
    median, p95 = float(m.group(6)), float(m.group(7))
    assert chunks >= proxied["chunks"] > 0
    frames = list(RecordingReader(record).frames(images=False))
    # a tick per decided chunk (one answered too late, or after the end, is no tick)
    assert len(frames) == chunks - late - at_close == ticks - idle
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
