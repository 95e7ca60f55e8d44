"""The wire payloads the real lerobot 0.6.1 sends (tests/fixtures/lerobot_wire/, captured by
tests/interop/make_wire_fixtures.py): LeRobot's RobotClient's ``RemotePolicyConfig`` and
``TimedObservation`` for a bimanual robot, and its PolicyServer's ``list[TimedAction]`` answer.
patchmon's restricted unpickler must read each one, and patchmon's own pickle of what it read
must reference the same LeRobot classes and read back to the same fields."""

from __future__ import annotations

import hashlib
import io
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from patchmon.joint import JointLayout
from policies.lerobot import wire

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures" / "lerobot_wire"
CAMERAS = ("top", "wrist_left", "wrist_right")


class _Recording(wire.RestrictedUnpickler):
    """The restricted unpickler, noting every (module, name) a payload references."""

    def __init__(self, data: bytes) -> None:
        super().__init__(io.BytesIO(data))
        self.refs: set[tuple[str, str]] = set()

    def find_class(self, module: str, name: str):
        self.refs.add((module, name))
        return super().find_class(module, name)


def _load(data: bytes) -> tuple[object, set[tuple[str, str]]]:
    u = _Recording(data)
    return u.load(), u.refs


def _classes(refs: set[tuple[str, str]]) -> set[tuple[str, str]]:
    return {r for r in refs if r[0] == wire.HELPERS_MODULE}


@pytest.fixture(scope="module")
def manifest() -> dict:
    return json.loads((FIXTURES / "manifest.json").read_text())


def _bytes(name: str) -> bytes:
    return (FIXTURES / name).read_bytes()


def test_the_fixtures_are_the_ones_the_manifest_describes(manifest):
    assert manifest["lerobot"] == "0.6.1"
    for name, meta in manifest["files"].items():
        data = _bytes(name)
        assert len(data) == meta["bytes"], name
        assert hashlib.sha256(data).hexdigest() == meta["sha256"], name


def test_remote_policy_config_from_lerobots_robot_client(manifest):
    cfg, refs = _load(_bytes("remote_policy_config.pkl"))
    assert isinstance(cfg, wire.RemotePolicyConfig)
    assert _classes(refs) == {(wire.HELPERS_MODULE, "RemotePolicyConfig")}
    assert cfg.extra == {}  # lerobot 0.6.1 sends no field patchmon does not know
    assert cfg.policy_type == "act"
    assert cfg.actions_per_chunk == manifest["actions_per_chunk"]
    assert cfg.device == "cpu"
    assert cfg.rename_map == {}
    feats = cfg.lerobot_features
    state = feats[wire.OBS_STATE]
    assert list(state["names"]) == list(JointLayout.bimanual().names) == manifest["state_names"]
    assert tuple(state["shape"]) == (14,)
    for cam in CAMERAS:
        f = feats[f"{wire.OBS_IMAGES}.{cam}"]
        assert f["dtype"] == "image"
        assert list(f["shape"]) == manifest["cameras"][cam]
    assert set(feats) == {wire.OBS_STATE, *(f"{wire.OBS_IMAGES}.{c}" for c in CAMERAS)}

    again, again_refs = _load(wire.dumps(cfg))
    assert _classes(again_refs) == _classes(refs)
    assert again == cfg


def test_timed_observation_from_lerobots_robot_client(manifest):
    obs, refs = _load(_bytes("timed_observation.pkl"))
    assert isinstance(obs, wire.TimedObservation)
    assert _classes(refs) == {(wire.HELPERS_MODULE, "TimedObservation")}
    assert obs.extra == {}
    assert obs.get_timestep() == manifest["observation_timestep"]
    assert obs.must_go is True
    raw = obs.observation
    assert raw["task"] == manifest["task"]
    names = manifest["state_names"]
    assert all(isinstance(raw[n], float) and np.isfinite(raw[n]) for n in names)
    for cam in CAMERAS:
        img = raw[cam]
        assert isinstance(img, np.ndarray) and img.dtype == np.uint8
        assert list(img.shape) == manifest["cameras"][cam]
    assert set(raw) == {*names, *CAMERAS, "task"}
    # the raw state is what JointLayout reads back into our arms
    qs = JointLayout.bimanual().state_from_raw(raw)
    np.testing.assert_array_equal(qs["left"], [raw[n] for n in names[:7]])
    np.testing.assert_array_equal(qs["right"], [raw[n] for n in names[7:]])

    again, again_refs = _load(wire.dumps(obs))
    assert _classes(again_refs) == _classes(refs)
    assert (again.timestamp, again.timestep, again.must_go) == (
        obs.timestamp,
        obs.timestep,
        obs.must_go,
    )
    assert set(again.observation) == set(raw)
    for k, v in raw.items():
        if isinstance(v, np.ndarray):
            np.testing.assert_array_equal(again.observation[k], v)
        else:
            assert again.observation[k] == v


def test_timed_actions_from_lerobots_policy_server(manifest):
    chunk, refs = _load(_bytes("timed_actions.pkl"))
    assert _classes(refs) == {(wire.HELPERS_MODULE, "TimedAction")}
    assert isinstance(chunk, list) and len(chunk) == manifest["actions_per_chunk"]
    assert all(isinstance(a, wire.TimedAction) and a.extra == {} for a in chunk)
    assert [a.timestep for a in chunk] == manifest["chunk_timesteps"]
    assert all(isinstance(a.action, torch.Tensor) and a.action.shape == (14,) for a in chunk)
    t0, rows = wire.action_rows(chunk, dim=14)
    assert t0 == manifest["observation_timestep"]
    assert rows.shape == (manifest["actions_per_chunk"], 14) and np.all(np.isfinite(rows))
    per_arm = JointLayout.bimanual().from_policy(rows)
    np.testing.assert_array_equal(per_arm["left"], rows[:, :7])
    np.testing.assert_array_equal(per_arm["right"], rows[:, 7:])
    with pytest.raises(wire.RemotePolicyError):
        wire.action_rows(chunk, dim=7)  # a one-arm reader of a 14-value chunk is refused

    again, again_refs = _load(wire.dumps(chunk))
    assert _classes(again_refs) == _classes(refs)
    t0b, rows_b = wire.action_rows(again, dim=14)
    assert t0b == t0
    np.testing.assert_array_equal(rows_b, rows)
    assert [a.timestamp for a in again] == [a.timestamp for a in chunk]


def test_the_tiny_acts_config_declares_the_bimanual_features(manifest):
    cfg = json.loads(_bytes("act_config.json"))
    assert cfg["type"] == "act"
    inputs, outputs = cfg["input_features"], cfg["output_features"]
    assert inputs[wire.OBS_STATE] == {"type": "STATE", "shape": [14]}
    assert outputs["action"] == {"type": "ACTION", "shape": [14]}
    for cam in CAMERAS:
        h, w, c = manifest["cameras"][cam]
        assert inputs[f"{wire.OBS_IMAGES}.{cam}"] == {"type": "VISUAL", "shape": [c, h, w]}
    assert cfg["chunk_size"] == manifest["actions_per_chunk"]
