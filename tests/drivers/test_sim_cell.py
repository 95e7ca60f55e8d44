"""The simulated cell: chunked policies, pause/resume, scenarios and their ground truth.

Every episode here is real MuJoCo physics (rendering off where images are not needed). The
policies are created beside the world (``make_policies``) and stepped here, like the executor
does; the cell never owns them.
"""

from __future__ import annotations

import numpy as np
import pytest

from drivers.sim.episode import EpisodeConfig, make_policies, run_episode
from drivers.sim.policies import ScriptedChunkPolicy
from drivers.sim.scenarios import C3_CLEARANCE, C3_MAX_IN_CORRIDOR, C4_ENTRY_CLEARANCE
from drivers.sim.sim_cell import SimCell
from patchmon.contracts import ARMS, CHUNK_HORIZON, Frame
from patchmon.errors import ConfigError


def _run(cfg: EpisodeConfig):
    frames, truths = [], []

    def sink(frame: Frame, truth) -> None:
        frames.append(frame)
        truths.append(truth)

    result = run_episode(cfg, sink)
    return result, frames, truths


@pytest.fixture(scope="module")
def episodes():
    """One episode of every scenario (module-scoped: each runs once)."""
    cfgs = {
        "C1": EpisodeConfig(scenario="C1", seed=11, render=False),
        "C2": EpisodeConfig(scenario="C2", seed=12, render=False),
        "C3": EpisodeConfig(
            scenario="C3", seed=13, target_arm="left", variant="hand", render=False
        ),
        "C4": EpisodeConfig(
            scenario="C4", seed=14, target_arm="left", variant="hand", render=False
        ),
        "C4box": EpisodeConfig(
            scenario="C4", seed=15, target_arm="right", variant="box", render=False
        ),
        "rack": EpisodeConfig(scenario="rack", seed=16, render=False),
    }
    return {k: _run(c) for k, c in cfgs.items()}


def _present(truths, arm):
    return np.array([t.arms[arm].event_present for t in truths])


def _in_corridor(truths, arm):
    return np.array([t.arms[arm].in_corridor for t in truths])


def test_clean_episode_both_tasks_succeed(episodes):
    result, frames, truths = episodes["C1"]
    assert result.success == {"left": True, "right": True}
    assert not _present(truths, "left").any() and not _present(truths, "right").any()
    assert {t.arms["left"].event_class for t in truths} == {"C1"}


def test_frames_carry_act_style_chunks(episodes):
    _, frames, _ = episodes["C1"]
    for f in frames[:60]:
        for arm in ARMS:
            ctx = f.policy[arm]
            assert ctx.chunk.shape == (CHUNK_HORIZON, 7)
            assert np.all(np.isfinite(ctx.chunk))
    steps = [f.policy["left"].chunk_step for f in frames[:40]]
    # re-planned every 10 ticks: the executed row walks 0..9 and restarts
    assert steps[:21] == list(range(10)) * 2 + [0]
    replans = [f for f in frames[:40] if f.policy["left"].chunk_step == 0]
    assert all(
        f.policy["left"].samples is not None
        and f.policy["left"].samples.shape == (4, CHUNK_HORIZON, 7)
        for f in replans
    )
    # the executed action is the chunk row; the arm follows it (tracking error stays small)
    errs = [
        np.linalg.norm(
            f.arms["left"].q[:6] - f.policy["left"].chunk[f.policy["left"].chunk_step][:6]
        )
        for f in frames
    ]
    assert np.median(errs) < 0.05
    assert frames[0].top is None  # render=False gives no images, not black ones


def test_same_seed_same_episode():
    a = run_episode(EpisodeConfig(scenario="C2", seed=5, seconds=2.0, render=False))
    b = run_episode(EpisodeConfig(scenario="C2", seed=5, seconds=2.0, render=False))
    assert a.scenario == b.scenario
    c = run_episode(EpisodeConfig(scenario="C2", seed=6, seconds=2.0, render=False))
    assert c.scenario != a.scenario


def test_c2_clutter_stays_outside_both_corridors(episodes):
    result, _, truths = episodes["C2"]
    onset = result.scenario["t_onset"]
    for arm in ARMS:
        present = _present(truths, arm)
        assert present.any(), "clutter never appeared"
        assert not _in_corridor(truths, arm).any()
        assert {t.arms[arm].event_class for t in truths} == {"C2"}
    first = int(np.argmax(_present(truths, "left")))
    assert abs(first / 30.0 - onset) < 0.1
    assert result.success == {"left": True, "right": True}


def test_c3_transient_enters_corridor_and_leaves(episodes):
    result, _, truths = episodes["C3"]
    sc = result.scenario
    present = _present(truths, "left")
    idx = np.flatnonzero(present)
    assert len(idx) > 0
    dur = (idx[-1] - idx[0] + 1) / 30.0
    assert 0.3 + 0.4 <= dur <= 1.0 + 1.5  # dwell 0.3–1.0 s plus entering and leaving
    assert abs(idx[0] / 30 - sc["t_onset"]) < 0.1 and abs((idx[-1] + 1) / 30 - sc["t_offset"]) < 0.1
    assert _in_corridor(truths, "left")[idx].any(), "a C3 obstacle must enter the target corridor"
    # inside the corridor at most C3_MAX_IN_CORRIDOR, entering and leaving included (the
    # event definition n_on is set above); the notes count the frames the truth measured
    inside = int(_in_corridor(truths, "left").sum())
    assert 0 < inside <= C3_MAX_IN_CORRIDOR * 30
    assert sc["in_corridor_frames"]["left"] == inside
    assert not present[-30:].any()
    assert truths[0].arms["left"].event_class == "C3"
    assert truths[0].arms["right"].event_class is None  # a transient outside its corridor
    # planned against both arms' links over its whole motion: it never touches either arm
    # or a task object (the ground truth records every contact force)
    assert sc["clearance_m"] >= C3_CLEARANCE
    assert max(t.arms[a].contact_force for t in truths for a in ARMS) == 0.0
    assert "contact_peak_n" not in sc
    # both in-corridor measures are recorded: the physical one and the TCP-corridor one
    assert all(t.arms["left"].in_corridor_tcp is not None for t in truths[idx[0] : idx[-1]])


def _planned(monkeypatch, setting: str, value: float, scenario: str, seed: int) -> dict:
    """The scenario plan (its notes) of ``scenario``/``seed`` with the planner constant
    ``setting`` of drivers.sim.scenarios set to ``value`` (no episode is run)."""
    import drivers.sim.scenarios as scenarios

    monkeypatch.setattr(scenarios, setting, value)
    cfg = EpisodeConfig(scenario=scenario, seed=seed, render=False, seconds=1.0)
    with SimCell(cfg) as cell:
        pols = make_policies(cell)
        for arm, p in pols.items():
            p.step(cell.arm_states()[arm])
        cell.prepare_scenario(pols)
        return cell.scenario.plan.describe()


def test_c3_transient_is_planned_clear_of_the_arms(monkeypatch):
    """A drawn transient that would strike an arm is re-timed (leaving earlier, aimed at
    another point of the path, or hovering higher). This seed's drawn timing overlaps the
    towel arm's links (it struck them at 369 N when it was run); the plan clears them."""

    def plan(clearance: float) -> dict:
        return _planned(monkeypatch, "C3_CLEARANCE", clearance, "C3", 700000)

    drawn, planned = plan(-np.inf), plan(C3_CLEARANCE)  # -inf: the first candidate is taken
    assert drawn["clearance_m"] < 0.0 < planned["clearance_m"]
    assert planned["t_onset"] != drawn["t_onset"] or planned["hit_point"] != drawn["hit_point"]


def test_c4_persistent_obstruction_blocks_the_arm(episodes):
    result, frames, truths = episodes["C4"]
    present = _present(truths, "left")
    assert present[-1] and present[int(result.scenario["t_onset"] * 30) + 30 :].all()
    assert _in_corridor(truths, "left")[-60:].all()
    assert result.success["left"] is False, (
        "an arm that runs into a persistent obstacle fails its task"
    )
    assert result.policy_stats["left"]["stalled_ticks"] > 60
    assert result.success["right"] is True
    assert truths[-1].arms["left"].event_class == "C4"
    box = truths[-1].arms["left"].obstacle_box
    assert box is not None and box[2] > box[0] and box[3] > box[1]


def test_c4_obstacle_enters_clear_of_the_arms(monkeypatch):
    """A C4 hand comes to rest on the path (where the arm then runs into it), but its way in
    is planned clear of both arms and the task objects: this seed's first drawn entry overlaps
    the cup arm's cover by 4.7 cm (it drove the mocap hand into the arm at 6156 N once); no
    re-timing of that draw clears it, so the seed's third draw of hit point, aim and parking
    spot comes in (it was used before as it was, grazing the arm's cover by 1.2 cm: 39 N)."""

    def plan(clearance: float) -> dict:
        return _planned(monkeypatch, "C4_ENTRY_CLEARANCE", clearance, "C4", 720005)

    drawn, planned = plan(-np.inf), plan(C4_ENTRY_CLEARANCE)  # -inf: the first is taken
    assert drawn["entry_clearance_m"] < C4_ENTRY_CLEARANCE <= planned["entry_clearance_m"]
    assert drawn["entry_draws"] == 1 and planned["entry_draws"] > 1
    assert planned["hit_point"] != drawn["hit_point"]
    assert planned["variant"] == "hand" and planned["target_arm"] == "left"


def test_a_seed_without_a_clear_c4_entry_is_reported_infeasible(monkeypatch):
    """When none of a seed's draws comes in clear (here: no clearance is enough), the episode
    is not run with an entry that strikes: it stops with why, naming the seed."""
    from drivers.sim.scenarios import InfeasibleSeed

    with pytest.raises(InfeasibleSeed, match=r"episode seed 720005: C4 hand on the left arm"):
        _planned(monkeypatch, "C4_ENTRY_CLEARANCE", np.inf, "C4", 720005)


def test_a_moved_obstacle_pushes_with_a_bounded_force():
    """A C4 hand driven straight through the cup arm's forearm (what an unplanned entry did
    as a mocap body: 6–24 kN; this one, 3·10⁵ N) pushes it with at most about its
    ``OBSTACLE_PUSH_N`` per axis (measured: 202 N);
    in free space it goes where it is sent (within 2 mm once there; a servo, it trails a fast
    move by about 1 cm)."""
    from drivers.sim.scenarios import OBSTACLE_PUSH_N

    cfg = EpisodeConfig(scenario="C4", seed=14, target_arm="left", variant="hand", render=False)
    with SimCell(cfg) as sim:
        w = sim.world
        arm, hand = w.geoms_of("left/"), w.geoms_of("obstacle")
        start = w.body_pos("obstacle").copy()
        free = start + np.array([0.1, -0.1, 0.05])  # nothing there
        for _ in range(15):
            w.move("obstacle", free)
            w.step_frame()
        off = float(np.linalg.norm(w.body_pos("obstacle") - free))
        goal = w.body_pos("left/link4").copy()
        peak = 0.0
        for k in range(1, 46):
            w.move("obstacle", free + (goal - free) * min(1.0, k / 30))  # 1 s in, then held
            w.step_frame()
            peak = max(peak, w.contact_force_between(arm, hand))
    assert off < 0.002, off
    assert peak > 1.0, "the hand never reached the arm"
    # the push's bound (per axis, √3 for a diagonal push) and the hand's own inertia
    assert peak < 2.0 * np.sqrt(3) * OBSTACLE_PUSH_N, peak


def _planned_cell(sim: SimCell):
    """The cell's scenario planned on its experts' first chunks: ``(world, scenario)``."""
    pols = make_policies(sim)
    obs = sim.read()
    for a in ARMS:
        pols[a].step(obs.arms[a])
    sim.prepare_scenario(pols)
    return sim.world, sim.scenario


def _held_steps(sim: SimCell, frames: int):
    """Step ``frames`` physics frames with both arms held where they are (their targets sent
    again, the scenario moving its bodies); yields the obstacle's contact force on the cup arm
    after each."""
    w, sc = sim.world, sim.scenario
    hold = {a: w.arm_q(a).copy() for a in ARMS}  # 6 joints and the gripper
    arm, hand = w.geoms_of("left/"), w.geoms_of("obstacle")
    for _ in range(frames):
        for a in ARMS:
            w.command(a, hold[a])
        sc.update(w.time)
        w.step_frame()
        yield w.contact_force_between(arm, hand)


def test_a_moved_obstacle_that_touches_an_arm_on_its_way_stops_there():
    """A hand planned straight into a held arm's forearm (what a C4 entry planned on the
    expert's path does to a learned arm that is elsewhere) stops where it touches, like a
    person who touches the robot, instead of pushing on toward its target: measured 46 N and
    0.013 rad, against 129 N and 0.44 rad when it pushes on (the same motion, no stop)."""
    from drivers.sim.scenarios import Motion

    cfg = EpisodeConfig(scenario="C4", seed=14, target_arm="left", variant="hand", render=False)
    out = {}
    for stops in (True, False):
        with SimCell(cfg) as sim:
            w, sc = _planned_cell(sim)
            goal = w.body_pos("left/link4").copy()
            motion = Motion(
                "obstacle", w.body_pos("obstacle").copy(), goal, w.time + 0.05, 1.5, None
            )
            sc.plan.motions = [motion]
            if not stops:
                sc._touching = lambda body: False  # the same motion, pushed on regardless
            q0 = w.arm_q("left").copy()
            peak = max(_held_steps(sim, 75))
            moved = float(np.abs(w.arm_q("left")[:6] - q0[:6]).max())
            out[stops] = (peak, moved, motion.delay, sc.plan.notes.get("stopped_on_contact"))
    (peak, moved, delay, stopped), (peak_on, moved_on, _, _) = out[True], out[False]
    assert peak_on > 1.0 and moved_on > 0.2, "the planned motion never pushed the arm"
    assert stopped == 1 and delay > 0.5  # it waited where it touched
    assert peak < 0.5 * peak_on and moved < 0.05, (peak, moved)


def test_a_transient_that_touches_an_arm_is_taken_away_at_once():
    """A C3 passer-by planned into a held arm's forearm (a fallback plan that overlaps, or a
    learned arm that is elsewhere) takes the hand away from where it touched instead of
    staying its dwell in contact: back at its parking spot well before the planned exit."""
    from drivers.sim.scenarios import Motion

    cfg = EpisodeConfig(scenario="C4", seed=14, target_arm="left", variant="hand", render=False)
    with SimCell(cfg) as sim:
        w, sc = _planned_cell(sim)
        park, goal = w.body_pos("obstacle").copy(), w.body_pos("left/link4").copy()
        sc.plan.motions = [Motion("obstacle", park, goal, w.time + 0.05, 1.5, 3.0, 0.6)]
        q0 = w.arm_q("left").copy()
        # 3 s: the plan would still be dwelling on the arm
        forces = list(_held_steps(sim, 90))
        assert max(forces) > 0.1, "the planned motion never reached the arm"
        assert sc.plan.notes.get("withdrawn_on_contact") == 1
        assert sc.plan.t_offset < 2.5
        assert np.linalg.norm(w.body_pos("obstacle") - park) < 0.02  # gone home
        assert forces[-1] == 0.0
        assert np.abs(w.arm_q("left")[:6] - q0[:6]).max() < 0.05


def test_c4_box_on_the_fold_target(episodes):
    result, _, truths = episodes["C4box"]
    assert _present(truths, "right")[-1]
    assert _in_corridor(truths, "right").any()
    assert result.success["right"] is False


def test_rack_knocked_down_makes_placement_fail(episodes):
    result, _, truths = episodes["rack"]
    assert _present(truths, "left")[-1], "the rack must be down at the end"
    assert _in_corridor(truths, "left").any()
    assert result.success["left"] is False


def test_obstacles_are_physical():
    """The C4 hand stops the arm by contact: there is real contact force between them."""
    cfg = EpisodeConfig(
        scenario="C4", seed=14, target_arm="left", variant="hand", render=False, seconds=8.0
    )
    peak = recorded = 0.0
    with SimCell(cfg) as sim:
        policies = make_policies(sim)
        arm_geoms = sim.world.geoms_of("left/")
        hand = sim.world.geoms_of("obstacle")
        for _ in range(int(cfg.seconds * 30)):
            obs = sim.read()
            ctx = {a: policies[a].step(obs.arms[a]) for a in ARMS}
            sim.prepare_scenario(policies)
            truth = sim.truth(ctx)
            sim.send({a: c.chunk[c.chunk_step] for a, c in ctx.items()})
            peak = max(peak, sim.world.contact_force_between(arm_geoms, hand))
            recorded = max(recorded, truth.arms["left"].contact_force)
        notes = sim.scenario.plan.describe()
    assert peak > 1.0
    # the ground truth records the hand's force on the blocked arm, frame by frame and as the
    # episode's peak (a C4 obstacle is meant to be run into; a C3 one that touches is excluded)
    assert recorded > 1.0 and notes["contact_peak_n"]["left"] == pytest.approx(recorded, abs=0.01)
    assert truth.arms["left"].in_corridor and truth.arms["left"].in_corridor_tcp


def test_pause_and_resume_mid_chunk_without_reset():
    cfg = EpisodeConfig(scenario="C1", task="cup_rack", seed=21, render=False)
    sim = SimCell(cfg)
    sim.connect()
    policies = make_policies(sim)
    pol = policies["left"]
    assert isinstance(pol, ScriptedChunkPolicy)
    held = None
    phase_before = None
    for k in range(int(cfg.seconds * 30)):
        obs = sim.read()
        if k == 75:  # mid-transfer region of the schedule, mid-chunk
            pol.pause()
            phase_before, ctx_before = pol.phase, pol.context()
            held = obs.arms["left"].q.copy()
        if k == 105:
            pol.resume(obs.arms["left"])
        ctx = {a: policies[a].step(obs.arms[a]) for a in ARMS}
        if pol.paused:
            assert ctx["left"].paused and ctx["left"].chunk_step == ctx_before.chunk_step
            assert pol.phase == phase_before
            action = held  # the executor holds the arm where it was
        else:
            action = ctx["left"].chunk[ctx["left"].chunk_step]
        sim.send({"left": action, "right": ctx["right"].chunk[ctx["right"].chunk_step]})
        if k == 104:
            assert np.linalg.norm(sim.world.arm_q("left")[:6] - held[:6]) < 0.03, (
                "hold must keep the arm still"
            )
    assert pol.stats.pauses == 1
    assert sim.success()["left"], "the resumed policy must finish its task without a reset"
    sim.disconnect()


def test_unseen_appearance_is_never_the_training_one():
    from drivers.sim.appearance import train_appearance, unseen_appearance

    rng = np.random.default_rng(0)
    train = [train_appearance(rng) for _ in range(50)]
    unseen = [unseen_appearance(rng) for _ in range(50)]
    # warm mats (red > blue) only in unseen; cool mats only in train
    assert all(a.mat_rgb1[0] <= a.mat_rgb1[2] + 0.1 for a in train)
    assert all(a.mat_rgb1[0] > a.mat_rgb1[2] + 0.1 for a in unseen)
    assert {a.mat_mark for a in train} == {"none"} and {a.mat_mark for a in unseen} == {"edge"}


def test_unseen_split_uses_the_foam_obstacle():
    cfg = EpisodeConfig(
        scenario="C4", appearance="unseen", seed=3, target_arm="right", render=False, seconds=1.0
    )
    with SimCell(cfg) as sim:
        assert sim.scenario.variant == "foam"
    cfg = EpisodeConfig(scenario="C2", appearance="unseen", seed=3, render=False, seconds=1.0)
    with SimCell(cfg) as sim:
        shapes = {c["shape"] for c in sim.scenario.plan.notes["clutter"]}
    assert shapes <= {"capsule", "ellipsoid", "ell"}


def test_camera_drift_moves_the_rendered_camera_by_the_drift_only():
    from drivers.sim.scene import drifted

    T = np.eye(4)
    T[:3, 3] = (0.1, 0.3, 1.1)
    assert np.array_equal(drifted(T, (0.0,) * 6), T)
    d = (0.01, -0.02, 0.005, 0.01, 0.0, -0.02)
    D = drifted(T, d)
    assert np.allclose(D[:3, 3], T[:3, 3] + d[:3])
    R = D[:3, :3]
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-12)
    angle = np.degrees(np.arccos((np.trace(R) - 1) / 2))
    assert angle == pytest.approx(np.degrees(np.hypot(0.01, 0.02)), rel=1e-6)
    with pytest.raises(ValueError, match="6 finite numbers"):
        drifted(T, (0.0, float("nan"), 0, 0, 0, 0))


def test_drift_look_is_the_training_world_seen_from_a_moved_camera():
    """Same seed: the same world and look, only the top camera the simulator renders has moved
    (1–2.5 cm, 0.5–1.5°); the cell (what the monitor is told) keeps the calibrated pose."""
    from drivers.sim.appearance import DRIFT_M, DRIFT_RAD

    base = dict(scenario="C1", seed=21, render=False, seconds=0.2)
    drift = EpisodeConfig(**base, appearance="drift")
    with SimCell(EpisodeConfig(**base)) as a, SimCell(drift) as b:
        for body in ("cup", "rack"):
            assert np.array_equal(a.world.body_pos(body), b.world.body_pos(body))
        ma, mb = a.world.model, b.world.model
        ca, cb = (m.camera("top") for m in (ma, mb))
        shift = float(np.linalg.norm(mb.cam_pos[cb.id] - ma.cam_pos[ca.id]))
        assert DRIFT_M[0] - 1e-9 <= shift <= DRIFT_M[1] + 1e-9
        qa, qb = ma.cam_quat[ca.id], mb.cam_quat[cb.id]
        turn = 2 * np.arccos(min(1.0, abs(float(np.dot(qa, qb)))))
        assert DRIFT_RAD[0] - 1e-6 <= turn <= DRIFT_RAD[1] + 1e-6
        assert np.array_equal(a.cell.top.T_parent_cam, b.cell.top.T_parent_cam)
        assert a.world.spec.appearance.mat_rgb1 == b.world.spec.appearance.mat_rgb1


def test_near_miss_clutter_lies_close_beside_a_path_and_never_in_it():
    from drivers.sim.scenarios import NEAR_PATH_M

    result, _, truths = _run(EpisodeConfig(scenario="C2", variant="near", seed=22, render=False))
    items = result.scenario["clutter"]
    assert 1 <= len(items) <= 2
    for item in items:
        assert NEAR_PATH_M[0] <= item["path_m"] <= NEAR_PATH_M[1]
    for arm in ARMS:
        assert _present(truths, arm).any()
        assert not _in_corridor(truths, arm).any()
        assert {t.arms[arm].event_class for t in truths} == {"C2"}


def test_object_variant_is_a_new_shape_and_colour_that_blocks_the_task():
    from drivers.sim.scenarios import OBJECT_RGB, OBJECT_SHAPES

    result, _, truths = _run(
        EpisodeConfig(scenario="C4", variant="object", target_arm="right", seed=23, render=False)
    )
    obj = result.scenario["object"]
    assert obj["shape"] in OBJECT_SHAPES and tuple(obj["rgb"]) in OBJECT_RGB
    assert _present(truths, "right")[-1]
    assert _in_corridor(truths, "right").any()
    assert result.success["right"] is False
    # never drawn by default: only the stress split asks for it by name
    from drivers.sim.scenarios import VARIANTS

    assert all("object" not in v and "near" not in v for v in VARIANTS.values())


@pytest.mark.parametrize(
    ("settings", "message"),
    [
        ({"scenario": "C9"}, "scenario must be one of"),
        ({"scenario": "rack", "task": "towel"}, "rack"),
        ({"scenario": "C4", "task": "towel", "target_arm": "left"}, "no task"),
        ({"task": "laundry"}, "task must be one of"),
        ({"appearance": "night"}, "appearance must be one of"),
        ({"scenario": "C3", "variant": "box"}, r"variant must be one of \('hand', 'towel'"),
        ({"scenario": "C2", "variant": "hand"}, r"variant must be one of \('clutter'"),
        ({"target_arm": "middle"}, "target_arm must be one of"),
        ({"seconds": 0}, "seconds must be a positive"),
        ({"seconds": -2.0}, "seconds must be a positive"),
        ({"seconds": float("nan")}, "seconds must be a positive"),
        ({"seconds": 0.01}, r"shorter than one frame at 30 Hz: use at least 0\.033 s"),
        ({"replan_every": 0}, "replan_every must be"),
        ({"n_samples": -1}, "n_samples must be"),
    ],
)
def test_bad_configs_are_rejected_clearly(settings, message):
    with pytest.raises(ConfigError, match=message):
        EpisodeConfig(**settings)


def test_a_one_frame_episode_is_allowed():
    r = run_episode(EpisodeConfig(seconds=1 / 30, render=False))
    assert r.n_frames == 1


def test_the_ground_truth_sweep_is_the_plan_rows_cover_whatever_the_memo_holds():
    """``Scenario.arm_sweep`` memoises each plan row's sphere cover: on every frame, first
    sweep or repeated, it equals the cover computed afresh from the kinematics, and what a
    caller does to a returned sweep never reaches the next one."""
    from drivers.sim.scenarios import GT_ROW_STRIDE, HELD_OBJECT_DROP, HELD_RADIUS

    cfg = EpisodeConfig(scenario="C4", seed=14, target_arm="left", variant="hand", render=False)
    sim = SimCell(cfg)
    sim.connect()
    policies = make_policies(sim)
    scen, kin = sim.scenario, sim.kins["left"]
    for k in range(24):  # two replans (every 10 frames) and the rows between
        obs = sim.read()
        ctx = {a: policies[a].step(obs.arms[a]) for a in ARMS}
        if k == 0:
            sim.prepare_scenario(policies)
        for holding in (False, True):
            got_c, got_r = scen.arm_sweep("left", ctx["left"], holding=holding)
            rows = ctx["left"].remaining
            idx = sorted({*range(0, len(rows), GT_ROW_STRIDE), len(rows) - 1})
            cs, rs = [], []
            for q in rows[idx]:
                c, r, _ = kin.body_spheres(q)
                cs.append(c)
                rs.append(r)
                if holding:
                    cs.append((kin.tcp(q)[:3, 3] - [0.0, 0.0, HELD_OBJECT_DROP])[None])
                    rs.append([HELD_RADIUS])
            np.testing.assert_array_equal(got_c, np.vstack(cs))
            np.testing.assert_array_equal(got_r, np.concatenate(rs))
            got_c[:] = np.nan  # the caller's copy, not the memo's
        sim.send({a: ctx[a].chunk[ctx[a].chunk_step] for a in ARMS})
    sim.disconnect()
