"""One remote policy for both arms over LeRobot's protocol (real gRPC on loopback): the joint
planner's observation (LeRobot's bi_* state names, units, cameras by key), its chunks split per
arm, one session for both arms; the setup check of a policy's declared features (config.json
in a tmp dir) and the timeout's hint; ``[policy.both]`` cell tables and RigPolicies' views."""

from __future__ import annotations

import json
import logging
import math
import threading
from concurrent import futures

import grpc
import numpy as np
import pytest
import torch

from patchmon.contracts import ARMS, ArmState
from patchmon.errors import ConfigError
from patchmon.joint import bimanual_names
from policies.lerobot import RemotePolicy, RemotePolicyError, RemotePolicyOptions, wire
from policies.lerobot import services_pb2 as pb
from policies.lerobot import services_pb2_grpc as pb_grpc
from policies.lerobot.client import RemotePlanner, check_features, remote_joint_policy
from policies.lerobot.config import BOTH, build_policies, remote_policies_from_mapping

H = 20


class _Joint(pb_grpc.AsyncInferenceServicer):
    """A LeRobot-protocol server of a joint policy: it builds ``observation.state`` from the raw
    observation by the names its ``lerobot_features`` give (as LeRobot's server does) and
    answers row i = state + (i+1)·step for every value. ``silent``: the handshake works, the
    chunk never comes (a server that failed on the observation)."""

    def __init__(self, *, step: float = 0.01, silent: bool = False) -> None:
        self.step = step
        self.silent = silent
        self.readies = 0
        self.config = None
        self.observations: list = []
        self.lock = threading.Lock()

    def Ready(self, request, context):  # noqa: N802
        with self.lock:
            self.readies += 1
        return pb.Empty()

    def SendPolicyInstructions(self, request, context):  # noqa: N802
        self.config = wire.loads(request.data)
        return pb.Empty()

    def SendObservations(self, request_iterator, context):  # noqa: N802
        self.observations.append(wire.loads(wire.join(request_iterator)))
        return pb.Empty()

    def GetActions(self, request, context):  # noqa: N802
        if self.silent or not self.observations:
            return pb.Empty()
        obs = self.observations[-1]
        names = self.config.lerobot_features["observation.state"]["names"]
        state = torch.tensor([obs.observation[n] for n in names], dtype=torch.float32)
        acts = [
            wire.TimedAction(0.0, obs.timestep + i, state + (i + 1) * self.step) for i in range(H)
        ]
        return pb.Actions(data=wire.dumps(acts))


@pytest.fixture
def joint_server():
    servers = []

    def start(**kw):
        servicer = _Joint(**kw)
        server = grpc.server(futures.ThreadPoolExecutor(max_workers=2))
        pb_grpc.add_AsyncInferenceServicer_to_server(servicer, server)
        port = server.add_insecure_port("127.0.0.1:0")
        server.start()
        servers.append(server)
        return servicer, f"127.0.0.1:{port}"

    yield start
    for s in servers:
        s.stop(0)


def _state(v: float) -> ArmState:
    return ArmState(v + np.arange(7) / 100.0, np.zeros(7), 0.0)


IMAGES = {
    "top": np.full((24, 32, 3), 1, np.uint8),
    "wrist_left": np.full((16, 16, 3), 2, np.uint8),
    "wrist_right": np.full((16, 16, 3), 3, np.uint8),
}


def test_one_policy_drives_both_arms_over_one_session(joint_server):
    servicer, addr = joint_server()
    hub = remote_joint_policy(addr, RemotePolicyOptions(pretrained_name_or_path="bi/act"))
    assert set(hub.views) == set(ARMS)
    states = {"left": _state(0.1), "right": _state(0.5)}
    hub.reset(states)
    hub.observe_images(IMAGES)
    left = hub.views["left"].step(states["left"])
    right = hub.views["right"].step(states["right"])
    assert servicer.readies == 1 and len(servicer.observations) == 1  # one session, one plan
    assert left.chunk.shape == (H, 7) and right.chunk.shape == (H, 7)
    assert np.allclose(left.chunk[0], states["left"].q + 0.01)
    assert np.allclose(right.chunk[3], states["right"].q + 0.04)
    assert left.policy_id == right.policy_id == "act:bi/act"
    feats = servicer.config.lerobot_features
    assert feats["observation.state"]["shape"] == (14,)
    assert feats["observation.state"]["names"] == list(bimanual_names())
    assert feats["observation.images.wrist_right"]["shape"] == (16, 16, 3)
    raw = servicer.observations[0].observation
    assert raw["right_joint_1.pos"] == pytest.approx(0.5)
    assert raw["left_gripper.pos"] == pytest.approx(0.16)
    assert np.array_equal(raw["wrist_left"], IMAGES["wrist_left"]) and "patchmon.events" not in raw
    assert servicer.observations[0].timestep == 0 and servicer.observations[0].must_go
    hub.close()


def test_units_and_camera_keys_of_the_layout_go_over_the_wire(joint_server):
    servicer, addr = joint_server(step=1.0)  # 1 degree / 1 mm per row
    opts = RemotePolicyOptions(
        joint_unit="deg", gripper_unit="mm",
        cameras={"top": "cam_high", "wrist_left": "cam_left_wrist", "wrist_right": "cam_right"},
    )  # fmt: skip
    hub = remote_joint_policy(addr, opts)
    states = {a: _state(0.2) for a in ARMS}
    hub.reset(states)
    hub.observe_images(IMAGES)
    ctx = hub.views["right"].step(states["right"])
    raw = servicer.observations[0].observation
    assert raw["right_joint_2.pos"] == pytest.approx(math.degrees(0.21))
    assert raw["right_gripper.pos"] == pytest.approx(260.0)  # 0.26 m in mm
    assert set(raw) >= {"cam_high", "cam_left_wrist", "cam_right"} and "top" not in raw
    # the chunk came back in deg/mm: row 0 is the state + 1 deg per joint, + 1 mm of gripper
    assert np.allclose(ctx.chunk[0][:6], states["right"].q[:6] + math.radians(1.0))
    assert ctx.chunk[0][6] == pytest.approx(states["right"].q[6] + 0.001)
    hub.close()


def test_a_held_arm_keeps_its_rows_while_the_other_plays_the_joint_chunk(joint_server):
    servicer, addr = joint_server()
    hub = remote_joint_policy(addr, RemotePolicyOptions(replan_every=5, cameras={}))
    q = {"left": 0.1, "right": 0.5}
    hub.reset({a: _state(q[a]) for a in ARMS})
    left, right = hub.views["left"], hub.views["right"]
    left.step(_state(q["left"]))
    right.step(_state(q["right"]))
    left.pause()
    steps = [right.step(_state(q["right"])).chunk_step for _ in range(7)]
    assert steps == [1, 2, 3, 4, 0, 1, 2]  # right re-planned once (at its 6th tick) alone
    assert len(servicer.observations) == 2
    raw = servicer.observations[1].observation
    assert raw["left_joint_1.pos"] == pytest.approx(0.1)  # planned with left where it is held
    assert left.context().paused and left.context().chunk_step == 0
    hub.close()


def test_a_joint_planner_without_images_or_with_a_short_chunk_holds_with_the_reason(joint_server):
    _, addr = joint_server()
    planner = RemotePlanner(addr, RemotePolicyOptions())
    planner.reset()
    states = {a: _state(0.0) for a in ARMS}
    with pytest.raises(RemotePolicyError, match="camera 'wrist_left' gave no image"):
        planner.plan(states, {"top": IMAGES["top"]}, 0)
    with pytest.raises(ConfigError, match="one arm per session"):
        RemotePlanner(addr, RemotePolicyOptions(policy_type="patchmon_sim"))
    # the one-arm RemotePolicy speaks the same wire (7 values by its own names)
    one = RemotePolicy("left", addr, RemotePolicyOptions(cameras={}))
    one.reset(_state(0.0))
    assert one.step(_state(0.0)).chunk.shape == (H, 7)  # a one-arm policy on the same wire
    one.close()
    planner.close()


# ----------------------------------------------------------------------------- setup checks


def _config(tmp_path, state=14, action=14, cameras=("top", "wrist_left", "wrist_right")):
    cfg = {
        "type": "act",
        "input_features": {
            "observation.state": {"type": "STATE", "shape": [state]},
            **{f"observation.images.{c}": {"type": "VISUAL", "shape": [3, 96, 128]}
               for c in cameras},
        },
        "output_features": {"action": {"type": "ACTION", "shape": [action]}},
    }  # fmt: skip
    d = tmp_path / "bi_act"
    d.mkdir(exist_ok=True)
    (d / "config.json").write_text(json.dumps(cfg))
    return d


def test_a_matching_policy_config_passes_and_a_mismatch_is_refused_at_reset(tmp_path, joint_server):
    servicer, addr = joint_server()
    good = _config(tmp_path)
    hub = remote_joint_policy(addr, RemotePolicyOptions(pretrained_name_or_path=str(good)))
    hub.reset({a: _state(0.0) for a in ARMS})  # checked: matches
    # a one-arm layout (7 values, cameras top + wrist) against the bimanual policy
    one = RemotePolicy("left", addr, RemotePolicyOptions(pretrained_name_or_path=str(good)))
    with pytest.raises(ConfigError) as err:
        one.reset(_state(0.0))
    msg = str(err.value)
    assert "observation.state of shape [14], the layout sends 7 values" in msg
    assert "it needs wrist_left, wrist_right that the layout does not send" in msg
    assert "camera key(s) wrist that the policy does not read" in msg
    assert "action of shape [14], the layout takes 7" in msg
    assert "top → top, wrist_left → wrist" in msg and "[policy.both]" in msg
    assert servicer.readies == 0  # refused before anything streamed
    # wrong camera names for a bimanual layout
    cams = {"top": "top", "wrist_left": "left_wrist", "wrist_right": "right_wrist"}
    bad = remote_joint_policy(addr, RemotePolicyOptions(pretrained_name_or_path=str(good),
                                                        cameras=cams))  # fmt: skip
    with pytest.raises(ConfigError, match="needs wrist_left, wrist_right that the layout does not"):
        bad.reset({a: _state(0.0) for a in ARMS})
    hub.close()


def test_policy_config_names_a_local_copy_and_an_unreadable_one_is_said_once(
    tmp_path, joint_server, caplog
):
    _, addr = joint_server()
    copy = _config(tmp_path, state=7, action=7, cameras=("top", "wrist"))
    ok = RemotePolicy(
        "right", addr, RemotePolicyOptions(pretrained_name_or_path="/on/the/gpu/box",
                                           policy_config=str(copy / "config.json"))
    )  # fmt: skip
    ok.reset(_state(0.0))
    refused = remote_joint_policy(addr, RemotePolicyOptions(policy_config=str(copy)))
    with pytest.raises(ConfigError, match="shape \\[7\\], the layout sends 14 values"):
        refused.reset({a: _state(0.0) for a in ARMS})
    with pytest.raises(ConfigError, match="not a readable LeRobot config.json"):
        RemotePolicy(
            "left", addr, RemotePolicyOptions(policy_config=str(tmp_path / "nope.json"))
        ).reset(_state(0.0))
    caplog.set_level(logging.WARNING, logger="policies.lerobot.client")
    hub = remote_joint_policy(addr, RemotePolicyOptions(pretrained_name_or_path="user/bi_act"))
    for _ in range(3):
        hub.reset({a: _state(0.0) for a in ARMS})
    said = [r for r in caplog.records if "could not be checked" in r.getMessage()]
    assert len(said) == 1 and "user/bi_act/config.json" in said[0].getMessage()


def test_check_features_names_environment_inputs_too():
    cfg = {"input_features": {"observation.state": {"shape": [14]},
                              "observation.environment_state": {"shape": [3]}}}  # fmt: skip
    layout = RemotePolicyOptions(cameras={}).layout()
    with pytest.raises(ConfigError, match="needs observation.environment_state"):
        check_features(cfg, layout)
    check_features({"input_features": {"observation.state": {"shape": [14]}}}, layout)


def test_a_chunk_that_never_comes_after_the_handshake_points_at_the_features(joint_server):
    _, addr = joint_server(silent=True)
    hub = remote_joint_policy(addr, RemotePolicyOptions(timeout_s=0.3, cameras={}))
    hub.reset({a: _state(0.0) for a in ARMS})
    with pytest.raises(RemotePolicyError) as err:
        hub.views["left"].step(_state(0.0))
    msg = str(err.value)
    assert "sent no chunk for step 0" in msg and "holding the left and right arm(s)" in msg
    assert "usual sign of a feature mismatch" in msg and "check the server's log" in msg
    assert "this sends 14 values" in msg and "raise timeout_s" in msg
    hub.close()


# ----------------------------------------------------------------------------- cell tables


def test_policy_both_tables():
    specs = remote_policies_from_mapping(
        {"policy": {"both": {"server": "h:1", "state_names": list(bimanual_names()),
                             "joint_unit": "deg"}}}
    )  # fmt: skip
    spec = specs[BOTH]
    assert spec.layout.dim == 14 and spec.layout.arms == ARMS and spec.layout.joint_unit == "deg"
    arms = {"left": list(range(7, 14)), "right": list(range(7))}
    names = [f"v{i}" for i in range(14)]
    custom = remote_policies_from_mapping(
        {"policy": {"both": {"server": "h:1", "state_names": names, "arms": arms}}}
    )[BOTH]
    assert custom.layout.parts["left"].indices == tuple(range(7, 14))
    with pytest.raises(ConfigError, match="the left arm has both a \\[policy.left\\] table"):
        remote_policies_from_mapping(
            {"policy": {"both": {"server": "h:1"}, "left": {"server": "h:2"}}}
        )
    with pytest.raises(ConfigError, match="\\[policy.left\\]: a one-arm policy has 7 state values"):
        remote_policies_from_mapping(
            {"policy": {"left": {"server": "h:1", "state_names": list(bimanual_names())}}}
        )
    with pytest.raises(ConfigError, match="\\[policy.both\\]: .*cannot find the left arm"):
        remote_policies_from_mapping({"policy": {"both": {"server": "h:1", "state_names": names}}})
    with pytest.raises(ConfigError, match="names the cell's cameras"):
        remote_policies_from_mapping(
            {"policy": {"both": {"server": "h:1", "cameras": {"top": "top", "wrist": "w"}}}}
        )
    with pytest.raises(ConfigError, match="arms is for one policy driving both"):
        remote_policies_from_mapping({"policy": {"left": {"server": "h:1", "arms": arms}}})
    # a one-arm policy of LeRobot's bi_* names for the right arm only, next to a left table
    right_names = [n for n in bimanual_names() if n.startswith("right_")]
    mixed = remote_policies_from_mapping(
        {"policy": {"both": {"server": "h:1", "state_names": right_names},
                    "left": {"server": "h:2"}}}
    )  # fmt: skip
    assert mixed[BOTH].layout.arms == ("right",)


def test_rig_policies_return_the_views_of_a_joint_policy(joint_server):
    _, addr = joint_server()
    specs = remote_policies_from_mapping({"policy": {"both": {"server": addr, "cameras": {}}}})
    pols = build_policies(specs, {a: _state(0.3) for a in ARMS})
    assert set(pols) == set(ARMS)
    assert pols["left"].hub is pols["right"].hub
    ctx = pols["right"].step(_state(0.3))
    assert np.allclose(ctx.chunk[0], _state(0.3).q + 0.01)
    pols["left"].close()
