"""PATCH-Router, one test per line of the paper's rule table and per transition."""

from __future__ import annotations

import math

import pytest

from patchmon.errors import ConfigError, PatchmonError
from patchmon.skills import HUMAN, SkillLibrary
from router import (
    RobotState,
    Router,
    RouterConfig,
    RouterError,
    free,
    why_not_free,
)

DT = 0.1


class Loop:
    """Drives a router tick by tick like the executor: y per arm, availability, contexts."""

    def __init__(self, kit, config: RouterConfig | None = None, lib: SkillLibrary | None = None):
        self.kit = kit
        self.router = Router(config or RouterConfig(release_ticks=2))
        self.lib = lib if lib is not None else kit.library()
        self.t = 0.0
        self.seq = 0
        self.robots = dict(kit.FREE)
        self.contexts = {"left": kit.ctx("pick", 0), "right": kit.ctx("place", 0)}
        self.events: list = []

    def tick(self, left="clear", right="clear", **kw):
        self.t += DT
        self.seq += 1
        signals = {}
        for arm, what in (("left", left), ("right", right)):
            if what == "missing":
                continue
            if not isinstance(what, str):
                signals[arm] = what
                continue
            signals[arm] = self.kit.sig(
                arm,
                y=what == "y",
                t=self.t - (10.0 if what == "stale" else 0.0),
                seq=self.seq,
                failsafe=what == "failsafe",
                reason="camera 'top' returned no frame" if what == "failsafe" else "",
                n_off=kw.get("n_off"),
                policy_id=self.contexts[arm].policy_id,
            )
        d = self.router.step(signals, self.robots, self.lib, now=self.t, contexts=self.contexts)
        self.events.extend(self.router.events)
        return d

    def advance_contexts(self, step: int) -> None:
        self.contexts = {
            "left": self.kit.ctx("pick", step),
            "right": self.kit.ctx("place", step),
        }


@pytest.fixture
def loop(kit):
    return Loop(kit)


# --------------------------------------------------------------------------- line 4: free(r)


@pytest.mark.parametrize(
    ("state", "expected"),
    [
        (RobotState(), True),
        (RobotState(gripper_effort=0.4), True),
        (RobotState(gripper_effort=0.41), False),
        (RobotState(gripper_effort=float("nan")), False),
        (RobotState(holding_object=True), False),
        (RobotState(executing_intervention=True), False),
        (RobotState(in_transition=True), False),
        (None, False),
    ],
)
def test_line4_free(state, expected):
    assert free(state) is expected
    assert (why_not_free(state) == "") is expected


def test_line4_threshold_is_configurable_per_arm(kit):
    cfg = RouterConfig(gripper_threshold=0.4, gripper_thresholds={"right": 1.0})
    assert cfg.threshold("left") == 0.4 and cfg.threshold("right") == 1.0
    assert not free(RobotState(gripper_effort=0.8), gripper_threshold=cfg.threshold("left"))
    assert free(RobotState(gripper_effort=0.8), gripper_threshold=cfg.threshold("right"))


# --------------------------------------------------------------------------- line 2: run


def test_line2_nothing_latched_runs(loop):
    for _ in range(5):
        d = loop.tick()
        assert d["left"].mode == d["right"].mode == "run"
        assert d["left"].extras["latched"] is False
    assert loop.events == []
    assert loop.router.state("left").mode == "run"


# --------------------------------------------------------------------------- line 3: hold


def test_line3_trigger_holds_and_preserves_policy_state(loop):
    loop.tick()
    loop.advance_contexts(7)
    d = loop.tick(left="y")
    assert d["left"].mode == "hold"
    assert d["left"].resume_policy_id == "pick" and d["left"].resume_chunk_step == 7
    assert d["right"].mode == "run"
    (ev,) = loop.router.events
    assert (ev.arm, ev.from_mode, ev.to_mode) == ("left", "run", "hold")
    assert ev.y is True and ev.seq == loop.seq and ev.box == loop.kit.BOX
    assert ev.failsafe is False and ev.monitor == "fake" and ev.rho == pytest.approx(0.8)
    st = loop.router.state("left")
    assert st.latched and st.latched_mode == "hold" and st.trigger_seq == loop.seq
    assert st.preserved is not None and st.preserved.chunk_step == 7
    assert st.q == (0.1,) * 7 and st.tau == (0.2,) * 7
    assert st.triggers == 1


def test_line3_without_context_keeps_the_signals_policy_id(kit):
    r = Router()
    d = r.step(
        {"left": kit.sig("left", True, t=0.0, policy_id="stack"), "right": kit.sig("right", t=0.0)},
        kit.FREE,
        kit.library(),
        now=0.0,
    )
    assert d["left"].mode == "hold"
    assert d["left"].resume_policy_id == "stack" and d["left"].resume_chunk_step is None


# --------------------------------------------------------------------------- line 5: self


def test_line5_hold_to_self_recovery(loop):
    loop.tick(left="y")
    d = loop.tick(left="y")
    left = d["left"]
    assert left.mode == "self_recovery" and left.actor == "left" and left.skill == "nudge"
    assert left.target_box == loop.kit.BOX and left.resume_policy_id == "pick"
    run = loop.router.run(left.extras["run_id"])
    assert run is not None and run.actor == "left" and run.target_arm == "left"
    assert run.target.arm == "left" and run.target.box == loop.kit.BOX
    assert d["right"].mode == "run"
    (ev,) = loop.router.events
    assert (ev.from_mode, ev.to_mode, ev.skill, ev.actor) == (
        "hold",
        "self_recovery",
        "nudge",
        "left",
    )


def test_line5_not_free_self_goes_to_the_peer(loop, kit):
    loop.robots["left"] = kit.robot(effort=1.2)  # holds the object: not free (line 4)
    loop.tick(left="y")
    d = loop.tick(left="y")
    assert d["left"].mode == "peer_robot_int" and d["left"].actor == "right"
    assert "gripper effort" in d["left"].reason


# --------------------------------------------------------------------------- line 6: peer


def test_line6_peer_intervention_and_the_peers_own_decision(loop, kit):
    loop.robots["left"] = kit.robot(holding=True)
    loop.tick(left="y")
    loop.advance_contexts(4)  # the peer's own context when it is paused to serve
    d = loop.tick(left="y")
    left, right = d["left"], d["right"]
    assert left.mode == "peer_robot_int" and left.actor == "right" and left.skill == "push_away"
    assert right.mode == "peer_robot_int" and right.actor == "right"
    assert right.extras["for_arm"] == "left"
    assert right.extras["run_id"] == left.extras["run_id"]
    assert right.resume_policy_id == "place" and right.resume_chunk_step == 4
    assert left.resume_policy_id == "pick" and left.resume_chunk_step == 0
    assert {(e.arm, e.from_mode, e.to_mode) for e in loop.router.events} == {
        ("left", "hold", "peer_robot_int"),
        ("right", "run", "peer_robot_int"),
    }
    assert loop.router.state("right").serving_for == "left"
    run_id = left.extras["run_id"]

    loop.robots["right"] = kit.robot(busy=True)
    for _ in range(3):
        d = loop.tick(left="y")
        assert d["right"].mode == "peer_robot_int"  # keeps serving until reported
    assert loop.router.skill_finished(run_id, ok=True) is True
    loop.robots["right"] = kit.robot()
    d = loop.tick(left="y")
    assert d["right"].mode == "run"
    assert d["right"].extras["resume"] is True and d["right"].extras["reset"] is False
    assert d["right"].resume_policy_id == "place" and d["right"].resume_chunk_step == 4
    assert d["left"].mode == "hold"  # finished, not yet cleared: stays latched
    d = loop.tick(left="clear")
    assert d["left"].mode == "hold"
    d = loop.tick(left="clear")
    assert d["left"].mode == "run" and d["left"].extras["resume"] is True


@pytest.mark.parametrize("why", ["triggered", "latched", "not_free", "no_skill"])
def test_line6_unavailable_peer_falls_through_to_human(kit, why):
    lib = kit.library(self_actors=(), peer_actors=("left",) if why == "no_skill" else ("right",))
    loop = Loop(kit, lib=lib)
    right = "y" if why in ("triggered", "latched") else "clear"
    if why == "not_free":
        loop.robots["right"] = kit.robot(transition=True)
    if why == "latched":
        loop.tick(right="y")  # right latched one tick earlier, then clears
        right = "clear"
    loop.tick(left="y", right=right)
    d = loop.tick(left="y", right=right)
    assert d["left"].mode == "human_int" and d["left"].actor == HUMAN
    assert d["right"].mode != "peer_robot_int"


# --------------------------------------------------------------------------- line 7: human


def _to_human(kit, **kw):
    loop = Loop(kit, lib=kit.library(self_actors=(), peer_actors=()), **kw)
    loop.tick(left="y")
    d = loop.tick(left="y")
    assert d["left"].mode == "human_int"
    return loop, d


def test_line7_human_waits_for_approval_then_runs_until_cleared(kit):
    loop, d = _to_human(kit)
    left = d["left"]
    assert left.actor == HUMAN and left.skill == "remove_by_hand"
    assert left.target_box == kit.BOX and left.extras["approval"] == "pending"
    assert "run_id" not in left.extras and loop.router.runs() == ()
    d = loop.tick(left="y")
    assert d["left"].extras["approval"] == "pending"

    assert loop.router.approve("left") is True
    assert loop.router.approve("left") is False  # no longer pending
    d = loop.tick(left="y")
    assert d["left"].mode == "human_int" and d["left"].extras["approval"] == "approved"
    run_id = d["left"].extras["run_id"]
    assert loop.router.run(run_id).actor == HUMAN
    assert loop.router.events == ()  # approval is not a mode change

    for _ in range(3):  # cleared, but the human has not reported done: stays human_int
        d = loop.tick(left="clear")
        assert d["left"].mode == "human_int"
    assert loop.router.skill_finished(run_id, ok=True)
    d = loop.tick(left="clear")
    assert d["left"].mode == "run" and d["left"].resume_policy_id == "pick"
    assert [(e.from_mode, e.to_mode) for e in loop.events] == [
        ("run", "hold"),
        ("hold", "human_int"),
        ("human_int", "run"),
    ]


def test_line7_denied_stays_in_hold_and_is_not_asked_again(kit):
    loop, _ = _to_human(kit, config=RouterConfig(release_ticks=2, escalate_after_s=0.2))
    assert loop.router.deny("right") is False
    assert loop.router.deny("left", "operator busy") is True
    d = loop.tick(left="y")
    assert d["left"].mode == "hold" and d["left"].extras["approval"] == "denied"
    assert "denied" in d["left"].reason and "operator busy" in d["left"].reason
    (ev,) = loop.router.events
    assert (ev.from_mode, ev.to_mode) == ("human_int", "hold")
    for _ in range(10):  # neither re-selection nor escalation asks again
        assert loop.tick(left="y")["left"].mode == "hold"
    assert loop.router.state("left").denied
    loop.tick(left="clear")
    assert loop.tick(left="clear")["left"].mode == "run"


def test_line7_human_without_a_human_skill_still_exposes_the_target(kit):
    loop = Loop(kit, lib=SkillLibrary())
    loop.tick(left="y")
    d = loop.tick(left="y")
    assert d["left"].mode == "human_int" and d["left"].skill is None
    assert d["left"].target_box == kit.BOX


# --------------------------------------------------------------------------- line 8: latched


def test_line8_finished_skill_that_did_not_clear_stays_latched(loop):
    loop.tick(left="y")
    run_id = loop.tick(left="y")["left"].extras["run_id"]
    assert loop.router.skill_finished(run_id, ok=False, reason="obstacle slipped")
    assert loop.router.skill_finished(run_id, ok=False) is False  # reported once
    for _ in range(10):
        d = loop.tick(left="y")
        assert d["left"].mode == "hold"  # no retry, no escalation without a timeout
    assert "obstacle slipped" in d["left"].reason
    assert loop.router.state("left").exhausted
    assert loop.router.runs() == ()


def test_line8_timeout_escalates_to_human_only(kit):
    loop = Loop(kit, config=RouterConfig(release_ticks=2, escalate_after_s=0.45))
    loop.tick(left="y")
    d = loop.tick(left="y")
    run_id = d["left"].extras["run_id"]
    modes = [loop.tick(left="y")["left"].mode for _ in range(5)]
    assert modes[:3] == ["self_recovery"] * 3 and modes[-1] == "human_int"
    d = loop.router.decisions
    assert d["left"].extras["approval"] == "pending"
    assert d["left"].extras["cancelled_run"] == run_id
    assert loop.router.run(run_id).cancelled
    assert loop.events[-1].from_mode == "self_recovery" and loop.events[-1].to_mode == "human_int"
    # the cancelled run blocks release until the executor reports it stopped
    loop.tick(left="clear")
    assert loop.tick(left="clear")["left"].mode == "human_int"
    assert loop.router.skill_finished(run_id, ok=False, reason="cancelled")
    assert loop.tick(left="clear")["left"].mode == "run"


def test_line8_timeout_never_resumes(kit):
    loop = Loop(kit, config=RouterConfig(release_ticks=1000, escalate_after_s=0.2))
    loop.tick(left="y")
    run_id = loop.tick(left="y")["left"].extras["run_id"]
    loop.router.skill_finished(run_id, ok=True)
    for _ in range(30):  # clear, but not for the (long) window: the timeout does nothing
        d = loop.tick(left="clear")
        assert d["left"].mode == "hold"


def test_line8_peer_timeout_cancels_the_peer_run(kit):
    loop = Loop(kit, config=RouterConfig(release_ticks=2, escalate_after_s=0.25))
    loop.robots["left"] = kit.robot(holding=True)
    loop.tick(left="y")
    run_id = loop.tick(left="y")["left"].extras["run_id"]
    for _ in range(3):
        d = loop.tick(left="y")
    assert d["left"].mode == "human_int"
    assert d["right"].mode == "hold" and d["right"].extras["cancelled_run"] == run_id
    assert loop.router.skill_finished(run_id, ok=False, reason="cancelled")
    d = loop.tick(left="y")
    assert d["right"].mode == "run" and d["right"].extras["resume"] is True


# --------------------------------------------------------------------------- release window


def test_release_window_counts_consecutive_clear_ticks(kit):
    loop = Loop(kit, config=RouterConfig(release_ticks=3), lib=SkillLibrary())
    loop.tick(left="y")
    modes = [loop.tick(left=w)["left"].mode for w in ("clear", "clear", "y", "clear", "clear")]
    assert "run" not in modes
    assert loop.router.state("left").clear_ticks == 2
    assert loop.router.state("left").release_window == 3
    d = loop.tick(left="clear")
    assert d["left"].mode == "run"
    assert loop.router.state("left").releases == 1 and not loop.router.state("left").latched


def test_release_window_of_a_latched_monitor_is_its_own(kit):
    loop = Loop(kit, config=RouterConfig(release_ticks=5))
    loop.tick(left="y", n_off=4)
    d = loop.tick(left="clear", n_off=4)  # y already went through the monitor's n_off
    assert d["left"].mode == "run"


@pytest.mark.parametrize("bad", ["failsafe", "missing", "stale"])
def test_release_window_is_broken_by_a_failsafe_tick(kit, bad):
    loop = Loop(kit, config=RouterConfig(release_ticks=2))
    loop.tick(left="y")
    loop.tick(left="clear")
    assert loop.tick(left=bad)["left"].mode == "hold"
    assert loop.tick(left="clear")["left"].mode == "hold"
    assert loop.tick(left="clear")["left"].mode == "run"


def test_resume_carries_the_preserved_context_not_the_current_one(loop):
    loop.advance_contexts(11)
    loop.tick(left="y")
    loop.advance_contexts(12)  # a paused policy keeps its chunk; later contexts are ignored
    run_id = loop.tick(left="y")["left"].extras["run_id"]
    loop.advance_contexts(15)
    loop.router.skill_finished(run_id, ok=True)
    loop.tick(left="clear")
    d = loop.tick(left="clear")["left"]
    assert d.mode == "run"
    assert (d.resume_policy_id, d.resume_chunk_step) == ("pick", 11)
    assert d.extras == {"latched": False, "resume": True, "reset": False}
    assert "without reset" in d.reason


# --------------------------------------------------------------------------- both arms


def test_both_arms_triggered_each_is_decided(loop):
    loop.tick(left="y", right="y")
    d = loop.tick(left="y", right="y")
    assert d["left"].mode == "self_recovery" and d["left"].actor == "left"
    assert d["right"].mode == "self_recovery" and d["right"].actor == "right"


def test_both_arms_triggered_no_one_is_a_peer(kit):
    loop = Loop(kit, lib=kit.library(self_actors=()))
    loop.tick(left="y", right="y")
    d = loop.tick(left="y", right="y")
    assert d["left"].mode == d["right"].mode == "human_int"


def test_a_serving_peer_that_triggers_keeps_serving_then_holds(loop, kit):
    loop.robots["left"] = kit.robot(holding=True)
    loop.tick(left="y")
    run_id = loop.tick(left="y")["left"].extras["run_id"]
    d = loop.tick(left="y", right="y")
    assert d["right"].mode == "peer_robot_int" and loop.router.state("right").latched
    loop.router.skill_finished(run_id, ok=True)
    d = loop.tick(left="y", right="y")
    assert d["right"].mode == "hold"  # its own trigger, not run
    assert d["left"].mode == "hold"
    d = loop.tick(left="y", right="y")
    assert d["right"].mode == "self_recovery"  # right is free for itself again


def test_a_robot_serves_one_intervention_at_a_time(kit):
    loop = Loop(kit, lib=kit.library(self_actors=()))
    loop.tick(left="y")
    d = loop.tick(left="y")
    assert d["left"].mode == "peer_robot_int" and d["right"].extras["for_arm"] == "left"
    assert loop.router.state("left").serving_for is None
    assert len([r for r in loop.router.runs() if r.actor == "right"]) == 1


# --------------------------------------------------------------------------- fail-safe


@pytest.mark.parametrize("bad", ["failsafe", "missing", "stale"])
def test_failsafe_holds_and_starts_nothing(kit, bad):
    loop = Loop(kit)
    for _ in range(6):
        d = loop.tick(left=bad)
        assert d["left"].mode == "hold" and d["left"].extras["failsafe"] is True
        assert d["left"].skill is None and "run_id" not in d["left"].extras
    assert loop.router.runs() == ()
    assert loop.router.state("left").latched and loop.router.state("left").failsafe
    assert [(e.from_mode, e.to_mode) for e in loop.events] == [("run", "hold")]
    assert loop.events[0].failsafe is True
    assert loop.events[0].y is (None if bad == "missing" else bad == "failsafe")
    reason = d["left"].reason
    assert {"failsafe": "camera 'top'", "missing": "no intervention signal", "stale": "old"}[
        bad
    ] in reason
    assert d["right"].mode == "run"


def test_signal_without_time_is_stale(kit):
    r = Router()
    s = kit.sig("left", t=float("nan"))
    d = r.step({"left": s, "right": kit.sig("right", t=1.0)}, kit.FREE, kit.library(), now=1.0)
    assert d["left"].mode == "hold" and "no time" in d["left"].reason
    r2 = Router(RouterConfig(max_signal_age_s=None))
    d = r2.step({"left": s, "right": kit.sig("right", t=1.0)}, kit.FREE, kit.library(), now=1.0)
    assert d["left"].mode == "run"


def test_failsafe_during_self_recovery_cancels_the_run(loop):
    loop.tick(left="y")
    run_id = loop.tick(left="y")["left"].extras["run_id"]
    d = loop.tick(left="failsafe")
    assert d["left"].mode == "hold" and d["left"].extras["cancelled_run"] == run_id
    assert loop.router.run(run_id).cancelled
    d = loop.tick(left="y")  # evidence again, but the cancelled run is not reported stopped
    assert d["left"].mode == "hold"
    loop.router.skill_finished(run_id, ok=False, reason="cancelled")
    d = loop.tick(left="y")
    assert d["left"].mode == "self_recovery" and d["left"].extras["run_id"] != run_id


def test_failsafe_of_the_serving_peer_cancels_its_run(loop, kit):
    loop.robots["left"] = kit.robot(holding=True)
    loop.tick(left="y")
    run_id = loop.tick(left="y")["left"].extras["run_id"]
    d = loop.tick(left="y", right="failsafe")
    assert d["right"].mode == "hold" and d["right"].extras["failsafe"] is True
    assert d["left"].mode == "hold"
    assert loop.router.run(run_id).cancelled
    loop.router.skill_finished(run_id, ok=False, reason="cancelled")
    d = loop.tick(left="y", right="clear")
    assert d["left"].mode == "human_int"  # right is latched by its fail-safe: not a peer
    assert d["right"].mode == "hold"


def test_failsafe_withdraws_a_pending_human_request(kit):
    loop, _ = _to_human(kit)
    d = loop.tick(left="failsafe")
    assert d["left"].mode == "hold" and "approval" not in d["left"].extras
    assert loop.router.approve("left") is False


# --------------------------------------------------------------------------- contract


def test_time_must_not_go_backwards(kit):
    r = Router()
    sigs = {a: kit.sig(a, t=1.0) for a in ("left", "right")}
    r.step(sigs, kit.FREE, kit.library(), now=1.0)
    with pytest.raises(RouterError, match="backwards"):
        r.step(sigs, kit.FREE, kit.library(), now=0.5)
    with pytest.raises(RouterError, match="finite"):
        r.step(sigs, kit.FREE, kit.library(), now=math.nan)


def test_signal_under_the_wrong_arm_is_an_error(kit):
    with pytest.raises(RouterError, match="filed under"):
        Router().step({"left": kit.sig("right", t=0.0)}, kit.FREE, kit.library(), now=0.0)
    with pytest.raises(RouterError, match="unknown arm"):
        Router().step({"middle": kit.sig("middle", t=0.0)}, kit.FREE, kit.library(), now=0.0)
    with pytest.raises(PatchmonError):
        Router().state("middle")


def test_reset_forgets_everything_but_never_reuses_run_ids(loop):
    loop.tick(left="y")
    run_id = loop.tick(left="y")["left"].extras["run_id"]
    loop.router.reset()
    assert loop.router.state("left").latched is False and loop.router.runs() == ()
    assert loop.router.skill_finished(run_id, ok=True) is False
    loop.t = 0.0
    loop.tick(left="y")
    assert loop.tick(left="y")["left"].extras["run_id"] > run_id


@pytest.mark.parametrize(
    "kwargs",
    [
        {"release_ticks": 0},
        {"release_ticks": 1.5},
        {"gripper_threshold": -1},
        {"gripper_threshold": float("nan")},
        {"escalate_after_s": 0},
        {"max_signal_age_s": -0.1},
        {"gripper_thresholds": {"left": float("inf")}},
    ],
)
def test_config_rejects_bad_values(kwargs):
    with pytest.raises(ConfigError):
        RouterConfig(**kwargs)


def test_config_from_mapping():
    cfg = RouterConfig.from_mapping({"release_ticks": 4, "escalate_after_s": 10.0})
    assert cfg.release_ticks == 4 and cfg.escalate_after_s == 10.0
    with pytest.raises(ConfigError, match="unknown router setting"):
        RouterConfig.from_mapping({"release_tick": 4})


def test_decisions_are_recordable_plain_values(loop):
    loop.robots["left"] = loop.kit.robot(holding=True)
    loop.tick(left="y")
    for d in loop.tick(left="y").values():
        for v in d.extras.values():
            assert isinstance(v, bool | int | str)


def test_points_become_the_targets_world_point(kit):
    r = Router()
    lib = kit.library()
    for n in range(2):
        sigs = {"left": kit.sig("left", True, t=n * DT), "right": kit.sig("right", t=n * DT)}
        d = r.step(sigs, kit.FREE, lib, now=n * DT, points={"left": (0.3, -0.1, 0.0)})
    target = r.run(d["left"].extras["run_id"]).target
    assert target.point == (0.3, -0.1, 0.0) and target.box == kit.BOX
    assert r.state("left").target == target
