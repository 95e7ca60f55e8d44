"""A stand-in for LeRobot's ``RobotClient`` (``lerobot.async_inference.robot_client``), step by
step, for tests that run without LeRobot.

It speaks the protocol exactly as LeRobot 0.6.1's client does — and nothing patchmon-specific
(no ``patchmon-client`` metadata, no ``patchmon.events``):

1. ``Ready``, then ``SendPolicyInstructions`` with a ``RemotePolicyConfig(policy_type,
   pretrained_name_or_path, lerobot_features, actions_per_chunk, device)`` whose
   ``lerobot_features`` are :func:`hw_to_dataset_features` of the robot's
   ``observation_features`` (LeRobot's ``map_robot_keys_to_lerobot_features``);
2. each control step: if the action queue holds an action, pop it and
   ``robot.send_action({name: action[i]})`` over the robot's ``action_features`` in order;
   then, while ``queue size / chunk size <= chunk_size_threshold``, send the robot's raw
   observation (``get_observation()`` plus ``"task"``) as a ``TimedObservation(timestamp,
   timestep = max(latest executed timestep, 0), observation, must_go)`` in
   ``SendObservations`` pieces; ``must_go`` is set when the queue is empty and no
   ``must_go`` observation is outstanding;
3. ``GetActions`` until a non-empty ``list[TimedAction]`` arrives; it is merged into the queue as
   LeRobot's ``_aggregate_action_queues`` does: actions at or before the latest executed
   timestep are dropped, a timestep already queued gets ``aggregate(old, new)``
   (``latest_only``: new; ``weighted_average``: 0.3·old + 0.7·new), and the queue becomes the
   incoming chunk's timesteps only.

LeRobot runs 2 and 3 in two threads at ``fps``; here :meth:`LeRobotClient.step` runs one control
step and, after an observation it sent, polls ``GetActions`` in the same call (up to
``max_polls`` empty answers), so a test is deterministic and needs no sleeps.

API (kept small; the proxy's tests use it too)::

    client = LeRobotClient(robot, "127.0.0.1:8080", policy_type="act",
                           pretrained_name_or_path="patchmon-act:cup_rack",
                           actions_per_chunk=50, chunk_size_threshold=0.5,
                           aggregate="weighted_average", task="")
    client.start()          # Ready + SendPolicyInstructions (a refusal raises grpc.RpcError)
    client.step()           # one control step; returns the action dict executed, or None
    client.run(n)           # n steps; returns the number of actions executed
    client.actions_executed, client.observations_sent, client.chunks_received,
    client.latest_action, client.queue (list of TimedAction), client.stop()

``robot``: anything with LeRobot's robot surface (``drivers.sim.lerobot_robot.SimLeRobot``);
connected by :meth:`start` unless it already is. ``clock``: where timestamps come from.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import grpc
import torch

from patchmon.clock import SYSTEM_CLOCK, Clock
from policies.lerobot import services_pb2 as pb
from policies.lerobot import services_pb2_grpc as pb_grpc
from policies.lerobot.wire import (
    MAX_MESSAGE_BYTES,
    RemotePolicyConfig,
    TimedAction,
    TimedObservation,
    dumps,
    loads,
    split,
)

AGGREGATE_FUNCTIONS: dict[str, Callable[[torch.Tensor, torch.Tensor], torch.Tensor]] = {
    "weighted_average": lambda old, new: 0.3 * old + 0.7 * new,
    "latest_only": lambda old, new: new,
    "average": lambda old, new: 0.5 * old + 0.5 * new,
    "conservative": lambda old, new: 0.7 * old + 0.3 * new,
}
"""LeRobot's ``AGGREGATE_FUNCTIONS`` (``async_inference/configs.py``)."""


def hw_to_dataset_features(
    hw_features: Mapping[str, Any], prefix: str = "observation", use_video: bool = False
) -> dict[str, dict]:
    """LeRobot's ``hw_to_dataset_features``: ``float`` values become one
    ``<prefix>.state`` feature (names in order), ``(H, W, C)`` shapes one
    ``<prefix>.images.<key>`` each (``prefix="action"``: one ``action`` feature)."""
    joints = [k for k, v in hw_features.items() if v is float]
    cams = {k: v for k, v in hw_features.items() if isinstance(v, tuple)}
    out: dict[str, dict] = {}
    if joints:
        key = prefix if prefix == "action" else f"{prefix}.state"
        out[key] = {"dtype": "float32", "shape": (len(joints),), "names": joints}
    for key, shape in cams.items():
        if len(shape) == 3 and shape[2] in (1, 3):
            out[f"{prefix}.images.{key}"] = {
                "dtype": "video" if use_video else "image",
                "shape": shape,
                "names": ["height", "width", "channels"],
            }
    return out


class LeRobotClient:
    """LeRobot's ``RobotClient`` protocol, one control step at a time (see the module
    docstring)."""

    def __init__(
        self,
        robot: Any,
        server: str,
        *,
        policy_type: str = "act",
        pretrained_name_or_path: str = "",
        actions_per_chunk: int = 50,
        chunk_size_threshold: float = 0.5,
        aggregate: str = "weighted_average",
        task: str = "",
        device: str = "cpu",
        lerobot_features: dict | None = None,
        max_polls: int = 3,
        clock: Clock = SYSTEM_CLOCK,
    ) -> None:
        if aggregate not in AGGREGATE_FUNCTIONS:
            raise ValueError(f"aggregate must be one of {sorted(AGGREGATE_FUNCTIONS)}")
        if not 0 <= chunk_size_threshold <= 1:
            raise ValueError("chunk_size_threshold must be within 0…1")
        self.robot = robot
        self.server = server
        self.task = task
        self.chunk_size_threshold = float(chunk_size_threshold)
        self.aggregate = AGGREGATE_FUNCTIONS[aggregate]
        self.max_polls = int(max_polls)
        self.clock = clock
        features = lerobot_features
        if features is None:
            features = hw_to_dataset_features(robot.observation_features, "observation")
        self.policy_config = RemotePolicyConfig(
            policy_type, pretrained_name_or_path, features, actions_per_chunk, device
        )
        opts = [
            ("grpc.max_receive_message_length", MAX_MESSAGE_BYTES),
            ("grpc.max_send_message_length", MAX_MESSAGE_BYTES),
            # its own connection, as a RobotClient in its own process has (gRPC would share
            # one between the channels of a process, and a server keys sessions by connection)
            ("grpc.use_local_subchannel_pool", 1),
        ]
        self.channel = grpc.insecure_channel(server, options=opts)
        self.stub = pb_grpc.AsyncInferenceStub(self.channel)
        self.queue: list[TimedAction] = []
        self.latest_action = -1
        self.action_chunk_size = -1
        self.must_go = True
        self.actions_executed = 0
        self.observations_sent = 0
        self.chunks_received = 0

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        """Connect the robot (unless it is), then ``Ready`` and ``SendPolicyInstructions``;
        the server's refusal raises its ``grpc.RpcError``."""
        if not self.robot.is_connected:
            self.robot.connect()
        self.stub.Ready(pb.Empty())
        self.stub.SendPolicyInstructions(pb.PolicySetup(data=dumps(self.policy_config)))

    def stop(self) -> None:
        """Disconnect the robot and close the channel (as LeRobot's ``stop``)."""
        self.robot.disconnect()
        self.channel.close()

    # ------------------------------------------------------------------ the loop
    def step(self) -> dict[str, float] | None:
        """One control step (see the module docstring); the action dict executed, or None
        when the queue was empty. A server error raises its ``grpc.RpcError``."""
        performed = self._execute() if self.queue else None
        if self._ready_to_send():
            self._send_observation()
            self._receive()
        return performed

    def run(self, steps: int) -> int:
        """``steps`` control steps; the number of actions they executed."""
        before = self.actions_executed
        for _ in range(steps):
            self.step()
        return self.actions_executed - before

    # ------------------------------------------------------------------ the parts
    def _execute(self) -> dict[str, float]:
        timed = self.queue.pop(0)
        v = timed.action
        action = {k: float(v[i].item()) for i, k in enumerate(self.robot.action_features)}
        performed = self.robot.send_action(action)
        self.latest_action = int(timed.timestep)
        self.actions_executed += 1
        return performed

    def _ready_to_send(self) -> bool:
        return len(self.queue) / self.action_chunk_size <= self.chunk_size_threshold

    def _send_observation(self) -> None:
        raw = self.robot.get_observation()
        raw["task"] = self.task
        obs = TimedObservation(
            timestamp=self.clock.time(),
            timestep=max(self.latest_action, 0),
            observation=raw,
            must_go=self.must_go and not self.queue,
        )
        self.stub.SendObservations(split(dumps(obs), pb.Observation))
        self.observations_sent += 1
        if obs.must_go:
            self.must_go = False

    def _receive(self) -> None:
        for _ in range(max(self.max_polls, 1)):
            reply = self.stub.GetActions(pb.Empty())
            if reply.data:
                break
        else:
            return
        actions = loads(reply.data, what="the actions")
        self.action_chunk_size = max(self.action_chunk_size, len(actions))
        self._aggregate(actions)
        self.chunks_received += 1
        self.must_go = True

    def _aggregate(self, incoming: list[TimedAction]) -> None:
        current = {int(a.timestep): a.action for a in self.queue}
        out = []
        for new in incoming:
            t = int(new.timestep)
            if t <= self.latest_action:
                continue
            if t not in current:
                out.append(new)
                continue
            out.append(TimedAction(new.timestamp, t, self.aggregate(current[t], new.action)))
        self.queue = out


__all__ = ["AGGREGATE_FUNCTIONS", "LeRobotClient", "hw_to_dataset_features"]
