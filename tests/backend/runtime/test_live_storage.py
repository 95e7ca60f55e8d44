"""The live service on a low or full disk (backend/runtime/live.py with
backend/data/retention.py), on the real simulated cell, real SQLite and real MCAP files.

The free-space probe is injected (a function standing in for ``shutil.disk_usage``, whose
answer the test sets or derives from the real files), so the machine's disk is never filled;
the hold's re-check waits on a simulated clock. One test fills a real disk: a 1.5 MB tmpfs
mounted for it (root only; skipped elsewhere), so the write really fails with ENOSPC."""

from __future__ import annotations

import math
import os
import secrets
import shutil
import subprocess
import time
from pathlib import Path
from types import SimpleNamespace

import pytest

from backend.data.retention import GB, MB, Retention, StorageLimits
from backend.runtime.live import LiveConfig, LiveService
from drivers.sim.session import SimSource
from patchmon.cell import load_cell
from patchmon.clock import SimulatedClock
from patchmon.recording import RecordingReader, RecordingWriter


def _wait(pred, timeout=90.0, step=0.02):
    t0 = time.monotonic()
    v = None
    while time.monotonic() - t0 < timeout:
        v = pred()
        if v:
            return v
        time.sleep(step)
    raise AssertionError(f"timed out waiting; last: {v!r}")


class Disk:
    """Free space = ``base`` minus the bytes of the recordings under ``folder`` (so it shrinks
    as a session records and grows when retention deletes)."""

    def __init__(self, base: int, folder: Path) -> None:
        self.base = base
        self.folder = folder

    def __call__(self, path: Path) -> SimpleNamespace:
        used = sum(f.stat().st_size for f in self.folder.glob("*.mcap"))
        return SimpleNamespace(total=10 * GB, used=used, free=max(self.base - used, 0))


def _old_session(store, data: Path, name: str, *, pad: int = 0, label: bool = False) -> tuple:
    path = data / "sessions" / f"{name}.mcap"
    path.parent.mkdir(parents=True, exist_ok=True)
    RecordingWriter(path, load_cell(), {"pad": secrets.token_hex(pad // 2)}).close()
    sid = store.begin_session(
        cell="sim",
        driver="sim",
        monitor="none",
        checkpoint=None,
        recording=str(path),
        episode={},
        pid=os.getpid(),
    )
    store.end_session(sid, outcome={"end": "timeout"})
    if label:
        store.create_label(by=None, session_id=sid, arm="left", t0=0.0, t1=1.0, cls="C4")
    return sid, path


def _service(store, data, disk, *, seconds=1.0, episodes=1, need_mb=100.0, clock=None, **kw):
    ret = Retention(
        store, data, StorageLimits(keep_gb=0, keep_days=0, min_free_mb=need_mb), disk_usage=disk
    )
    cfg = LiveConfig(
        source=SimSource.of(seed=7, seconds=seconds),
        monitor="none",
        realtime=False,
        max_episodes=episodes,
        pause_s=0,
        **kw,
    )
    return LiveService(store, data, cfg, clock=clock or SimulatedClock(), retention=ret)


def test_a_low_disk_prunes_first_and_then_starts(empty_store, tmp_path):
    data = tmp_path / "data"
    sid_old, old = _old_session(empty_store, data, "old", pad=200_000)
    disk = Disk(100 * MB + 100_000, data / "sessions")  # short by ~100 kB with the old file
    svc = _service(empty_store, data, disk)
    svc.start()
    assert svc.join(120)
    assert not old.exists()
    assert empty_store.get_session(sid_old)["recording_pruned"].startswith("disk low (")
    new = [s for s in empty_store.list_sessions() if s["id"] != sid_old]
    assert [(s["status"], s["outcome"]["end"]) for s in new] == [("ended", "timeout")]


def test_a_full_disk_holds_the_cell_until_space_returns(empty_store, tmp_path):
    data = tmp_path / "data"
    sid_kept, kept = _old_session(empty_store, data, "labelled", pad=10_000, label=True)
    disk = Disk(50 * MB, data / "sessions")
    clock = SimulatedClock()
    svc = _service(empty_store, data, disk, clock=clock, disk_recheck_s=10.0)
    svc.start()
    try:
        hold = _wait(lambda: svc.status()["storage"]["hold"])
        free = math.floor((50 * MB - kept.stat().st_size) / MB * 10) / 10
        assert hold == f"holding: disk full ({free:.1f} MB free under {data}, need 100.0 MB)"
        st = svc.status()
        assert st["running"] and st["session_id"] is None and st["ticks"] == 0
        assert st["storage"]["min_free_mb"] == 100.0 and st["storage"]["free_mb"] is not None
        assert (
            "nothing left to delete (1 labelled, intervened or disk-full"
            in st["storage"]["warning"]
        )
        assert [s["id"] for s in empty_store.list_sessions()] == [sid_kept]  # none began
        assert kept.exists()  # a labelled recording is never pruned
        clock.settle(1)
        clock.advance(10.0)  # the next check: still full, still holding
        clock.settle(1)
        assert svc.status()["storage"]["hold"] == hold
        assert len(empty_store.list_sessions()) == 1
        disk.base = 5 * GB  # space is back
        clock.advance(10.0)
        assert svc.join(120)
    finally:
        svc.stop()
    new = [s for s in empty_store.list_sessions() if s["id"] != sid_kept]
    assert [(s["status"], s["outcome"]["end"]) for s in new] == [("ended", "timeout")]
    assert svc.status()["storage"]["hold"] == ""


def test_a_disk_that_fills_while_recording_ends_the_session_readable(empty_store, tmp_path):
    data = tmp_path / "data"
    disk = Disk(100 * MB + 300_000, data / "sessions")  # room for ~300 kB of recording
    clock = SimulatedClock()
    svc = _service(empty_store, data, disk, seconds=20.0, episodes=2, clock=clock, disk_check_s=0.2)
    svc.start()
    try:
        _wait(lambda: svc.status()["storage"]["hold"])
        ended = _wait(lambda: [s for s in empty_store.list_sessions() if s["status"] != "running"])
        first = ended[0]
        assert first["status"] == "ended" and first["outcome"]["end"] == "disk_full"
        assert (
            first["outcome"]["disk"].startswith("disk full (")
            and "need 100.0 MB" in (first["outcome"]["disk"])
        )
        n = RecordingReader(first["recording"]).n_frames
        assert 0 < n < 600  # it stopped early, and what it wrote reads back
        assert len(empty_store.list_sessions()) == 1  # no second session while full
        # retention spares the session the full disk ended (its file is the evidence), so
        # the cell holds until space returns
        clock.settle(1)
        clock.advance(10.0)
        clock.settle(1)
        assert Path(first["recording"]).exists() and svc.status()["storage"]["hold"]
        assert len(empty_store.list_sessions()) == 1
        disk.base = 5 * GB
        clock.settle(1)
        clock.advance(10.0)
        _wait(lambda: len(empty_store.list_sessions()) == 2)
    finally:
        svc.stop()
    assert all(s["status"] != "running" for s in empty_store.list_sessions())


def _mount_tmpfs(where: Path, size: str) -> bool:
    if os.geteuid() != 0 or shutil.which("mount") is None:
        return False
    where.mkdir(parents=True)
    run = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(where)], capture_output=True
    )
    return run.returncode == 0


def test_a_real_enospc_ends_the_session_and_prunes_to_make_room(empty_store, tmp_path):
    """A real full disk: the data dir is a 1.5 MB tmpfs (the database stays outside it, on
    the test's own folder), so the recording's write fails with the kernel's ENOSPC."""
    data = tmp_path / "small"
    if not _mount_tmpfs(data, "1500k"):
        pytest.skip("mounting a tmpfs needs root (and the mount command)")
    try:
        sid_old, old = _old_session(empty_store, data, "old", pad=600_000)
        svc = _service(
            empty_store,
            data,
            shutil.disk_usage,
            seconds=10.0,
            need_mb=0.4,
            disk_check_s=1e9,  # no check while recording: the write itself must find it full
        )
        svc.start()
        assert svc.join(120)
        rows = {s["id"]: s for s in empty_store.list_sessions()}
        new = next(s for i, s in rows.items() if i != sid_old)
        assert new["status"] == "ended_abnormally", new
        assert new["outcome"]["end"] == "disk_full"
        assert "No space left" in new["outcome"]["error"]
        reader = RecordingReader(new["recording"])
        frames = sum(1 for _ in reader.frames())
        assert frames > 0  # readable as far as it was written (the tail the disk refused is not)
        assert reader.error is None or "damaged" in str(reader.error)
        # after the session, retention pruned the old recording to bring back free space
        assert not old.exists() and rows[sid_old]["recording_pruned"].startswith("disk low")
        assert shutil.disk_usage(data).free >= 0.4 * MB
    finally:
        subprocess.run(["umount", "-l", str(data)], check=False)
