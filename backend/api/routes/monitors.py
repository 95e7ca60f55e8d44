"""Monitor versions (list, one, promote, roll back, promotions) over the store, and the
background jobs that make and compare them (estimate, submit, list, one, cancel, resume) over
the app's job runner (``backend.runtime.jobs.JobRunner``, ``app.state.jobs``; without one the
job routes answer 503).

Anyone logged in reads; an admin changes. The store audits promote, rollback and a new job;
cancel and resume are audited here, once each. Errors: an unknown version or job 404, nothing
to roll back to or a job in the wrong state 409, parameters the runner refuses 422.
"""

from __future__ import annotations

from typing import Annotated, Any, Protocol

from fastapi import APIRouter, Depends, HTTPException, Query, Request, status
from pydantic import BaseModel, ConfigDict, Field

from backend.api.auth import AdminUser, CurrentUser
from backend.api.models import (
    Id,
    Job,
    JobEstimate,
    JobKind,
    MonitorVersion,
    Promotion,
    error_responses,
)
from backend.api.routes.deps import StoreDep
from patchmon.errors import ConfigError

router = APIRouter(prefix="/api")

READ = error_responses(401, 422)
READ_ONE = error_responses(401, 404, 422)
CHANGE = error_responses(400, 401, 403, 404, 409, 422)
JOB_READ = error_responses(401, 422, 503)
JOB_READ_ONE = error_responses(401, 404, 422, 503)
JOB_CHANGE = error_responses(400, 401, 403, 404, 409, 422, 503)


class JobControl(Protocol):
    """What the routes call on the job runner (``backend.runtime.jobs.JobRunner``): each
    returns the job's row, ``estimate`` a dict; bad parameters raise ``ConfigError``."""

    def estimate(self, kind: str, params: dict[str, Any]) -> dict[str, Any]: ...
    def submit(self, kind: str, params: dict[str, Any], *, by: int | None) -> dict[str, Any]: ...
    def cancel(self, job_id: int, *, by: int | None) -> dict[str, Any]: ...
    def resume(self, job_id: int, *, by: int | None) -> dict[str, Any]: ...
    def poll(self) -> None: ...


def get_jobs(request: Request) -> JobControl:
    """The app's job runner; 503 when this process runs none."""
    jobs = getattr(request.app.state, "jobs", None)
    if jobs is None:
        raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, "no job runner in this process")
    return jobs


JobsDep = Annotated[JobControl, Depends(get_jobs)]


class PromoteBody(BaseModel):
    model_config = ConfigDict(extra="forbid")
    reason: str = Field("", max_length=1000, description="Why (kept in the audit log).")


class JobBody(BaseModel):
    """A job's kind and parameters (calibrate: ``version_id``, ``alpha``, ``session_ids``;
    train: ``version_id``, ``mode`` finetune|scratch, ``epochs``, ``base_data``; compare:
    ``candidate_id``, ``current_id``, ``session_ids``; docs/dashboard.md "Monitors")."""

    model_config = ConfigDict(extra="forbid")
    kind: JobKind
    params: dict[str, Any] = Field(default_factory=dict, max_length=32)


def _number(d: dict[str, Any], *keys: str) -> Any:
    """The first of ``keys`` in ``d`` that holds a number (a dict: its ``total``)."""
    for k in keys:
        v = d.get(k)
        if isinstance(v, dict):
            v = v.get("total")
        if isinstance(v, int | float) and not isinstance(v, bool):
            return v
    return None


def estimate_summary(kind: str, est: dict[str, Any]) -> dict[str, Any]:
    """The runner's estimate as :class:`~backend.api.models.JobEstimate`."""
    frames = _number(est, "frames", "n_frames")
    windows = _number(est, "windows_per_arm", "windows", "n_windows")
    sessions = _number(est, "sessions", "n_sessions", "episodes")
    seconds = _number(est, "seconds", "eta_s", "time_s")
    return {
        "kind": kind,
        "frames": None if frames is None else int(frames),
        "windows": None if windows is None else int(windows),
        "sessions": None if sessions is None else int(sessions),
        "seconds": None if seconds is None else float(seconds),
        "detail": est,
    }


def _refused(call: Any) -> Any:
    """``call()``, with the runner's refusal of a parameter as a 422."""
    try:
        return call()
    except ConfigError as exc:
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, str(exc)) from None


# --------------------------------------------------------------------------- versions


@router.get("/monitors", tags=["monitors"], response_model=list[MonitorVersion], responses=READ)
def list_versions(_: CurrentUser, store: StoreDep) -> list[dict[str, Any]]:
    """Every monitor version, newest first; ``active`` marks the one the cell runs."""
    return store.list_versions()


@router.get(
    "/monitors/promotions", tags=["monitors"], response_model=list[Promotion], responses=READ
)
def list_promotions(_: CurrentUser, store: StoreDep) -> list[dict[str, Any]]:
    """Promotions and rollbacks, newest first."""
    return store.list_promotions()


@router.post(
    "/monitors/rollback", tags=["monitors"], response_model=MonitorVersion, responses=CHANGE
)
def rollback(user: AdminUser, store: StoreDep) -> dict[str, Any]:
    """Go back to the version active before the newest promotion (the cell switches at its
    next episode); 409 when there is none."""
    return store.rollback_version(by=user["id"])


@router.get(
    "/monitors/{version_id}", tags=["monitors"], response_model=MonitorVersion, responses=READ_ONE
)
def get_version(version_id: Id, _: CurrentUser, store: StoreDep) -> dict[str, Any]:
    """One monitor version."""
    return store.get_version(version_id)


@router.post(
    "/monitors/{version_id}/promote",
    tags=["monitors"],
    response_model=MonitorVersion,
    responses=CHANGE,
)
def promote(
    version_id: Id, user: AdminUser, store: StoreDep, body: PromoteBody | None = None
) -> dict[str, Any]:
    """Make this version the active one: the live cell switches to it at its next episode
    (audited by the store)."""
    reason = body.reason if body is not None else ""
    return store.promote_version(version_id, by=user["id"], reason=reason)


# --------------------------------------------------------------------------- jobs


@router.post("/jobs/estimate", tags=["jobs"], response_model=JobEstimate, responses=JOB_CHANGE)
def estimate(body: JobBody, _: AdminUser, jobs: JobsDep) -> dict[str, Any]:
    """What the job would take (frames, windows, seconds) before anything starts."""
    return estimate_summary(body.kind, _refused(lambda: jobs.estimate(body.kind, body.params)))


@router.post(
    "/jobs",
    tags=["jobs"],
    status_code=status.HTTP_201_CREATED,
    response_model=Job,
    responses=JOB_CHANGE,
)
def submit(body: JobBody, user: AdminUser, jobs: JobsDep) -> dict[str, Any]:
    """Queue a job; it starts in the background (its row; the store audits ``job.create``)."""
    return _refused(lambda: jobs.submit(body.kind, body.params, by=user["id"]))


@router.get("/jobs", tags=["jobs"], response_model=list[Job], responses=JOB_READ)
def list_jobs(
    _: CurrentUser,
    jobs: JobsDep,
    store: StoreDep,
    kind: JobKind | None = None,
    limit: Annotated[int, Query(ge=1, le=500)] = 50,
) -> list[dict[str, Any]]:
    """Jobs, newest first (``?kind=``: of one kind). Starts queued jobs and reaps ended ones
    first, so the list is current."""
    jobs.poll()
    return store.list_jobs(kind=kind, limit=limit)


@router.get("/jobs/{job_id}", tags=["jobs"], response_model=Job, responses=JOB_READ_ONE)
def get_job(job_id: Id, _: CurrentUser, jobs: JobsDep, store: StoreDep) -> dict[str, Any]:
    """One job, with its progress (and its result once done)."""
    jobs.poll()
    return store.get_job(job_id)


def _control(
    action: str, job_id: int, user: dict[str, Any], store: Any, call: Any
) -> dict[str, Any]:
    store.get_job(job_id)  # 404 before anything else
    job = _refused(call)
    store.audit(user_id=user["id"], action=f"job.{action}", target=f"job:{job_id}", detail={})
    return job


@router.post("/jobs/{job_id}/cancel", tags=["jobs"], response_model=Job, responses=JOB_CHANGE)
def cancel(job_id: Id, user: AdminUser, jobs: JobsDep, store: StoreDep) -> dict[str, Any]:
    """Cancel a queued or running job (409 when it has ended)."""
    return _control("cancel", job_id, user, store, lambda: jobs.cancel(job_id, by=user["id"]))


@router.post("/jobs/{job_id}/resume", tags=["jobs"], response_model=Job, responses=JOB_CHANGE)
def resume(job_id: Id, user: AdminUser, jobs: JobsDep, store: StoreDep) -> dict[str, Any]:
    """Run a cancelled or failed job again from its saved state (409 when it is queued,
    running or done)."""
    return _control("resume", job_id, user, store, lambda: jobs.resume(job_id, by=user["id"]))


__all__ = ["JobControl", "JobsDep", "estimate_summary", "router"]
