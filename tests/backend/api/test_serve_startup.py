"""``build_server``'s start-up order on a real data folder: a dead process's session is closed
and its recording recovered first, then retention runs — so a crashed session over the limit
is pruned at start-up like any ended one (it no longer counts as running)."""

from __future__ import annotations

import subprocess
from pathlib import Path

from backend.data.migrate import upgrade
from backend.data.store import Store
from backend.runtime.live import LiveConfig, default_source
from backend.serve import build_server
from patchmon.cell import load_cell
from patchmon.recording import RecordingWriter
from patchmon.settings import load_settings


def test_a_crashed_session_is_recovered_then_pruned_at_startup(tmp_path: Path) -> None:
    data = tmp_path / "data"
    rec = data / "sessions" / "crashed.mcap"
    rec.parent.mkdir(parents=True)
    url = f"sqlite:///{data / 'patchmon.db'}"
    upgrade(url)
    RecordingWriter(rec, load_cell(), {"name": "crashed"}).close()
    dead = subprocess.Popen(["true"])  # a process that has ended: its pid no longer runs
    dead.wait()
    store = Store(url)
    sid = store.begin_session(
        cell="sim",
        driver="sim",
        monitor="none",
        checkpoint=None,
        recording=str(rec),
        episode={},
        pid=dead.pid,
    )
    store.close()
    settings = load_settings(
        data_dir=data, database_url=url, keep_gb=1e-9, keep_days=0, min_free_mb=0
    )
    srv = build_server(
        settings, live_config=LiveConfig(source=default_source(), monitor="none"), view=False
    )
    try:
        row = srv.store.get_session(sid)
    finally:
        srv.close()
    assert row["status"] == "ended_abnormally"
    assert "recovered" in row["outcome"]
    assert row["recording_pruned"] and not rec.exists()
