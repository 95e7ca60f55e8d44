"""The store's rows of the fleet: registered cell agents, their tokens, and the rows they upload.

A mixin of :class:`backend.data.store.Store` (the same rules: keyword arguments, one transaction
per call, JSON-ready dicts, audited mutations). A *cell* is an agent (``patchmon agent``) that
runs one cell on its robot PC with its own store; the dashboard holds a copy of that store's
sessions, interventions and events, keyed by the agent's ids (``origin_id``), so an upload is an
idempotent upsert and the :meth:`CellStoreMixin.agent_cursor` computed from this database tells
a restarted dashboard's agents what to send again.

A cell's bearer token is made by its caller (:func:`backend.runtime.fleet.new_token`; the name
rule is the fleet's, too); the store keeps only the token's SHA-256.
"""

from __future__ import annotations

import datetime as dt
import hashlib
from collections.abc import Iterable, Sequence
from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from backend.data.db import (
    INTERVENTION_STATUSES,
    SESSION_STATUSES,
    Cell,
    Event,
    Intervention,
    MonitorVersion,
    RunSession,
    User,
    utcnow,
)
from backend.data.store_errors import ConflictError, NotFoundError
from patchmon.errors import ConfigError

OPEN_INTERVENTIONS = ("pending", "approved")
_RANK = {"pending": 0, "approved": 1, "denied": 2, "done": 2, "cancelled": 2}
"""How far an intervention has got: an upload never moves a row back (a stale batch)."""
_SESSION_RANK = {"running": 0, "ended": 1, "ended_abnormally": 1}


def token_sha256(token: str) -> str:
    """The SHA-256 (hex) a cell's token is stored as."""
    return hashlib.sha256(token.encode()).hexdigest()


def _iso(value: dt.datetime | None) -> str | None:
    return None if value is None else value.astimezone(dt.UTC).isoformat()


def _when(value: str | None, what: str) -> dt.datetime | None:
    """An ISO-8601 time of the wire as an aware UTC datetime (a naive one is taken as UTC)."""
    if value is None or value == "":
        return None
    try:
        parsed = dt.datetime.fromisoformat(value)
    except ValueError:
        raise ConfigError(f"{what} {value!r} is not an ISO-8601 time") from None
    return parsed.replace(tzinfo=dt.UTC) if parsed.tzinfo is None else parsed.astimezone(dt.UTC)


def _reset(target: RunSession, row: dict[str, Any]) -> bool:
    """Whether the agent's session ``row`` is another session than the dashboard's copy with
    its origin id (a session's start never changes: a different one means the agent's ids
    began again, from a new store)."""
    new = _when(row.get("started_at"), "started_at")
    old = target.started_at
    if new is None or old is None:
        return False
    if old.tzinfo is None:
        old = old.replace(tzinfo=dt.UTC)
    return abs((new - old).total_seconds()) > 1.0


def _check_name(name: str) -> str:
    if not isinstance(name, str) or not 1 <= len(name) <= 64:
        raise ConfigError(f"cell name {name!r} is not valid; give 1-64 characters")
    return name


class CellStoreMixin:
    """Cells, their tokens, and the agents' uploads (see the module docstring)."""

    # provided by Store
    _tx: Any
    _read: Any
    _audit: Any

    # ------------------------------------------------------------------ cells

    @staticmethod
    def _cell(r: Cell) -> dict[str, Any]:
        return {
            "id": r.id,
            "name": r.name,
            "created_by": r.created_by,
            "created_at": _iso(r.created_at),
            "last_seen_at": _iso(r.last_seen_at),
            "agent": r.agent or {},
            "revoked": r.token_sha256 is None,
            "revoked_at": _iso(r.revoked_at),
        }

    @staticmethod
    def _cell_named(s: Session, name: str, *, lock: bool = False) -> Cell:
        q = select(Cell).where(Cell.name == name)
        row = s.scalar(q.with_for_update() if lock else q)
        if row is None:
            raise NotFoundError(f"cell {name!r} not found; see `patchmon admin cell list`")
        return row

    def create_cell(self, *, name: str, token: str, by: int | None = None) -> dict[str, Any]:
        """Register the cell ``name`` with the bearer token ``token`` (only its SHA-256 is
        kept); the cell. :class:`ConflictError` when the name is taken."""
        _check_name(name)
        with self._tx() as s:
            if s.scalar(select(Cell.id).where(Cell.name == name)) is not None:
                raise ConflictError(
                    f"cell {name!r} exists; rotate its token instead "
                    f"(`patchmon admin cell rotate {name}`)"
                )
            row = Cell(name=name, token_sha256=token_sha256(token), created_by=by, agent={})
            s.add(row)
            s.flush()
            self._audit(s, by, "cell.create", f"cell:{name}", {})
            return self._cell(row)

    def rotate_cell_token(self, name: str, *, token: str, by: int | None = None) -> dict[str, Any]:
        """Give cell ``name`` the new token ``token`` (the old one stops working; a revoked
        cell is enabled again); the cell."""
        with self._tx() as s:
            row = self._cell_named(s, name, lock=True)
            row.token_sha256 = token_sha256(token)
            row.revoked_at = None
            self._audit(s, by, "cell.rotate", f"cell:{name}", {})
            s.flush()
            return self._cell(row)

    def revoke_cell(self, name: str, *, by: int | None = None) -> dict[str, Any]:
        """Revoke cell ``name``'s token (its agent gets 401 until a rotate); its rows stay."""
        with self._tx() as s:
            row = self._cell_named(s, name, lock=True)
            if row.token_sha256 is not None:
                row.token_sha256 = None
                row.revoked_at = utcnow()
            self._audit(s, by, "cell.revoke", f"cell:{name}", {})
            s.flush()
            return self._cell(row)

    def cell_by_token(self, token: str) -> dict[str, Any] | None:
        """The cell whose (unrevoked) token this is, or None."""
        with self._read() as s:
            row = s.scalar(select(Cell).where(Cell.token_sha256 == token_sha256(token)))
            return None if row is None else self._cell(row)

    def get_cell(self, name: str) -> dict[str, Any]:
        """One cell by name, with its ``pending`` interventions' count."""
        with self._read() as s:
            row = s.scalar(select(Cell).where(Cell.name == name))
            if row is None:
                raise NotFoundError(f"cell {name!r} not found; see `patchmon admin cell list`")
            return {**self._cell(row), "pending": self._pending(s, [name]).get(name, 0)}

    def list_cells(self) -> list[dict[str, Any]]:
        """Every registered cell by name, each with its ``pending`` interventions' count."""
        with self._read() as s:
            rows = s.scalars(select(Cell).order_by(Cell.name)).all()
            pending = self._pending(s, [r.name for r in rows])
            return [{**self._cell(r), "pending": pending.get(r.name, 0)} for r in rows]

    @staticmethod
    def _pending(s: Session, names: Sequence[str]) -> dict[str, int]:
        if not names:
            return {}
        q = (
            select(RunSession.cell, func.count(Intervention.id))
            .join(RunSession, RunSession.id == Intervention.session_id)
            .where(
                RunSession.cell.in_(names),
                RunSession.origin_id.is_not(None),
                Intervention.status == "pending",
            )
            .group_by(RunSession.cell)
        )
        return {cell: int(n) for cell, n in s.execute(q).all()}

    def touch_cell(self, name: str, *, agent: dict[str, Any]) -> None:
        """Mark cell ``name`` seen now, by the agent ``agent`` (an ``AgentInfo`` dict)."""
        with self._tx() as s:
            row = self._cell_named(s, name, lock=True)
            row.last_seen_at = utcnow()
            row.agent = dict(agent)

    # ------------------------------------------------------------------ the agents' rows

    def upsert_agent_rows(
        self,
        cell: str,
        *,
        agent: dict[str, Any] | None = None,
        sessions: Iterable[dict[str, Any]] = (),
        interventions: Iterable[dict[str, Any]] = (),
        events: Iterable[dict[str, Any]] = (),
        decisions: Iterable[dict[str, Any]] = (),
    ) -> dict[str, Any]:
        """Store one sync of cell ``cell``'s agent, in one transaction: mark the cell seen
        (``agent``: its ``AgentInfo`` dict), upsert its ``sessions`` (``SessionRow`` dicts) by
        origin id, then ``interventions`` and ``events`` (``InterventionRow``, ``EventRow``;
        ascending, as sent: at the first one whose session is not stored the rest wait for a
        later sync, so the cursor never passes them), then apply ``decisions`` the agent acked
        (``{"intervention_id", "status", "user_id", "reason"}``: the dashboard's row becomes
        approved or denied by that user, audited).

        Re-sending the same rows changes nothing; an upload never moves a row's status back.
        The cell's row is locked first, so two syncs of one cell run one after the other (and
        two cells side by side). Returns ``{"sessions", "interventions", "events", "skipped",
        "decided": {dashboard intervention id: its row}}``."""
        sessions, interventions, events = list(sessions), list(interventions), list(events)
        counts: dict[str, Any] = {
            "sessions": 0,
            "interventions": 0,
            "events": 0,
            "skipped": 0,
            "decided": {},
        }
        with self._tx() as s:
            row = self._cell_named(s, cell, lock=True)
            row.last_seen_at = utcnow()
            if agent is not None:
                row.agent = dict(agent)
            info = row.agent or {}
            session_ids = self._upsert_sessions(s, cell, info, sessions)
            counts["sessions"] = len(sessions)
            wanted = {r["session_origin_id"] for r in (*interventions, *events)} - set(session_ids)
            session_ids.update(self._session_ids(s, cell, wanted))
            users = self._user_ids(s, [r.get("decided_by") for r in interventions])
            n, skipped = self._upsert_interventions(s, session_ids, users, interventions)
            counts["interventions"], counts["skipped"] = n, skipped
            n, skipped = self._insert_events(s, session_ids, events)
            counts["events"], counts["skipped"] = n, counts["skipped"] + skipped
            for d in decisions:
                decided = self._apply_decision(s, cell, d)
                if decided is not None:
                    counts["decided"][decided["id"]] = decided
        return counts

    @staticmethod
    def _session_ids(s: Session, cell: str, origin_ids: Iterable[int]) -> dict[int, int]:
        wanted = sorted(set(origin_ids))
        if not wanted:
            return {}
        q = select(RunSession.origin_id, RunSession.id).where(
            RunSession.cell == cell, RunSession.origin_id.in_(wanted)
        )
        return {int(o): int(i) for o, i in s.execute(q).all()}

    @staticmethod
    def _user_ids(s: Session, names: Iterable[str | None]) -> dict[str, int]:
        wanted = {n for n in names if n}
        if not wanted:
            return {}
        q = select(User.username, User.id).where(User.username.in_(wanted))
        return dict(s.execute(q).all())

    def _upsert_sessions(
        self, s: Session, cell: str, agent: dict[str, Any], rows: list[dict[str, Any]]
    ) -> dict[int, int]:
        """Insert or update the cell's sessions; origin id → the dashboard's session id."""
        for r in rows:
            if r["status"] not in SESSION_STATUSES:
                raise ConfigError(
                    f"session {r['origin_id']}: status {r['status']!r} is not one of "
                    f"{', '.join(SESSION_STATUSES)}"
                )
        existing = {
            int(x.origin_id): x
            for x in s.scalars(
                select(RunSession).where(
                    RunSession.cell == cell,
                    RunSession.origin_id.in_(sorted({r["origin_id"] for r in rows}) or [-1]),
                )
            )
        }
        shas = {r["monitor_sha256"] for r in rows if r.get("monitor_sha256")}
        versions = (
            dict(
                s.execute(
                    select(MonitorVersion.sha256, MonitorVersion.id).where(
                        MonitorVersion.sha256.in_(shas)
                    )
                ).all()
            )
            if shas
            else {}
        )
        ids: dict[int, int] = {}
        for r in sorted(rows, key=lambda r: r["origin_id"]):
            target = existing.get(r["origin_id"])
            if target is None:
                target = RunSession(cell=cell, origin_id=r["origin_id"])
                s.add(target)
                existing[r["origin_id"]] = target
            elif _reset(target, r):
                raise ConflictError(
                    f"cell {cell}: its session {r['origin_id']} started at {r.get('started_at')} "
                    f"on the agent, but the dashboard's session {r['origin_id']} of this cell "
                    f"started at {_iso(target.started_at)}: the agent's store is not the one "
                    "this cell's sessions came from (a new or wiped data dir). Nothing of this "
                    "sync was stored; give the agent a cell of its own (patchmon admin cell add "
                    "NAME) or its old data dir back"
                )
            elif _SESSION_RANK[r["status"]] < _SESSION_RANK[target.status]:
                ids[target.origin_id] = target.id
                continue  # a stale copy of a session the dashboard has as ended
            target.started_at = _when(r.get("started_at"), "started_at") or utcnow()
            target.ended_at = _when(r.get("ended_at"), "ended_at")
            target.status = r["status"]
            target.driver = r.get("driver") or agent.get("driver") or ""
            target.monitor = r.get("monitor") or ""
            target.checkpoint = r.get("checkpoint")
            target.recording = r.get("recording")
            target.outcome = r.get("outcome")
            target.episode = r.get("episode") or {}
            target.pid = int(agent.get("pid") or 0)
            target.host = str(agent.get("host") or "")[:255]
            target.monitor_version_id = versions.get(r.get("monitor_sha256"))
            s.flush()
            ids[target.origin_id] = target.id
        return ids

    def _upsert_interventions(
        self,
        s: Session,
        session_ids: dict[int, int],
        users: dict[str, int],
        rows: list[dict[str, Any]],
    ) -> tuple[int, int]:
        """Insert or update interventions (ascending origin id, up to the first whose session is
        not stored); (stored, skipped)."""
        rows = sorted(rows, key=lambda r: r["origin_id"])
        for r in rows:
            if r["status"] not in INTERVENTION_STATUSES:
                raise ConfigError(
                    f"intervention {r['origin_id']}: status {r['status']!r} is not one of "
                    f"{', '.join(INTERVENTION_STATUSES)}"
                )
        known = [r for r in rows if r["session_origin_id"] in session_ids]
        existing = {}
        if known:
            q = select(Intervention).where(
                Intervention.session_id.in_({session_ids[r["session_origin_id"]] for r in known}),
                Intervention.origin_id.in_({r["origin_id"] for r in known}),
            )
            existing = {(x.session_id, x.origin_id): x for x in s.scalars(q)}
        stored = 0
        for i, r in enumerate(rows):
            session_id = session_ids.get(r["session_origin_id"])
            if session_id is None:
                return stored, len(rows) - i
            target = existing.get((session_id, r["origin_id"]))
            if target is None:
                target = Intervention(session_id=session_id, origin_id=r["origin_id"])
                target.requested_at = _when(r.get("requested_at"), "requested_at") or utcnow()
                target.status = "pending"
                s.add(target)
            elif _RANK[r["status"]] < _RANK[target.status]:
                stored += 1
                continue
            target.arm = r["arm"]
            target.t = float(r["t"])
            target.mode = r["mode"]
            target.box = r.get("box")
            if r["status"] != target.status or target.decided_at is None:
                decided_at = _when(r.get("decided_at"), "decided_at")
                if decided_at is not None:
                    target.decided_at = decided_at
                name = r.get("decided_by")
                if name and target.decided_by is None:
                    target.decided_by = users.get(name)
            target.status = r["status"]
            target.reason = r.get("reason") or ""
            data = dict(r.get("data") or {})
            if r.get("decided_by"):
                data["decided_by_name"] = r["decided_by"]
            target.data = data
            stored += 1
        s.flush()
        return stored, 0

    @staticmethod
    def _insert_events(
        s: Session, session_ids: dict[int, int], rows: list[dict[str, Any]]
    ) -> tuple[int, int]:
        """Insert the events not stored yet (ascending origin id, up to the first whose session
        is not stored); events never change, so one stored is left as it is. (new, skipped)."""
        rows = sorted(rows, key=lambda r: r["origin_id"])
        cut = len(rows)
        for i, r in enumerate(rows):
            if r["session_origin_id"] not in session_ids:
                cut = i
                break
        rows, skipped = rows[:cut], len(rows) - cut
        if not rows:
            return 0, skipped
        q = select(Event.session_id, Event.origin_id).where(
            Event.session_id.in_({session_ids[r["session_origin_id"]] for r in rows}),
            Event.origin_id.in_({r["origin_id"] for r in rows}),
        )
        have = {(int(a), int(b)) for a, b in s.execute(q).all()}
        now = utcnow()
        new = []
        for r in rows:
            key = (session_ids[r["session_origin_id"]], r["origin_id"])
            if key in have:
                continue
            have.add(key)
            new.append(
                Event(
                    session_id=key[0],
                    origin_id=key[1],
                    t=float(r["t"]),
                    arm=r.get("arm"),
                    kind=r["kind"],
                    data=r.get("data") or {},
                    created_at=_when(r.get("created_at"), "created_at") or now,
                )
            )
        s.add_all(new)
        s.flush()
        return len(new), skipped

    def _apply_decision(self, s: Session, cell: str, d: dict[str, Any]) -> dict | None:
        """The dashboard's intervention row after an acked approve/deny (None: unknown row)."""
        row = s.get(Intervention, int(d["intervention_id"]), with_for_update=True)
        if row is None:
            return None
        status = d["status"]
        before = row.status
        if before == "pending" or (before == status and row.decided_by is None):
            row.status = status if before == "pending" else before
            row.decided_by = d.get("user_id")
            row.decided_at = row.decided_at or utcnow()
        if d.get("reason"):
            row.reason = d["reason"]
        self._audit(
            s,
            d.get("user_id"),
            f"intervention.{status}",
            f"intervention:{row.id}",
            {
                "from": before,
                "reason": d.get("reason", ""),
                "session_id": row.session_id,
                "arm": row.arm,
                "cell": cell,
                "origin_id": row.origin_id,
            },
        )
        s.flush()
        names = dict(
            s.execute(select(User.id, User.username).where(User.id == row.decided_by)).all()
        )
        return self._intervention(row, names)  # type: ignore[attr-defined]

    def agent_cursor(self, cell: str) -> dict[str, Any]:
        """What the dashboard holds of cell ``cell``'s agent (a ``Cursor`` dict), from the
        database: the highest session, event and intervention origin ids, and the sessions
        still running and interventions still open (pending or approved)."""
        with self._read() as s:
            mine = (RunSession.cell == cell, RunSession.origin_id.is_not(None))
            top = s.scalar(select(func.max(RunSession.origin_id)).where(*mine))
            running = s.scalars(
                select(RunSession.origin_id)
                .where(*mine, RunSession.status == "running")
                .order_by(RunSession.origin_id)
            ).all()
            top_event = s.scalar(
                select(func.max(Event.origin_id))
                .join(RunSession, RunSession.id == Event.session_id)
                .where(*mine)
            )
            ivs = (
                select(Intervention.origin_id)
                .join(RunSession, RunSession.id == Intervention.session_id)
                .where(*mine, Intervention.origin_id.is_not(None))
            )
            top_iv = s.scalar(
                select(func.max(Intervention.origin_id))
                .join(RunSession, RunSession.id == Intervention.session_id)
                .where(*mine)
            )
            open_ivs = s.scalars(
                ivs.where(Intervention.status.in_(OPEN_INTERVENTIONS)).order_by(
                    Intervention.origin_id
                )
            ).all()
            return {
                "sessions": int(top or 0),
                "open_sessions": [int(o) for o in running],
                "events": int(top_event or 0),
                "interventions": int(top_iv or 0),
                "open_interventions": [int(o) for o in open_ivs],
            }

    def remote_intervention(self, intervention_id: int) -> tuple[str, int] | None:
        """``(cell, the agent's id)`` of an intervention an agent uploaded; None for this
        process's own cell's, or an unknown id."""
        if not -(2**31) <= intervention_id < 2**31:
            return None  # no row has it (PostgreSQL's integer)
        with self._read() as s:
            row = s.execute(
                select(RunSession.cell, Intervention.origin_id)
                .join(RunSession, RunSession.id == Intervention.session_id)
                .where(
                    Intervention.id == intervention_id,
                    Intervention.origin_id.is_not(None),
                    RunSession.origin_id.is_not(None),
                )
            ).first()
            return None if row is None else (str(row[0]), int(row[1]))


__all__ = ["CellStoreMixin", "token_sha256"]
