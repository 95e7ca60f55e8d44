"""The monitor jobs in the background (backend/runtime/jobs.py, monitor_jobs.py): real job
processes (``python -m backend.cli monitor job-run``) on a real SQLite file, over real MuJoCo
recordings labelled clean and a real (tiny) PATCH checkpoint as the parent version.

Submit → progress in the row → done with a registered version (recalibrated, retrained, then
compared); a queued job waits for the running one; cancel mid-training → ``cancelled`` with the
work folder kept → resume → done, continuing from the last finished epoch; ``recover()`` of a
running job whose process is gone; bad parameters → a clear error and no row."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import shutil  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import pytest  # noqa: E402
import torch  # noqa: E402

from backend.data.migrate import upgrade  # noqa: E402
from backend.data.store import ConflictError, Store  # noqa: E402
from backend.runtime.jobs import JobRunner, ProgressWriter  # noqa: E402
from backend.runtime.monitor_jobs import (  # noqa: E402
    _train_inputs,
    base_dataset,
    check_params,
    clean_sessions,
)
from drivers.sim.dataset import DatasetSizes, build_dataset  # noqa: E402
from monitor.dynamics import DynamicsConfig  # noqa: E402
from monitor.patch import PatchMonitor, fit_patch  # noqa: E402
from monitor.training import TrainingConfig  # noqa: E402
from patchmon.contracts import ARMS  # noqa: E402
from patchmon.dataset import Dataset  # noqa: E402
from patchmon.errors import ConfigError  # noqa: E402
from patchmon.recording import RecordingReader  # noqa: E402

torch.set_num_threads(1)

TIMEOUT_S = 900.0  # waiting for a job process on a busy 2-core machine; never a pass condition
TINY = TrainingConfig(
    dynamics=DynamicsConfig.light(hidden=32, n_res=1), batch_size=8, lr=3e-3, stride=2, epochs=1
)


def _sizes() -> DatasetSizes:
    return DatasetSizes(
        train=2, clean=0, eval_per_class=0, rack=0, unseen_per_class=0, unseen_rack=0, seconds=1.5
    )


class World:
    """One database, one data folder, a parent version, two sessions labelled clean."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self.base = root / "base"
        build_dataset(self.base, _sizes(), workers=1)
        self.data_dir = root / "data"
        self.parent_ckpt = root / "parent.pt"
        # fitted into the jobs' latent cache: a train job encodes only the sessions' recordings
        fit_patch(
            self.base,
            self.parent_ckpt,
            training=TINY,
            cache_dir=self.data_dir / "latent_cache",
            progress=False,
            threads=1,
        )
        self.url = f"sqlite:///{root / 'patchmon.db'}"
        upgrade(self.url)
        self.store = Store(self.url)
        self.admin = self.store.create_user(username="ada", password="admin-pass-1", role="admin")
        self.parent = self.store.register_version(path=self.parent_ckpt, kind="imported")
        self.store.promote_version(self.parent["id"], by=self.admin["id"], reason="test")
        self.sessions = []
        # the sessions' recordings: copies of the base episodes (other files to the cache)
        for i, src in enumerate(Dataset.open(self.base).paths("train")):
            rec = root / "recordings" / f"session-{i}.mcap"
            rec.parent.mkdir(exist_ok=True)
            shutil.copyfile(src, rec)
            reader = RecordingReader(rec)
            sid = self.store.begin_session(
                cell=reader.cell.name,
                driver="sim",
                monitor="patch",
                checkpoint=str(self.parent_ckpt),
                recording=str(rec),
                episode={"scenario": "C1"},
                pid=os.getpid(),
                monitor_version_id=self.parent["id"],
            )
            self.store.end_session(sid)
            t1 = max(rf.frame.t for rf in reader.frames(images=False))
            for arm in ARMS:
                # the first session's left arm: a false alarm (C1: nothing needed a person),
                # a window of its own for compare (the 1.5 s recordings are too short for the
                # label truth's candidate windows)
                self.store.create_label(
                    by=self.admin["id"],
                    session_id=sid,
                    arm=arm,
                    t0=0.0,
                    t1=t1,
                    cls="C1",
                    false_alarm=(i == 0 and arm == "left"),
                )
            self.sessions.append(sid)
        # a session with a C4 label is not clean
        other = self.store.begin_session(
            cell="x", driver="sim", monitor="patch", checkpoint=None, recording=str(rec),
            episode={}, pid=os.getpid(),
        )  # fmt: skip
        self.store.end_session(other)
        self.store.create_label(
            by=self.admin["id"], session_id=other, arm="left", t0=0.0, t1=0.5, cls="C4"
        )
        self.runner = JobRunner(self.store, self.data_dir, db_url=self.url, nice=5)

    def wait(self, job_id: int, until=("done", "failed", "cancelled")) -> dict:
        deadline = time.monotonic() + TIMEOUT_S
        while time.monotonic() < deadline:
            self.runner.poll()
            job = self.store.get_job(job_id)
            if job["status"] in until:
                return job
            time.sleep(0.05)
        raise AssertionError(f"job {job_id} still {job['status']} after {TIMEOUT_S:.0f} s")

    def log(self, job: dict) -> str:
        p = Path(job["work_dir"]) / "job.log"
        return p.read_text() if p.exists() else "(no job.log)"


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    w = World(tmp_path_factory.mktemp("jobs"))
    yield w
    w.runner.close(cancel=True)
    w.store.close()
    assert not [p for p in w.runner._procs.values() if p.poll() is None]


def test_bad_parameters_are_refused_and_make_no_row(world):
    before = len(world.store.list_jobs(limit=1000))
    cases = [
        ("train", {"epochs": 0}, "epochs must be a whole number in \\[1, 1000\\]"),
        ("train", {"mode": "warm"}, "mode must be one of finetune, scratch"),
        ("train", {"bogus": 1}, "a train job takes no bogus; its parameters: version_id"),
        ("train", {"version_id": 999}, "version_id 999: no such monitor version"),
        ("train", {"session_ids": [10_000]}, "no session 10000"),
        ("train", {"base_data": str(world.root / "none")}, "base_data: .*not found"),
        ("train", {"lr": True}, "lr must be a number"),
        ("calibrate", {"alpha": 1.5}, "alpha must be a number in \\(0, 1\\)"),
        ("compare", {}, "candidate_id is required"),
        ("compare", {"candidate_id": world.parent["id"]}, "both version"),
        ("sing", {}, "job kind must be one of calibrate, train, compare"),
        ("train", {"name": "../x"}, "name must be a file name"),
    ]
    for kind, params, match in cases:
        with pytest.raises(ConfigError, match=match):
            world.runner.submit(kind, params, by=world.admin["id"])
    assert len(world.store.list_jobs(limit=1000)) == before


def test_the_base_d_train_of_a_retrain():
    """The job's base_data, else the parent's recorded base, else the data its checkpoint was
    trained on where that folder is here; else none, said why."""
    fake = {"id": 9, "path": "/nowhere/parent.pt", "data": {}}
    base, note = base_dataset({}, fake)
    assert base is None and "no base D_train" in note
    assert base_dataset({"base_data": "/d"}, fake) == ("/d", "the job's base_data")
    with pytest.raises(ConfigError, match="from scratch needs the base D_train"):
        _train_inputs({"mode": "scratch"}, [{"id": 1}], None)
    with pytest.raises(ConfigError, match="nothing to train on"):
        _train_inputs({}, [], None)


def test_the_sessions_labelled_clean(world):
    assert [s["id"] for s in clean_sessions(world.store)] == world.sessions
    assert check_params(world.store, "train", {"epochs": 2}) == {"epochs": 2}
    # the parent was fitted on the base dataset, which is here: that is its base D_train
    base, note = base_dataset({}, world.parent)
    assert base == str(world.base.resolve()) or base == str(world.base)
    assert "checkpoint was trained on" in note


def test_jobs_run_in_the_background_and_register_versions(world):
    """A calibrate and a train job submitted together: the first runs, the second waits in the
    queue; both end done with a new version (its parent, data and metrics); the row had
    progress and an estimate; then a compare job scores both against the parent."""
    params = {"mode": "finetune", "epochs": 1, "base_data": str(world.base), "lr": 1e-3}
    est = world.runner.estimate("train", params)
    assert est["sessions"] == 2 and est["episodes"] == 4 and est["seconds"] > 0
    assert est["episodes_cached"] == 2  # the base episodes, encoded by the parent's fit
    cal = world.runner.submit("calibrate", {"alpha": 0.1}, by=world.admin["id"])
    train = world.runner.submit("train", params, by=world.admin["id"])
    assert world.store.get_job(cal["id"])["status"] in ("queued", "running")
    assert world.store.get_job(train["id"])["status"] == "queued"  # one job at a time
    assert world.runner.process(cal["id"]) is not None
    assert world.runner.process(train["id"]) is None
    assert train["estimate"]["ticks_to_encode"] == est["ticks_to_encode"] > 0

    cal = world.wait(cal["id"])
    assert cal["status"] == "done", world.log(cal)
    train = world.wait(train["id"])
    assert train["status"] == "done", world.log(train)

    v = world.store.get_version(cal["result"]["version_id"])
    assert v["kind"] == "calibrated" and v["parent_id"] == world.parent["id"]
    assert v["data"]["session_ids"] == world.sessions and v["data"]["alpha"] == 0.1
    assert v["data"]["spans"] == {"C1": 3, "false_alarm": 1}
    assert "calibration" in v["metrics"] and v["created_by"] == world.admin["id"]
    assert Path(v["path"]).parent == world.data_dir / "monitors"

    t = world.store.get_version(train["result"]["version_id"])
    assert t["kind"] == "trained" and t["parent_id"] == world.parent["id"]
    assert t["data"]["session_ids"] == world.sessions and t["data"]["mode"] == "finetune"
    assert t["data"]["base_data"] == str(world.base)
    assert t["data"]["episodes"] == {"base": 2, "sessions": 2}
    arms = t["metrics"]["train"]["arms"]
    assert set(arms) == set(ARMS) and all(a["epochs"] == 1 for a in arms.values())
    mon = PatchMonitor.from_checkpoint(t["path"])
    assert mon.extra["train_summary"]["init_from"] == world.parent["path"]
    # progress was written while it ran, ending where the fit ended
    prog = train["progress"]
    assert prog["stage"] == "train right" and prog["done"] == prog["total"] > 0
    assert prog["message"] == "done"
    assert "running" in world.log(train) and train["pid"] and train["error"] == ""
    assert Path(train["work_dir"]).is_dir()

    cmp_ = world.runner.submit(
        "compare",
        {"candidate_id": t["id"], "current_id": world.parent["id"]},
        by=world.admin["id"],
    )
    assert cmp_["estimate"]["sessions"] == 3 and cmp_["estimate"]["seconds"] > 0
    cmp_ = world.wait(cmp_["id"])
    assert cmp_["status"] == "done", world.log(cmp_)
    res = cmp_["result"]
    assert res["candidate_id"] == t["id"] and res["current_id"] == world.parent["id"]
    assert res["n_matched"] == 1  # the false-alarm window, in both reports
    assert set(res["changes"]) >= {"false_alarm_removed", "detection_lost"}
    assert res["current"]["checkpoint"] == world.parent["path"]
    merged = world.store.get_version(t["id"])["metrics"]
    assert merged["compare"]["current_id"] == world.parent["id"] and "train" in merged
    assert "changed" not in merged["compare"]


def test_cancel_mid_training_then_resume_continues_the_same_epochs(world):
    epochs = 12
    job = world.runner.submit(
        "train",
        {"mode": "finetune", "epochs": epochs, "base_data": str(world.base)},
        by=world.admin["id"],
    )
    ckpt = Path(job["work_dir"]) / "monitor.work" / "dynamics.left.pt"
    deadline = time.monotonic() + TIMEOUT_S
    while not ckpt.exists():  # the left arm's first epoch is done
        world.runner.poll()
        assert world.store.get_job(job["id"])["status"] in ("queued", "running"), world.log(job)
        assert time.monotonic() < deadline
        time.sleep(0.02)
    running = world.store.get_job(job["id"])
    assert running["status"] == "running"
    base_nice = os.getpriority(os.PRIO_PROCESS, 0)
    assert os.getpriority(os.PRIO_PROCESS, running["pid"]) == min(19, base_nice + 5)
    world.runner.cancel(job["id"], by=world.admin["id"])
    job = world.wait(job["id"])
    assert job["status"] == "cancelled", world.log(job)
    assert "resume continues it" in job["progress"]["message"]
    saved = torch.load(ckpt, weights_only=True)
    k = int(saved["epoch"])
    assert 1 <= k < epochs  # stopped inside the left arm's fit
    assert (Path(job["work_dir"]) / "plan.json").is_file()
    with pytest.raises(ConflictError, match="nothing to cancel"):
        world.runner.cancel(job["id"], by=None)

    job = world.runner.resume(job["id"], by=world.admin["id"])
    job = world.wait(job["id"])
    assert job["status"] == "done", world.log(job)
    hist = job["result"]["summary"]["arms"]["left"]["history"]
    assert [h["epoch"] for h in hist] == list(range(1, epochs + 1))
    # the first k epochs are the saved ones (their timings too): continued, not restarted
    assert hist[:k] == saved["history"]
    assert "(resume)" in world.log(job)
    with pytest.raises(ConflictError, match="only a cancelled or failed job resumes"):
        world.runner.resume(job["id"], by=None)


def test_a_failing_job_ends_failed_with_one_line_and_its_traceback_in_the_log(world):
    """A job whose parent checkpoint has gone since it was queued: the row says why in one
    line, the traceback is in job.log, the process exits 1."""
    gone = world.root / "gone.pt"
    shutil.copyfile(world.parent_ckpt, gone)
    with gone.open("ab") as f:
        f.write(b"another file")  # another SHA-256: another version
    v = world.store.register_version(path=gone, kind="imported")
    gone.unlink()
    job = world.store.create_job(kind="train", params={"version_id": v["id"]}, by=None)
    deadline = time.monotonic() + TIMEOUT_S
    while world.runner.process(job["id"]) is None:  # the previous job's process may be exiting
        assert time.monotonic() < deadline
        world.runner.poll()
        time.sleep(0.05)
    proc = world.runner.process(job["id"])
    job = world.wait(job["id"])
    assert proc.wait(timeout=TIMEOUT_S) == 1
    assert job["status"] == "failed" and job["ended_at"]
    assert job["error"].startswith("CheckpointError: ") and str(gone) in job["error"]
    assert "\n" not in job["error"] and "Traceback" not in job["error"]
    assert "Traceback (most recent call last)" in world.log(job)


def test_a_queued_job_is_cancelled_at_once(world):
    blocker = world.store.create_job(kind="train", params={}, by=None)
    world.store.update_job(blocker["id"], status="running", pid=os.getpid())  # "running" here
    try:
        job = world.runner.submit("calibrate", {}, by=None)
        assert job["status"] == "queued" and world.runner.process(job["id"]) is None
        job = world.runner.cancel(job["id"], by=None)
        assert job["status"] == "cancelled" and job["ended_at"]
    finally:
        world.store.update_job(blocker["id"], status="failed")


def test_recover_fails_running_jobs_whose_process_is_gone(world):
    gone = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True)  # fmt: skip
    dead_pid = int(gone.stdout)
    rows = {}
    for name, pid in (("dead", dead_pid), ("alive", os.getpid()), ("reused", os.getpid())):
        j = world.store.create_job(kind="train", params={}, by=None)
        world.store.claim_job(j["id"], pid=pid)
        rows[name] = j["id"]
    # a pid now held by a process that started after the job was claimed: not the job's
    import datetime as dt

    world.store.update_job(rows["reused"], started_at=dt.datetime(2020, 1, 1, tzinfo=dt.UTC))
    failed = world.runner.recover()
    assert sorted(failed) == sorted([rows["dead"], rows["reused"]])
    for name in ("dead", "reused"):
        j = world.store.get_job(rows[name])
        assert j["status"] == "failed" and "resume continues it" in j["error"]
    assert world.store.get_job(rows["alive"])["status"] == "running"
    world.store.update_job(rows["alive"], status="failed")


def test_progress_is_written_about_once_a_second_with_an_eta(world):
    job = world.store.create_job(kind="train", params={}, by=None)
    now = [100.0]
    w = ProgressWriter(world.store, job["id"], clock=lambda: now[0])
    w("encode", 1, 10, "a")
    assert world.store.get_job(job["id"])["progress"]["done"] == 1  # a new stage: at once
    now[0] += 0.5
    w("encode", 5, 10, "b")
    assert world.store.get_job(job["id"])["progress"]["done"] == 1  # within the second
    now[0] += 0.6
    w("encode", 6, 10, "c")
    p = world.store.get_job(job["id"])["progress"]
    assert (
        p["done"] == 6 and p["message"] == "c" and p["eta_s"] == pytest.approx(1.1 * 4 / 6, abs=0.1)
    )
    w("train left", 1, 4)
    assert world.store.get_job(job["id"])["progress"]["stage"] == "train left"
    assert w.writes == 3
    world.store.update_job(job["id"], status="failed")
