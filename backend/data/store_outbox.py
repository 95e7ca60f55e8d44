"""The store's reads for a cell agent's uploads (``backend.runtime.agent``): the rows its
dashboard lacks, as the wire's dicts (:mod:`backend.runtime.fleet_wire`).

A mixin of :class:`backend.data.store.Store` (read-only; the same rules: keyword arguments,
JSON-ready dicts). On the agent's own store every row is the cell's, so its ids are the
``origin_id`` the dashboard keys its copy by. A row's ``decided_by`` on the wire is the deciding
user's *name*: the approval event's ``by`` (a dashboard operator's name, applied by the agent),
else the local user's name.
"""

from __future__ import annotations

import datetime as dt
from collections.abc import Iterable
from typing import Any

from sqlalchemy import func, or_, select

from backend.data.db import AuditLog, Event, Intervention, MonitorVersion, RunSession, User


def _iso(value: dt.datetime | None) -> str | None:
    return None if value is None else value.astimezone(dt.UTC).isoformat()


def _ids(values: Iterable[int | None]) -> list[int]:
    return sorted({int(v) for v in values if v is not None})


class OutboxStoreMixin:
    """Queries of the cell agent's outbox (see the module docstring)."""

    def outbox_sessions(
        self, *, after: int, ids: Iterable[int | None] = (), limit: int
    ) -> list[dict[str, Any]]:
        """Sessions with id > ``after`` (the first ``limit``, ascending) and those named in
        ``ids`` (first), at most ``limit`` in all, ascending; as ``SessionRow`` dicts."""
        named = _ids(ids)[:limit]
        with self._read() as s:
            rows = list(
                s.scalars(select(RunSession).where(RunSession.id.in_(named))) if named else []
            )
            more = limit - len(rows)
            if more > 0:
                rows += s.scalars(
                    select(RunSession)
                    .where(RunSession.id > after, RunSession.id.not_in(named or [-1]))
                    .order_by(RunSession.id)
                    .limit(more)
                ).all()
            vids = _ids(r.monitor_version_id for r in rows)
            sha = (
                dict(
                    s.execute(
                        select(MonitorVersion.id, MonitorVersion.sha256).where(
                            MonitorVersion.id.in_(vids)
                        )
                    ).all()
                )
                if vids
                else {}
            )
            return [
                {
                    "origin_id": r.id,
                    "started_at": _iso(r.started_at),
                    "ended_at": _iso(r.ended_at),
                    "status": r.status,
                    "driver": r.driver,
                    "monitor": r.monitor,
                    "checkpoint": r.checkpoint,
                    "recording": r.recording,
                    "outcome": r.outcome,
                    "episode": r.episode or {},
                    "monitor_sha256": sha.get(r.monitor_version_id),
                }
                for r in sorted(rows, key=lambda r: r.id)
            ]

    def outbox_interventions(
        self,
        *,
        after: int,
        ids: Iterable[int | None] = (),
        session_id: int | None = None,
        limit: int,
    ) -> list[dict[str, Any]]:
        """Interventions with id > ``after``, named in ``ids`` or of the session ``session_id``
        (the running one), at most ``limit``, ascending (named and the running session's
        first); as ``InterventionRow`` dicts."""
        named = _ids(ids)
        with self._read() as s:
            first = []
            if named or session_id is not None:
                cond = [Intervention.id.in_(named)] if named else []
                if session_id is not None:
                    cond.append(Intervention.session_id == session_id)
                first = s.scalars(
                    select(Intervention).where(or_(*cond)).order_by(Intervention.id).limit(limit)
                ).all()
            seen = {r.id for r in first}
            rest = s.scalars(
                select(Intervention)
                .where(Intervention.id > after, Intervention.id.not_in(seen or {-1}))
                .order_by(Intervention.id)
                .limit(max(0, limit - len(first)))
            ).all()
            rows = sorted([*first, *rest], key=lambda r: r.id)
            by = self._deciders(s, rows)
            return [
                {
                    "origin_id": r.id,
                    "session_origin_id": r.session_id,
                    "arm": r.arm,
                    "t": float(r.t),
                    "mode": r.mode,
                    "box": r.box,
                    "status": r.status,
                    "requested_at": _iso(r.requested_at),
                    "decided_by": by.get(r.id),
                    "decided_at": _iso(r.decided_at),
                    "reason": r.reason or "",
                    "data": r.data or {},
                }
                for r in rows
            ]

    @staticmethod
    def _deciders(s, rows: list[Intervention]) -> dict[int, str]:
        """Each decided intervention's decider, by name (module docstring)."""
        out: dict[int, str] = {}
        sids = _ids(r.session_id for r in rows if r.decided_at is not None)
        if sids:
            for e in s.scalars(
                select(Event)
                .where(Event.session_id.in_(sids), Event.kind == "approval")
                .order_by(Event.id)
            ):
                iid, name = (e.data or {}).get("intervention"), (e.data or {}).get("by")
                if isinstance(iid, int) and isinstance(name, str) and name:
                    out.setdefault(iid, name[:64])
        uids = _ids(r.decided_by for r in rows if r.id not in out)
        if uids:
            names = dict(s.execute(select(User.id, User.username).where(User.id.in_(uids))).all())
            for r in rows:
                if r.id not in out and r.decided_by in names:
                    out[r.id] = names[r.decided_by]
        return out

    def outbox_events(self, *, after: int, limit: int) -> list[dict[str, Any]]:
        """Events with id > ``after``, ascending, at most ``limit``; as ``EventRow`` dicts."""
        with self._read() as s:
            rows = s.scalars(
                select(Event).where(Event.id > after).order_by(Event.id).limit(limit)
            ).all()
            return [
                {
                    "origin_id": e.id,
                    "session_origin_id": e.session_id,
                    "t": float(e.t),
                    "arm": e.arm,
                    "kind": e.kind,
                    "data": e.data or {},
                    "created_at": _iso(e.created_at),
                }
                for e in rows
            ]

    def max_event_id(self) -> int:
        """The newest event's id (0: none)."""
        with self._read() as s:
            return int(s.scalar(select(func.max(Event.id))) or 0)

    def outbox_moved(self, *, after: int, limit: int) -> list[tuple[int, int]]:
        """The recordings moved (``recording.move``: uploaded to ``recordings_url``) after
        audit row ``after``: ``(audit id, session id)``, the first ``limit``, ascending. A
        session uploaded before its recording moved is sent again so the dashboard names the
        new place."""
        with self._read() as s:
            rows = s.execute(
                select(AuditLog.id, AuditLog.target)
                .where(AuditLog.action == "recording.move", AuditLog.id > after)
                .order_by(AuditLog.id)
                .limit(limit)
            ).all()
        out = []
        for aid, target in rows:
            kind, _, sid = str(target).partition(":")
            if kind == "session" and sid.isdigit():
                out.append((int(aid), int(sid)))
        return out


__all__ = ["OutboxStoreMixin"]
