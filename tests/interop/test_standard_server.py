"""The real LeRobot ``RobotClient`` (lerobot 0.6.1, unchanged) against ``patchmon policy serve``
(a subprocess) in its standard mode, driving the stand-in robot ``SimLeRobot`` over the
simulated cell.

RobotClient builds its robot with ``make_robot_from_config(config.robot)``; a third-party robot
is a registered ``RobotConfig`` subclass. This file registers ``PatchmonSimConfig``
(``type="patchmon_sim"``) and makes ``make_robot_from_config`` build a ``SimLeRobot`` for it
(lerobot's own lookup, ``make_device_from_device_class``, searches modules derived from the
config's module path, which a test module cannot offer). Everything else — the handshake, its
``map_robot_keys_to_lerobot_features``, the observation and action threads, the queue
aggregation, ``send_action`` over ``robot.action_features`` — is lerobot's code as shipped.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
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
SERVER_START_TIMEOUT_S = 120.0
RUN_DEADLINE_S = 180.0


@pytest.fixture(scope="module")
def patchmon_server():
    """``patchmon policy serve`` in a subprocess of this Python (patchmon beside lerobot)."""
    import grpc

    port = free_port()
    env = {
        **os.environ,
        "MUJOCO_GL": "egl",
        "PATCHMON_THREADS": "1",
        "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]),
    }
    proc = subprocess.Popen(
        [sys.executable, "-m", "backend.cli", "policy", "serve", "--port", str(port)],
        cwd=ROOT, env=env, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    address = f"127.0.0.1:{port}"
    try:
        with grpc.insecure_channel(address) as ch:
            grpc.channel_ready_future(ch).result(timeout=SERVER_START_TIMEOUT_S)
        yield address
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            _, err = proc.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            _, err = proc.communicate()
    assert proc.returncode == 0, err[-3000:]


def _run(rc, built, address: str, robot_cfg: PatchmonSimConfig, uri: str, **kw) -> dict:
    """One RobotClient run against ``address`` until RUN_ACTIONS actions were executed."""
    from lerobot.async_inference.configs import RobotClientConfig

    cfg = RobotClientConfig(
        policy_type="act",
        pretrained_name_or_path=uri,
        robot=robot_cfg,
        actions_per_chunk=kw.get("actions_per_chunk", 50),
        server_address=address,
        chunk_size_threshold=kw.get("chunk_size_threshold", 0.5),
        aggregate_fn_name=kw.get("aggregate", "weighted_average"),
        fps=30,
    )
    return run_client(rc, built, cfg, deadline_s=RUN_DEADLINE_S)


def test_the_real_robot_client_runs_a_bimanual_act_on_patchmon_policy_serve(
    patchmon_server, robot_client, interop_figure
):
    rc, built = robot_client
    out = _run(rc, built, patchmon_server, PatchmonSimConfig(), "patchmon-act:bimanual")
    assert out["started"]
    assert out["actions"] >= RUN_ACTIONS, out
    assert out["moved"]["left"] > 0.02 and out["moved"]["right"] > 0.02, out
    interop_figure(
        "real RobotClient -> patchmon policy serve (bimanual ACT, 14 values): actions executed "
        "per second",
        round(out["rate"], 1),
        "actions/s",
    )


def test_the_real_robot_client_runs_a_one_arm_act(patchmon_server, robot_client, interop_figure):
    rc, built = robot_client
    cfg = PatchmonSimConfig(arm="left", task="cup_rack")
    out = _run(rc, built, patchmon_server, cfg, "patchmon-act:cup_rack", aggregate="latest_only")
    assert out["started"]
    assert out["actions"] >= RUN_ACTIONS, out
    assert out["moved"]["left"] > 0.02 and out["moved"]["right"] < 1e-3, out
    interop_figure(
        "real RobotClient -> patchmon policy serve (one-arm ACT, 7 values): actions executed "
        "per second",
        round(out["rate"], 1),
        "actions/s",
    )


def test_a_mismatched_robot_is_refused_at_start_with_the_names(patchmon_server, robot_client):
    """RobotClient.start() gets INVALID_ARGUMENT naming the mismatch (lerobot logs it and
    returns False), instead of a stream of observations answered by nothing."""
    import grpc

    rc, built = robot_client
    from lerobot.async_inference.configs import RobotClientConfig

    cfg = RobotClientConfig(
        policy_type="act",
        pretrained_name_or_path="patchmon-act:bimanual",
        robot=PatchmonSimConfig(arm="left", task="cup_rack"),
        actions_per_chunk=50,
        server_address=patchmon_server,
    )
    client = rc.RobotClient(cfg)
    assert client.start() is False
    # the same instructions straight over lerobot's stub: the refusal's code and text
    with pytest.raises(grpc.RpcError) as err:
        import pickle

        from lerobot.transport import services_pb2

        client.stub.Ready(services_pb2.Empty())
        client.stub.SendPolicyInstructions(
            services_pb2.PolicySetup(data=pickle.dumps(client.policy_config))
        )
    client.stop()
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert "14 state values" in err.value.details()
    assert "the robot sends 7: joint_1.pos" in err.value.details()
