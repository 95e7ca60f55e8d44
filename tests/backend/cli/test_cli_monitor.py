"""``patchmon monitor ...`` in-process through ``backend.cli.main`` on a real SQLite file, the
shipped PATCH checkpoint and a real recorded episode: list, register, promote, rollback, and a
recalibration and a compare run as real background jobs (``monitor job-run`` processes)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from backend.data.migrate import upgrade
from backend.data.store import Store
from drivers.sim.dataset import record_episode
from drivers.sim.episode import EpisodeConfig
from monitor import DEFAULT_CHECKPOINT, PatchMonitor
from patchmon.contracts import ARMS
from patchmon.recording import RecordingReader
from tests.backend.cli.test_cli_errors import assert_one_error, cli

pytestmark = pytest.mark.xdist_group("cli_monitor")


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> dict:
    """A database with one ended session (a 2 s clean episode, labelled C1 on both arms: two
    recalibration windows per arm) and the shipped checkpoint registered and promoted."""
    root = tmp_path_factory.mktemp("cli_monitor")
    rec = root / "c1.mcap"
    record_episode(EpisodeConfig(scenario="C1", seed=3, seconds=2.0), rec)
    url = f"sqlite:///{root / 'patchmon.db'}"
    upgrade(url)
    store = Store(url)
    shipped = store.register_version(path=DEFAULT_CHECKPOINT, kind="shipped")
    store.promote_version(shipped["id"], by=None, reason="test")
    reader = RecordingReader(rec)
    sid = store.begin_session(
        cell=reader.cell.name, driver="sim", monitor="patch", checkpoint=shipped["path"],
        recording=str(rec), episode={"scenario": "C1"}, pid=os.getpid(),
        monitor_version_id=shipped["id"],
    )  # fmt: skip
    store.end_session(sid)
    t1 = max(rf.frame.t for rf in reader.frames(images=False))
    for arm in ARMS:
        store.create_label(by=None, session_id=sid, arm=arm, t0=0.0, t1=t1, cls="C1")
    store.close()
    other = root / "other.pt"
    mon = PatchMonitor.from_checkpoint(DEFAULT_CHECKPOINT)
    mon.save(other, extra={**mon.extra, "note": "another file"})
    return {"url": url, "root": root, "shipped": shipped, "other": other, "session": sid}


def test_list_register_promote_rollback(capsys, world) -> None:
    url = world["url"]
    code, out, _ = cli(capsys, "monitor", "register", str(world["other"]), "--url", url,
                       "--note", "a copy")  # fmt: skip
    assert code == 0 and out.startswith("version ")
    vid = int(out.split()[1])
    code, out, _ = cli(capsys, "monitor", "list", "--url", url)
    assert code == 0 and "imported" in out and "shipped" in out and "a copy" in out
    code, out, _ = cli(capsys, "monitor", "promote", str(vid), "--url", url, "--reason", "t")
    assert code == 0 and f"version {vid}" in out and "next episode" in out
    store = Store(url)
    try:
        assert store.active_version()["id"] == vid
        code, out, _ = cli(capsys, "monitor", "rollback", "--url", url)
        assert code == 0 and f"version {world['shipped']['id']}" in out
        assert store.active_version()["id"] == world["shipped"]["id"]
        assert store.list_audit()[0]["action"] == "monitor.rollback"
    finally:
        store.close()


def _error(capsys, *args: str) -> tuple[int, str]:
    code, _, err = cli(capsys, *args)
    return code, err


def test_mistakes_are_one_error_line(capsys, world, tmp_path: Path) -> None:
    url = world["url"]
    assert_one_error(*_error(capsys, "monitor", "promote", "999", "--url", url), "not found")
    assert_one_error(
        *_error(capsys, "monitor", "register", str(tmp_path / "none.pt"), "--url", url), "none.pt"
    )
    assert_one_error(
        *_error(capsys, "monitor", "calibrate", "--url", url, "--sessions", "x,y"), "--sessions"
    )
    assert_one_error(
        *_error(capsys, "monitor", "list", "--url", f"sqlite:///{tmp_path / 'no.db'}"),
        "db upgrade",
    )


def test_calibrate_then_compare_as_jobs(capsys, world) -> None:
    url, data = world["url"], world["root"] / "data"
    code, out, err = cli(capsys, "monitor", "calibrate", "--url", url, "--data-dir", str(data),
                         "--alpha", "0.2")  # fmt: skip
    assert code == 0, err
    assert "estimate:" in err and "done" in out and "registered" in out
    vid = int(out.split("version ")[1].split()[0])
    store = Store(url)
    try:
        v = store.get_version(vid)
        assert v["kind"] == "calibrated" and v["parent_id"] == world["shipped"]["id"]
        assert v["metrics"]["calibration"]["alpha"] == 0.2
        (job,) = [j for j in store.list_jobs() if j["kind"] == "calibrate"]
        assert job["status"] == "done" and job["created_by"] is None
    finally:
        store.close()
    code, out, err = cli(capsys, "monitor", "compare", str(vid), "--url", url,
                         "--data-dir", str(data))  # fmt: skip
    assert code == 0, err
    assert f"candidate (v{vid})" in out and "false alarm removed" in out
    code, out, _ = cli(capsys, "monitor", "list", "--url", url)
    assert code == 0 and "ρ_on" in out
