"""The store's rows of the monitor's life cycle: versions, promotions and jobs.

A mixin of :class:`backend.data.store.Store` (the same rules: keyword arguments, one
transaction per call, JSON-ready dicts, audited mutations). A *version* is a checkpoint the
cell can run, identified by its file's SHA-256; the newest *promotion* of a cell (or of every
cell: ``cell`` None) says which version it runs, and the live cell switches at its next
episode. A rollback promotes the version that ran before the current one. A *job* is
background work on the monitor (``backend.runtime.jobs``): its row carries the parameters,
the estimate shown before it started, the progress, and the result or error.
"""

from __future__ import annotations

import hashlib
import socket
from pathlib import Path
from typing import Any

from sqlalchemy import or_, select
from sqlalchemy.orm import Session

from backend.data.db import (
    JOB_KINDS,
    JOB_STATUSES,
    VERSION_KINDS,
    Job,
    MonitorPromotion,
    MonitorVersion,
    utcnow,
)
from backend.data.store_errors import ConflictError
from patchmon.errors import ConfigError

JOB_FIELDS = (
    "status",
    "progress",
    "result",
    "error",
    "pid",
    "host",
    "started_at",
    "ended_at",
    "work_dir",
    "estimate",
)
"""What :meth:`MonitorStoreMixin.update_job` may change."""
CLAIMABLE = ("queued", "cancelled", "failed")
"""Job statuses a job process may claim (a cancelled or failed job resumes)."""


def file_sha256(path: Path | str) -> str:
    """The SHA-256 of a file, hex (a checkpoint's identity)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _iso(value: Any) -> str | None:
    return value.isoformat() if value is not None else None


class MonitorStoreMixin:
    """Versions, promotions and jobs (see the module docstring)."""

    # provided by Store
    _tx: Any
    _read: Any
    _audit: Any
    _names: Any
    _get: Any

    # ------------------------------------------------------------------ versions

    def _active_id(self, s: Session, cell: str | None) -> int | None:
        q = select(MonitorPromotion).order_by(
            MonitorPromotion.at.desc(), MonitorPromotion.id.desc()
        )
        q = (
            q.where(MonitorPromotion.cell.is_(None))
            if cell is None
            else q.where(or_(MonitorPromotion.cell == cell, MonitorPromotion.cell.is_(None)))
        )
        row = s.scalars(q.limit(1)).first()
        return row.version_id if row is not None else None

    def _version(self, r: MonitorVersion, names: dict, active: int | None) -> dict:
        return {
            "id": r.id,
            "sha256": r.sha256,
            "path": r.path,
            "monitor": r.monitor,
            "parent_id": r.parent_id,
            "kind": r.kind,
            "note": r.note,
            "data": r.data,
            "metrics": r.metrics,
            "created_by": r.created_by,
            "created_by_name": names.get(r.created_by),
            "created_at": _iso(r.created_at),
            "active": r.id == active,
        }

    def register_version(
        self,
        *,
        path: Path | str,
        kind: str,
        monitor: str = "patch",
        parent_id: int | None = None,
        data: dict | None = None,
        metrics: dict | None = None,
        note: str = "",
        by: int | None = None,
    ) -> dict:
        """The version of the checkpoint file ``path`` (registered now, or the existing row of
        a file with the same SHA-256: registering twice is harmless)."""
        if kind not in VERSION_KINDS:
            raise ConfigError(f"version kind must be one of {VERSION_KINDS}, got {kind!r}")
        p = Path(path)
        if not p.is_file():
            raise ConfigError(f"no checkpoint file at {p}")
        digest = file_sha256(p)
        with self._tx() as s:
            row = s.scalars(select(MonitorVersion).where(MonitorVersion.sha256 == digest)).first()
            if row is None:
                if parent_id is not None:
                    self._get(s, MonitorVersion, parent_id, "monitor version")
                row = MonitorVersion(
                    sha256=digest,
                    path=str(p.resolve()),
                    monitor=monitor,
                    parent_id=parent_id,
                    kind=kind,
                    note=note,
                    data=data or {},
                    metrics=metrics or {},
                    created_by=by,
                )
                s.add(row)
                s.flush()
                self._audit(
                    s,
                    by,
                    "monitor.register",
                    f"monitor:{row.id}",
                    {"sha256": digest, "path": row.path, "kind": kind, "parent_id": parent_id},
                )
            return self._version(row, self._names(s, [row.created_by]), self._active_id(s, None))

    def get_version(self, version_id: int, *, cell: str | None = None) -> dict:
        """One version by id (``active``: for ``cell``)."""
        with self._read() as s:
            row = self._get(s, MonitorVersion, version_id, "monitor version")
            return self._version(row, self._names(s, [row.created_by]), self._active_id(s, cell))

    def find_version(self, *, sha256: str) -> dict | None:
        """The version of a checkpoint by its SHA-256, or None."""
        with self._read() as s:
            row = s.scalars(select(MonitorVersion).where(MonitorVersion.sha256 == sha256)).first()
            if row is None:
                return None
            return self._version(row, self._names(s, [row.created_by]), self._active_id(s, None))

    def list_versions(self, *, cell: str | None = None) -> list[dict]:
        """Every version, newest first (``active``: for ``cell``)."""
        with self._read() as s:
            rows = s.scalars(select(MonitorVersion).order_by(MonitorVersion.id.desc())).all()
            names = self._names(s, [r.created_by for r in rows])
            active = self._active_id(s, cell)
            return [self._version(r, names, active) for r in rows]

    def update_version(
        self,
        version_id: int,
        *,
        metrics: dict | None = None,
        note: str | None = None,
        by: int | None = None,
    ) -> dict:
        """Merge ``metrics`` into a version's (key by key) and/or set its note."""
        with self._tx() as s:
            row = self._get(s, MonitorVersion, version_id, "monitor version", lock=True)
            if metrics:
                row.metrics = {**(row.metrics or {}), **metrics}
            if note is not None:
                row.note = note
            self._audit(
                s,
                by,
                "monitor.update",
                f"monitor:{row.id}",
                {"metrics": sorted(metrics or {}), "note": note},
            )
            s.flush()
            return self._version(row, self._names(s, [row.created_by]), self._active_id(s, None))

    def active_version(self, cell: str | None = None) -> dict | None:
        """The version ``cell`` runs (its newest promotion, or a promotion for every cell), or
        None when nothing was promoted."""
        with self._read() as s:
            vid = self._active_id(s, cell)
            if vid is None:
                return None
            row = s.get(MonitorVersion, vid)
            return self._version(row, self._names(s, [row.created_by]), vid)

    def promote_version(
        self, version_id: int, *, by: int | None, cell: str | None = None, reason: str = ""
    ) -> dict:
        """From now on ``cell`` (None: every cell) runs ``version_id``; the live cell switches
        at its next episode. Returns the version."""
        return self._promote(version_id, by=by, cell=cell, reason=reason, rollback=False)

    def _promote(
        self, version_id: int, *, by: int | None, cell: str | None, reason: str, rollback: bool
    ) -> dict:
        with self._tx() as s:
            row = self._get(s, MonitorVersion, version_id, "monitor version", lock=True)
            before = self._active_id(s, cell)
            s.add(
                MonitorPromotion(
                    version_id=row.id,
                    cell=cell,
                    by=by,
                    reason=reason,
                    rollback=rollback,
                    at=utcnow(),
                )
            )
            s.flush()
            self._audit(
                s,
                by,
                "monitor.rollback" if rollback else "monitor.promote",
                f"monitor:{row.id}",
                {"cell": cell, "from": before, "to": row.id, "reason": reason},
            )
            return self._version(row, self._names(s, [row.created_by]), row.id)

    def rollback_version(self, *, by: int | None, cell: str | None = None) -> dict:
        """Run again the version that ran before the current one (a :class:`ConflictError`
        when there is none). Returns the version now active."""
        with self._read() as s:
            q = select(MonitorPromotion).order_by(
                MonitorPromotion.at.desc(), MonitorPromotion.id.desc()
            )
            q = (
                q.where(MonitorPromotion.cell.is_(None))
                if cell is None
                else q.where(or_(MonitorPromotion.cell == cell, MonitorPromotion.cell.is_(None)))
            )
            history = [r.version_id for r in s.scalars(q)]
        if not history:
            raise ConflictError("no monitor version was promoted: nothing to roll back")
        current = history[0]
        earlier = next((v for v in history[1:] if v != current), None)
        if earlier is None:
            raise ConflictError(
                f"version {current} is the only one that ever ran here: nothing to roll back to"
            )
        return self._promote(earlier, by=by, cell=cell, reason="rollback", rollback=True)

    def list_promotions(self, *, cell: str | None = None, limit: int = 100) -> list[dict]:
        """Promotions and rollbacks, newest first (of ``cell`` and of every cell)."""
        with self._read() as s:
            q = select(MonitorPromotion).order_by(
                MonitorPromotion.at.desc(), MonitorPromotion.id.desc()
            )
            if cell is not None:
                q = q.where(or_(MonitorPromotion.cell == cell, MonitorPromotion.cell.is_(None)))
            rows = s.scalars(q.limit(limit)).all()
            names = self._names(s, [r.by for r in rows])
            return [
                {
                    "id": r.id,
                    "version_id": r.version_id,
                    "cell": r.cell,
                    "at": _iso(r.at),
                    "by": r.by,
                    "by_name": names.get(r.by),
                    "reason": r.reason,
                    "rollback": r.rollback,
                }
                for r in rows
            ]

    # ------------------------------------------------------------------ jobs

    @staticmethod
    def _job(r: Job, names: dict) -> dict:
        return {
            "id": r.id,
            "kind": r.kind,
            "status": r.status,
            "params": r.params,
            "estimate": r.estimate,
            "progress": r.progress,
            "result": r.result,
            "error": r.error,
            "work_dir": r.work_dir,
            "pid": r.pid,
            "host": r.host,
            "created_by": r.created_by,
            "created_by_name": names.get(r.created_by),
            "created_at": _iso(r.created_at),
            "started_at": _iso(r.started_at),
            "ended_at": _iso(r.ended_at),
        }

    def create_job(
        self,
        *,
        kind: str,
        params: dict,
        by: int | None,
        estimate: dict | None = None,
        work_dir: str | None = None,
    ) -> dict:
        """A new ``queued`` job (audited ``job.create``)."""
        if kind not in JOB_KINDS:
            raise ConfigError(f"job kind must be one of {JOB_KINDS}, got {kind!r}")
        with self._tx() as s:
            row = Job(
                kind=kind,
                params=params,
                estimate=estimate,
                work_dir=work_dir,
                created_by=by,
                status="queued",
                progress={},
                error="",
            )
            s.add(row)
            s.flush()
            self._audit(s, by, "job.create", f"job:{row.id}", {"kind": kind, "params": params})
            return self._job(row, self._names(s, [by]))

    def get_job(self, job_id: int) -> dict:
        with self._read() as s:
            row = self._get(s, Job, job_id, "job")
            return self._job(row, self._names(s, [row.created_by]))

    def list_jobs(
        self, *, kind: str | None = None, status: str | None = None, limit: int = 50
    ) -> list[dict]:
        """Jobs, newest first."""
        with self._read() as s:
            q = select(Job).order_by(Job.id.desc())
            if kind is not None:
                q = q.where(Job.kind == kind)
            if status is not None:
                q = q.where(Job.status == status)
            rows = s.scalars(q.limit(limit)).all()
            names = self._names(s, [r.created_by for r in rows])
            return [self._job(r, names) for r in rows]

    def update_job(self, job_id: int, **fields: Any) -> dict:
        """Set some of a job's :data:`JOB_FIELDS` (the runner's bookkeeping: not audited)."""
        unknown = sorted(set(fields) - set(JOB_FIELDS))
        if unknown:
            raise ConfigError(f"jobs have no field {unknown}; change {', '.join(JOB_FIELDS)}")
        if "status" in fields and fields["status"] not in JOB_STATUSES:
            raise ConfigError(f"job status must be one of {JOB_STATUSES}, got {fields['status']!r}")
        with self._tx() as s:
            row = self._get(s, Job, job_id, "job", lock=True)
            for k, v in fields.items():
                setattr(row, k, v)
            s.flush()
            return self._job(row, self._names(s, [row.created_by]))

    def claim_job(self, job_id: int, *, pid: int) -> dict:
        """Mark a queued (or cancelled / failed: a resume) job ``running`` in process ``pid`` on
        this host; a :class:`ConflictError` when it runs or ran to the end already."""
        with self._tx() as s:
            row = self._get(s, Job, job_id, "job", lock=True)
            if row.status not in CLAIMABLE:
                raise ConflictError(f"job {job_id} is {row.status}: it cannot start again")
            row.status = "running"
            row.pid = int(pid)
            row.host = socket.gethostname()
            row.started_at = utcnow()
            row.ended_at = None
            row.error = ""
            s.flush()
            return self._job(row, self._names(s, [row.created_by]))


__all__ = ["CLAIMABLE", "JOB_FIELDS", "MonitorStoreMixin", "file_sha256"]
