"""``patchmon policy serve``'s standard mode against the LeRobot-protocol stand-in client and the
stand-in LeRobot robot over the simulated cell (real gRPC on loopback, real MuJoCo renders, the
shipped ACT checkpoints and the real frozen encoder): a one-arm and a bimanual run execute
actions and move the arms; every refusal is INVALID_ARGUMENT naming what is missing."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
from functools import lru_cache
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import grpc
import numpy as np
import pytest
import torch

from drivers.sim.episode import EpisodeConfig
from drivers.sim.lerobot_robot import SimLeRobot
from patchmon.errors import ConfigError
from policies.lerobot import services_pb2 as pb
from policies.lerobot.sim_server import ActPolicies, ActPolicySpec, serve
from policies.lerobot.wire import TimedAction, TimedObservation, dumps, loads, split
from tests.policies.lerobot_client import LeRobotClient, hw_to_dataset_features

ROOT = Path(__file__).resolve().parents[2]
CKPT = ROOT / "policies" / "act" / "checkpoints"
EPISODE = EpisodeConfig(task="both", scenario="C1", seed=1, seconds=4.0)


@pytest.fixture(scope="module")
def server():
    from monitor.encoders import make_encoder

    torch.set_num_threads(1)
    act = ActPolicies(lru_cache(maxsize=None)(make_encoder))
    srv, port, servicer = serve("127.0.0.1", 0, act=act)
    yield f"127.0.0.1:{port}"
    srv.stop(0)
    servicer.close()


def _client(address: str, arm: str | None, uri: str, **kw) -> LeRobotClient:
    task = "both" if arm is None else {"left": "cup_rack", "right": "towel"}[arm]
    robot = SimLeRobot(EpisodeConfig(task=task, scenario="C1", seed=1, seconds=4.0), arm=arm)
    return LeRobotClient(robot, address, pretrained_name_or_path=uri, **kw)


def _q(robot: SimLeRobot) -> dict[str, np.ndarray]:
    return robot.joint_positions()


def _refusal(address: str, client: LeRobotClient) -> str:
    with pytest.raises(grpc.RpcError) as err:
        client.start()
    client.stop()
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT, err.value.details()
    return err.value.details()


# --------------------------------------------------------------------------- runs


def test_a_one_arm_act_run_executes_actions_and_moves_its_arm(server):
    c = _client(server, "left", "patchmon-act:cup_rack", actions_per_chunk=40)
    c.start()
    q0 = _q(c.robot)
    executed = c.run(60)
    q1 = _q(c.robot)
    c.stop()
    # the first step only fetches the first chunk; every later step executes one action
    assert executed == 59 == c.robot.actions_sent == c.actions_executed
    assert c.action_chunk_size == 40  # actions_per_chunk honoured
    assert c.chunks_received >= 2 and c.observations_sent == c.chunks_received
    assert np.abs(q1["left"] - q0["left"]).max() > 0.05  # the ACT moved its arm
    assert np.abs(q1["right"] - q0["right"]).max() < 1e-3  # the other arm holds


def test_a_bimanual_act_run_moves_both_arms_with_14_value_actions(server):
    c = _client(server, None, "patchmon-act:bimanual", actions_per_chunk=30)
    c.start()
    q0 = _q(c.robot)
    first = c.step()
    assert first is None and len(c.queue) == 30  # timesteps from the observation's (0)
    a = c.queue[0]
    assert isinstance(a, TimedAction) and a.timestep == 0
    assert a.action.dtype == torch.float32 and tuple(a.action.shape) == (14,)
    assert [x.timestep for x in c.queue] == list(range(30))
    executed = c.run(45)
    q1 = _q(c.robot)
    c.stop()
    assert executed == 45 == c.robot.actions_sent
    assert c.latest_action == 44
    for arm in ("left", "right"):
        assert np.abs(q1[arm] - q0[arm]).max() > 0.05, arm


def test_two_clients_share_one_server_by_connection(server):
    """No patchmon metadata: each client's session is its own connection's."""
    one = _client(server, "right", "patchmon-act:towel", actions_per_chunk=20)
    both = _client(server, None, "patchmon-act:bimanual?left=hold", actions_per_chunk=20)
    one.start()
    both.start()
    q0 = _q(both.robot)
    for _ in range(25):
        one.step()
        both.step()
    q1 = _q(both.robot)
    one.stop()
    both.stop()
    assert one.actions_executed == both.actions_executed == 24
    assert np.abs(q1["left"] - q0["left"]).max() < 1e-3  # left=hold
    assert np.abs(q1["right"] - q0["right"]).max() > 0.05


def test_a_checkpoint_file_or_folder_names_the_policy(server):
    c = _client(server, "right", str(CKPT / "act_towel.pt"), actions_per_chunk=10)
    c.start()
    assert c.run(12) == 11
    c.stop()
    c = _client(server, None, str(CKPT), actions_per_chunk=10)
    c.start()
    assert c.run(5) == 4
    c.stop()


# --------------------------------------------------------------------------- refusals


def test_other_policy_types_are_refused_naming_what_is_served(server):
    c = _client(server, "left", "patchmon-act:cup_rack", policy_type="smolvla")
    msg = _refusal(server, c)
    assert "'smolvla'" in msg and "'act'" in msg and "'patchmon_sim'" in msg


def test_7_against_14_state_values_is_refused_with_the_names(server):
    msg = _refusal(server, _client(server, "left", "patchmon-act:bimanual"))
    assert "both arms: 14 state values" in msg and "left_joint_1.pos" in msg
    assert "the robot sends 7: joint_1.pos" in msg
    msg = _refusal(server, _client(server, None, "patchmon-act:cup_rack"))
    assert "one arm: 7 state values" in msg and "patchmon-act:bimanual" in msg
    assert "not expected: left_joint_1.pos" in msg


def test_a_missing_camera_is_refused_with_its_name(server):
    robot = SimLeRobot(EPISODE)
    feats = hw_to_dataset_features(robot.observation_features)
    del feats["observation.images.wrist_right"]
    c = LeRobotClient(
        robot, server, pretrained_name_or_path="patchmon-act:bimanual", lerobot_features=feats
    )
    msg = _refusal(server, c)
    assert "no camera observation.images.wrist_right" in msg
    assert "the robot sends: top, wrist_left" in msg


def test_rename_map_maps_the_robots_camera_names(server):
    robot = SimLeRobot(EpisodeConfig(task="cup_rack", seed=1, seconds=4.0), arm="left")
    c = LeRobotClient(robot, server, pretrained_name_or_path="patchmon-act:cup_rack")
    c.policy_config.rename_map = {"observation.images.wrist": "observation.images.hand"}
    msg = _refusal(server, c)  # the policy's 'wrist' is now missing
    assert "no camera observation.images.wrist" in msg and "hand" in msg


def test_unknown_names_and_bad_options_are_refused(server):
    for uri, text in [
        ("user/act_piper", "names nothing served"),
        ("patchmon-act:fold", "names no policy"),
        ("patchmon-act:bimanual?left=towel", "trained on the right arm"),
        ("patchmon-act:bimanual?left=hold&right=hold", "every arm holds"),
        ("patchmon-act:cup_rack?joint_unit=grad", "joint_unit must be"),
        ("patchmon-act:cup_rack?speed=2", "unknown option 'speed'"),
    ]:
        assert text in _refusal(server, _client(server, "left", uri)), uri


def test_observations_that_lack_a_value_or_a_camera_are_refused_by_name(server):
    c = _client(server, "left", "patchmon-act:cup_rack")
    c.start()
    raw = c.robot.get_observation()
    cases = [
        ({k: v for k, v in raw.items() if k != "gripper.pos"}, "lacks 1 of the policy's 7"),
        ({k: v for k, v in raw.items() if k != "wrist"}, "has no camera 'wrist'"),
        ({**raw, "top": raw["top"][..., 0]}, "'top' image is not an (H, W, 3) uint8"),
        ({**raw, "joint_2.pos": float("nan")}, "not finite"),
    ]
    for obs, text in cases:
        msg = dumps(TimedObservation(0.0, 0, obs, True))
        with pytest.raises(grpc.RpcError) as err:
            c.stub.SendObservations(split(msg, pb.Observation))
        assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        assert text in err.value.details(), err.value.details()
    # a good observation after refused ones is answered from its own timestep
    good = dumps(TimedObservation(0.0, 7, raw, True))
    c.stub.SendObservations(split(good, pb.Observation))
    actions = loads(c.stub.GetActions(pb.Empty()).data)
    assert [a.timestep for a in actions[:3]] == [7, 8, 9]
    c.stop()


def test_a_timestep_planned_already_is_dropped_unless_it_must_go(server):
    c = _client(server, "left", "patchmon-act:cup_rack", actions_per_chunk=5)
    c.start()
    raw = c.robot.get_observation()
    c.stub.SendObservations(split(dumps(TimedObservation(0.0, 3, raw, False)), pb.Observation))
    assert len(loads(c.stub.GetActions(pb.Empty()).data)) == 5
    c.stub.SendObservations(split(dumps(TimedObservation(0.0, 3, raw, False)), pb.Observation))
    assert c.stub.GetActions(pb.Empty()).data == b""  # dropped: nothing to plan on
    c.stub.SendObservations(split(dumps(TimedObservation(0.0, 3, raw, True)), pb.Observation))
    assert len(loads(c.stub.GetActions(pb.Empty()).data)) == 5  # must_go goes through
    c.stop()


def test_spec_parsing():
    spec = ActPolicySpec.parse("patchmon-act:bimanual?right=hold&joint_unit=deg")
    assert spec.bimanual and spec.arms["right"] is None and spec.joint_unit == "deg"
    assert spec.arms["left"] == CKPT / "act_cup_rack.pt"
    spec = ActPolicySpec.parse("patchmon-act:towel", folder="/tmp/x")
    assert spec.arms == {"right": Path("/tmp/x/act_towel.pt")} and not spec.bimanual
    with pytest.raises(ConfigError, match="patchmon-act:<task>"):
        ActPolicySpec.parse("")


# --------------------------------------------------------------------------- the command


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_patchmon_policy_serve_answers_the_lerobot_protocol_in_standard_mode():
    port = _free_port()
    env = {**os.environ, "MUJOCO_GL": "egl", "PATCHMON_THREADS": "1"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "backend.cli", "policy", "serve", "--port", str(port)],
        cwd=ROOT, env=env, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        c = _client(f"127.0.0.1:{port}", None, "patchmon-act:bimanual", actions_per_chunk=20)
        grpc.channel_ready_future(c.channel).result(timeout=60)
        c.start()
        assert c.run(25) == 24
        c.stop()
    finally:
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err[-2000:]
    assert f"listening on 127.0.0.1:{port}" in err


def test_standard_mode_needs_the_encoder():
    srv, port, servicer = serve("127.0.0.1", 0)  # no ActPolicies: act is refused
    try:
        c = _client(f"127.0.0.1:{port}", "left", "patchmon-act:cup_rack")
        assert "does not serve policy_type 'act'" in _refusal("", c)
    finally:
        srv.stop(0)
        servicer.close()
