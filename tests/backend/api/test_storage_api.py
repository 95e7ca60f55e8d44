"""Storage in the API: ``GET /api/live`` carries the real LiveService's storage (free space,
recordings, limits, last pruning, the disk-full hold), and a session whose recording retention
pruned says so in its row, its timeline and the export — on real SQLite and MCAP files with an
injected free-space probe and a simulated clock for the hold's re-check."""

from __future__ import annotations

import os
import time
from types import SimpleNamespace

from pydantic import TypeAdapter

from backend.api import models as m
from backend.data.retention import GB, MB, Retention, StorageLimits
from backend.runtime.live import LiveConfig, LiveService
from drivers.sim.session import SimSource
from patchmon.cell import load_cell
from patchmon.clock import SimulatedClock
from patchmon.recording import RecordingWriter


def _wait(pred, timeout=60.0):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if v := pred():
            return v
        time.sleep(0.02)
    raise AssertionError("timed out")


def test_live_status_shows_the_disk_full_hold_and_pruned_sessions_say_so(
    dash_factory, store, tmp_path
) -> None:
    data = tmp_path / "live"
    path = data / "sessions" / "old.mcap"
    path.parent.mkdir(parents=True)
    RecordingWriter(path, load_cell(), {}).close()
    old = store.begin_session(
        cell="sim",
        driver="sim",
        monitor="none",
        checkpoint=None,
        recording=str(path),
        episode={},
        pid=os.getpid(),
    )
    store.end_session(old)
    free = [50 * MB]
    ret = Retention(
        store,
        data,
        StorageLimits(keep_gb=20, keep_days=30, min_free_mb=100),
        disk_usage=lambda p: SimpleNamespace(total=GB, used=0, free=free[0]),
    )
    clock = SimulatedClock()
    svc = LiveService(
        store,
        data,
        LiveConfig(
            source=SimSource.of(seed=7, seconds=0.5),
            monitor="none",
            realtime=False,
            max_episodes=1,
            pause_s=0,
        ),
        clock=clock,
        retention=ret,
    )
    d = dash_factory(live=svc)
    vera, olga = d.client("vera"), d.client("olga")
    svc.start()
    try:
        _wait(lambda: svc.status()["storage"]["hold"])
        body = vera.get("/api/live").json()
        TypeAdapter(m.LiveStatus).validate_python(body)
        st = body["storage"]
        assert st["hold"] == f"holding: disk full (50.0 MB free under {data}, need 100.0 MB)"
        assert (st["keep_gb"], st["keep_days"], st["min_free_mb"]) == (20.0, 30.0, 100.0)
        assert st["free_mb"] == 50.0 and st["recordings_mb"] == 0.0
        # the low disk pruned the old, uneventful recording first (not enough: still holding)
        assert st["last_pruned"]["session_ids"] == [old] and st["last_pruned"]["why"] == "disk low"
        assert body["running"] and body["session_id"] is None
    finally:
        svc.stop()
    row = vera.get(f"/api/sessions/{old}").json()
    TypeAdapter(m.RunSession).validate_python(row)
    assert row["recording"] == str(path) and row["recording_pruned"].startswith("disk low (")
    assert row["recording_pruned_at"] is not None
    r = vera.get(f"/api/sessions/{old}/timeline")
    assert r.status_code == 404 and "was pruned at" in r.json()["detail"]
    r = olga.post("/api/export", json={"session_ids": [old]})
    assert r.status_code in (400, 404, 409, 422) and "recording pruned" in r.json()["detail"]
    assert vera.get(f"/api/sessions/{old}/events").status_code == 200  # the row is kept
