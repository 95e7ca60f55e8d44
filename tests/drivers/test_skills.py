"""Recovery skills in the simulated cell (drivers/sim/skills.py), in real MuJoCo physics.

Each end-to-end case runs the normal scripted policies until the disturbance is in place,
pauses the blocked arm's policy (as the executor holds it), runs a skill from the library
through ``cell.send`` until it is done, checks the obstacle really moved (continuously, by
contact or by being carried — never a jump) out of the corridor, the actor is back where it
started, then resumes the policies and checks the original task completes.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest

from drivers.sim.episode import EpisodeConfig, make_policies
from drivers.sim.human import HIDDEN_GROUP, HUMAN_HAND
from drivers.sim.sim_cell import SimCell
from drivers.sim.skills import (
    in_corridor,
    locate,
    present_obstacles,
    rack_restored,
    sim_skill_library,
)
from patchmon.contracts import ARMS, peer_of
from patchmon.skills import HUMAN, RecoverySkill, SkillRun, Target

MAX_JUMP = 0.1
"""Most an obstacle may move in one 30 Hz frame over the table (3 m/s, a quick hand): more
would be a teleport."""


def _tick(cell, pols, override=None):
    obs = cell.read()
    ctx = {a: pols[a].step(obs.arms[a]) for a in ARMS}
    cell.prepare_scenario(pols)
    if override is not None:
        ctx.update(override(obs))
    cell.send({a: c.chunk[c.chunk_step] for a, c in ctx.items()})
    return obs


def _episode(**kw):
    cell = SimCell(EpisodeConfig(render=False, seconds=40.0, **kw))
    cell.connect()
    pols = make_policies(cell)
    return cell, pols


def _until_present(cell, pols, extra_s: float, limit_s: float = 8.0):
    while not present_obstacles(cell) and cell.time < limit_s:
        _tick(cell, pols)
    t1 = cell.time + extra_s
    while cell.time < t1:
        _tick(cell, pols)
    obs = present_obstacles(cell)
    assert obs, "the disturbance never appeared"
    return obs[0]


def _run_skill(cell, pols, skill: RecoverySkill, actor: str, target: Target, max_ticks=900):
    """Pause the blocked arm (and an arm actor's own policy), step the run to the end; returns
    (run, actor start q, obstacle track, actor touched the obstacle)."""
    pols[target.arm].pause()
    if actor in ARMS:
        pols[actor].pause()
    state = cell.world.arm_state(actor) if actor in ARMS else None
    run = skill.start(actor, target, state)
    assert isinstance(run, SkillRun)
    ob = locate(cell, target)
    name = ob.name if ob is not None else None
    track = [cell.world.body_pos(name)] if name else []
    touched = False
    w = cell.world
    mine = w.geoms_of(f"{actor}/") if actor in ARMS else None
    theirs = w.geoms_of(name) if name else None
    n = 0
    while not run.done and n < max_ticks:

        def step(obs):
            ctx = run.step(obs.arms[actor] if actor in ARMS else None)
            if actor in ARMS:
                assert ctx is not None and ctx.chunk.shape == (100, 7)
                return {actor: ctx}
            assert ctx is None
            return {}

        _tick(cell, pols, step)
        if name:
            track.append(w.body_pos(name))
        if mine is not None and theirs is not None and len(theirs):
            touched |= w.contact_force_between(mine, theirs) > 0.0
        n += 1
    assert run.done, f"{skill.name} did not finish in {max_ticks} ticks"
    q0 = None if state is None else state.q
    return run, q0, np.array(track), touched


def _resume_and_finish(cell, pols, limit_s=16.0):
    states = cell.arm_states()
    for a in ARMS:
        pols[a].resume(states[a])
    t_end = cell.time + limit_s
    while cell.time < t_end and not all(p.done for p in pols.values()):
        _tick(cell, pols)
    for _ in range(15):
        _tick(cell, pols)
    return cell.success()


def _assert_physical(track):
    # frames over the table (a body let go beyond the table's edge falls freely to the floor)
    on = (np.abs(track[:, 0]) < 0.7) & (track[:, 1] > -0.15) & (track[:, 1] < 0.75)
    over = on[:-1] & on[1:]
    steps = np.linalg.norm(np.diff(track, axis=0), axis=1)[over]
    assert steps.max() < MAX_JUMP, f"the obstacle jumped {steps.max():.3f} m in one frame"
    assert np.linalg.norm(track[-1] - track[0]) > 0.05, "the obstacle did not move"


# ----------------------------------------------------------------------------- can_clear


def test_can_clear_truth_table_hand_and_wrong_actors():
    cell, pols = _episode(task="both", scenario="C4", variant="hand", target_arm="left", seed=5)
    try:
        lib = sim_skill_library(cell)
        assert [s.name for s in lib] == [
            "sim_self_push",
            "sim_peer_push",
            "sim_peer_rack",
            "sim_human",
        ]
        tgt0 = Target("left", None, (0.0, 0.3, 0.0))
        # nothing in the way yet: no skill claims it can clear anything
        _tick(cell, pols)
        assert not any(s.can_clear(a, tgt0) for s in lib for a in (*ARMS, HUMAN))
        ob = _until_present(cell, pols, 0.8)
        assert ob.kind == "hand"
        tgt = Target("left", None, tuple(ob.pos))
        for s in lib:
            if s.mode != "human_int":
                assert not s.can_clear("left", tgt), f"{s.name}: an arm cannot push a person"
                assert not s.can_clear("right", tgt), f"{s.name}: an arm cannot push a person"
        human = lib.get("sim_human")
        assert human.can_clear(HUMAN, tgt)
        assert not human.can_clear("left", tgt) and not human.can_clear("right", tgt)
        assert lib.find("human_int", HUMAN, tgt) is human
        assert lib.find("peer_robot_int", "right", tgt) is None
    finally:
        cell.disconnect()


def test_can_clear_box_modes_and_actors():
    cell, pols = _episode(task="both", scenario="C4", variant="box", target_arm="right", seed=4)
    try:
        lib = sim_skill_library(cell)
        ob = _until_present(cell, pols, 0.5)
        assert ob.kind == "box"
        tgt = Target("right", None, tuple(ob.pos))
        self_push, peer_push = lib.get("sim_self_push"), lib.get("sim_peer_push")
        assert self_push.can_clear("right", tgt)
        assert not self_push.can_clear("left", tgt), "self recovery is the blocked arm's"
        assert not peer_push.can_clear("right", tgt), "a peer is the other arm"
        assert not lib.get("sim_peer_rack").can_clear("left", tgt), "not a rack"
        assert not lib.get("sim_human").can_clear("left", tgt)
        assert lib.get("sim_human").can_clear(HUMAN, tgt)
        # a target with only an image box finds the same obstacle
        truth = cell.truth({a: p.context() for a, p in pols.items()})
        box = truth.arms["right"].obstacle_box
        assert box is not None
        assert locate(cell, Target("right", box)).name == ob.name
    finally:
        cell.disconnect()


def test_arm_holding_an_object_is_not_available():
    cell, pols = _episode(task="both", scenario="C4", variant="box", target_arm="right", seed=2)
    try:
        ob = _until_present(cell, pols, 0.5)  # the box lands while the towel arm holds a corner
        assert cell.holding_object("right")
        tgt = Target("right", None, tuple(ob.pos))
        lib = sim_skill_library(cell)
        assert not lib.get("sim_self_push").can_clear("right", tgt)
        assert lib.get("sim_human").can_clear(HUMAN, tgt)
    finally:
        cell.disconnect()


def test_intervention_bodies_are_inert_by_default():
    cell, _ = _episode(task="both", scenario="C1", seed=0)
    try:
        m, d = cell.world.model, cell.world.data
        bid = m.body(HUMAN_HAND).id
        geoms = np.flatnonzero(m.geom_bodyid == bid)
        assert len(geoms) and np.all(m.geom_group[geoms] == HIDDEN_GROUP)
        assert np.all(m.geom_contype[geoms] == 0) and np.all(m.geom_conaffinity[geoms] == 0)
        welds = [i for i in range(m.neq) if m.equality(i).name.startswith(("human/", "grasp/"))]
        assert welds and not any(d.eq_active[i] for i in welds)
        assert not cell.holding_object("left") and not cell.holding_object("right")
    finally:
        cell.disconnect()


# ----------------------------------------------------------------------------- end to end


def test_self_recovery_pushes_box_off_fold_target_and_towel_task_completes():
    # seed 4: without an intervention the towel fold fails (the box sits on the fold target)
    cell, pols = _episode(task="both", scenario="C4", variant="box", target_arm="right", seed=4)
    try:
        lib = sim_skill_library(cell)
        ob = _until_present(cell, pols, 0.5)
        tgt = Target("right", None, tuple(ob.pos))
        assert in_corridor(cell, "right", ob)
        skill = lib.find("self_recovery", "right", tgt)
        assert skill is not None and skill.name == "sim_self_push"
        run, q0, track, touched = _run_skill(cell, pols, skill, "right", tgt)
        assert run.ok, run.reason
        assert touched, "the gripper never touched the box"
        _assert_physical(track)
        assert not in_corridor(cell, "right", ob)
        back = np.linalg.norm(cell.world.arm_q("right")[:6] - q0[:6])
        assert back < 0.03, f"the arm is {back:.3f} rad from where it started"
        assert _resume_and_finish(cell, pols)["right"]
    finally:
        cell.disconnect()


def test_peer_lifts_box_off_rack_and_cup_task_completes():
    # the cup task alone: the towel arm is idle (free); the box lands on the rack's top plate
    cell, pols = _episode(task="cup_rack", scenario="C4", variant="box", target_arm="left", seed=6)
    try:
        lib = sim_skill_library(cell)
        ob = _until_present(cell, pols, 0.6)
        tgt = Target("left", None, tuple(ob.pos))
        skill = lib.find("peer_robot_int", peer_of("left"), tgt)
        assert skill is not None and skill.name == "sim_peer_push"
        assert lib.find("peer_robot_int", "left", tgt) is None
        run, q0, track, touched = _run_skill(cell, pols, skill, "right", tgt)
        assert run.ok, run.reason
        assert touched
        _assert_physical(track)
        assert track[-1][2] < 0.06, "the box is still up on the rack"
        assert rack_restored(cell), "the rack was disturbed"
        assert np.linalg.norm(cell.world.arm_q("right")[:6] - q0[:6]) < 0.03
        assert _resume_and_finish(cell, pols)["left"]
    finally:
        cell.disconnect()


def test_human_takes_box_away_and_towel_task_completes():
    cell, pols = _episode(task="both", scenario="C4", variant="box", target_arm="right", seed=4)
    try:
        lib = sim_skill_library(cell)
        ob = _until_present(cell, pols, 0.5)
        tgt = Target("right", None, tuple(ob.pos))
        skill = lib.find("human_int", HUMAN, tgt)
        assert skill is not None
        run, _, track, _ = _run_skill(cell, pols, skill, HUMAN, tgt)
        assert run.ok, run.reason
        _assert_physical(track)
        assert not present_obstacles(cell), "the box is still in the workspace"
        m = cell.world.model
        geoms = np.flatnonzero(m.geom_bodyid == m.body(HUMAN_HAND).id)
        assert np.all(m.geom_group[geoms] == HIDDEN_GROUP), "the hand went away again"
        assert _resume_and_finish(cell, pols)["right"]
    finally:
        cell.disconnect()


def test_human_withdraws_hand_and_cup_task_completes():
    cell, pols = _episode(task="both", scenario="C4", variant="hand", target_arm="left", seed=5)
    try:
        lib = sim_skill_library(cell)
        ob = _until_present(cell, pols, 1.0)
        tgt = Target("left", None, tuple(ob.pos))
        run, _, track, _ = _run_skill(cell, pols, lib.get("sim_human"), HUMAN, tgt)
        assert run.ok, run.reason
        _assert_physical(track)
        assert not present_obstacles(cell)
        assert _resume_and_finish(cell, pols)["left"]
    finally:
        cell.disconnect()


def test_human_stands_knocked_rack_back_up_and_cup_task_completes():
    cell, pols = _episode(task="both", scenario="rack", seed=1)
    try:
        while cell.time < 5.0:
            _tick(cell, pols)
        assert not rack_restored(cell)
        ctx = {a: pols[a].context() for a in ARMS}
        assert cell.truth(ctx).arms["left"].event_present  # the knocked rack is the event
        lib = sim_skill_library(cell)
        tgt = Target("left", None, tuple(cell.tasks["left"].rack_pos0))
        # the knock throws this rack onto the robots' table edge: out of the towel arm's reach
        assert not lib.get("sim_peer_rack").can_clear("right", tgt)
        skill = lib.find("human_int", HUMAN, tgt)
        assert skill is not None
        run, _, track, _ = _run_skill(cell, pols, skill, HUMAN, tgt)
        assert run.ok, run.reason
        _assert_physical(track)
        assert rack_restored(cell)
        _tick(cell, pols)
        ctx = {a: pols[a].context() for a in ARMS}
        assert not cell.truth(ctx).arms["left"].event_present  # stood up again: the event ended
        assert cell.scenario.plan.notes.get("t_rack_restored") is not None
        assert _resume_and_finish(cell, pols)["left"]
    finally:
        cell.disconnect()


@pytest.mark.parametrize("actor", ["left", HUMAN])
def test_start_on_an_infeasible_target_finishes_not_ok(actor):
    cell, pols = _episode(task="both", scenario="C1", seed=0)
    try:
        _tick(cell, pols)
        lib = sim_skill_library(cell)
        skill = lib.get("sim_self_push" if actor == "left" else "sim_human")
        state = cell.world.arm_state(actor) if actor in ARMS else None
        run = skill.start(actor, Target("left", None, (0.0, 0.3, 0.0)), state)
        for _ in range(400):
            if run.done:
                break
            ctx = run.step(cell.world.arm_state(actor) if actor in ARMS else None)
            _tick(cell, pols, (lambda obs, c=ctx: {actor: c}) if ctx is not None else None)
        assert run.done and not run.ok and run.reason
    finally:
        cell.disconnect()
