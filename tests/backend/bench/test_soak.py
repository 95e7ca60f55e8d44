"""The soak benchmark's audit (``backend.bench.soak.audit``) on a real database and real
recordings: it must find every kind of loss it claims to check. (The soak itself is a
benchmark — ``patchmon bench soak`` — not a test.)"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

from backend.bench.soak import SoakConfig, _Kill, _Log, audit
from backend.cli import main
from backend.data.migrate import upgrade
from backend.data.store import Store
from patchmon.errors import ConfigError
from patchmon.recording import RecordingReader


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, float]:
    """A real 1 s simulated episode and the time of its last frame."""
    out = tmp_path_factory.mktemp("rec") / "ep.mcap"
    try:
        main(["sim", "record", "--seconds", "1", "--out", str(out)])
    except SystemExit as exc:
        assert exc.code in (0, None), f"sim record failed with {exc.code}"
    last = max(rf.frame.t for rf in RecordingReader(out).frames(images=False))
    return out, float(last)


def _data(tmp_path: Path) -> tuple[Path, Store]:
    data = tmp_path / "data"
    (data / "sessions").mkdir(parents=True)
    url = f"sqlite:///{data / 'patchmon.db'}"
    upgrade(url)
    return data, Store(url)


def _session(store: Store, rec: Path | None) -> int:
    return store.begin_session(
        cell="sim_two_piper",
        driver="sim",
        monitor="patch",
        checkpoint=None,
        recording=str(rec) if rec is not None else None,
        episode={"scenario": "C4"},
        pid=os.getpid(),
    )


def test_a_clean_run_has_no_problems(tmp_path: Path, recording) -> None:
    src, last = recording
    data, store = _data(tmp_path)
    rec = shutil.copy(src, data / "sessions" / "a.mcap")
    sid = _session(store, Path(rec))
    store.end_session(sid, status="ended")
    log = _Log()
    log.sessions_seen = {sid}
    found = audit(data, log, [], 0.6)
    store.close()
    assert found["problems"] == []
    assert found["sessions"] == 1 and found["by_status"] == {"ended": 1}
    assert found["recorded_frames"] >= 25


def test_it_finds_each_kind_of_loss(tmp_path: Path, recording) -> None:
    src, last = recording
    data, store = _data(tmp_path)
    # a killed session whose recording lost its tail: the operator saw 2 s past its end
    torn = data / "sessions" / "killed.mcap"
    shutil.copy(src, torn)
    killed = _session(store, torn)
    store.end_session(killed, status="ended_abnormally")  # and no outcome.recovered
    # a killed session whose recording retention pruned: its loss is read from the outcome
    pruned = _session(store, data / "sessions" / "pruned.mcap")
    kept = {"frames": 9, "t_start": 0.0, "t_end": 0.3}
    store.end_session(pruned, status="ended_abnormally", outcome={"recovered": kept})
    store.mark_recording_pruned(pruned, reason="size limit", detail={})
    # a session still running, one whose recording vanished, one the database never had
    running = _session(store, None)
    gone = _session(store, data / "sessions" / "gone.mcap")
    store.end_session(gone, status="ended")
    iid = store.open_intervention(
        session_id=killed, arm="left", t=0.5, mode="human_int", box=None, data={}
    )
    log = _Log()
    log.sessions_seen = {killed, running, gone, 999}
    done = store.open_intervention(
        session_id=killed, arm="right", t=0.6, mode="human_int", box=None, data={}
    )
    store.close_intervention(done, status="approved", user_id=None, reason="")
    store.close_intervention(done, status="done", user_id=None, reason="evidence cleared")
    # the operator approved both; one is still pending in the database, one has since finished
    log.decisions = {iid: "approved", done: "approved"}
    log.injects = [{"scenario": "C4", "arm": "left"}]  # never audited
    log.errors_5xx = ["GET /api/sessions → 500"]
    kills = [
        _Kill(at_s=60.0, session_id=killed, t_seen=last + 2.0, seq_seen=None, trigger_seen={}),
        _Kill(at_s=90.0, session_id=pruned, t_seen=1.3, seq_seen=None, trigger_seen=None),
    ]
    found = audit(data, log, kills, 0.6)
    store.close()
    text = "\n".join(found["problems"])
    assert "1 session(s) left running" in text
    assert "[999]" in text
    assert f"session {gone}: recording" in text and "missing" in text
    assert f"killed session {pruned}: recording ends at t=0.3 s" in text and "1.000 s lost" in text
    assert found["kill_loss_s"] == [pytest.approx(1.0)] and found["pruned_recordings"] == 1
    assert f"intervention {iid}: decided approved, stored pending" in text
    assert f"intervention {done}:" not in text  # approved, then done: the lifecycle
    assert f"interventions left open in ended sessions: [{iid}]" in text
    assert "1 injections made, 0 audited" in text
    assert "HTTP 5xx" in text
    assert f"killed session {killed}: the restart did not recover its recording" in text
    assert "pruned.mcap is missing" not in text  # the database says it was pruned


def test_a_killed_session_within_the_bound_passes(tmp_path: Path, recording) -> None:
    src, last = recording
    data, store = _data(tmp_path)
    rec = shutil.copy(src, data / "sessions" / "k.mcap")
    sid = _session(store, Path(rec))
    kept = {"frames": 30, "t_start": 0.0, "t_end": last}
    store.end_session(sid, status="ended_abnormally", outcome={"recovered": kept})
    log = _Log()
    kills = [_Kill(at_s=1.0, session_id=sid, t_seen=last + 0.2, seq_seen=None, trigger_seen=None)]
    found = audit(data, log, kills, 0.6)
    store.close()
    assert found["problems"] == []
    assert found["kill_loss_s_max"] == pytest.approx(0.2, abs=0.02)


@pytest.mark.parametrize(
    "kw", [{"minutes": 0}, {"minutes": 2000}, {"kill_every_s": 1}, {"inject_every_s": 0}]
)
def test_a_senseless_config_is_refused(kw) -> None:
    with pytest.raises(ConfigError):
        SoakConfig(**kw).check()
