"""The dashboard's live service (backend/runtime/live.py) on the real simulated cell and a real
SQLite store with the migrations applied.

The intervention tests use the executor tests' ground-truth stand-in monitor (``TruthMonitor``:
y while the obstacle is inside the arm's corridor) so that the service's bookkeeping — pending
intervention, approval by a user, resume, events, audit — is tested apart from PATCH's
accuracy; PATCH itself closes the same loop in ``test_patch_serves_a_human_intervention``.
"""

from __future__ import annotations

import time

import pytest

from backend.runtime.live import LiveConfig, LiveService
from drivers.replay.session import ReplaySource
from drivers.sim.session import SimSource
from patchmon.clock import SimulatedClock
from patchmon.errors import ConfigError, PatchmonError
from patchmon.recording import RecordingReader
from tests.backend.runtime.test_executor import TruthMonitor


def sim(**episode) -> SimSource:
    """The simulated cell's source with the dashboard's defaults (seed 7, both tasks)."""
    return SimSource.of(**{"seed": 7, "seconds": 30.0, **episode})


@pytest.fixture
def store(empty_store):
    return empty_store


@pytest.fixture
def operator(store):
    return store.create_user(username="olga", password="a long password 1", role="operator")


def _wait(pred, timeout=60.0, step=0.02):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        v = pred()
        if v:
            return v
        time.sleep(step)
    raise AssertionError(f"timed out waiting; last: {v!r}")


def test_every_episode_is_a_session_with_its_recording(store, tmp_path):
    svc = LiveService(
        store,
        tmp_path,
        LiveConfig(
            source=sim(seconds=1.5), monitor="none", realtime=False, max_episodes=2, pause_s=0
        ),
    )
    svc.start()
    assert svc.join(120)
    assert not svc.running and svc.status()["error"] == ""
    sessions = sorted(store.list_sessions(), key=lambda s: s["id"])
    assert [s["status"] for s in sessions] == ["ended", "ended"]
    assert [s["episode"]["seed"] for s in sessions] == [7, 8]
    for s in sessions:
        assert s["outcome"]["end"] == "timeout" and s["outcome"]["ticks"] == 45
        assert s["monitor"] == "none" and s["ended_at"] is not None
        assert RecordingReader(s["recording"]).n_frames == 45
    assert svc.latest() is not None and svc.latest().frame.top is not None


def test_inject_ends_the_episode_and_runs_the_disturbance(store, operator, tmp_path):
    svc = LiveService(
        store, tmp_path, LiveConfig(source=sim(seconds=60.0), monitor="none", pause_s=0)
    )
    with pytest.raises(ConfigError, match="scenario"):
        svc.inject("C9", "right", user=operator)
    with pytest.raises(ConfigError, match="arm"):
        svc.inject("C4", "middle", user=operator)
    with pytest.raises(ConfigError, match="variant"):
        svc.inject("C4", "right", "pillow", user=operator)
    assert store.list_sessions() == [] and not svc.running  # nothing started, nothing written
    try:
        svc.start()
        _wait(lambda: svc.status()["ticks"] > 5)
        first = svc.status()["session_id"]
        st = svc.inject("C4", "right", "box", user=operator)
        assert st["running"]
        _wait(lambda: svc.status()["session_id"] not in (None, first))
        _wait(lambda: svc.status()["ticks"] > 3)
        ep = svc.status()["episode"]
        assert (ep["scenario"], ep["target_arm"], ep["variant"]) == ("C4", "right", "box")
        # real-time pacing runs: ≈ 30 Hz on a quiet machine, 4.7 Hz measured with the suite's
        # two workers on one core; the rate itself is a benchmark (bench dashboard)
        assert svc.status()["loop_hz"] > 1
    finally:
        svc.stop()
    old = store.get_session(first)
    assert old["status"] == "ended" and old["outcome"]["end"] == "injected"
    assert store.get_session(svc.status()["session_id"])["outcome"]["end"] == "stopped"
    audit = [a for a in store.list_audit() if a["action"] == "inject"]
    assert audit and audit[0]["user_id"] == operator["id"]


def _truth_service(store, tmp_path, **kw):
    # the executor tests' human-mode episode (no robot-side skill offered)
    source = sim(scenario="C4", seed=4, seconds=kw.pop("seconds", 35.0), render=False)
    source.modes = ("human_int",)
    cfg = LiveConfig(source=source, realtime=False, max_episodes=1, pause_s=0, **kw)
    svc = LiveService(store, tmp_path, cfg, monitor_factory=TruthMonitor)
    source.plan_next("C4", "right", "box")
    return svc


def test_an_operator_approves_the_human_intervention(store, operator, tmp_path):
    svc = _truth_service(store, tmp_path)
    svc.start()
    try:
        pending = _wait(lambda: svc.status()["pending"], timeout=90)
        iid = pending[0]["id"]
        assert pending[0]["arm"] == "right" and pending[0]["mode"] == "human_int"
        assert pending[0]["box"] is not None and pending[0]["t"] > 0
        assert svc.status()["arms"]["right"]["mode"] == "human_int"
        row = store.get_intervention(iid)
        assert row["status"] == "pending" and row["arm"] == "right"
        with pytest.raises(LookupError):
            svc.approve(999_999, user=operator)
        out = svc.approve(iid, user=operator)
        assert out["status"] == "approved" and out["decided_by"] == operator["id"]
        with pytest.raises(ValueError, match="not pending"):
            svc.approve(iid, user=operator)
        try:
            _wait(lambda: svc.status()["arms"]["right"]["mode"] == "run", timeout=90)
        except AssertionError:
            raise AssertionError(str(svc.status())) from None
    finally:
        svc.join(120)
    sid = store.list_sessions()[0]["id"]
    kinds = [e["kind"] for e in store.list_events(sid)]
    assert "trigger" in kinds and "approval" in kinds and "resume" in kinds
    assert (
        kinds.index("trigger")
        < kinds.index("approval")
        < len(kinds) - 1 - kinds[::-1].index("resume")
    )
    assert store.get_intervention(iid)["status"] == "done"
    s = store.get_session(sid)
    assert s["status"] == "ended" and s["outcome"]["success"]["right"] is True
    assert s["outcome"]["interventions"] == 1
    assert any(a["action"] == "intervention.approved" for a in store.list_audit())


def test_an_automatic_approval_is_stored_as_an_approval(store, tmp_path):
    """``approve_after_s`` (the study's and the feedback bench's simulated operator): the
    executor approves by itself, and the stored intervention says approved, then done — not
    cancelled as if nobody had decided."""
    svc = _truth_service(store, tmp_path, approve_after_s=0.5)
    svc.start()
    assert svc.join(180)
    sid = store.list_sessions()[0]["id"]
    (iv,) = store.list_interventions()
    assert iv["session_id"] == sid and iv["arm"] == "right"
    assert iv["status"] == "done" and iv["decided_by"] is None
    assert iv["decided_at"] is not None
    kinds = [e["kind"] for e in store.list_events(sid)]
    assert kinds.index("trigger") < kinds.index("approval")


def test_an_episode_that_ends_under_an_approved_intervention_closes_it(store, operator, tmp_path):
    """Stopped right after the approval (the simulated human still at work, or just done):
    the intervention ends cancelled or done, never left approved in an ended session."""
    svc = _truth_service(store, tmp_path)
    svc.start()
    try:
        iid = _wait(lambda: svc.status()["pending"], timeout=90)[0]["id"]
        assert svc.approve(iid, user=operator)["status"] == "approved"
    finally:
        svc.stop()
    row = store.get_intervention(iid)
    assert row["status"] in ("cancelled", "done"), row
    if row["status"] == "cancelled":
        assert row["reason"] == "the episode ended while it ran"
    assert store.list_interventions(status="approved") == []


def test_a_denied_intervention_keeps_the_arm_held(store, operator, tmp_path):
    svc = _truth_service(store, tmp_path, seconds=12.0)
    svc.start()
    try:
        iid = _wait(lambda: svc.status()["pending"], timeout=90)[0]["id"]
        out = svc.deny(iid, user=operator, reason="not now")
        assert out["status"] == "denied" and out["reason"] == "not now"
        time.sleep(0.5)
        assert svc.status()["arms"]["right"]["mode"] != "run"
    finally:
        svc.join(120)
    s = store.list_sessions()[0]
    assert s["outcome"]["success"]["right"] is False  # held to the end: the fold never happened


def test_a_failing_monitor_build_ends_the_session_abnormally(store, tmp_path):
    def broken(cell, policies):
        raise PatchmonError("the checkpoint is unreadable")

    svc = LiveService(
        store, tmp_path, LiveConfig(realtime=False, max_episodes=1), monitor_factory=broken
    )
    svc.start()
    svc.join(60)
    st = svc.status()
    assert "checkpoint is unreadable" in st["error"] and not st["running"]
    assert store.list_sessions() == [] or store.list_sessions()[0]["status"] == "ended_abnormally"


def test_a_recording_plays_through_the_live_loop(store, operator, tmp_path):
    """``--driver replay``: a recorded session played back through the live monitor, router
    and recorder as its own session (a recording cannot be steered, nor disturbed)."""
    src = LiveService(
        None,
        tmp_path / "src",
        LiveConfig(source=sim(seconds=1.0), monitor="none", realtime=False, max_episodes=1),
    )
    src.start()
    src.join(120)
    (rec,) = sorted((tmp_path / "src" / "sessions").glob("*.mcap"))
    with pytest.raises(ConfigError, match="recordings not found"):
        ReplaySource((tmp_path / "nope.mcap",))
    svc = LiveService(
        store,
        tmp_path,
        LiveConfig(
            source=ReplaySource((rec,)),
            monitor="none",
            realtime=False,
            max_episodes=1,
            pause_s=0,
        ),
    )
    with pytest.raises(ConfigError, match="simulated cell only"):
        svc.inject("C4", "right", user=operator)
    svc.start()
    svc.join(120)
    assert svc.status()["error"] == ""
    (s,) = store.list_sessions()
    assert s["driver"] == "replay" and s["status"] == "ended"
    assert s["episode"]["recording"] == str(rec) and s["outcome"]["ticks"] == 30
    assert RecordingReader(s["recording"]).n_frames == 30


def test_the_status_rates_count_events_over_a_window():
    from backend.runtime.status import Rate

    r = Rate(window_s=3.0)
    assert r.hz(0.0) == 0.0
    for k in range(31):  # 30 Hz for one second
        r.add(100.0 + k / 30.0)
    assert r.hz(101.0) == pytest.approx(30.0)
    for k in range(1, 29):  # then 7 Hz for four seconds: the window forgets the fast second
        r.add(101.0 + k / 7.0)
    assert r.hz(105.0) == pytest.approx(7.0, rel=0.05)
    assert r.hz(200.0) == 0.0


def test_the_pause_between_sessions_and_the_snapshots_run_on_the_services_clock(store, tmp_path):
    """An hour's pause between two sessions passes when the clock says so, not in real time;
    snapshots carry the clock's wall time."""
    clock = SimulatedClock(wall=1.9e9)
    cfg = LiveConfig(
        source=sim(seconds=0.5), monitor="none", realtime=False, max_episodes=2, pause_s=3600.0
    )
    svc = LiveService(store, tmp_path, cfg, clock=clock)
    svc.start()
    _wait(lambda: [s for s in store.list_sessions() if s["status"] == "ended"], timeout=120)
    clock.settle(threads=1)  # the loop waits out its pause on the clock
    assert len(store.list_sessions()) == 1 and svc.running
    assert svc.latest().wall == pytest.approx(1.9e9)
    clock.advance(3600.0)
    assert svc.join(120)
    assert [s["status"] for s in store.list_sessions()] == ["ended", "ended"]


def test_a_source_closed_while_it_waits_ends_the_loop_without_an_error(store, tmp_path):
    """A source closed before its next session came (the proxy stopped before a client
    connected) ends the live loop as a normal end: no error in the status, no traceback."""
    from drivers.session import SessionSource, SourceClosed
    from patchmon.cell import load_cell

    class _Closed(SessionSource):
        def open(self):
            raise SourceClosed("the proxy closed before a LeRobot client sent a chunk")

        def cell_config(self):
            return load_cell()

    class _Broken(_Closed):
        def open(self):
            raise RuntimeError("the source broke")

    for source, error in ((_Closed(), ""), (_Broken(), "the live loop stopped: the source broke")):
        live = LiveService(store, tmp_path / type(source).__name__, LiveConfig(source=source))
        live.start()
        live._thread.join(30)
        assert not live.running
        assert live.status()["error"] == error
