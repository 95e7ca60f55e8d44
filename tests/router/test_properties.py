"""Properties of PATCH-Router over random sequences of signals, availability and executor
reports (skill runs finishing, approvals, denials)."""

from __future__ import annotations

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from patchmon.contracts import ARMS
from router import Router, RouterConfig

KINDS = ("clear",) * 6 + ("y",) * 6 + ("failsafe", "missing", "stale")
FAILSAFE = ("failsafe", "missing", "stale")
DT = 0.1

arm_tick = st.tuples(
    st.sampled_from(KINDS),
    st.booleans(),  # the signal carries a monitor latch with n_off > 1
    st.sampled_from(("free",) * 6 + ("holding", "effort", "busy", "transition")),
)
report = st.one_of(
    st.tuples(st.just("finish"), st.integers(0, 3), st.booleans()),
    st.tuples(st.just("approve"), st.sampled_from(ARMS), st.just(False)),
    st.tuples(st.just("deny"), st.sampled_from(ARMS), st.just(False)),
)
tick = st.tuples(arm_tick, arm_tick, st.lists(report, max_size=2))
scenario = st.fixed_dictionaries(
    {
        "ticks": st.lists(tick, min_size=1, max_size=60),
        "release_ticks": st.integers(1, 3),
        "escalate": st.sampled_from((None, 0.3, 1.0)),
        "self_actors": st.sampled_from(((), ("left",), ("left", "right"))),
        "peer_actors": st.sampled_from(((), ("right",), ("left", "right"))),
        "human": st.booleans(),
        # an arm that is nearly always clear, so that it can serve as a peer
        "quiet": st.sampled_from((None, "left", "right")),
    }
)


def _robot(kit, what: str):
    return {
        "free": kit.robot(),
        "holding": kit.robot(holding=True),
        "effort": kit.robot(effort=0.9),
        "busy": kit.robot(busy=True),
        "transition": kit.robot(transition=True),
    }[what]


def _run(kit, sc):
    """Play a scenario; yield (signals kinds, windows, previous modes, decisions, events,
    router) per tick."""
    router = Router(
        RouterConfig(release_ticks=sc["release_ticks"], escalate_after_s=sc["escalate"])
    )
    lib = kit.library(
        self_actors=sc["self_actors"], peer_actors=sc["peer_actors"], human=sc["human"]
    )
    prev = {arm: "run" for arm in ARMS}
    for n, (left, right, reports) in enumerate(sc["ticks"]):
        t = (n + 1) * DT
        for what, a, ok in reports:  # the executor's reports since the last tick
            if what == "finish":
                runs = router.runs()
                if runs:
                    router.skill_finished(runs[a % len(runs)].run_id, ok=ok)
            elif what == "approve":
                router.approve(a)
            else:
                router.deny(a, "no")
        signals, kinds, windows, robots = {}, {}, {}, {}
        for arm, (kind, latched, avail) in zip(ARMS, (left, right), strict=True):
            if arm == sc["quiet"]:
                kind = "y" if kind == "stale" else "clear"
            kinds[arm] = kind
            windows[arm] = 1 if latched else sc["release_ticks"]
            robots[arm] = _robot(kit, avail)
            if kind == "missing":
                continue
            signals[arm] = kit.sig(
                arm,
                y=kind == "y",
                t=t - (5.0 if kind == "stale" else 0.0),
                seq=n,
                failsafe=kind == "failsafe",
                n_off=4 if latched else None,
            )
        ctxs = {arm: kit.ctx("p-" + arm, n % 20) for arm in ARMS}
        decisions = router.step(signals, robots, lib, now=t, contexts=ctxs)
        yield kinds, windows, dict(prev), decisions, router.events, router
        prev = {arm: d.mode for arm, d in decisions.items()}


SETTINGS = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@SETTINGS
@given(sc=scenario)
def test_a_triggered_arm_is_never_run(kit, sc):
    for kinds, _, _, decisions, _, router in _run(kit, sc):
        for arm in ARMS:
            if kinds[arm] == "y":
                assert decisions[arm].mode != "run"
                assert router.state(arm).latched


@SETTINGS
@given(sc=scenario)
def test_a_failsafe_always_holds_and_starts_nothing(kit, sc):
    for kinds, _, _, decisions, _, router in _run(kit, sc):
        for arm in ARMS:
            if kinds[arm] in FAILSAFE:
                d = decisions[arm]
                assert d.mode == "hold" and d.extras["failsafe"] is True
                assert d.skill is None and "run_id" not in d.extras
                live = [r for r in router.runs() if not r.cancelled]
                assert not [r for r in live if arm in (r.actor, r.target_arm)]


@SETTINGS
@given(sc=scenario)
def test_run_only_through_clearance_or_never_triggered(kit, sc):
    clear_streak = dict.fromkeys(ARMS, 0)
    triggered = dict.fromkeys(ARMS, False)  # a non-clear signal since the arm last ran
    for kinds, windows, prev, decisions, _, router in _run(kit, sc):
        for arm in ARMS:
            if kinds[arm] == "clear":
                clear_streak[arm] += 1
            else:
                clear_streak[arm] = 0
                triggered[arm] = True
            d = decisions[arm]
            if d.mode == "run" and prev[arm] != "run":
                assert d.extras["resume"] is True and d.extras["reset"] is False
                if triggered[arm]:
                    assert clear_streak[arm] >= windows[arm], (arm, clear_streak, windows)
            if d.mode == "run" and triggered[arm] and prev[arm] == "run":
                # never triggered while running means nothing latched: this tick is clear
                assert kinds[arm] == "clear"
            if d.mode != "run" and not router.state(arm).latched:
                # not latched yet not running: serving the peer or waiting on a cancelled run
                assert d.actor == arm and d.extras.get("for_arm") or "cancelled_run" in d.extras
            if d.mode == "run":
                triggered[arm] = False


@SETTINGS
@given(sc=scenario)
def test_events_exactly_at_mode_changes(kit, sc):
    for _, _, prev, decisions, events, _ in _run(kit, sc):
        changed = {(a, prev[a], d.mode) for a, d in decisions.items() if d.mode != prev[a]}
        assert {(e.arm, e.from_mode, e.to_mode) for e in events} == changed
        assert len(events) == len(changed)


@SETTINGS
@given(sc=scenario)
def test_one_intervention_per_robot_and_peers_only_when_untriggered(kit, sc):
    seen_runs: set[int] = set()
    for kinds, _, _, decisions, _, router in _run(kit, sc):
        actors = [r.actor for r in router.runs() if r.actor in ARMS]
        assert len(actors) == len(set(actors))
        for arm in ARMS:
            d = decisions[arm]
            run_id = d.extras.get("run_id")
            if d.mode == "peer_robot_int" and d.actor == arm and run_id not in seen_runs:
                # a new peer run: its actor was neither triggered nor latched
                assert kinds[arm] == "clear"
            if isinstance(run_id, int):
                seen_runs.add(run_id)


@settings(max_examples=40, deadline=None)
@given(sc=scenario)
def test_deterministic(kit, sc):
    first = [(repr(d), repr(e)) for _, _, _, d, e, _ in _run(kit, sc)]
    again = [(repr(d), repr(e)) for _, _, _, d, e, _ in _run(kit, sc)]
    assert first == again
