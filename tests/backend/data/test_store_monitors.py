"""The store's monitor versions, promotions, jobs and false-alarm labels, on a real database."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

from backend.data.store import ConflictError, NotFoundError, Store
from monitor import DEFAULT_CHECKPOINT
from patchmon.errors import ConfigError


def _copy(tmp_path: Path, name: str, extra: bytes = b"") -> Path:
    """A checkpoint file; ``extra`` bytes make its SHA-256 another one."""
    out = tmp_path / name
    shutil.copyfile(DEFAULT_CHECKPOINT, out)
    if extra:
        with open(out, "ab") as f:
            f.write(extra)
    return out


def test_register_is_idempotent_on_the_file_hash(store: Store, tmp_path: Path) -> None:
    a = store.register_version(path=DEFAULT_CHECKPOINT, kind="shipped", note="the package's")
    again = store.register_version(path=_copy(tmp_path, "same.pt"), kind="imported")
    assert again["id"] == a["id"] and again["kind"] == "shipped"
    b = store.register_version(
        path=_copy(tmp_path, "b.pt", b"x"),
        kind="calibrated",
        parent_id=a["id"],
        data={"sessions": [1, 2]},
        metrics={"calibration": {"alpha": 0.05}},
    )
    assert b["id"] != a["id"] and b["parent_id"] == a["id"] and len(b["sha256"]) == 64
    assert [v["id"] for v in store.list_versions()] == [b["id"], a["id"]]
    assert store.find_version(sha256=b["sha256"])["id"] == b["id"]
    assert store.get_version(b["id"])["data"] == {"sessions": [1, 2]}


def test_register_refuses_bad_input(store: Store, tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="no checkpoint file"):
        store.register_version(path=tmp_path / "missing.pt", kind="imported")
    with pytest.raises(ConfigError, match="version kind"):
        store.register_version(path=DEFAULT_CHECKPOINT, kind="magic")
    with pytest.raises(NotFoundError):
        store.register_version(path=DEFAULT_CHECKPOINT, kind="shipped", parent_id=999)
    assert store.list_versions() == []


def test_promote_and_rollback(store: Store, tmp_path: Path, h) -> None:
    ada = h.uid("ada")
    assert store.active_version() is None
    with pytest.raises(ConflictError, match="nothing to roll back"):
        store.rollback_version(by=ada)
    a = store.register_version(path=DEFAULT_CHECKPOINT, kind="shipped")
    b = store.register_version(path=_copy(tmp_path, "b.pt", b"b"), kind="calibrated")
    store.promote_version(a["id"], by=None, reason="first start")
    with pytest.raises(ConflictError, match="only one"):
        store.rollback_version(by=ada)
    store.promote_version(b["id"], by=ada, reason="fewer false alarms")
    assert store.active_version()["id"] == b["id"]
    assert {v["id"]: v["active"] for v in store.list_versions()} == {a["id"]: False, b["id"]: True}
    back = store.rollback_version(by=ada)
    assert back["id"] == a["id"] and store.active_version()["id"] == a["id"]
    hist = store.list_promotions()
    assert [p["version_id"] for p in hist] == [a["id"], b["id"], a["id"]]
    assert hist[0]["rollback"] and hist[0]["by_name"] == "ada"
    actions = [r["action"] for r in store.list_audit()]
    assert actions[:3] == ["monitor.rollback", "monitor.promote", "monitor.promote"]
    # a cell's own promotion wins over the every-cell one for that cell only
    store.promote_version(b["id"], by=ada, cell="bench-2")
    assert store.active_version("bench-2")["id"] == b["id"]
    assert store.active_version("sim_two_piper")["id"] == a["id"]
    assert store.active_version()["id"] == a["id"]


def test_update_version_merges_metrics(store: Store) -> None:
    v = store.register_version(path=DEFAULT_CHECKPOINT, kind="shipped", metrics={"a": 1})
    out = store.update_version(v["id"], metrics={"compare": {"2": "x"}}, note="n")
    assert out["metrics"] == {"a": 1, "compare": {"2": "x"}} and out["note"] == "n"


def test_sessions_record_their_version(store: Store) -> None:
    v = store.register_version(path=DEFAULT_CHECKPOINT, kind="shipped")
    sid = store.begin_session(
        cell="c",
        driver="sim",
        monitor="patch",
        checkpoint=v["path"],
        recording=None,
        episode={},
        pid=os.getpid(),
        monitor_version_id=v["id"],
    )
    assert store.get_session(sid)["monitor_version_id"] == v["id"]


def test_job_life_cycle(store: Store, h) -> None:
    ada = h.uid("ada")
    job = store.create_job(kind="calibrate", params={"alpha": 0.05}, by=ada, estimate={"s": 3})
    assert job["status"] == "queued" and job["created_by_name"] == "ada"
    running = store.claim_job(job["id"], pid=os.getpid())
    assert running["status"] == "running" and running["pid"] == os.getpid()
    with pytest.raises(ConflictError, match="running"):
        store.claim_job(job["id"], pid=1)
    store.update_job(job["id"], progress={"stage": "replay", "done": 1, "total": 4})
    store.update_job(job["id"], status="cancelled")
    assert store.claim_job(job["id"], pid=2)["status"] == "running"  # a resume
    done = store.update_job(job["id"], status="done", result={"version_id": 3})
    with pytest.raises(ConflictError, match="done"):
        store.claim_job(job["id"], pid=3)
    assert done["result"] == {"version_id": 3}
    assert [j["id"] for j in store.list_jobs(kind="calibrate")] == [job["id"]]
    assert store.list_jobs(status="queued") == []
    with pytest.raises(ConfigError, match="no field"):
        store.update_job(job["id"], kind="train")
    with pytest.raises(ConfigError, match="job status"):
        store.update_job(job["id"], status="exploded")
    with pytest.raises(ConfigError, match="job kind"):
        store.create_job(kind="dance", params={}, by=ada)


def test_false_alarm_labels(store: Store, h) -> None:
    sid = h.session()
    lab = store.create_label(
        by=None, session_id=sid, arm="right", t0=1.0, t1=2.0, cls="C2", false_alarm=True
    )
    assert lab["false_alarm"] is True
    assert store.list_labels(session_id=sid)[0]["false_alarm"] is True
    with pytest.raises(ConfigError, match="false alarm"):
        store.create_label(
            by=None, session_id=sid, arm="right", t0=1.0, t1=2.0, cls="C4", false_alarm=True
        )
    with pytest.raises(ConfigError, match="false alarm"):
        store.update_label(lab["id"], by=None, cls="C4")
    plain = store.create_label(by=None, session_id=sid, arm="left", t0=0, t1=1, cls="C4")
    assert plain["false_alarm"] is False
    assert store.update_label(lab["id"], by=None, false_alarm=False)["false_alarm"] is False
