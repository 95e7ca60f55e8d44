"""The LeRobot wire format: our pickles read as LeRobot's classes by a plain ``pickle`` (in a
subprocess with stand-in ``lerobot.async_inference.helpers`` dataclasses of the pinned commit's
shape — LeRobot itself is not installed here), LeRobot-style pickles (torch tensors sharing one
storage, as ``list(chunk_tensor)`` gives) read by our restricted unpickler, and malicious
pickles refused without running anything."""

from __future__ import annotations

import os
import pickle
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch

from policies.lerobot import services_pb2 as pb
from policies.lerobot import wire

ROOT = Path(__file__).resolve().parents[2]

FAKE_HELPERS = textwrap.dedent(
    """
    # stand-in for lerobot.async_inference.helpers at the pinned commit: same class names and
    # fields (torch and lerobot's other imports left out)
    from dataclasses import dataclass, field
    from typing import Any

    @dataclass
    class TimedData:
        timestamp: float
        timestep: int

    @dataclass
    class TimedAction(TimedData):
        action: Any
        server_send_timestamp: float | None = None

    @dataclass
    class TimedObservation(TimedData):
        observation: dict
        must_go: bool = False
        client_send_timestamp: float | None = None

    @dataclass
    class RemotePolicyConfig:
        policy_type: str | None
        pretrained_name_or_path: str | None
        lerobot_features: dict
        actions_per_chunk: int | None
        device: str | None = "cpu"
        rename_map: dict = field(default_factory=dict)
    """
)


@pytest.fixture(scope="module")
def fake_lerobot(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("fake_lerobot")
    pkg = root / "lerobot" / "async_inference"
    pkg.mkdir(parents=True)
    (root / "lerobot" / "__init__.py").write_text("")
    (pkg / "__init__.py").write_text("")
    (pkg / "helpers.py").write_text(FAKE_HELPERS)
    return root


def _run(fake: Path, code: str, stdin: bytes = b"") -> bytes:
    env = {**os.environ, "PYTHONPATH": str(fake)}
    r = subprocess.run(
        [sys.executable, "-c", code], input=stdin, capture_output=True, env=env, cwd=fake
    )
    assert r.returncode == 0, r.stderr.decode()[-2000:]
    return r.stdout


def test_our_pickles_load_as_lerobots_classes_in_a_plain_pickle(fake_lerobot):
    img = np.arange(4 * 5 * 3, dtype=np.uint8).reshape(4, 5, 3)
    obs = wire.TimedObservation(
        12.5, 7, {"joint_1.pos": 0.25, "top": img, "task": "fold"}, must_go=True
    )
    cfg = wire.RemotePolicyConfig("act", "user/ckpt", {"observation.state": {"shape": (7,)}}, 100)
    code = textwrap.dedent(
        """
        import pickle, sys
        from lerobot.async_inference.helpers import TimedObservation, RemotePolicyConfig
        obs, cfg = pickle.loads(sys.stdin.buffer.read())
        assert type(obs) is TimedObservation and type(cfg) is RemotePolicyConfig
        assert obs.timestep == 7 and obs.must_go is True and obs.timestamp == 12.5
        assert obs.client_send_timestamp is None  # a newer field: the class default
        assert obs.observation["top"].shape == (4, 5, 3) and obs.observation["top"][3, 4, 2] == 59
        assert cfg.policy_type == "act" and cfg.actions_per_chunk == 100 and cfg.device == "cpu"
        assert cfg.rename_map == {}
        print("ok")
        """
    )
    assert _run(fake_lerobot, code, wire.dumps((obs, cfg))).strip() == b"ok"


def test_a_lerobot_servers_chunk_reads_through_the_allowlist(fake_lerobot):
    code = textwrap.dedent(
        """
        import pickle, sys, time, torch
        from lerobot.async_inference.helpers import TimedAction
        chunk = torch.arange(5 * 7, dtype=torch.float32).reshape(5, 7) / 10
        acts = [TimedAction(time.time() + i / 30, 40 + i, a) for i, a in enumerate(chunk)]
        acts[0].server_send_timestamp = 1.0
        sys.stdout.buffer.write(pickle.dumps(acts))
        """
    )
    data = _run(fake_lerobot, code)
    actions = wire.loads(data)
    assert all(type(a) is wire.TimedAction for a in actions)
    assert actions[0].extra == {"server_send_timestamp": 1.0}  # newer fields are kept aside
    t0, rows = wire.action_rows(actions, dim=7)
    assert t0 == 40
    assert np.allclose(rows, np.arange(35).reshape(5, 7) / 10)


def test_round_trip_of_our_pickler_and_our_unpickler():
    img = np.random.default_rng(0).integers(0, 255, (6, 8, 3), dtype=np.uint8)
    obs = wire.TimedObservation(1.0, 3, {"joint_1.pos": 0.5, "wrist": img}, must_go=True)
    back = wire.loads(wire.dumps(obs))
    assert type(back) is wire.TimedObservation and back.timestep == 3 and back.must_go
    assert np.array_equal(back.observation["wrist"], img)
    acts = [wire.TimedAction(0.0, 9 + i, r) for i, r in enumerate(torch.ones(3, 7) * 0.5)]
    t0, rows = wire.action_rows(wire.loads(wire.dumps(acts)), dim=7)
    assert t0 == 9 and rows.shape == (3, 7) and np.allclose(rows, 0.5)


class _Evil:
    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


@pytest.mark.parametrize(
    "payload",
    ["os.system", "eval", "nested", "persistent"],
)
def test_a_malicious_pickle_is_refused_and_nothing_runs(tmp_path, payload):
    marker = tmp_path / "pwned"
    if payload == "os.system":
        data = pickle.dumps(_Evil(marker))
    elif payload == "eval":
        data = b"cbuiltins\neval\n(Vopen('" + str(marker).encode() + b"','w')\ntR."
    elif payload == "nested":  # hidden inside an allowed TimedAction's action field
        data = wire.dumps([wire.TimedAction(0.0, 0, _Evil(marker))])
    else:
        data = b"\x80\x04P0\n."  # PERSID
    with pytest.raises(wire.UnsafePayloadError, match="never loads|persistent id|refused"):
        wire.loads(data, what="the chunk")
    assert not marker.exists()


def test_a_subclassed_numpy_array_is_refused():
    data = pickle.dumps(np.ma.masked_array([1.0, 2.0]))
    with pytest.raises(wire.UnsafePayloadError):
        wire.loads(data)


@pytest.mark.parametrize(
    "actions, match",
    [
        ([], "empty"),
        ({"a": 1}, "not a non-empty list"),
        ([wire.TimedAction(0, 0, torch.zeros(6))], "6 values; this arm takes 7"),
        (
            [wire.TimedAction(0, 0, torch.zeros(7)), wire.TimedAction(0, 2, torch.zeros(7))],
            "not consecutive",
        ),  # noqa: E501
        ([wire.TimedAction(0, 0, torch.full((7,), float("nan")))], "non-finite"),
        ([1.0], "element 0"),
    ],
)
def test_unusable_chunks_say_what_is_wrong(actions, match):
    with pytest.raises(wire.RemotePolicyError, match=match):
        wire.action_rows(actions, dim=7)


def test_a_garbage_payload_is_a_clear_error():
    with pytest.raises(wire.RemotePolicyError, match="not a readable LeRobot pickle"):
        wire.loads(b"this is not a pickle", what="the chunk")


def test_split_and_join_cut_like_lerobot():
    data = bytes(range(256)) * 10
    pieces = list(wire.split(data, pb.Observation, chunk=1000))
    states = [p.transfer_state for p in pieces]
    assert states == [pb.TRANSFER_BEGIN, pb.TRANSFER_MIDDLE, pb.TRANSFER_END]
    assert wire.join(iter(pieces)) == data
    one = list(wire.split(b"abc", pb.Observation))
    assert [p.transfer_state for p in one] == [pb.TRANSFER_END]  # one piece alone is END
    assert wire.join(iter(pieces[:2])) is None
    with pytest.raises(wire.RemotePolicyError, match="exceeds"):
        wire.join(iter(pieces), limit=1500)


def test_the_proto_matches_lerobots_names_and_field_numbers():
    svc = pb.DESCRIPTOR.services_by_name["AsyncInference"]
    assert svc.full_name == "transport.AsyncInference"
    methods = {m.name: (m.input_type.name, m.output_type.name) for m in svc.methods}
    assert methods == {
        "SendObservations": ("Observation", "Empty"),
        "GetActions": ("Empty", "Actions"),
        "SendPolicyInstructions": ("PolicySetup", "Empty"),
        "Ready": ("Empty", "Empty"),
    }
    assert svc.methods_by_name["SendObservations"].client_streaming
    obs = pb.Observation.DESCRIPTOR.fields_by_name
    assert (obs["transfer_state"].number, obs["data"].number) == (1, 2)
    assert pb.Actions.DESCRIPTOR.fields_by_name["data"].number == 1
    assert pb.PolicySetup.DESCRIPTOR.fields_by_name["data"].number == 1
    # the bytes on the wire: field 1 varint 3 (END), field 2 length-delimited
    assert pb.Observation(transfer_state=pb.TRANSFER_END, data=b"hi").SerializeToString() == (
        b"\x08\x03\x12\x02hi"
    )
