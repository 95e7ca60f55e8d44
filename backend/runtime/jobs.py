"""Background monitor jobs, each in its own niced process (the live cell's loop keeps the CPU).

:class:`JobRunner` lives in the server: :meth:`~JobRunner.submit` checks a job's parameters
(:func:`backend.runtime.monitor_jobs.check_params`; a bad one is a ``ConfigError`` and no row),
stores the estimate shown before it starts, queues it and starts its process when fewer than
``max_running`` jobs run::

    python -m backend.cli monitor job-run ID --url URL --data-dir DIR --nice N

in a process group of its own, output appended to ``work_dir/job.log`` (``work_dir`` is
``data_dir/jobs/<id>``). :meth:`~JobRunner.poll` (the server calls it on a timer and on the job
routes) reaps ended processes and starts queued jobs; :meth:`~JobRunner.cancel` sends SIGTERM to
a running job's process group (a queued job is cancelled at once); :meth:`~JobRunner.resume`
queues a cancelled or failed job again, which continues from its ``work_dir``;
:meth:`~JobRunner.recover` (at start) marks a ``running`` job whose process is gone (or whose pid
now belongs to a later process: a reboot, a reused pid) ``failed``.

The job process (:func:`run_job`) claims its row, turns SIGTERM into ``cancelled() -> True``
(the job stops at its next batch, recording or frame, keeps ``work_dir`` and ends
``cancelled``), writes its progress about once a second (:class:`ProgressWriter`: stage,
done / total, message, eta_s), and ends ``done`` with its result or ``failed`` with a one-line
error (the traceback goes to ``job.log``), exiting 1 on failure.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import traceback
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from backend.data.store import ConflictError, Store, process_started_at
from backend.runtime.monitor_jobs import JobCancelled, check_params, estimate_job, json_ready
from patchmon.errors import ConfigError, PatchmonError

log = logging.getLogger(__name__)

PID_SLACK_S = 2.0
"""A pid whose process started more than this after its job claimed it is another process
(``/proc``'s start time is exact to a clock tick, the boot time to a second)."""


def _repo_root() -> Path:
    return Path(__file__).resolve().parents[2]


class JobRunner:
    """Queues, starts, cancels, resumes and reaps the monitor jobs of one server (module
    docstring). ``db_url``: the database the job processes open (the store's);
    ``python``: the interpreter they run on; ``nice``: their niceness increment."""

    def __init__(
        self,
        store: Store,
        data_dir: Path | str,
        *,
        db_url: str,
        python: str = sys.executable,
        nice: int = 10,
        max_running: int = 1,
    ) -> None:
        if max_running < 1:
            raise ValueError(f"max_running must be >= 1, got {max_running}")
        self.store = store
        self.data_dir = Path(data_dir)
        self.db_url = db_url
        self.python = python
        self.nice = int(nice)
        self.max_running = int(max_running)
        self._procs: dict[int, subprocess.Popen] = {}
        self._lock = threading.RLock()

    # ------------------------------------------------------------------ API

    def estimate(self, kind: str, params: Mapping[str, Any]) -> dict[str, Any]:
        """What a job would cost (parameters checked first). Its inputs not being usable (a
        recording unreadable, a dataset broken) is a ``ConfigError`` too."""
        p = check_params(self.store, kind, params)
        try:
            return estimate_job(self.store, kind, p, data_dir=self.data_dir)
        except ConfigError:
            raise
        except PatchmonError as exc:
            raise ConfigError(f"cannot start a {kind} job: {exc}") from exc

    def submit(self, kind: str, params: Mapping[str, Any], *, by: int | None) -> dict[str, Any]:
        """Check, estimate and queue a job, starting it when nothing else runs; its row."""
        p = check_params(self.store, kind, params)
        est = self.estimate(kind, p)
        job = self.store.create_job(kind=kind, params=p, by=by, estimate=json_ready(est))
        work = self.data_dir / "jobs" / str(job["id"])
        work.mkdir(parents=True, exist_ok=True)
        self.store.update_job(job["id"], work_dir=str(work))
        self.poll()
        return self.store.get_job(job["id"])

    def cancel(self, job_id: int, *, by: int | None) -> dict[str, Any]:
        """Cancel a queued job now, or ask a running one to stop (SIGTERM to its process
        group; it ends ``cancelled`` at its next batch). A job that ended: ConflictError."""
        with self._lock:
            job = self.store.get_job(job_id)
            proc = self._procs.get(job_id)
            if proc is not None and proc.poll() is None and job["status"] == "queued":
                # started, not claimed yet: stop the process, and the row says cancelled
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.pid, signal.SIGTERM)
            if job["status"] == "queued":
                return self.store.update_job(
                    job_id, status="cancelled", ended_at=_now(), progress=_said("cancelled")
                )
            if job["status"] != "running":
                raise ConflictError(f"job {job_id} is {job['status']}: nothing to cancel")
            pid = job["pid"]
            if pid is None or not self._ours(job):
                # not started by a process we can signal: it cannot be running any more
                return self._interrupted(job)
            try:
                os.killpg(pid, signal.SIGTERM)
            except ProcessLookupError:
                return self._interrupted(job)
            prog = {**(job["progress"] or {}), "message": "cancelling: stops at its next step"}
            return self.store.update_job(job_id, progress=prog)

    def resume(self, job_id: int, *, by: int | None) -> dict[str, Any]:
        """Queue a cancelled or failed job again; it continues from its work folder."""
        with self._lock:
            job = self.store.get_job(job_id)
            if job["status"] not in ("cancelled", "failed"):
                raise ConflictError(
                    f"job {job_id} is {job['status']}: only a cancelled or failed job resumes"
                )
            self.store.update_job(job_id, status="queued", error="", ended_at=None, pid=None)
        self.poll()
        return self.store.get_job(job_id)

    def recover(self) -> list[int]:
        """Mark ``failed`` every ``running`` job of this host whose process is gone; their ids."""
        failed = []
        for job in self.store.list_jobs(status="running", limit=10_000):
            if job["host"] not in (None, socket.gethostname()):
                continue
            if job["id"] in self._procs or self._ours(job):
                continue
            self._interrupted(job)
            failed.append(job["id"])
        return failed

    def poll(self) -> None:
        """Reap ended job processes, then start queued jobs while fewer than ``max_running``
        run."""
        with self._lock:
            for job_id, proc in list(self._procs.items()):
                rc = proc.poll()
                if rc is None:
                    continue
                del self._procs[job_id]
                job = self.store.get_job(job_id)
                # the row is still this process's (not resumed since) and it never ended it
                if job["pid"] == proc.pid and job["status"] in ("running", "queued"):
                    self.store.update_job(
                        job_id,
                        status="failed",
                        ended_at=_now(),
                        error=f"the job process exited with code {rc} before it finished; "
                        f"see {job['work_dir']}/job.log",
                    )
            running = {j["id"] for j in self.store.list_jobs(status="running", limit=10_000)}
            free = self.max_running - len(running | set(self._procs))
            if free <= 0:
                return
            queued = [
                j
                for j in sorted(self.store.list_jobs(status="queued", limit=10_000), key=_id)
                if j["id"] not in self._procs
            ]
            for job in queued[:free]:
                self._start(job)

    def close(self, *, cancel: bool = False, timeout: float = 30.0) -> None:
        """Stop tracking the job processes; ``cancel``: SIGTERM them first and wait up to
        ``timeout`` s for each (left running, a job ends on its own and writes its row)."""
        with self._lock:
            for proc in self._procs.values():
                if cancel and proc.poll() is None:
                    with contextlib.suppress(ProcessLookupError):
                        os.killpg(proc.pid, signal.SIGTERM)
            for proc in self._procs.values():
                if cancel:
                    try:
                        proc.wait(timeout)
                    except subprocess.TimeoutExpired:
                        os.killpg(proc.pid, signal.SIGKILL)
                        proc.wait()
            if cancel:
                self.poll()
            self._procs.clear()

    def process(self, job_id: int) -> subprocess.Popen | None:
        """The process this runner started for ``job_id`` (None: none, or reaped)."""
        return self._procs.get(job_id)

    # ------------------------------------------------------------------ internals

    def command(self, job_id: int) -> list[str]:
        return [
            self.python,
            "-m",
            "backend.cli",
            "monitor",
            "job-run",
            str(job_id),
            "--url",
            self.db_url,
            "--data-dir",
            str(self.data_dir),
            "--nice",
            str(self.nice),
        ]

    def _start(self, job: dict[str, Any]) -> None:
        work = Path(job["work_dir"] or self.data_dir / "jobs" / str(job["id"]))
        work.mkdir(parents=True, exist_ok=True)
        env = dict(os.environ)
        root = str(_repo_root())
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        with open(work / "job.log", "ab") as out:
            proc = subprocess.Popen(
                self.command(job["id"]),
                stdin=subprocess.DEVNULL,
                stdout=out,
                stderr=subprocess.STDOUT,
                cwd=root,
                env=env,
                start_new_session=True,
            )
        self._procs[job["id"]] = proc
        # the process claims the row (status running) itself; until then it stays queued
        self.store.update_job(
            job["id"],
            pid=proc.pid,
            host=socket.gethostname(),
            work_dir=str(work),
            progress=_said("starting"),
        )
        log.info("job %s (%s) started as pid %s", job["id"], job["kind"], proc.pid)

    def _ours(self, job: Mapping[str, Any]) -> bool:
        """Whether the job's pid is still its process (alive, started no later than the job
        was claimed)."""
        pid = job.get("pid")
        if pid is None:
            return False
        proc = self._procs.get(job["id"])
        if proc is not None:
            return proc.poll() is None
        started = process_started_at(int(pid))
        if started is None:
            return False
        claimed = job.get("started_at")
        if claimed is None or started == 0.0:
            return True
        at = dt.datetime.fromisoformat(claimed)
        if at.tzinfo is None:
            at = at.replace(tzinfo=dt.UTC)
        return started <= at.timestamp() + PID_SLACK_S

    def _interrupted(self, job: Mapping[str, Any]) -> dict[str, Any]:
        return self.store.update_job(
            job["id"],
            status="failed",
            ended_at=_now(),
            error="interrupted (its process is gone); resume continues it",
        )


def _id(job: Mapping[str, Any]) -> int:
    return int(job["id"])


def _now() -> dt.datetime:
    return dt.datetime.now(dt.UTC)


def _said(message: str) -> dict[str, Any]:
    return {"stage": "", "done": None, "total": None, "message": message, "eta_s": None}


# --------------------------------------------------------------------------- the job process


class ProgressWriter:
    """A job's ``progress(stage, done, total, message="")``: written to its row at most every
    ``every`` s of ``clock`` (and at each new stage), with ``eta_s`` from the stage's rate."""

    def __init__(
        self,
        store: Store,
        job_id: int,
        *,
        every: float = 1.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.store, self.job_id, self.every, self.clock = store, job_id, every, clock
        self._stage: str | None = None
        self._stage_t0 = 0.0
        self._last = -float("inf")
        self.latest: dict[str, Any] = {}
        self.writes = 0

    def __call__(self, stage: str, done: float, total: float, message: str = "") -> None:
        now = self.clock()
        if stage != self._stage:
            self._stage, self._stage_t0 = stage, now
            self._last = -float("inf")
        eta = None
        elapsed = now - self._stage_t0
        if total and done and elapsed > 0:
            eta = round(elapsed * (total - done) / done, 1)
        self.latest = {
            "stage": stage,
            "done": done,
            "total": total,
            "message": message,
            "eta_s": eta,
        }
        if now - self._last >= self.every or (total and done >= total):
            self.flush()
            self._last = now

    def flush(self, **changes: Any) -> None:
        if self.latest or changes:
            self.latest = {**self.latest, **changes}
            self.store.update_job(self.job_id, progress=json_ready(self.latest))
            self.writes += 1


def run_job(
    job_id: int,
    *,
    db_url: str,
    data_dir: Path | str,
    runners: Mapping[str, Callable[..., dict[str, Any]]],
    nice: int = 0,
) -> int:
    """Run job ``job_id`` in this process (the body of ``patchmon monitor job-run``): 0 when
    it is done or cancelled, 1 when it failed, 3 when it could not be claimed."""
    if nice > 0 and hasattr(os, "nice"):
        os.nice(nice)
    store = Store(db_url)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        job = store.get_job(job_id)
        resume = job["started_at"] is not None  # it ran before: continue its work folder
        work = Path(job["work_dir"] or Path(data_dir) / "jobs" / str(job_id))
        work.mkdir(parents=True, exist_ok=True)
        root = logging.getLogger()
        for h in root.handlers:  # the console keeps warnings; job.log gets the story
            h.setLevel(max(h.level, logging.WARNING))
        handler = logging.FileHandler(work / "job.log")
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
        root.addHandler(handler)
        root.setLevel(min(root.level, logging.INFO) if root.level else logging.INFO)
        try:
            job = store.claim_job(job_id, pid=os.getpid())
        except ConflictError as exc:
            log.error("%s", exc)
            return 3
        log.info(
            "job %s (%s) running%s: %s",
            job_id,
            job["kind"],
            " (resume)" if resume else "",
            job["params"],
        )
        progress = ProgressWriter(store, job_id)
        try:
            result = runners[job["kind"]](
                store,
                job["params"],
                data_dir=Path(data_dir),
                progress=progress,
                cancelled=stop.is_set,
                work_dir=work,
                resume=resume,
                by=job["created_by"],
                name=f"{'calibrated' if job['kind'] == 'calibrate' else job['kind']}-job{job_id}",
            )
        except BaseException as exc:  # noqa: BLE001 - every end is written to the row
            if stop.is_set() or isinstance(exc, JobCancelled):
                log.info("job %s cancelled: %s", job_id, exc)
                progress.flush(message="cancelled; resume continues it")
                store.update_job(job_id, status="cancelled", ended_at=_now(), error="")
                return 0
            log.error("job %s failed:\n%s", job_id, traceback.format_exc())
            progress.flush()
            line = " ".join(str(exc).split()) or type(exc).__name__
            store.update_job(
                job_id,
                status="failed",
                ended_at=_now(),
                error=f"{type(exc).__name__}: {line}"[:2000],
            )
            return 1
        progress.flush(message="done")
        store.update_job(job_id, status="done", ended_at=_now(), result=json_ready(result))
        log.info("job %s done: %s", job_id, {k: result[k] for k in result if k != "summary"})
        return 0
    finally:
        store.close()


__all__ = ["JobRunner", "ProgressWriter", "run_job"]
