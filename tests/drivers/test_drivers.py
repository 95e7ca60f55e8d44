"""Drivers as device layers: the registry, connection state, action checks, and the simulated
world's seams (policies above it, ground truth beside the frame). Real MuJoCo throughout."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from drivers.base import (
    DRIVERS,
    ActionError,
    Cell,
    DriverConfig,
    known_drivers,
    make_config,
    make_driver,
)
from drivers.sim.config_sim_cell import SimCellConfig
from drivers.sim.dataset import DatasetSizes
from drivers.sim.episode import (
    EpisodeConfig,
    make_policies,
    policy_phases,
    run_episode,
)
from drivers.sim.sim_cell import SimCell
from patchmon.contracts import ARMS, Frame, FrameTruth
from patchmon.errors import ConfigError, DriverError, NotConnectedError
from patchmon.policy import ChunkPolicy, PolicyError

SHORT = {"seconds": 0.2, "render": False}


def _compare_module():
    path = Path(__file__).with_name("compare_episodes.py")
    spec = importlib.util.spec_from_file_location("compare_episodes", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


# --------------------------------------------------------------------------- registry


def test_registry_knows_sim_and_replay():
    assert {"sim", "replay"} <= set(known_drivers())
    cell = make_driver("sim", scenario="C2", seed=4, **SHORT)
    assert isinstance(cell, SimCell) and not cell.is_connected
    assert isinstance(cell.config, SimCellConfig) and cell.config.scenario == "C2"
    assert cell.name == "sim" and DRIVERS["sim"].config is SimCellConfig
    assert make_config("replay", path="x.mcap").type == "replay"


def test_unknown_driver_lists_the_known_ones():
    with pytest.raises(
        ConfigError, match=r"unknown driver 'piper9'; known drivers: piper, replay, sim"
    ):
        make_driver("piper9")


def test_unknown_setting_lists_the_driver_settings():
    with pytest.raises(ConfigError, match=r"driver 'sim' has no setting\(s\) speed;.*scenario"):
        make_driver("sim", speed=2)
    with pytest.raises(ConfigError, match="needs path="):
        make_driver("replay")
    with pytest.raises(ConfigError, match="a driver name"):
        make_driver(42)


def test_an_episode_config_is_a_sim_config_and_overrides_keep_its_class():
    cell = make_driver(EpisodeConfig(seed=2, **SHORT), seed=5)
    assert isinstance(cell, SimCell) and type(cell.config) is EpisodeConfig
    assert cell.config.seed == 5 and cell.config.replan_every == 10


def test_config_fields_are_the_recorded_episode_settings():
    """``asdict(EpisodeConfig)`` is written into every recording and manifest: its keys and
    their order must not change (the benchmark dataset is compared against them)."""
    from dataclasses import asdict

    assert list(asdict(EpisodeConfig())) == [
        "task",
        "scenario",
        "seed",
        "seconds",
        "appearance",
        "target_arm",
        "variant",
        "render",
        "cell_path",
        "replan_every",
        "n_samples",
        "policy",
    ]


def test_negative_dataset_sizes_are_config_errors():
    with pytest.raises(ConfigError, match="train must be a whole number of episodes ≥ 0, got -1"):
        DatasetSizes(train=-1)
    with pytest.raises(ConfigError, match="seconds must be a positive"):
        DatasetSizes(seconds=0)
    assert DatasetSizes(train=0).train == 0


# --------------------------------------------------------------------------- connection


def test_read_and_send_need_a_connection():
    cell = make_driver("sim", **SHORT)
    hold = {arm: np.zeros(7) for arm in ARMS}
    with pytest.raises(NotConnectedError, match=r"read\(\) on the sim driver before connect"):
        cell.read()
    with pytest.raises(NotConnectedError, match=r"send\(\) on the sim driver before connect"):
        cell.send(hold)
    with pytest.raises(NotConnectedError, match="before connect"):
        cell.truth({})
    with cell:
        assert cell.is_connected
        obs = cell.read()
        assert obs.seq == 0 and obs.top is None
        with pytest.raises(DriverError, match="already connected"):
            cell.connect()
    assert not cell.is_connected
    with pytest.raises(NotConnectedError, match="after disconnect"):
        cell.read()
    with pytest.raises(NotConnectedError, match="after disconnect"):
        cell.send(hold)
    cell.disconnect()  # idempotent
    cell.disconnect()
    assert issubclass(NotConnectedError, DriverError)


def test_never_connected_disconnect_is_a_no_op():
    make_driver("sim", **SHORT).disconnect()


def test_reconnecting_starts_the_episode_over():
    cell = make_driver("sim", seed=8, **SHORT)
    with cell:
        q0 = cell.read().arms["left"].q
        cell.send({arm: cell.read().arms[arm].q + 0.05 for arm in ARMS})
        assert cell.read().seq == 1
    with cell:
        obs = cell.read()
        assert obs.seq == 0 and obs.t == 0.0
        np.testing.assert_array_equal(obs.arms["left"].q, q0)


# --------------------------------------------------------------------------- send checks


@pytest.fixture(scope="module")
def sim():
    with make_driver("sim", seed=1, seconds=1.0, render=False) as cell:
        yield cell


@pytest.mark.parametrize(
    ("bad", "message"),
    [
        ({"left": np.full(7, np.nan)}, "not finite"),
        ({"left": np.array([0, 0, 0, np.inf, 0, 0, 0])}, "not finite"),
        ({"left": np.zeros(6)}, r"shape \(7,\)"),
        ({"left": np.zeros((1, 7))}, r"shape \(7,\)"),
        ({"left": ["a"] * 7}, "not numeric"),
    ],
)
def test_bad_actions_never_reach_an_arm(sim, bad, message):
    obs = sim.read()
    actions = {arm: obs.arms[arm].q.copy() for arm in ARMS}
    actions.update(bad)
    ctrl = sim.world.data.ctrl.copy()
    with pytest.raises(ActionError, match=message):
        sim.send(actions)
    np.testing.assert_array_equal(sim.world.data.ctrl, ctrl)  # nothing was commanded
    assert sim.read().seq == obs.seq  # and no time passed


def test_every_arm_needs_an_action(sim):
    q = sim.read().arms["left"].q
    with pytest.raises(ActionError, match="no action for right.*hold"):
        sim.send({"left": q})
    with pytest.raises(ActionError, match="unknown arm"):
        sim.send({"left": q, "right": q, "middle": q})
    with pytest.raises(ActionError, match="mapping"):
        sim.send([q, q])
    assert issubclass(ActionError, DriverError) and issubclass(ActionError, ValueError)


# --------------------------------------------------------------------------- the seams


def test_policies_live_above_the_cell():
    cfg = EpisodeConfig(scenario="C2", seed=5, **SHORT)
    with SimCell(cfg) as cell:
        policies = make_policies(cell)
        assert set(policies) == set(ARMS)
        assert all(isinstance(p, ChunkPolicy) for p in policies.values())
        obs = cell.read()
        ctx = {arm: policies[arm].step(obs.arms[arm]) for arm in ARMS}
        cell.prepare_scenario(policies)
        truth = cell.truth(ctx, policy_phases(policies))
        assert isinstance(truth, FrameTruth) and truth.arms["left"].phase == "approach"

        def holds_a_policy(obj) -> bool:
            values = list(vars(obj).values())
            for v in list(values):
                if isinstance(v, dict):
                    values += list(v.values())
            return any(isinstance(v, ChunkPolicy) for v in values)

        assert not holds_a_policy(cell), "the cell must not own a policy"
        assert not holds_a_policy(cell.scenario), "nor may its scenario keep one"
        assert not hasattr(cell, "policies")


def test_truth_travels_beside_the_frame_never_inside():
    seen: list[tuple[Frame, FrameTruth]] = []
    cfg = EpisodeConfig(scenario="C4", seed=14, target_arm="left", **SHORT)
    run_episode(cfg, lambda f, t: seen.append((f, t)))
    assert len(seen) == 6
    for frame, truth in seen:
        assert isinstance(truth, FrameTruth)
        assert not any(isinstance(v, FrameTruth) for v in vars(frame).values())
        assert not hasattr(frame, "truth")


def test_scripted_policy_errors_say_what_to_call_first():
    with SimCell(EpisodeConfig(task="cup_rack", **SHORT)) as cell:
        from drivers.sim.policies import ScriptedChunkPolicy

        task = cell.tasks["left"]
        pol = ScriptedChunkPolicy("left", task.policy_id, task.segments, cell.kins["left"])
        with pytest.raises(PolicyError, match="before reset"):
            pol.step(cell.read().arms["left"])
        pol.reset(cell.read().arms["left"])
        with pytest.raises(PolicyError, match="no context yet"):
            pol.context()


def test_two_runs_of_one_config_are_identical_with_images():
    """Same config → the same episode, every field of every frame (images, q, τ, effort,
    contexts with samples, truth) and the outcome."""
    cmp = _compare_module()
    cfg = EpisodeConfig(scenario="C3", seed=31, target_arm="right", seconds=1.0)

    def record() -> dict:
        out: dict = {}

        def sink(frame, truth) -> None:
            for k, v in cmp.frame_record(frame, truth).items():
                out[f"{frame.seq}/{k}"] = v

        result = run_episode(cfg, sink)
        assert result.n_frames == 30
        out["success"] = np.asarray(sorted(result.success.items()))
        return out

    a, b = record(), record()
    assert a["0/frame.top"].shape[2] == 3 and a["0/frame.top"].any()
    assert cmp.compare_dicts(a, b) == []
    b["29/frame.arms.left.q"] = b["29/frame.arms.left.q"] + 1e-12
    assert cmp.compare_dicts(a, b) == ["29/frame.arms.left.q: values differ"]


def test_cell_is_the_abstract_base():
    assert issubclass(SimCell, Cell) and issubclass(SimCellConfig, DriverConfig)
    with pytest.raises(TypeError):
        Cell(DriverConfig())  # abstract
