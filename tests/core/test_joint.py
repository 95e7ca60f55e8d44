"""patchmon.joint: a policy's vector layout (units, index order, names, errors) and the hub that
plays one joint planner's chunks as one chunk policy per arm (what holding one arm means)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from drivers.base import Observation
from patchmon.cell import DEFAULT_CELL, load_cell
from patchmon.contracts import ARMS, ArmState
from patchmon.dataset import Dataset
from patchmon.errors import ConfigError
from patchmon.joint import (
    ArmPart,
    JointLayout,
    JointPlanner,
    JointPolicy,
    ObservesCell,
    bimanual_names,
    find_arm,
    layout_from_cell,
)
from patchmon.lerobot_dataset import import_lerobot
from patchmon.policy import ChunkPolicy, PolicyError, observe_images
from patchmon.recording import RecordingReader
from policies.lerobot.config import remote_policies_from_cell_toml
from policies.lerobot.proxy_source import ProxySource

LEROBOT_FIXTURES = Path(__file__).resolve().parents[1] / "fixtures" / "lerobot"

# ----------------------------------------------------------------------------- layouts


def _q(base: float) -> np.ndarray:
    return base + np.arange(7) / 10.0


def test_bimanual_names_are_lerobots_bi_names_arm_by_arm():
    names = bimanual_names()
    assert names[0] == "left_joint_1.pos" and names[6] == "left_gripper.pos"
    assert names[7] == "right_joint_1.pos" and names[-1] == "right_gripper.pos"
    lay = JointLayout.bimanual()
    assert lay.dim == 14 and lay.arms == ARMS
    assert lay.parts["right"].indices == tuple(range(7, 14))
    assert lay.cameras == {"top": "top", "wrist_left": "wrist_left", "wrist_right": "wrist_right"}


def test_units_deg_and_mm_convert_both_ways():
    lay = JointLayout.bimanual(joint_unit="deg", gripper_unit="mm")
    qs = {"left": _q(0.0), "right": _q(1.0)}
    v = lay.to_policy(qs)
    assert v.shape == (14,)
    assert v[1] == pytest.approx(math.degrees(0.1))
    assert v[6] == pytest.approx(600.0)  # the left gripper, 0.6 m → mm
    assert v[13] == pytest.approx(1600.0)
    back = lay.from_policy(v)
    assert set(back) == set(ARMS)
    for arm in ARMS:
        assert np.allclose(back[arm], qs[arm])
    # chunks (n, D) convert row by row
    chunk = np.stack([v, 2 * v])
    arms = lay.from_policy(chunk)
    assert arms["right"].shape == (2, 7) and np.allclose(arms["right"][1], 2 * qs["right"])


def test_a_custom_index_order_and_names_found_by_prefix_in_any_order():
    # the right arm first, its gripper before its joints; the left arm's joints reversed
    names = (
        ["right_gripper.pos"]
        + [f"right_joint_{i}.pos" for i in range(1, 7)]
        + [f"left_joint_{i}.pos" for i in range(6, 0, -1)]
        + ["left_gripper.pos"]
    )
    lay = JointLayout.bimanual(names)
    assert lay.parts["right"].indices == (1, 2, 3, 4, 5, 6, 0)
    assert lay.parts["left"].indices == (12, 11, 10, 9, 8, 7, 13)
    qs = {"left": _q(0.0), "right": _q(1.0)}
    raw = lay.raw_state(qs)
    assert raw["right_gripper.pos"] == pytest.approx(1.6)
    assert raw["left_joint_6.pos"] == pytest.approx(0.5)
    back = lay.state_from_raw(raw)
    assert np.allclose(back["left"], qs["left"]) and np.allclose(back["right"], qs["right"])
    # the same order given explicitly by index, and by name
    by_idx = JointLayout.from_mapping(
        {"state_names": names, "arms": {"left": list(lay.parts["left"].indices),
                                        "right": [1, 2, 3, 4, 5, 6, 0]}}
    )  # fmt: skip
    by_name = JointLayout.from_mapping(
        {"state_names": names, "arms": {a: [names[i] for i in lay.parts[a].indices] for a in ARMS}}
    )
    assert by_idx.parts == lay.parts == by_name.parts
    # other spellings of LeRobot's motors
    alt = [f"left_joint{i}" for i in range(1, 8)]
    assert find_arm(alt, "left") == tuple(range(7))


def test_a_one_arm_policy_found_by_prefix_drives_only_that_arm():
    names = [f"right_joint_{i}.pos" for i in range(1, 7)] + ["right_gripper.pos"]
    lay = JointLayout.from_mapping({"state_names": names})
    assert lay.arms == ("right",) and lay.dim == 7
    assert lay.cameras == {"top": "top", "wrist_right": "wrist_right"}
    single = JointLayout.single("left", cameras={"top": "cam_high", "wrist_left": "cam_left"})
    assert single.names[0] == "joint_1.pos" and single.cameras["wrist_left"] == "cam_left"
    assert JointLayout.single("left").cameras == {"top": "top", "wrist_left": "wrist"}


def test_explicit_arms_keep_the_default_cameras_unless_named():
    names = list(bimanual_names())
    lay = JointLayout.from_mapping(
        {"state_names": names, "arms": {"left": list(range(7)), "right": list(range(7, 14))}}
    )
    assert lay.cameras == {"top": "top", "wrist_left": "wrist_left", "wrist_right": "wrist_right"}
    none = JointLayout.from_mapping(
        {"state_names": names, "arms": {"left": list(range(7)), "right": list(range(7, 14))},
         "cameras": {}}
    )  # fmt: skip
    assert none.cameras == {}


@pytest.mark.parametrize(
    "table, match",
    [
        ({"state_names": ["a"] * 14}, "repeated: a"),
        ({"joint_unit": "grad"}, "joint_unit must be one of"),
        ({"gripper_unit": "in"}, "gripper_unit must be one of"),
        ({"state_names": [f"j{i}" for i in range(14)]}, "cannot find the left arm's joint_1"),
        (
            {"state_names": list(bimanual_names()) + ["left_joint1"]},
            "several match left_joint_1.pos",
        ),
        ({"state_names": list(bimanual_names()), "arms": {"left": [0, 1]}}, "needs 7 values"),
        (
            {"state_names": list(bimanual_names()), "arms": {"left": list(range(6)) + [20]}},
            "index 20 is outside the policy's 14 values",
        ),
        (
            {"state_names": list(bimanual_names()),
             "arms": {"left": list(range(7)), "right": list(range(6, 13))}},
            "value 6 \\(left_gripper.pos\\) is given to both the left and the right arm",
        ),
        (
            {"state_names": list(bimanual_names()), "arms": {"middle": list(range(7))}},
            "'middle' is no arm of the cell",
        ),
        (
            {"state_names": list(bimanual_names()),
             "arms": {"left": ["left_joint_1.pos"] * 6 + ["left_elbow"]}},
            "names \\['left_elbow'\\], not in state_names",
        ),
        ({"arms": {"left": list(range(7))}}, "give state_names with arms"),
        ({"cameras": {"top": "x", "wrist_left": "x"}}, "same policy camera key"),
    ],
    ids=[
        "repeated", "joint-unit", "gripper-unit", "no-names", "several", "short-arm",
        "out-of-range", "overlap", "no-such-arm", "unknown-name", "arms-without-names",
        "camera-twice",
    ],
)  # fmt: skip
def test_bad_layouts_are_config_errors_that_name_what_is_wrong(table, match):
    with pytest.raises(ConfigError, match=match) as err:
        JointLayout.from_mapping(table, where="[policy.both]")
    assert str(err.value).startswith("[policy.both]: ")


def test_vectors_and_observations_of_the_wrong_size_are_named():
    lay = JointLayout.bimanual()
    with pytest.raises(ConfigError, match="has 7 values; its layout has 14"):
        lay.from_policy(np.zeros(7))
    with pytest.raises(ConfigError, match="no values for the right arm"):
        lay.to_policy({"left": np.zeros(7)})
    with pytest.raises(ConfigError, match="have 6 entries, not 7"):
        lay.to_policy({"left": np.zeros(6), "right": np.zeros(7)})
    raw = lay.raw_state({"left": np.zeros(7), "right": np.zeros(7)})
    del raw["right_gripper.pos"]
    with pytest.raises(ConfigError, match="lacks 1 of the policy's 14 state values: right_grip"):
        lay.state_from_raw(raw)
    raw["right_gripper.pos"] = "open"
    with pytest.raises(ConfigError, match="right_gripper.pos are not numbers"):
        lay.state_from_raw(raw)
    with pytest.raises(ConfigError, match="one-arm policy has 7 state values"):
        JointLayout.single("left", bimanual_names())
    with pytest.raises(ConfigError, match="drives no arm"):
        JointLayout(("a",), {})
    assert JointLayout(tuple(bimanual_names()), {"left": ArmPart("left", tuple(range(7)))}).dim


# ----------------------------------------------------------------------------- the cell file

BI = list(bimanual_names())
SWAPPED = f"""
[policy.both]
server = "127.0.0.1:8080"
pretrained_name_or_path = "/models/bi_act"
timeout_s = 2.0
state_names = {BI!r}
arms = {{ left = {BI[7:]!r}, right = {BI[:7]!r} }}
joint_unit = "deg"
gripper_unit = "mm"
cameras = {{ top = "top", wrist_left = "wrist_right", wrist_right = "wrist_left" }}
"""
"""A [policy.both] table whose every layout key differs from the defaults (the arms and the
wrist cameras swapped, degrees and millimetres), beside the client's own options."""


def _cell_file(tmp_path: Path, extra: str) -> Path:
    path = tmp_path / "cell.toml"
    path.write_text(DEFAULT_CELL.read_text() + "\n" + extra)
    return path


def test_one_policy_both_table_gives_the_client_the_proxy_and_the_import_one_layout(tmp_path):
    cf = _cell_file(tmp_path, SWAPPED)
    client = remote_policies_from_cell_toml(cf)["both"].layout
    assert client.parts["left"].indices == tuple(range(7, 14))
    assert (client.joint_unit, client.gripper_unit) == ("deg", "mm")
    assert client.cameras["wrist_left"] == "wrist_right"
    proxy = ProxySource(cell_file=cf)
    proxy.preflight()
    assert proxy.settings.layout == client
    out = tmp_path / "imported"
    import_lerobot(
        LEROBOT_FIXTURES / "v3_images", out, load_cell(cf), cell_file=cf, resize=True, horizon=2
    )
    (rec,) = Dataset.open(out).paths("train")
    assert RecordingReader(rec).meta["layout"] == client.describe()
    assert layout_from_cell(cf) == client


def test_the_layout_of_a_cell_file_reads_only_policy_both_and_its_layout_keys(tmp_path):
    assert layout_from_cell({}) is None
    assert layout_from_cell({"policy": {"left": {"server": "h:1"}}}) is None
    assert layout_from_cell(DEFAULT_CELL) is None
    units = {"server": "h:1", "replan_every": 5, "joint_unit": "deg"}
    lay = layout_from_cell({"policy": {"both": units}})
    assert lay == JointLayout.bimanual(joint_unit="deg")
    mine = BI[7:] + BI[:7]
    assert layout_from_cell({"policy": {"both": {}}}, names=mine).names == tuple(mine)
    given = {"policy": {"both": {"state_names": BI}}}
    assert layout_from_cell(given, names=mine).names == tuple(BI)


@pytest.mark.parametrize(
    "text, match",
    [
        ("policy = 3\n", r"\[policy\] must hold one table per policy"),
        ("[policy]\nboth = 3\n", r"\[policy.both\] must be a table"),
        ("[policy.middle]\narms = {}\n", r"\[policy.middle\] names no arm of the cell"),
        ('[policy.both]\nstate_names = "left_joint_1.pos"\n', "state_names must be a list"),
        ('[policy.both]\njoint_unit = "grad"\n', r"\[policy.both\]: joint_unit must be"),
        ("[policy.both\n", "is not valid TOML"),
    ],
    ids=[
        "policy-not-tables",
        "both-not-a-table",
        "no-such-table",
        "names-a-string",
        "bad-unit",
        "not-toml",
    ],
)
def test_a_bad_policy_both_table_is_a_config_error_naming_the_file(tmp_path, text, match):
    cf = tmp_path / "cell.toml"
    cf.write_text(text)
    with pytest.raises(ConfigError, match=match) as err:
        layout_from_cell(cf)
    assert str(cf) in str(err.value)
    with pytest.raises(ConfigError, match="cannot read the cell file"):
        layout_from_cell(tmp_path / "missing.toml")


# ----------------------------------------------------------------------------- the hub


class Planner:
    """A deterministic joint planner: row k of arm a's plan is a's planned-from q + (k+1)·0.01
    (and the timestep in the last value), so a row tells which plan and which state it came
    from. ``fail``: the timesteps at which planning raises."""

    policy_id = "joint:test"
    arms = ARMS

    def __init__(self, n: int = 20, fail: tuple[int, ...] = ()) -> None:
        self.n = n
        self.fail = set(fail)
        self.calls: list[tuple[int, dict[str, np.ndarray], dict]] = []
        self.resets = 0

    def plan(self, states, images, timestep):
        self.calls.append((timestep, {a: np.array(s.q) for a, s in states.items()}, images))
        if timestep in self.fail:
            self.fail.discard(timestep)
            raise PolicyError(f"planner failed at {timestep}")
        k = np.arange(1, self.n + 1)[:, None] * 0.01
        return {a: np.asarray(states[a].q) + k for a in self.arms}

    def reset(self):
        self.resets += 1


def _state(v: float) -> ArmState:
    return ArmState(np.full(7, v), np.zeros(7), 0.0)


class Cell:
    """Ticks like the executor: an observation handed to every policy, then each running arm's
    view stepped (a held one asked for its context), arm by arm in ARMS order."""

    def __init__(self, hub: JointPolicy) -> None:
        self.hub = hub
        self.q = {"left": 0.0, "right": 10.0}
        self.seq = 0

    def tick(self) -> dict[str, object]:
        self.seq += 1
        arms = {a: _state(self.q[a]) for a in ARMS}
        img = np.zeros((4, 4, 3), np.uint8)
        obs = Observation(self.seq, self.seq / 30, img, {a: img for a in ARMS}, arms)
        observe_images(self.hub.views, obs)
        out = {}
        for arm, view in self.hub.views.items():
            if view.paused:
                out[arm] = view.context()
                continue
            try:
                ctx = view.step(arms[arm])
            except PolicyError as exc:
                out[arm] = exc
                continue
            out[arm] = ctx
            self.q[arm] = float(ctx.chunk[ctx.chunk_step][0])  # the arm follows its row
        return out


def _hub(**kw) -> tuple[JointPolicy, Planner, Cell]:
    planner = Planner(**kw)
    hub = JointPolicy(planner, replan_every=5)
    cell = Cell(hub)
    hub.reset({a: _state(cell.q[a]) for a in ARMS})
    return hub, planner, cell


def test_views_are_chunk_policies_that_observe_the_cell():
    hub, planner, _ = _hub()
    assert isinstance(planner, JointPlanner)
    for arm, view in hub.views.items():
        assert isinstance(view, ChunkPolicy) and isinstance(view, ObservesCell)
        assert view.arm == arm and view.policy_id == "joint:test" and not view.done
    assert planner.resets == 1


def test_both_arms_play_their_rows_of_one_plan_and_replan_on_schedule():
    hub, planner, cell = _hub()
    steps = [cell.tick() for _ in range(12)]
    assert [c[0] for c in planner.calls] == [0, 5, 10]  # one plan per replan_every ticks
    first = steps[0]
    assert np.allclose(first["left"].chunk[0], 0.01) and np.allclose(first["right"].chunk[0], 10.01)
    assert [s["left"].chunk_step for s in steps[:5]] == [0, 1, 2, 3, 4]
    assert [s["right"].chunk_step for s in steps[:6]] == [0, 1, 2, 3, 4, 0]
    # each plan saw both arms where they were: the arms followed their rows 0..4
    _, states, images = planner.calls[1]
    assert states["left"][0] == pytest.approx(0.05) and states["right"][0] == pytest.approx(10.05)
    assert set(images) == {"top", "wrist_left", "wrist_right"}


def test_holding_one_arm_keeps_the_other_playing_and_replanning_with_the_held_state():
    hub, planner, cell = _hub()
    for _ in range(3):
        cell.tick()
    hub.views["left"].pause()
    held = cell.q["left"]
    preserved = hub.views["left"].context()
    assert preserved.paused and preserved.chunk_step == 2
    steps = [cell.tick() for _ in range(8)]  # ticks 4..11
    assert all(s["left"] is hub.views["left"].context() or s["left"].paused for s in steps)
    assert all(np.array_equal(s["left"].chunk, preserved.chunk) for s in steps)
    assert cell.q["left"] == held  # the held arm's rows were never played
    right_steps = [s["right"].chunk_step for s in steps]
    assert right_steps == [3, 4, 0, 1, 2, 3, 4, 0]
    assert [c[0] for c in planner.calls] == [0, 5, 10]
    for _, states, _ in planner.calls[1:]:
        assert states["left"][0] == pytest.approx(held)  # re-planned from where left is held
    assert cell.q["right"] > 10.05


def test_a_resumed_arm_replans_at_once_from_both_arms_states():
    hub, planner, cell = _hub()
    for _ in range(3):
        cell.tick()
    hub.views["left"].pause()
    for _ in range(3):
        cell.tick()  # ticks 4..6: right plays on (a re-plan at tick 6)
    n = len(planner.calls)
    hub.views["left"].resume(_state(cell.q["left"]))
    out = cell.tick()
    assert len(planner.calls) == n + 1  # the resumed arm's step re-planned, once for both
    _, states, _ = planner.calls[-1]
    assert states["left"][0] == pytest.approx(cell.q["left"] - 0.01)
    assert out["left"].chunk_step == 0 and not out["left"].paused
    assert out["right"].chunk_step == 0  # the running arm takes the new plan too
    assert np.allclose(out["right"].chunk[0], states["right"] + 0.01)
    # and the schedule restarts from that plan
    for _ in range(4):
        cell.tick()
    assert len(planner.calls) == n + 1
    cell.tick()
    assert len(planner.calls) == n + 2


def test_a_resumed_arm_stepped_after_the_other_still_replans_for_both():
    planner = Planner()
    hub = JointPolicy(planner, replan_every=5)
    hub.reset({a: _state(0.0) for a in ARMS})
    right, left = hub.views["right"], hub.views["left"]
    right.step(_state(0.0))
    left.step(_state(0.0))
    right.pause()
    left.step(_state(0.5))
    left.step(_state(0.6))
    right.resume(_state(3.0))
    n = len(planner.calls)
    ctx = right.step(_state(3.0))
    assert len(planner.calls) == n + 1 and ctx.chunk_step == 0
    assert np.allclose(ctx.chunk[0], 3.01)


def test_with_every_arm_held_the_planner_is_not_asked():
    hub, planner, cell = _hub()
    cell.tick()
    for v in hub.views.values():
        v.pause()
    n = len(planner.calls)
    steps = [cell.tick() for _ in range(20)]
    assert len(planner.calls) == n
    assert all(s[a].paused for s in steps for a in ARMS)


def test_a_failed_plan_raises_for_both_views_of_that_tick_but_asks_the_planner_once():
    hub, planner, cell = _hub(fail=(5,))
    for _ in range(5):
        cell.tick()
    out = cell.tick()  # tick 6: the re-plan at timestep 5 fails
    assert isinstance(out["left"], PolicyError) and isinstance(out["right"], PolicyError)
    assert out["left"] is out["right"] and "failed at 5" in str(out["left"])
    assert [c[0] for c in planner.calls] == [0, 5]
    out = cell.tick()  # the next tick plans again (the failure advanced nothing)
    assert [c[0] for c in planner.calls] == [0, 5, 5]
    assert out["left"].chunk_step == 0 and out["right"].chunk_step == 0


def test_a_plan_missing_an_arm_is_a_policy_error_for_both():
    class Half(Planner):
        def plan(self, states, images, timestep):
            rows = super().plan(states, images, timestep)
            del rows["right"]
            return rows

    hub = JointPolicy(Half(), replan_every=5)
    cell = Cell(hub)
    hub.reset({a: _state(0.0) for a in ARMS})
    out = cell.tick()
    assert isinstance(out["right"], PolicyError) and "planned no rows for ['right']" in str(
        out["right"]
    )


def test_context_before_any_step_is_a_hold_at_the_reset_state_and_errors_before_reset():
    planner = Planner()
    hub = JointPolicy(planner, replan_every=5)
    with pytest.raises(PolicyError, match="no chunk yet"):
        hub.views["left"].context()
    hub.reset({a: _state(2.0) for a in ARMS})
    ctx = hub.views["left"].context()
    assert ctx.chunk.shape == (5, 7) and np.allclose(ctx.chunk, 2.0)
    with pytest.raises(ConfigError, match="replan_every"):
        JointPolicy(planner, replan_every=0)


def test_observe_images_hands_the_whole_observation_to_a_cell_observer_only():
    seen = {}

    class Images:
        def observe(self, images):
            seen["images"] = images

    class Both:
        def observe(self, images):
            seen["both.observe"] = images

        def observe_cell(self, obs):
            seen["both.cell"] = obs

    img = np.zeros((2, 2, 3), np.uint8)
    obs = Observation(1, 0.0, img, {"left": None, "right": img}, {})
    observe_images({"left": Images(), "right": Both()}, obs)
    assert seen["images"]["top"] is img and seen["images"]["wrist"] is None
    assert seen["both.cell"] is obs and "both.observe" not in seen
