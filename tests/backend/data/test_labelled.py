"""Operator labels as ground truth (backend/data/labelled.py): per-tick truth from labels, the
sessions a store can score (and the ones skipped, with why), intervention and false-alarm
windows, on real MCAP recordings of the simulated cell in the real database."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from backend.data.labelled import (
    INTERVENTION_LEAD_S,
    LabelError,
    WindowRules,
    approved_human,
    clean_spans,
    labelled_sessions,
    labels_to_ticks,
    most_severe,
    positive_spans,
)
from backend.data.store import NotFoundError
from drivers.sim.dataset import record_episode
from drivers.sim.episode import EpisodeConfig
from monitor.features import TickTruth
from monitor.recalibrate import CleanSpan
from patchmon.recording import RecordingReader

STRIDE = 2


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    """A real 2.5 s simulated episode (no camera images: only its clock is read here)."""
    path = tmp_path_factory.mktemp("labelled") / "ep.mcap"
    record_episode(EpisodeConfig(scenario="C1", seed=3, seconds=2.5, render=False), path)
    return path


def _times(path: Path) -> np.ndarray:
    return np.array([rf.frame.t for rf in RecordingReader(path).frames(every=STRIDE, images=False)])


def _session(store, recording: Path | str | None, *, end: bool = True) -> int:
    sid = store.begin_session(
        cell="sim_two_piper",
        driver="sim",
        monitor="patch",
        checkpoint=None,
        recording=None if recording is None else str(recording),
        episode={},
        pid=os.getpid(),
    )
    if end:
        store.end_session(sid)
    return sid


def _label(store, sid, arm, t0, t1, cls, **kw) -> dict:
    return store.create_label(by=None, session_id=sid, arm=arm, t0=t0, t1=t1, cls=cls, **kw)


def test_ticks_from_labels_most_severe_class_and_inclusive_spans():
    times = np.arange(10) * 0.1
    labels = [
        {"t0": 0.1, "t1": 0.3, "cls": "C2"},
        {"t0": 0.3, "t1": 0.5, "cls": "C4"},
        {"t0": 0.7, "t1": 0.8, "cls": "C3"},
        {"t0": 0.0, "t1": 0.9, "cls": "C1"},
    ]
    cls, ticks = labels_to_ticks(labels, times)
    assert cls == "C4"
    want_present = [0, 1, 1, 1, 1, 1, 0, 1, 1, 0]
    want_corridor = [0, 0, 0, 1, 1, 1, 0, 1, 1, 0]
    assert ticks == [
        TickTruth("C4", bool(p), bool(c)) for p, c in zip(want_present, want_corridor, strict=True)
    ]
    # a tick exactly on t0 or t1 is covered; the next one is not
    _, one = labels_to_ticks([{"t0": times[2], "t1": times[4], "cls": "C2"}], times)
    assert [t.event_present for t in one] == [k in (2, 3, 4) for k in range(10)]
    assert labels_to_ticks([], times) == (None, [])
    assert most_severe(["C1", "C3", "C2"]) == "C3" and most_severe([]) is None
    with pytest.raises(LabelError, match="unknown label class"):
        labels_to_ticks([{"t0": 0, "t1": 1, "cls": "C5"}], times)
    with pytest.raises(LabelError, match="t0 <= t1"):
        labels_to_ticks([{"t0": 0.5, "t1": 0.2, "cls": "C2"}], times)


def test_labelled_sessions_intervention_and_false_alarm_windows(store, recording):
    times = _times(recording)
    n = len(times)
    assert n == 38
    sid = _session(store, recording)
    _label(store, sid, "left", float(times[5]), float(times[12]), "C2")
    _label(store, sid, "left", float(times[13]), float(times[30]), "C4")
    _label(store, sid, "right", 0.0, float(times[-1]), "C1")
    fa = _label(store, sid, "right", float(times[20]), float(times[26]), "C1", false_alarm=True)
    iv = store.open_intervention(
        session_id=sid, arm="right", t=float(times[33]) + 0.01, mode="human_int", box=None, data={}
    )
    store.close_intervention(iv, status="approved", user_id=None)
    denied = store.open_intervention(
        session_id=sid, arm="left", t=1.0, mode="human_int", box=None, data={}
    )
    store.close_intervention(denied, status="denied", user_id=None)

    lset = labelled_sessions(store, stride=STRIDE)
    (s,) = lset.sessions
    assert s.session_id == sid and s.n_ticks == n and lset.skipped == []
    np.testing.assert_array_equal(s.tick_times, times)
    assert s.classes == {"left": "C4", "right": "C1"}
    left = s.ticks["left"]
    assert [t.event_present for t in left] == [5 <= k <= 30 for k in range(n)]
    assert [t.hit for t in left] == [13 <= k <= 30 for k in range(n)]
    assert not any(t.event_present for t in s.ticks["right"])
    assert [i["id"] for i in s.interventions] == [iv]

    wins = lset.event_windows()
    by_source = {w.source: w for w in wins}
    assert len(wins) == 2 and set(by_source) == {"intervention", "false_alarm"}
    w = by_source["intervention"]
    assert (w.arm, w.cls, w.start_tick, w.n_ticks, w.ref_id) == ("right", "C4", 19, 15, iv)
    assert (w.t0, w.t1) == (times[19], times[33])
    w = by_source["false_alarm"]
    assert (w.arm, w.cls, w.start_tick, w.n_ticks, w.ref_id) == ("right", "C1", 20, 7, fa["id"])
    # an intervention early in the session: the window is cut at the first tick
    short = lset.event_windows(WindowRules(window_ticks=40))
    w = next(x for x in short if x.source == "intervention")
    assert (w.start_tick, w.n_ticks) == (0, 34)
    report = lset.report(wins)
    assert report["by_source"] == {"label": 0, "intervention": 1, "false_alarm": 1}
    assert report["by_class"] == {"C1": 1, "C2": 0, "C3": 0, "C4": 1}
    assert report["by_source_class"]["false_alarm"] == {"C1": 1}
    assert report["sessions"] == [sid]


def test_an_approved_intervention_alone_makes_a_session_labelled(store, recording):
    sid = _session(store, recording)
    iv = store.open_intervention(
        session_id=sid, arm="left", t=2.0, mode="human_int", box=None, data={}
    )
    assert labelled_sessions(store).sessions == []  # pending: not yet an operator's word
    store.close_intervention(iv, status="approved", user_id=None)
    store.close_intervention(iv, status="done", user_id=None)
    (s,) = labelled_sessions(store).sessions
    assert s.classes == {} and [w.source for w in labelled_sessions(store).event_windows()] == [
        "intervention"
    ]
    # approved, then cancelled when the episode ended: still the operator's approval
    assert approved_human({"status": "cancelled", "data": {"cancelled_at": "x"}})
    assert not approved_human({"status": "cancelled", "data": {}})
    assert not approved_human({"status": "denied", "data": {}})


def test_sessions_that_cannot_be_scored_are_skipped_with_why(store, recording, tmp_path):
    ok = _session(store, recording)
    running = _session(store, recording, end=False)
    pruned = _session(store, recording)
    missing = _session(store, tmp_path / "gone.mcap")
    broken = tmp_path / "broken.mcap"
    broken.write_bytes(b"not an mcap file at all")
    damaged = _session(store, broken)
    unlabelled = _session(store, recording)
    for sid in (ok, running, pruned, missing, damaged):
        _label(store, sid, "left", 0.0, 1.0, "C1")
    store.mark_recording_pruned(pruned, reason="over the size limit", detail={})

    lset = labelled_sessions(store)
    assert [s.session_id for s in lset.sessions] == [ok]
    why = {s["session_id"]: s["reason"] for s in lset.skipped}
    assert set(why) == {running, pruned, missing, damaged}  # an unlabelled one is not "skipped"
    assert why[running] == "still running"
    assert "pruned" in why[pruned] and "over the size limit" in why[pruned]
    assert "missing" in why[missing]
    assert why[damaged].startswith("recording unreadable")

    asked = labelled_sessions(store, [unlabelled, ok])
    assert [s.session_id for s in asked.sessions] == [ok]
    assert asked.skipped == [
        {"session_id": unlabelled, "reason": "no label, no approved intervention"}
    ]
    with pytest.raises(NotFoundError):
        labelled_sessions(store, [ok, 10_000])
    with pytest.raises(LabelError, match="stride"):
        labelled_sessions(store, stride=0)


def test_clean_spans_are_the_c1_and_false_alarm_labels(store, recording, tmp_path):
    a = _session(store, recording)
    b = _session(store, recording)
    running = _session(store, recording, end=False)
    c1 = _label(store, a, "left", 0.0, 2.0, "C1")
    _label(store, a, "left", 2.0, 2.0, "C1")  # no length: no window
    _label(store, a, "right", 0.5, 1.5, "C4")
    fa = _label(store, b, "right", 1.0, 1.8, "C2", false_alarm=True)
    fa1 = _label(store, b, "left", 0.2, 0.9, "C1", false_alarm=True)
    _label(store, running, "left", 0.0, 1.0, "C1")

    spans = clean_spans(store)
    got = {(s.session_id, s.label_id): s for s in spans}
    assert set(got) == {(a, c1["id"]), (b, fa["id"]), (b, fa1["id"])}
    s = got[(a, c1["id"])]
    assert (s.recording, s.arm, s.t0, s.t1, s.source) == (recording, "left", 0.0, 2.0, "C1")
    assert got[(b, fa["id"])].source == "false_alarm" and got[(b, fa["id"])].arm == "right"
    assert got[(b, fa1["id"])].source == "false_alarm"
    assert all(isinstance(x, CleanSpan) for x in spans)
    assert {x.session_id for x in clean_spans(store, [b])} == {b}


def test_passing_spans_and_positive_spans(store, recording):
    """Recalibration's negatives with ``passing`` (C2 / C3 labels too) and its positives: C4
    labels and the approved interventions no C4 label covers."""
    sid = _session(store, recording)
    _label(store, sid, "left", 0.0, 2.0, "C1")
    c2 = _label(store, sid, "left", 2.0, 3.0, "C2")
    c4 = _label(store, sid, "right", 1.0, 3.0, "C4")
    covered = store.open_intervention(
        session_id=sid, arm="right", t=2.0, mode="human_int", box=None, data={}
    )
    store.close_intervention(covered, status="approved", user_id=None)
    alone = store.open_intervention(
        session_id=sid, arm="left", t=2.5, mode="human_int", box=None, data={}
    )
    store.close_intervention(alone, status="approved", user_id=None)
    pending = store.open_intervention(
        session_id=sid, arm="left", t=1.0, mode="human_int", box=None, data={}
    )
    assert pending
    assert {s.source for s in clean_spans(store)} == {"C1"}
    passing = {(s.label_id, s.source) for s in clean_spans(store, passing=True)}
    assert (c2["id"], "C2") in passing and all(src != "C4" for _, src in passing)
    pos = positive_spans(store)
    assert [(s.source, s.arm, s.label_id) for s in pos] == [
        ("C4", "right", c4["id"]),
        ("intervention", "left", None),
    ]
    iv = pos[1]
    assert iv.t0 == pytest.approx(2.5 - INTERVENTION_LEAD_S) and iv.t1 > 2.5
    assert all(isinstance(x, CleanSpan) and x.recording == recording for x in pos)
