"""Recordings beyond one disk (backend/data/recordings.py): a real simulated live session ends
with ``recordings_url`` set, its MCAP is copied through fsspec (its in-process ``memory://``
filesystem, a real fsspec implementation, or a ``file://`` folder), its row names the URL, and
Review, both exports, scoring and retention read or delete it there; a failed copy keeps the
local file and is retried after the next session."""

from __future__ import annotations

import datetime as dt
import json
import logging
import os
import uuid
from pathlib import Path

import fsspec
import pytest
from sqlalchemy import update

from backend.data import review
from backend.data.db import RunSession
from backend.data.export import export_dataset
from backend.data.export_lerobot import export_sessions_lerobot
from backend.data.labelled import labelled_sessions
from backend.data.recordings import RecordingUploader, recording_cache, review_file
from backend.data.retention import Retention, StorageLimits
from backend.runtime.live import LiveConfig, LiveService
from drivers.sim.session import SimSource
from patchmon.clock import SimulatedClock
from patchmon.errors import ConfigError
from patchmon.recording import RecordingReader, location
from patchmon.settings import load_settings

pytestmark = pytest.mark.sqlite_only  # the store's part (move_recording) is one audited UPDATE


@pytest.fixture
def bucket():
    """A fresh ``memory://`` prefix, removed after the test."""
    name = f"recs-{uuid.uuid4().hex}"
    yield f"memory://{name}/fleet"
    fs = fsspec.filesystem("memory")
    if fs.exists(f"/{name}"):
        fs.rm(f"/{name}", recursive=True)


def _live(store, data: Path, uploader: RecordingUploader | None, *, episodes: int = 1):
    cfg = LiveConfig(
        source=SimSource.of(seed=7, seconds=1.0),
        monitor="none",
        realtime=False,
        max_episodes=episodes,
        pause_s=0,
    )
    svc = LiveService(store, data, cfg, clock=SimulatedClock(), recordings=uploader)
    svc.start()
    assert svc.join(120)
    return svc


def _age(store, sid: int, days: float) -> None:
    ended = dt.datetime.now(dt.UTC) - dt.timedelta(days=days)
    with store.engine.begin() as conn:
        conn.execute(
            update(RunSession)
            .where(RunSession.id == sid)
            .values(started_at=ended - dt.timedelta(minutes=1), ended_at=ended)
        )


def test_an_ended_session_is_uploaded_and_read_back_through_fsspec(
    store, settings, tmp_path, bucket
):
    settings = settings.model_copy(update={"recordings_url": bucket})
    uploader = RecordingUploader.from_settings(store, settings)
    assert uploader is not None and not uploader.keep_local
    _live(store, settings.data_dir, uploader)
    (s,) = store.list_sessions()
    name = Path(s["recording"]).name
    assert s["status"] == "ended" and s["recording"] == f"{bucket}/{s['cell']}/{name}"
    assert not list((settings.data_dir / "sessions").glob("*.mcap"))  # the local copy is gone
    audit = [a for a in store.list_audit() if a["action"] == "recording.move"]
    assert audit[0]["detail"]["to"] == s["recording"]
    assert audit[0]["detail"]["from"].endswith(f"sessions/{name}")
    remote = RecordingReader(s["recording"])
    assert remote.n_frames == 30 and remote.meta["session_id"] == s["id"]

    # Review: the frame and the timeline read the cached local copy of the URL
    local = review_file(s["recording"], settings)
    assert local.parent == (settings.data_dir / "cache" / "recordings").absolute()
    assert local.read_bytes() == fsspec.open(s["recording"], "rb").open().read()
    jpeg, meta = review.frame_view(local, 0.5, ["P"])
    assert jpeg[:2] == b"\xff\xd8" and abs(meta["t"] - 0.5) < 0.02
    assert review.timeline(local)["n_frames"] == 30
    assert review_file(s["recording"], settings) == local  # the second read: the same copy
    direct, _ = review.frame_view(s["recording"], 0.5, ["P"])  # review itself reads URLs too
    assert direct == jpeg and review.timeline(s["recording"])["n_frames"] == 30

    # both exports read it through fsspec
    store.create_label(by=None, session_id=s["id"], arm="left", t0=0.0, t1=0.9, cls="C1")
    out = export_dataset(store, tmp_path / "export", [s["id"]])
    copied = tmp_path / "export" / "recordings" / f"session-{s['id']}.mcap"
    assert out["n_episodes"] == 1 and copied.read_bytes() == local.read_bytes()
    lr = export_sessions_lerobot(store, tmp_path / "lerobot", [s["id"]])
    assert lr["n_episodes"] == 1 and lr["n_frames"] == 30
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".lerobot.")]  # fetched: gone
    # scoring reads the URL as it is (a Path would turn memory:// into memory:/)
    (ls,) = labelled_sessions(store, [s["id"]], stride=2).sessions
    assert ls.recording == s["recording"] and len(ls.tick_times) == 15

    # retention: the age limit deletes the uploaded copy through fsspec; disk limits never do
    ret = Retention(
        store,
        settings.data_dir,
        StorageLimits(keep_gb=0, keep_days=30, min_free_mb=0),
        recordings_url=bucket,
    )
    store.delete_label(store.list_labels(session_id=s["id"])[0]["id"], by=None)
    assert ret.run() == [] and location.exists(s["recording"])  # a day old: kept
    _age(store, s["id"], 31)
    (pruned,) = ret.run()
    assert pruned["session_id"] == s["id"] and pruned["bytes"] == local.stat().st_size
    assert not location.exists(s["recording"])
    assert store.get_session(s["id"])["recording_pruned"] == "older than 30 days"


def test_retention_never_touches_a_url_outside_recordings_url(store, tmp_path, bucket):
    data = tmp_path / "data"
    _live(store, data, RecordingUploader(store, data, bucket))
    (s,) = store.list_sessions()
    _age(store, s["id"], 90)
    limits = StorageLimits(keep_gb=0, keep_days=30, min_free_mb=0)
    assert Retention(store, data, limits).run() == []  # no recordings_url: not ours
    other = Retention(store, data, limits, recordings_url=bucket + "-other")
    assert other.run() == [] and location.exists(s["recording"])


def test_a_failed_upload_keeps_the_local_file_and_is_retried(store, tmp_path, caplog):
    data = tmp_path / "data"
    target = tmp_path / "shelf"
    target.write_text("a file where the recordings' folder should be")
    uploader = RecordingUploader(store, data, f"file://{target}", keep_local=True)
    with caplog.at_level(logging.WARNING, logger="backend.data.recordings"):
        _live(store, data, uploader)
    (s,) = store.list_sessions()
    local = Path(s["recording"])
    assert local.is_file() and local.parent == data / "sessions"  # the row keeps the local path
    lines = [r.getMessage() for r in caplog.records if "upload to" in r.getMessage()]
    assert len(lines) == 1 and f"session {s['id']}" in lines[0] and str(local) in lines[0]
    assert uploader.last_error.startswith(f"session {s['id']}: ")

    target.unlink()  # the store is back: the next session's end uploads both
    _live(store, data, uploader)
    rows = sorted(store.list_sessions(), key=lambda r: r["id"])
    assert len(rows) == 2 and uploader.last_error == ""
    for r in rows:
        name = Path(r["recording"]).name
        assert r["recording"] == f"file://{target}/{r['cell']}/{name}"
        assert RecordingReader(r["recording"]).n_frames == 30
        assert (data / "sessions" / name).is_file()  # keep_local_recordings: both kept
    assert uploader.run() == []  # nothing left that is local


def test_a_running_session_and_a_foreign_file_are_never_uploaded(store, tmp_path, bucket):
    data = tmp_path / "data"
    elsewhere = tmp_path / "elsewhere.mcap"
    elsewhere.write_bytes(b"not ours")
    for rec in (str(elsewhere), str(data / "sessions" / "running.mcap")):
        (data / "sessions").mkdir(parents=True, exist_ok=True)
        Path(rec).write_bytes(b"x")
        sid = store.begin_session(
            cell="sim", driver="sim", monitor="none", checkpoint=None, recording=rec,
            episode={}, pid=os.getpid(),
        )  # fmt: skip
        if rec == str(elsewhere):
            store.end_session(sid, outcome={"end": "timeout"})
    assert RecordingUploader(store, data, bucket).run() == []
    assert sorted(s["recording"] for s in store.list_sessions()) == sorted(
        [str(elsewhere), str(data / "sessions" / "running.mcap")]
    )


def test_settings_and_errors(store, tmp_path):
    plain = load_settings(data_dir=tmp_path)
    assert plain.recordings_url == "" and RecordingUploader.from_settings(store, plain) is None
    with pytest.raises(ConfigError, match="s3:// needs the fsspec package s3fs"):
        RecordingUploader(store, tmp_path, "s3://bucket/prefix")  # at start, not after a session
    cache = recording_cache(load_settings(data_dir=tmp_path, recordings_cache_gb=0.5))
    assert cache.max_bytes == 500_000_000 and cache.folder == tmp_path / "cache" / "recordings"


def test_review_frame_over_the_api_reads_a_url_recording(dash_factory, store, settings, bucket):
    """``GET /api/sessions/{id}/frame`` and ``/timeline`` of a session whose row names a URL."""
    settings = settings.model_copy(update={"recordings_url": bucket})
    _live(store, settings.data_dir, RecordingUploader.from_settings(store, settings))
    (s,) = store.list_sessions()
    assert s["recording"].startswith("memory://")
    dash = dash_factory(settings_=settings)
    c = dash.client("vera")
    r = c.get(f"/api/sessions/{s['id']}/frame", params={"t": 0.5, "layers": "P"})
    assert r.status_code == 200 and r.headers["content-type"] == "image/jpeg", r.text
    assert r.content[:2] == b"\xff\xd8" and float(r.headers["X-Frame-T"]) == pytest.approx(
        0.5, abs=0.02
    )
    tl = c.get(f"/api/sessions/{s['id']}/timeline").json()
    assert tl["n_frames"] == 30
    fsspec.filesystem("memory").rm(s["recording"].removeprefix("memory://"))
    recording_cache(settings).clear()
    r = c.get(f"/api/sessions/{s['id']}/frame", params={"t": 0.5})
    assert r.status_code == 404 and "is missing" in json.dumps(r.json())
