"""Retention of session recordings (backend/data/retention.py) on a real SQLite file with real
small MCAP recordings: the clock (ages) and the free-space probe are injected, so a limit is
tested at its boundary without waiting days or filling the machine's disk."""

from __future__ import annotations

import datetime as dt
import errno
import math
import os
import sqlite3
import time
from pathlib import Path
from types import SimpleNamespace

import pytest
from sqlalchemy import update

from backend.data.db import RunSession
from backend.data.retention import GB, MB, Retention, StorageLimits, is_disk_full
from patchmon.cell import load_cell
from patchmon.clock import SimulatedClock
from patchmon.recording import RecordingError, RecordingReader, RecordingWriter

DAY = 86400.0


@pytest.fixture(scope="module")
def cell():
    return load_cell()


class Disk:
    """A free-space probe with a settable free size (what ``shutil.disk_usage`` answers)."""

    def __init__(self, free: int) -> None:
        self.free = free
        self.asked: list[Path] = []

    def __call__(self, path: Path) -> SimpleNamespace:
        self.asked.append(Path(path))
        return SimpleNamespace(total=10 * GB, used=10 * GB - self.free, free=self.free)


def _session(store, data, cell, name, *, age_days=1.0, now, label=False, iv=False, event=None):
    """An ended session with a real (empty) MCAP recording under ``data/sessions``."""
    path = data / "sessions" / f"{name}.mcap"
    path.parent.mkdir(parents=True, exist_ok=True)
    RecordingWriter(path, cell, {"name": name}).close()
    sid = store.begin_session(
        cell="sim",
        driver="sim",
        monitor="none",
        checkpoint=None,
        recording=str(path),
        episode={"name": name},
        pid=os.getpid(),
    )
    store.end_session(sid, outcome={"end": "timeout"})
    ended = dt.datetime.fromtimestamp(now - age_days * DAY, dt.UTC)
    with store.engine.begin() as conn:  # the injected age: when it ended
        conn.execute(
            update(RunSession)
            .where(RunSession.id == sid)
            .values(started_at=ended - dt.timedelta(minutes=1), ended_at=ended)
        )
    if label:
        store.create_label(by=None, session_id=sid, arm="left", t0=0.0, t1=1.0, cls="C4")
    if iv:
        store.open_intervention(
            session_id=sid, arm="right", t=1.0, mode="human_int", box=None, data={}
        )
    if event:
        store.add_events(sid, [{"t": 1.0, "arm": "right", "kind": event, "data": {}}])
    return sid, path


@pytest.fixture
def world(empty_store, tmp_path, cell):
    clock = SimulatedClock(wall=time.time())
    return SimpleNamespace(store=empty_store, data=tmp_path / "data", cell=cell, clock=clock)


def _make(w, *names_and_kw):
    out = {}
    now = w.clock.time()
    for name, kw in names_and_kw:
        out[name] = _session(w.store, w.data, w.cell, name, now=now, **kw)
    return out


def _size(w) -> int:
    return next((w.data / "sessions").glob("*.mcap")).stat().st_size


def test_age_limit_deletes_old_uneventful_and_triggered_but_keeps_labels_and_interventions(world):
    w = world
    s = _make(
        w,
        ("old_plain", {"age_days": 31}),
        ("old_trigger", {"age_days": 31, "event": "trigger"}),
        ("old_label", {"age_days": 40, "label": True}),
        ("old_iv", {"age_days": 40, "iv": True}),
        ("young", {"age_days": 29}),
    )
    ret = Retention(
        w.store,
        w.data,
        StorageLimits(keep_gb=0, keep_days=30, min_free_mb=0),
        clock=w.clock,
        disk_usage=Disk(5 * GB),
    )
    pruned = ret.run()
    assert sorted(p["session_id"] for p in pruned) == sorted(
        [s["old_plain"][0], s["old_trigger"][0]]
    )
    for name in ("old_plain", "old_trigger"):
        sid, path = s[name]
        assert not path.exists()
        row = w.store.get_session(sid)
        assert row["recording"] == str(path)  # the row stays and says where the file was
        assert row["recording_pruned"] == "older than 30 days"
        assert row["recording_pruned_at"] is not None
    for name in ("old_label", "old_iv", "young"):
        sid, path = s[name]
        assert path.exists() and w.store.get_session(sid)["recording_pruned"] is None
        RecordingReader(path)  # still a readable recording
    audit = [a for a in w.store.list_audit() if a["action"] == "recording.prune"]
    assert sorted(a["target"] for a in audit) == sorted(
        f"session:{s[n][0]}" for n in ("old_plain", "old_trigger")
    )
    assert all(a["user_id"] is None and a["detail"]["bytes"] > 0 for a in audit)
    assert ret.status()["last_pruned"]["session_ids"] == [p["session_id"] for p in pruned]
    assert ret.warning == ""
    # a second run finds nothing more; a day later, nothing young enough to go yet either
    assert ret.run() == []
    w.clock.advance(0.5 * DAY)
    assert ret.run() == []
    w.clock.advance(0.6 * DAY)  # "young" is now 30.1 days old
    assert [p["session_id"] for p in ret.run()] == [s["young"][0]]


def test_size_limit_deletes_oldest_uneventful_first_then_triggered(world):
    w = world
    s = _make(
        w,
        ("a_trigger", {"age_days": 5, "event": "trigger"}),
        ("b_plain", {"age_days": 4}),
        ("c_approval", {"age_days": 3, "event": "approval"}),
        ("d_plain", {"age_days": 2}),
        ("e_label", {"age_days": 6, "label": True}),
        ("f_fault", {"age_days": 1, "event": "fault"}),  # a fault alone does not protect it
    )
    size = _size(w)
    # room for 3.5 recordings: three must go — the two plain ones first (oldest first), and
    # the oldest eventful one, never the labelled one
    keep = StorageLimits(keep_gb=3.5 * size / GB, keep_days=0, min_free_mb=0)
    ret = Retention(w.store, w.data, keep, clock=w.clock, disk_usage=Disk(5 * GB))
    pruned = ret.run()
    names = {v[0]: k for k, v in s.items()}
    # the three without a trigger or an approval (a fault alone does not count), oldest first
    assert [names[p["session_id"]] for p in pruned] == ["b_plain", "d_plain", "f_fault"]
    assert all(p["reason"] == f"recordings over the {keep.keep_gb:g} GB limit" for p in pruned)
    left = sum(v[1].stat().st_size for v in s.values() if v[1].exists())
    assert ret.used() == left <= keep.keep_bytes < left + size
    # tighter: room for one — the flagged ones go, oldest first; the labelled one stays
    ret.limits = StorageLimits(keep_gb=1.5 * size / GB, keep_days=0, min_free_mb=0)
    assert [names[p["session_id"]] for p in ret.run()] == ["a_trigger", "c_approval"]
    assert s["e_label"][1].exists()
    # room for none: only the labelled one is left, so it says so instead of deleting it
    ret.limits = StorageLimits(keep_gb=0.5 * size / GB, keep_days=0, min_free_mb=0)
    assert ret.run() == []
    assert s["e_label"][1].exists()
    assert (
        "over the" in ret.warning
        and "1 labelled, intervened or disk-full session(s) are kept" in (ret.warning)
    )


def test_low_disk_deletes_until_enough_is_free(world):
    w = world
    s = _make(w, ("a", {"age_days": 3}), ("b", {"age_days": 2}), ("c", {"age_days": 1}))
    size = _size(w)

    class Shrinking(Disk):
        """Free space grows by what was deleted (the files are real; the disk is not full)."""

        def __call__(self, path):
            gone = sum(not v[1].exists() for v in s.values()) * size
            return SimpleNamespace(total=10 * GB, used=0, free=self.free + gone)

    need = 100 * MB
    disk = Shrinking(need - int(1.5 * size))
    ret = Retention(
        w.store,
        w.data,
        StorageLimits(keep_gb=0, keep_days=0, min_free_mb=need / MB),
        clock=w.clock,
        disk_usage=disk,
    )
    assert ret.low_space() == (
        f"{math.floor((need - int(1.5 * size)) / MB * 10) / 10:.1f} MB free under {w.data}, "
        "need 100.0 MB"
    )
    pruned = ret.run(why="disk low")
    assert [p["session_id"] for p in pruned] == [s["a"][0], s["b"][0]]
    assert pruned[0]["reason"].startswith("disk low (")
    assert ret.low_space() is None and ret.warning == ""
    assert s["c"][1].exists()
    assert ret.status()["last_pruned"]["why"] == "disk low"
    assert all(p == w.data for p in disk.asked)


def test_running_sessions_and_files_outside_the_data_dir_are_never_touched(world, tmp_path):
    w = world
    ((sid_old, path_old),) = _make(w, ("old", {"age_days": 90})).values()
    outside = tmp_path / "elsewhere" / "x.mcap"
    outside.parent.mkdir()
    RecordingWriter(outside, w.cell, {}).close()
    sid_out = w.store.begin_session(
        cell="sim",
        driver="replay",
        monitor="none",
        checkpoint=None,
        recording=str(outside),
        episode={},
        pid=os.getpid(),
    )
    w.store.end_session(sid_out)
    live = w.data / "sessions" / "live.mcap"
    RecordingWriter(live, w.cell, {}).close()
    sid_live = w.store.begin_session(
        cell="sim",
        driver="sim",
        monitor="none",
        checkpoint=None,
        recording=str(live),
        episode={},
        pid=os.getpid(),
    )
    ret = Retention(
        w.store,
        w.data,
        StorageLimits(keep_gb=1e-9, keep_days=1, min_free_mb=0),
        clock=SimulatedClock(wall=time.time() + 365 * DAY),
        disk_usage=Disk(5 * GB),
    )
    assert [p["session_id"] for p in ret.run()] == [sid_old]
    assert outside.exists() and live.exists() and not path_old.exists()
    assert w.store.get_session(sid_live)["recording_pruned"] is None
    assert w.store.get_session(sid_out)["recording_pruned"] is None
    assert "over the" in ret.warning  # the running one still counts


def test_limits_are_checked_and_disk_full_is_recognised():
    with pytest.raises(ValueError, match="keep_gb must be a finite number >= 0"):
        StorageLimits(keep_gb=-1)
    with pytest.raises(ValueError, match="min_free_mb"):
        StorageLimits(min_free_mb=float("nan"))
    assert StorageLimits(keep_gb=0).keep_bytes is None
    full = OSError(errno.ENOSPC, "No space left on device")
    try:
        try:
            raise full
        except OSError as exc:
            raise RecordingError(Path("x.mcap"), f"cannot write: {exc}") from exc
    except RecordingError as wrapped:
        assert is_disk_full(wrapped)
    assert is_disk_full(sqlite3.OperationalError("database or disk is full"))
    assert not is_disk_full(OSError(errno.EACCES, "Permission denied"))
    assert not is_disk_full(ValueError("full"))
