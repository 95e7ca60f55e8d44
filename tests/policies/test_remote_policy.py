"""RemotePolicy against real gRPC servers on loopback (free ports): the executor on the simulated
cell driven by remote policies served by ``patchmon policy serve``'s server gives the same joint
trajectory as the same episode with local scripted policies; pause/resume mid-chunk; a server
that dies, answers too slowly or sends a malformed chunk holds the arm with the reason; images
reach the server; the ``patchmon policy serve`` command itself."""

from __future__ import annotations

import os
import pickle
import signal
import socket
import subprocess
import sys
import time
from concurrent import futures
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import grpc
import numpy as np
import pytest
import torch

from backend.runtime.executor import Executor
from drivers.sim.episode import EpisodeConfig, make_policies
from drivers.sim.sim_cell import SimCell
from monitor.base import NullMonitor
from patchmon.contracts import ARMS, ArmState, InterventionSignal
from patchmon.errors import ConfigError
from patchmon.policy import PolicyError
from policies.lerobot import (
    SIM_POLICY_TYPE,
    RemotePolicy,
    RemotePolicyError,
    RemotePolicyOptions,
    wire,
)
from policies.lerobot import services_pb2 as pb
from policies.lerobot import services_pb2_grpc as pb_grpc
from policies.lerobot.sim_server import SimPolicySpec, serve, sim_policy_uri

ROOT = Path(__file__).resolve().parents[2]
CFG = EpisodeConfig(task="both", scenario="C1", seed=2, seconds=3.0, render=False)


class _Clear(NullMonitor):
    """Test stand-in for a monitor: every arm clear on every tick. These tests check the policy
    path, not the monitor, with the cameras off to stay fast (NullMonitor itself would hold
    arms whose cameras gave nothing); images over the wire are checked on their own below."""

    name = "clear"

    def _step_frame(self, frame):
        return {
            arm: InterventionSignal(
                arm=arm,
                y=False,
                rho=0.0,
                policy_id=frame.policy[arm].policy_id,
                q=frame.arms[arm].q,
                tau=frame.arms[arm].tau,
                score=0.0,
            )
            for arm in ARMS
        }


@pytest.fixture
def sim_server():
    server, port, servicer = serve("127.0.0.1", 0)
    yield server, port, servicer
    server.stop(0)
    servicer.close()


def _remote(port: int, cell: SimCell, local_ids: dict, **kw) -> dict[str, RemotePolicy]:
    pols = {}
    for arm in ARMS:
        opts = RemotePolicyOptions(
            policy_type=SIM_POLICY_TYPE,
            pretrained_name_or_path=sim_policy_uri(CFG, arm),
            cameras={},
            timeout_s=kw.get("timeout_s", 3.0),
            policy_id=local_ids[arm],
        )
        pols[arm] = RemotePolicy(arm, f"127.0.0.1:{port}", opts)
        pols[arm].reset(cell.arm_states()[arm])
    return pols  # the executor hands them each tick's images (Executor._feed_policies)


def _episode(port: int | None, n: int, **kw):
    """Run ``n`` ticks of CFG in the executor (monitor "none"); local scripted policies when
    ``port`` is None, else remote ones served on ``port``."""
    cell = SimCell(CFG)
    cell.connect()
    pols = make_policies(cell)
    if port is not None:
        pols = _remote(port, cell, {a: p.policy_id for a, p in pols.items()}, **kw)
    ex = Executor(
        cell, pols, _Clear(cell.cell), before_frame=lambda ctx: cell.prepare_scenario(pols)
    )
    return cell, pols, ex


def _q(res) -> np.ndarray:
    return np.stack([[r.frame.arms[a].q for a in ARMS] for r in res])


def test_remote_policies_drive_the_arms_like_the_local_scripted_ones(sim_server):
    _, port, _ = sim_server
    cell, _, ex = _episode(None, 90)
    try:
        local = ex.run(90)
    finally:
        cell.disconnect()
    cell, pols, ex = _episode(port, 90)
    try:
        remote = ex.run(90)
    finally:
        cell.disconnect()
    assert not ex.faults
    assert all(r.decisions[a].mode == "run" for r in remote for a in ARMS)
    q_local, q_remote = _q(local), _q(remote)
    moved = np.abs(q_local[-1] - q_local[0]).max()
    assert moved > 0.3  # the arms really travelled (rad)
    assert np.abs(q_remote - q_local).max() < 1e-6  # the same joint trajectory
    for a in ARMS:
        assert remote[-1].frame.policy[a].policy_id == local[-1].frame.policy[a].policy_id
        assert pols[a].replans == 9  # every 10 ticks, as the scripted policy


def test_pause_and_resume_mid_chunk_match_the_local_policy(sim_server):
    _, port, _ = sim_server
    cell = SimCell(CFG)
    cell.connect()
    try:
        local = make_policies(cell)["left"]
        st = cell.arm_states()["left"]
        opts = RemotePolicyOptions(
            policy_type=SIM_POLICY_TYPE,
            pretrained_name_or_path=sim_policy_uri(CFG, "left"),
            cameras={},
            timeout_s=3.0,
        )
        remote = RemotePolicy("left", f"127.0.0.1:{port}", opts)
        remote.reset(st)
        rng = np.random.default_rng(1)
        for k in range(25):
            q = st.q + rng.normal(0, 0.01, 7) * k / 25
            s = ArmState(q, st.tau, 0.0)
            a, b = local.step(s), remote.step(s)
            if k == 14:  # mid-chunk (row 4 of the second chunk)
                assert b.chunk_step == 4
                for p in (local, remote):
                    p.pause()
                held = remote.step(s)
                assert held.paused and held.chunk_step == 4 and remote.paused
                assert remote.context().paused
                moved = ArmState(q + 0.05, st.tau, 0.0)
                for p in (local, remote):
                    p.resume(moved)
                replans = remote.replans
                a, b = local.step(moved), remote.step(moved)
                assert remote.replans == replans + 1 and b.chunk_step == 0  # re-planned
            assert np.allclose(a.chunk[a.chunk_step :][: len(b.chunk) - b.chunk_step],
                               b.chunk[b.chunk_step :][: len(a.chunk) - a.chunk_step])  # fmt: skip
    finally:
        cell.disconnect()


def test_a_server_that_dies_mid_run_holds_the_arms_with_the_reason():
    server, port, servicer = serve("127.0.0.1", 0)
    cell, pols, ex = _episode(port, 60, timeout_s=1.0)
    try:
        ex.run(15)
        server.stop(0).wait()
        servicer.close()
        res = ex.run(10)
        assert any(f.kind == "policy" for f in ex.faults)
        msg = res[-1].decisions["left"].reason
        assert "not reachable" in msg and f"127.0.0.1:{port}" in msg
        assert all(r.decisions[a].mode == "hold" for r in res[6:] for a in ARMS)
        held = np.stack([r.actions["left"] for r in res[6:]])
        assert np.allclose(held, held[0])  # the arm keeps its joint targets
    finally:
        cell.disconnect()
        for p in pols.values():
            p.close()


def test_a_server_slower_than_the_timeout_holds_the_arm():
    server, port, servicer = serve("127.0.0.1", 0, latency_s=0.6)
    cell, pols, ex = _episode(port, 30, timeout_s=0.2)
    try:
        t = time.perf_counter()
        res = ex.run(3)
        assert time.perf_counter() - t < 3.0  # waited about timeout_s per try, not forever
        faults = [f for f in ex.faults if f.kind == "policy"]
        assert faults and "timeout" in faults[0].message
        assert all(r.decisions[a].mode == "hold" for a in ARMS for r in res[1:])
    finally:
        cell.disconnect()
        server.stop(0)
        servicer.close()


class _Canned(pb_grpc.AsyncInferenceServicer):
    """A real gRPC server that answers every chunk with ``reply`` (bytes) and keeps the last
    observation it got (decoded through the allowlist)."""

    def __init__(self, reply) -> None:
        self.reply = reply
        self.config = None
        self.observation = None

    def Ready(self, request, context):  # noqa: N802
        return pb.Empty()

    def SendPolicyInstructions(self, request, context):  # noqa: N802
        self.config = wire.loads(request.data)
        return pb.Empty()

    def SendObservations(self, request_iterator, context):  # noqa: N802
        self.observation = wire.loads(wire.join(request_iterator))
        return pb.Empty()

    def GetActions(self, request, context):  # noqa: N802
        data = self.reply(self.observation) if callable(self.reply) else self.reply
        return pb.Actions(data=data)


@pytest.fixture
def canned():
    servers = []

    def start(reply):
        servicer = _Canned(reply)
        server = grpc.server(futures.ThreadPoolExecutor(max_workers=2))
        pb_grpc.add_AsyncInferenceServicer_to_server(servicer, server)
        port = server.add_insecure_port("127.0.0.1:0")
        server.start()
        servers.append(server)
        return servicer, port

    yield start
    for s in servers:
        s.stop(0)


class _Boom:
    def __reduce__(self):
        return (os.system, ("echo pwned",))


def _chunk(obs, n=20, dim=7):
    t0 = obs.timestep
    return wire.dumps([wire.TimedAction(0.0, t0 + i, torch.zeros(dim)) for i in range(n)])


@pytest.mark.parametrize(
    "reply, match",
    [
        (b"\x00garbage", "not a readable LeRobot pickle"),
        (pickle.dumps(_Boom()), "never loads"),
        (lambda obs: _chunk(obs, dim=14), "14 values; this arm takes 7"),
        (lambda obs: wire.dumps({"not": "a list"}), "not a non-empty list"),
    ],
    ids=["garbage", "os.system", "wrong-size", "not-a-list"],
)
def test_a_malformed_reply_holds_the_arm_with_a_clear_reason(canned, reply, match):
    servicer, port = canned(reply)
    cell = SimCell(CFG)
    cell.connect()
    try:
        pols = make_policies(cell)
        opts = RemotePolicyOptions(cameras={}, timeout_s=1.0)
        pols["left"] = RemotePolicy("left", f"127.0.0.1:{port}", opts)
        pols["left"].reset(cell.arm_states()["left"])
        ex = Executor(cell, pols, _Clear(cell.cell))
        res = ex.run(4)
        assert [f.arm for f in ex.faults if f.kind == "policy"][:1] == ["left"]
        reason = res[-1].decisions["left"].reason
        assert "unusable chunk" in reason or "readable" in reason or "never loads" in reason
        assert any(m in f.message for f in ex.faults for m in [match])
        assert all(r.decisions["left"].mode == "hold" for r in res[1:])
        assert all(r.decisions["right"].mode == "run" for r in res)  # the other arm works on
    finally:
        cell.disconnect()


def test_images_and_state_reach_the_server_as_lerobot_expects(canned):
    servicer, port = canned(_chunk)
    top = np.full((48, 64, 3), 7, np.uint8)
    wrist = np.full((40, 40, 3), 9, np.uint8)
    opts = RemotePolicyOptions(
        pretrained_name_or_path="user/act_piper", cameras={"top": "cam_high", "wrist": "cam_left"},
        task="put the cup on the rack",
    )  # fmt: skip
    pol = RemotePolicy("left", f"127.0.0.1:{port}", opts)
    state = ArmState(np.arange(7) / 10, np.zeros(7), 0.0)
    pol.reset(state)
    with pytest.raises(RemotePolicyError, match="camera 'top' gave no image"):
        pol.step(state)  # no images yet: hold, never a black image
    pol.observe({"top": top, "wrist": wrist})
    ctx = pol.step(state)
    assert ctx.chunk.shape == (20, 7) and ctx.chunk_step == 0
    assert ctx.policy_id == "act:user/act_piper"
    feats = servicer.config.lerobot_features
    assert feats["observation.state"]["names"][-1] == "gripper.pos"
    assert feats["observation.images.cam_high"]["shape"] == (48, 64, 3)
    assert servicer.config.actions_per_chunk == 100 and servicer.config.policy_type == "act"
    raw = servicer.observation.observation
    assert servicer.observation.must_go and servicer.observation.timestep == 0
    assert raw["joint_2.pos"] == pytest.approx(0.1) and raw["task"] == "put the cup on the rack"
    assert np.array_equal(raw["cam_left"], wrist) and "patchmon.events" not in raw
    for _ in range(9):
        pol.step(state)
    assert servicer.observation.timestep == 0  # no re-plan before replan_every ticks
    pol.step(state)
    assert servicer.observation.timestep == 10
    pol.close()


def test_out_of_order_use_and_bad_options_are_clear_errors():
    pol = RemotePolicy("left", "127.0.0.1:1", RemotePolicyOptions(cameras={}))
    with pytest.raises(PolicyError, match="before reset"):
        pol.step(ArmState(np.zeros(7), np.zeros(7), 0.0))
    with pytest.raises(PolicyError, match="no chunk yet"):
        pol.context()
    with pytest.raises(ConfigError, match="host:port"):
        RemotePolicy("left", "localhost")
    with pytest.raises(ConfigError, match="timeout_s"):
        RemotePolicyOptions(timeout_s=0)
    with pytest.raises(ConfigError, match="unknown camera 'side'"):
        RemotePolicyOptions(cameras={"side": "x"})
    with pytest.raises(ConfigError, match="patchmon-sim:<scenario>"):
        SimPolicySpec.parse("user/act_piper")
    with pytest.raises(ConfigError, match="arm must be"):
        SimPolicySpec.parse("patchmon-sim:C1?seed=1&arm=middle")


def test_a_server_that_is_not_there_is_a_hold_not_a_crash():
    port = _free_port()
    pol = RemotePolicy(
        "right", f"127.0.0.1:{port}", RemotePolicyOptions(cameras={}, connect_timeout_s=0.5)
    )
    pol.reset(ArmState(np.zeros(7), np.zeros(7), 0.0))
    with pytest.raises(RemotePolicyError, match="not reachable|did not answer"):
        pol.step(ArmState(np.zeros(7), np.zeros(7), 0.0))
    assert pol.failures == 1


def test_sim_server_refuses_other_policy_types(sim_server):
    _, port, _ = sim_server
    opts = RemotePolicyOptions(policy_type="smolvla", cameras={})
    pol = RemotePolicy("left", f"127.0.0.1:{port}", opts)
    pol.reset(ArmState(np.zeros(7), np.zeros(7), 0.0))
    with pytest.raises(RemotePolicyError, match="serves policy_type 'act' .* 'patchmon_sim'"):
        pol.step(ArmState(np.zeros(7), np.zeros(7), 0.0))
    pol.close()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_patchmon_policy_serve_command_serves_until_stopped():
    port = _free_port()
    code = (  # mounted as the lead mounts it in backend/cli/__init__.py: `patchmon policy serve`
        "import typer; from backend.cli.policy import policy_app; app = typer.Typer(); "
        "app.add_typer(policy_app, name='policy'); app()"
    )
    env = {**os.environ, "MUJOCO_GL": "egl"}
    proc = subprocess.Popen(
        [sys.executable, "-c", code, "policy", "serve", "--port", str(port)],
        cwd=ROOT, env=env, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        cell = SimCell(CFG)
        cell.connect()
        try:
            pol = _remote(port, cell, {a: a for a in ARMS}, timeout_s=3.0)["left"]
            pol.options.connect_timeout_s = 20.0  # the subprocess is still importing
            deadline = time.monotonic() + 30
            while True:
                try:
                    ctx = pol.step(cell.arm_states()["left"])
                    break
                except RemotePolicyError:
                    if time.monotonic() > deadline or proc.poll() is not None:
                        raise
                    time.sleep(0.3)
            assert ctx.chunk.shape == (100, 7)
            pol.close()
        finally:
            cell.disconnect()
    finally:
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=20)
    assert proc.returncode == 0, err[-2000:]
    assert f"listening on 127.0.0.1:{port}" in err and "stopped" in err


def test_patchmon_policy_serve_rejects_a_bad_port():
    from typer.testing import CliRunner

    from backend.cli.policy import policy_app

    r = CliRunner().invoke(policy_app, ["serve", "--port", "70000"])
    assert r.exit_code != 0 and isinstance(r.exception, ConfigError)
    assert "--port must be 0…65535" in str(r.exception)
