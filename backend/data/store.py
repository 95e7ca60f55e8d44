"""The dashboard's data-access layer: every read and write of the database goes through
:class:`Store` (the routes and the LiveService stay thin).

Rules:

- Keyword-only arguments, JSON-ready dicts back (ISO-8601 UTC times, plain ints/floats/str).
- One transaction per call: a call either happens completely or not at all. Writes begin with
  ``BEGIN IMMEDIATE`` on SQLite (``backend.data.db.make_engine``), so concurrent writers (the live
  loop, the API) queue instead of failing. On PostgreSQL, where writers run side by side, a write
  that decides from what it read first locks those rows (``SELECT ... FOR UPDATE``; SQLite
  renders no clause): a second writer waits, then reads what the first committed, so two
  operators approving one intervention give one approval and one :class:`ConflictError`.
- Every mutation a user asks for writes an :class:`~backend.data.db.AuditLog` row in the same
  transaction (``by`` / ``user_id``: who; None: the system or the local CLI).
- Errors: :class:`NotFoundError` (a ``LookupError``: unknown id), :class:`ConflictError` (a
  ``ValueError``: the state forbids it, e.g. a name taken, an intervention already decided) and
  :class:`~patchmon.errors.ConfigError` (a bad value), each with a message that says what to do.

The store does not migrate: run :func:`backend.data.migrate.upgrade` first (the app does at start).
"""

from __future__ import annotations

import datetime as dt
import logging
import os
import re
import secrets
import socket
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from sqlalchemy import func, select, text
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session, sessionmaker

from backend.data.db import (
    FALSE_ALARM_CLASSES,
    INTERVENTION_STATUSES,
    LABEL_CLASSES,
    ROLES,
    AuditLog,
    Event,
    Intervention,
    Label,
    LoginSession,
    RunSession,
    User,
    make_engine,
    utcnow,
)
from backend.data.security import MIN_PASSWORD, hash_password, verify_password
from backend.data.store_cells import CellStoreMixin
from backend.data.store_errors import ConflictError, NotFoundError
from backend.data.store_monitors import MonitorStoreMixin
from backend.data.store_outbox import OutboxStoreMixin
from backend.data.store_recordings import RecordingStoreMixin
from patchmon.errors import ConfigError

log = logging.getLogger(__name__)

USERNAME = re.compile(r"^[A-Za-z0-9_.@-]{1,64}$")
ADMIN_NAME = "admin"
"""The account :meth:`Store.ensure_admin` creates on a first start."""
TRANSITIONS: dict[str, frozenset[str]] = {
    "pending": frozenset({"approved", "denied", "cancelled"}),
    "approved": frozenset({"done", "cancelled"}),
}
"""Which intervention statuses may follow which (denied, done, cancelled are final)."""
LABEL_FIELDS = ("arm", "t0", "t1", "cls", "note", "false_alarm")
FLAGGED_EVENTS = ("trigger", "approval")
"""Event kinds that make a session worth keeping longer (retention deletes these last)."""
PG_INTEGER = (-(2**31), 2**31 - 1)
"""PostgreSQL's ``integer``, the id columns' type there: an id outside it names no row (and
PostgreSQL would refuse to compare it)."""


def _iso(value: dt.datetime | None) -> str | None:
    return None if value is None else value.astimezone(dt.UTC).isoformat()


def _choice(what: str, value: str, allowed: Iterable[str]) -> str:
    allowed = tuple(allowed)
    if value not in allowed:
        raise ConfigError(f"{what} {value!r} is not allowed; choose one of: {', '.join(allowed)}")
    return value


def _check_password(password: str) -> str:
    if len(password) < MIN_PASSWORD:
        raise ConfigError(f"the password must have at least {MIN_PASSWORD} characters")
    return password


def _may_exist(s: Session, row_id: int) -> bool:
    """Whether a row may have id ``row_id`` (always on SQLite, whose integers are 64-bit)."""
    lo, hi = PG_INTEGER
    return lo <= row_id <= hi or s.get_bind().dialect.name != "postgresql"


def _check_span(t0: float, t1: float) -> None:
    if not (0 <= t0 <= t1):
        raise ConfigError(f"label span t0={t0:g} .. t1={t1:g} is not valid; need 0 <= t0 <= t1")


def _check_false_alarm(cls: str, false_alarm: Any) -> None:
    if not isinstance(false_alarm, bool):
        raise ConfigError(f"false_alarm must be true or false, got {false_alarm!r}")
    if false_alarm and cls not in FALSE_ALARM_CLASSES:
        raise ConfigError(
            f"a false alarm is a label of class {', '.join(FALSE_ALARM_CLASSES)} (what was there "
            f"when the monitor triggered for nothing), not {cls}"
        )


def _boot_time() -> float | None:
    """The machine's boot time (epoch seconds) from ``/proc/stat``; None off Linux."""
    try:
        for line in Path("/proc/stat").read_text().splitlines():
            if line.startswith("btime "):
                return float(line.split()[1])
    except OSError:
        pass
    return None


def process_started_at(pid: int) -> float | None:
    """When process ``pid`` started (epoch seconds), or None when it is not running.

    On Linux from ``/proc/<pid>/stat`` (so a pid reused by a later process is told apart);
    elsewhere only whether the pid is alive is known (then ``0.0``)."""
    boot = _boot_time()
    if boot is not None:
        try:
            stat = Path(f"/proc/{pid}/stat").read_text()
        except OSError:
            return None
        fields = stat.rsplit(")", 1)[1].split()  # after "(comm)", which may hold spaces
        if fields[0] in ("Z", "X"):  # a zombie has exited
            return None
        return boot + int(fields[19]) / os.sysconf("SC_CLK_TCK")
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return None
    except PermissionError:
        return 0.0
    return 0.0


class Store(MonitorStoreMixin, OutboxStoreMixin, RecordingStoreMixin, CellStoreMixin):
    """The database of one dashboard (``url``: a SQLAlchemy URL, the setting ``database_url``)."""

    def __init__(self, url: str) -> None:
        self.url = url
        self.engine = make_engine(url)
        self._read = sessionmaker(self.engine, expire_on_commit=False)
        self._write = sessionmaker(
            self.engine.execution_options(sqlite_immediate=True), expire_on_commit=False
        )

    def close(self) -> None:
        """Close every pooled connection."""
        self.engine.dispose()

    @contextmanager
    def _tx(self) -> Iterator[Session]:
        """One write transaction (committed at the end, rolled back on an error)."""
        with self._write.begin() as s:
            yield s

    def ping(self) -> bool:
        """Whether the database answers (``/api/health``)."""
        try:
            with self._read() as s:
                s.execute(text("SELECT 1"))
            return True
        except Exception:
            return False

    # ----------------------------------------------------------------------- audit

    @staticmethod
    def _audit(
        s: Session, user_id: int | None, action: str, target: str, detail: dict[str, Any]
    ) -> None:
        s.add(AuditLog(user_id=user_id, action=action, target=target, detail=detail))

    def audit(self, *, user_id: int | None, action: str, target: str, detail: dict) -> None:
        """Write one audit row (for actions outside the database, e.g. starting the cell)."""
        with self._tx() as s:
            self._audit(s, user_id, action, target, detail)

    def list_audit(self, *, limit: int = 100, offset: int = 0) -> list[dict]:
        """The audit log, newest first."""
        with self._read() as s:
            rows = s.scalars(
                select(AuditLog).order_by(AuditLog.id.desc()).limit(limit).offset(offset)
            ).all()
            names = self._names(s, [r.user_id for r in rows])
            return [
                {
                    "id": r.id,
                    "user_id": r.user_id,
                    "username": names.get(r.user_id),
                    "at": _iso(r.at),
                    "action": r.action,
                    "target": r.target,
                    "detail": r.detail,
                }
                for r in rows
            ]

    @staticmethod
    def _names(s: Session, ids: Iterable[int | None]) -> dict[int | None, str]:
        wanted = {i for i in ids if i is not None}
        if not wanted:
            return {}
        return dict(s.execute(select(User.id, User.username).where(User.id.in_(wanted))).all())

    # ----------------------------------------------------------------------- users

    @staticmethod
    def _user(u: User) -> dict:
        return {
            "id": u.id,
            "username": u.username,
            "role": u.role,
            "created_at": _iso(u.created_at),
            "disabled": u.disabled,
        }

    def create_user(
        self, *, username: str, password: str, role: str, by: int | None = None
    ) -> dict:
        """A new account (the password is stored as its argon2 hash only)."""
        if not USERNAME.match(username):
            raise ConfigError(
                f"username {username!r} is not valid; use 1-64 letters, digits and . _ - @"
            )
        _choice("role", role, ROLES)
        password_hash = hash_password(_check_password(password))
        try:
            with self._tx() as s:
                if s.scalar(select(User.id).where(User.username == username)) is not None:
                    raise ConflictError(f"user {username!r} exists; choose another name")
                user = User(username=username, password_hash=password_hash, role=role)
                s.add(user)
                s.flush()
                self._audit(
                    s, by, "user.create", f"user:{user.id}", {"username": username, "role": role}
                )
                return self._user(user)
        except IntegrityError:  # a concurrent create of the same name
            raise ConflictError(f"user {username!r} exists; choose another name") from None

    def authenticate(self, *, username: str, password: str) -> dict | None:
        """The user whose name and password these are (None: unknown, wrong or disabled)."""
        with self._read() as s:
            user = s.scalar(select(User).where(User.username == username))
            ok = verify_password(password, user.password_hash if user else None)
            if not ok or user is None or user.disabled:
                return None
            return self._user(user)

    def ensure_admin(self) -> str | None:
        """On a database without users, create ``admin`` with a random password and return
        that password (to be shown once); otherwise None."""
        with self._read() as s:
            if s.scalar(select(func.count()).select_from(User)):
                return None
        password = secrets.token_urlsafe(12)
        try:
            self.create_user(username=ADMIN_NAME, password=password, role="admin")
        except ConflictError:  # another process created it first
            return None
        return password

    def get_user(self, user_id: int) -> dict:
        """One user by id."""
        with self._read() as s:
            return self._user(self._get(s, User, user_id, "user"))

    def list_users(self) -> list[dict]:
        """All users, by id."""
        with self._read() as s:
            return [self._user(u) for u in s.scalars(select(User).order_by(User.id))]

    @staticmethod
    def _get(s: Session, model: type, row_id: int, what: str, *, lock: bool = False) -> Any:
        """The row ``row_id`` of ``model`` (``lock``: ``FOR UPDATE``, held to the commit)."""
        row = s.get(model, row_id, with_for_update=lock or None) if _may_exist(s, row_id) else None
        if row is None:
            raise NotFoundError(f"{what} {row_id} not found")
        return row

    @staticmethod
    def _lock_admins(s: Session) -> None:
        """Lock the enabled admins' rows (in id order, so two writers cannot deadlock), before
        a change that must leave one of them: a concurrent change waits, then counts anew."""
        s.execute(
            select(User.id)
            .where(User.role == "admin", User.disabled.is_(False))
            .order_by(User.id)
            .with_for_update()
        ).all()

    @staticmethod
    def _keep_an_admin(s: Session, user: User) -> None:
        """Refuse to leave the database without an enabled admin."""
        others = s.scalar(
            select(func.count())
            .select_from(User)
            .where(User.role == "admin", User.disabled.is_(False), User.id != user.id)
        )
        if not others:
            raise ConflictError(f"{user.username} is the last admin; make another user admin first")

    def update_user(
        self, user_id: int, *, by: int | None, role: str | None = None, password: str | None = None
    ) -> dict:
        """Change a user's role and/or password (a new password ends their logins)."""
        if role is not None:
            _choice("role", role, ROLES)
        new_hash = None if password is None else hash_password(_check_password(password))
        with self._tx() as s:
            if role is not None:
                self._lock_admins(s)
            user = self._get(s, User, user_id, "user", lock=True)
            changed: dict[str, Any] = {}
            if role is not None and role != user.role:
                if user.role == "admin" and not user.disabled:
                    self._keep_an_admin(s, user)
                changed["role"] = [user.role, role]
                user.role = role
            if new_hash is not None:
                user.password_hash = new_hash
                changed["password"] = "changed"
                s.execute(LoginSession.__table__.delete().where(LoginSession.user_id == user.id))
            self._audit(s, by, "user.update", f"user:{user.id}", changed)
            return self._user(user)

    def set_role(self, *, username: str, role: str, by: int | None = None) -> dict:
        """Change the role of the user named ``username`` (the CLI's ``users set-role``)."""
        with self._read() as s:
            user_id = s.scalar(select(User.id).where(User.username == username))
        if user_id is None:
            raise NotFoundError(f"user {username!r} not found; see `patchmon users list`")
        return self.update_user(user_id, by=by, role=role)

    def disable_user(self, user_id: int, *, by: int | None) -> dict:
        """Disable an account (``DELETE /api/users/{id}``): it can no longer log in and its
        logins end; its rows (labels, decisions, audit) keep their author."""
        with self._tx() as s:
            self._lock_admins(s)
            user = self._get(s, User, user_id, "user", lock=True)
            if user.role == "admin" and not user.disabled:
                self._keep_an_admin(s, user)
            user.disabled = True
            s.execute(LoginSession.__table__.delete().where(LoginSession.user_id == user.id))
            self._audit(s, by, "user.disable", f"user:{user.id}", {"username": user.username})
            return self._user(user)

    # ----------------------------------------------------------------------- logins

    def create_login(
        self, *, user_id: int, token_sha256: str, csrf_token: str, client: str, ttl_s: int
    ) -> dict:
        """Store a new login (the token's SHA-256 only) and drop expired ones."""
        now = utcnow()
        with self._tx() as s:
            s.execute(LoginSession.__table__.delete().where(LoginSession.expires_at <= now))
            login = LoginSession(
                token_sha256=token_sha256,
                user_id=user_id,
                created_at=now,
                expires_at=now + dt.timedelta(seconds=ttl_s),
                csrf_token=csrf_token,
                client=client[:255],
            )
            s.add(login)
            s.flush()
            self._audit(s, user_id, "auth.login", f"user:{user_id}", {"client": client})
            return {"id": login.id, "expires_at": _iso(login.expires_at)}

    def get_login(self, *, token_sha256: str) -> dict | None:
        """The unexpired login of an enabled user with this token hash, with its user."""
        with self._read() as s:
            row = s.execute(
                select(LoginSession, User)
                .join(User, User.id == LoginSession.user_id)
                .where(LoginSession.token_sha256 == token_sha256)
            ).first()
            if row is None:
                return None
            login, user = row
            if login.expires_at <= utcnow() or user.disabled:
                return None
            return {
                "id": login.id,
                "user": self._user(user),
                "csrf_token": login.csrf_token,
                "created_at": _iso(login.created_at),
                "expires_at": _iso(login.expires_at),
                "client": login.client,
            }

    def delete_login(self, *, token_sha256: str, by: int | None) -> None:
        """End a login (logout)."""
        with self._tx() as s:
            s.execute(
                LoginSession.__table__.delete().where(LoginSession.token_sha256 == token_sha256)
            )
            self._audit(s, by, "auth.logout", f"user:{by}", {})

    def login_failed(self, *, username: str, client: str) -> None:
        """Record a failed login in the audit log."""
        self.audit(
            user_id=None,
            action="auth.login_failed",
            target=f"username:{username[:64]}",
            detail={"client": client},
        )

    # ----------------------------------------------------------------------- run sessions

    @staticmethod
    def _session(r: RunSession) -> dict:
        return {
            "id": r.id,
            "started_at": _iso(r.started_at),
            "ended_at": _iso(r.ended_at),
            "status": r.status,
            "cell": r.cell,
            "driver": r.driver,
            "monitor": r.monitor,
            "checkpoint": r.checkpoint,
            "recording": r.recording,
            "recording_pruned": r.recording_pruned,
            "recording_pruned_at": _iso(r.recording_pruned_at),
            "outcome": r.outcome,
            "episode": r.episode,
            "pid": r.pid,
            "host": r.host,
            "monitor_version_id": r.monitor_version_id,
        }

    def begin_session(
        self,
        *,
        cell: str,
        driver: str,
        monitor: str,
        checkpoint: str | None,
        recording: str | None,
        episode: dict,
        pid: int,
        monitor_version_id: int | None = None,
    ) -> int:
        """A new ``running`` session on this host (run by the monitor version
        ``monitor_version_id`` when it is a registered one); its id."""
        with self._tx() as s:
            row = RunSession(
                cell=cell,
                driver=driver,
                monitor=monitor,
                checkpoint=checkpoint,
                recording=recording,
                episode=episode,
                pid=pid,
                host=socket.gethostname(),
                status="running",
                monitor_version_id=monitor_version_id,
            )
            s.add(row)
            s.flush()
            return row.id

    def end_session(
        self, session_id: int, *, status: str = "ended", outcome: dict | None = None
    ) -> None:
        """Close a session (``ended`` or ``ended_abnormally``) with its outcome."""
        _choice("session end status", status, ("ended", "ended_abnormally"))
        with self._tx() as s:
            row = self._get(s, RunSession, session_id, "session", lock=True)
            row.status = status
            row.ended_at = utcnow()
            if outcome is not None:
                row.outcome = outcome

    def mark_abandoned(self) -> int:
        """Mark this host's ``running`` sessions whose process is gone as ``ended_abnormally``
        (a crash or a kill left them open); the number marked.

        A session's process is gone when its pid is not running, or runs a process that started
        after the session did (the pid was reused, e.g. after a reboot or in a new container).
        Sessions of other hosts are left alone (their processes cannot be checked from here),
        and so are those a cell agent uploaded (``origin_id``): their agent owns their state.

        Each marked session's recording is then recovered (:func:`patchmon.recording.recover`:
        the dead writer left it without a summary) and what it kept goes into the session's
        ``outcome["recovered"]``."""
        host = socket.gethostname()
        with self._tx() as s:
            rows = s.scalars(
                select(RunSession)
                .where(
                    RunSession.status == "running",
                    RunSession.host == host,
                    RunSession.origin_id.is_(None),  # an agent's: the agent owns its state
                )
                .order_by(RunSession.id)
                .with_for_update()  # a second caller waits, then finds them ended
            ).all()
            marked: list[tuple[int, str | None]] = []
            for row in rows:
                started = process_started_at(row.pid)
                if started is not None and started <= row.started_at.timestamp() + 1.0:
                    continue  # its process still runs
                row.status = "ended_abnormally"
                row.ended_at = utcnow()
                row.outcome = {**(row.outcome or {}), "reason": "process gone (abandoned)"}
                marked.append((row.id, row.recording))
            if marked:
                self._audit(s, None, "session.abandoned", "sessions", {"count": len(marked)})
                # what the dead process left open can no longer happen: cancelled, audited
                open_ivs = s.scalars(
                    select(Intervention)
                    .where(
                        Intervention.session_id.in_([sid for sid, _ in marked]),
                        Intervention.status.in_(("pending", "approved")),
                    )
                    .order_by(Intervention.id)
                    .with_for_update()
                ).all()
                for iv in open_ivs:
                    before = iv.status
                    if before == "pending":
                        iv.decided_at = utcnow()
                    iv.status = "cancelled"
                    iv.reason = "the session's process died"
                    self._audit(
                        s,
                        None,
                        "intervention.cancelled",
                        f"intervention:{iv.id}",
                        {"from": before, "reason": iv.reason, "session_id": iv.session_id},
                    )
        for session_id, recording in marked:
            if recording:
                self._recover_recording(session_id, Path(recording))
        return len(marked)

    def _recover_recording(self, session_id: int, path: Path) -> None:
        """Recover an abandoned session's recording; what it kept into its outcome."""
        from patchmon.recording import RecordingError, recover

        if not path.is_file():
            kept: dict[str, Any] = {"error": f"{path} is missing"}
        else:
            try:
                report = recover(path)
                kept = {k: v for k, v in report.as_dict().items() if k != "path"}
                log.warning("session %d: %s", session_id, report.describe())
            except RecordingError as exc:
                kept = {"error": str(exc)}
        if "error" in kept:
            log.warning("session %d: its recording cannot be recovered: %s", session_id, kept)
        with self._tx() as s:
            row = self._get(s, RunSession, session_id, "session", lock=True)
            row.outcome = {**(row.outcome or {}), "recovered": kept}

    def list_sessions(self, *, limit: int = 50, offset: int = 0) -> list[dict]:
        """Sessions, newest first."""
        with self._read() as s:
            rows = s.scalars(
                select(RunSession).order_by(RunSession.id.desc()).limit(limit).offset(offset)
            )
            return [self._session(r) for r in rows]

    def get_session(self, session_id: int) -> dict:
        """One session by id."""
        with self._read() as s:
            return self._session(self._get(s, RunSession, session_id, "session"))

    def retention_candidates(self) -> list[dict]:
        """Ended sessions whose recording is still there to delete, oldest first, each with
        what retention weighs: ``labels`` and ``interventions`` (rows) and ``flagged`` (events of
        kind trigger or approval). A running session is never one."""
        labels = (
            select(func.count(Label.id)).where(Label.session_id == RunSession.id).scalar_subquery()
        )
        ivs = (
            select(func.count(Intervention.id))
            .where(Intervention.session_id == RunSession.id)
            .scalar_subquery()
        )
        flagged = (
            select(func.count(Event.id))
            .where(Event.session_id == RunSession.id, Event.kind.in_(FLAGGED_EVENTS))
            .scalar_subquery()
        )
        with self._read() as s:
            rows = s.execute(
                select(RunSession, labels, ivs, flagged)
                .where(
                    RunSession.status != "running",
                    RunSession.recording.is_not(None),
                    RunSession.recording_pruned_at.is_(None),
                )
                .order_by(RunSession.started_at, RunSession.id)
            ).all()
            return [
                {**self._session(r), "labels": n_lab, "interventions": n_iv, "flagged": n_fl}
                for r, n_lab, n_iv, n_fl in rows
            ]

    def mark_recording_pruned(self, session_id: int, *, reason: str, detail: dict) -> dict:
        """Record that a session's recording file was deleted (``reason``: why, kept on the
        row; ``detail``: the audit row's, e.g. its size); audited as ``recording.prune`` by the
        system. :class:`ConflictError` for a running session or one already pruned."""
        with self._tx() as s:
            row = self._get(s, RunSession, session_id, "session", lock=True)
            if row.status == "running":
                raise ConflictError(f"session {session_id} is running; its recording stays")
            if row.recording_pruned_at is not None:
                raise ConflictError(f"the recording of session {session_id} is pruned already")
            row.recording_pruned_at = utcnow()
            row.recording_pruned = reason[:255]
            self._audit(
                s,
                None,
                "recording.prune",
                f"session:{session_id}",
                {"recording": row.recording, "reason": reason, **detail},
            )
            s.flush()
            return self._session(row)

    def add_events(self, session_id: int, events: list[dict]) -> None:
        """Append events (each ``{"t", "arm", "kind", "data"}``) to a session, all or none."""
        if not events:
            return
        now = utcnow()
        rows = []
        for i, e in enumerate(events):
            if "t" not in e or "kind" not in e:
                raise ConfigError(f"event {i} has no 't' or 'kind': {sorted(e)}")
            rows.append(
                Event(
                    session_id=session_id,
                    t=float(e["t"]),
                    arm=e.get("arm"),
                    kind=str(e["kind"]),
                    data=e.get("data") or {},
                    created_at=now,
                )
            )
        with self._tx() as s:
            self._get(s, RunSession, session_id, "session")
            s.add_all(rows)

    def list_events(self, session_id: int, *, kind: str | None = None) -> list[dict]:
        """A session's events in time order."""
        with self._read() as s:
            self._get(s, RunSession, session_id, "session")
            q = select(Event).where(Event.session_id == session_id)
            if kind is not None:
                q = q.where(Event.kind == kind)
            return [
                {
                    "id": e.id,
                    "t": e.t,
                    "arm": e.arm,
                    "kind": e.kind,
                    "data": e.data,
                    "created_at": _iso(e.created_at),
                }
                for e in s.scalars(q.order_by(Event.t, Event.id))
            ]

    # ----------------------------------------------------------------------- interventions

    @staticmethod
    def _intervention(r: Intervention, names: dict[int | None, str]) -> dict:
        return {
            "id": r.id,
            "session_id": r.session_id,
            "arm": r.arm,
            "t": r.t,
            "mode": r.mode,
            "box": r.box,
            "status": r.status,
            "requested_at": _iso(r.requested_at),
            "decided_by": r.decided_by,
            "decided_by_name": names.get(r.decided_by),
            "decided_at": _iso(r.decided_at),
            "reason": r.reason,
            "data": r.data,
        }

    def open_intervention(
        self, *, session_id: int, arm: str, t: float, mode: str, box: list | None, data: dict
    ) -> int:
        """A new ``pending`` intervention request; its id."""
        with self._tx() as s:
            self._get(s, RunSession, session_id, "session")
            row = Intervention(
                session_id=session_id, arm=arm, t=float(t), mode=mode, box=box, data=data
            )
            s.add(row)
            s.flush()
            return row.id

    def close_intervention(
        self, intervention_id: int, *, status: str, user_id: int | None, reason: str = ""
    ) -> dict:
        """Move an intervention on: pending → approved | denied | cancelled, approved → done |
        cancelled; audited (``user_id`` None: the system). :class:`ConflictError` when the
        current status does not allow it, :class:`NotFoundError` for an unknown id."""
        _choice("intervention status", status, INTERVENTION_STATUSES[1:])
        with self._tx() as s:
            # locked: of two concurrent decisions the second sees the first's status
            row = self._get(s, Intervention, intervention_id, "intervention", lock=True)
            if status not in TRANSITIONS.get(row.status, ()):
                raise ConflictError(
                    f"intervention {intervention_id} is {row.status}; it cannot become {status}"
                )
            before = row.status
            if before == "pending":
                row.decided_by = user_id
                row.decided_at = utcnow()
            else:
                row.data = {**row.data, f"{status}_at": _iso(utcnow())}
            if reason:
                row.reason = reason
            row.status = status
            self._audit(
                s,
                user_id,
                f"intervention.{status}",
                f"intervention:{row.id}",
                {"from": before, "reason": reason, "session_id": row.session_id, "arm": row.arm},
            )
            s.flush()
            return self._intervention(row, self._names(s, [row.decided_by]))

    def get_intervention(self, intervention_id: int) -> dict | None:
        """One intervention, or None."""
        with self._read() as s:
            row = s.get(Intervention, intervention_id) if _may_exist(s, intervention_id) else None
            return (
                None if row is None else self._intervention(row, self._names(s, [row.decided_by]))
            )

    def list_interventions(self, *, status: str | None = None) -> list[dict]:
        """Interventions (with ``status`` only), oldest first."""
        if status is not None:
            _choice("status", status, INTERVENTION_STATUSES)
        with self._read() as s:
            q = select(Intervention).order_by(Intervention.id)
            if status is not None:
                q = q.where(Intervention.status == status)
            rows = s.scalars(q).all()
            names = self._names(s, [r.decided_by for r in rows])
            return [self._intervention(r, names) for r in rows]

    # ----------------------------------------------------------------------- labels

    @staticmethod
    def _label(r: Label, names: dict[int | None, str]) -> dict:
        return {
            "id": r.id,
            "session_id": r.session_id,
            "arm": r.arm,
            "t0": r.t0,
            "t1": r.t1,
            "cls": r.cls,
            "note": r.note,
            "false_alarm": bool(r.false_alarm),
            "created_by": r.created_by,
            "created_by_name": names.get(r.created_by),
            "created_at": _iso(r.created_at),
            "updated_by": r.updated_by,
            "updated_by_name": names.get(r.updated_by),
            "updated_at": _iso(r.updated_at),
        }

    def list_labels(self, *, session_id: int | None = None) -> list[dict]:
        """Labels (of one session only), by session and time."""
        with self._read() as s:
            q = select(Label).order_by(Label.session_id, Label.t0, Label.id)
            if session_id is not None:
                if not _may_exist(s, session_id):
                    return []
                q = q.where(Label.session_id == session_id)
            rows = s.scalars(q).all()
            names = self._names(s, [i for r in rows for i in (r.created_by, r.updated_by)])
            return [self._label(r, names) for r in rows]

    def get_label(self, label_id: int) -> dict:
        """One label by id."""
        with self._read() as s:
            row = self._get(s, Label, label_id, "label")
            return self._label(row, self._names(s, [row.created_by, row.updated_by]))

    def create_label(
        self,
        *,
        by: int | None,
        session_id: int,
        arm: str,
        t0: float,
        t1: float,
        cls: str,
        note: str = "",
        false_alarm: bool = False,
    ) -> dict:
        """A new label of ``[t0, t1]`` of ``arm`` in a session, by user ``by``
        (``false_alarm``: the monitor triggered there and nothing needed a person)."""
        _choice("label class", cls, LABEL_CLASSES)
        _check_span(t0, t1)
        _check_false_alarm(cls, false_alarm)
        with self._tx() as s:
            self._get(s, RunSession, session_id, "session")
            now = utcnow()
            row = Label(
                session_id=session_id,
                arm=arm,
                t0=t0,
                t1=t1,
                cls=cls,
                note=note,
                false_alarm=bool(false_alarm),
                created_by=by,
                created_at=now,
                updated_by=by,
                updated_at=now,
            )
            s.add(row)
            s.flush()
            detail = {k: getattr(row, k) for k in ("session_id", *LABEL_FIELDS)}
            self._audit(s, by, "label.create", f"label:{row.id}", detail)
            return self._label(row, self._names(s, [by]))

    def update_label(self, label_id: int, *, by: int | None, **changes: Any) -> dict:
        """Change some of a label's ``arm``, ``t0``, ``t1``, ``cls``, ``note``, ``false_alarm``
        (audited with the values before and after)."""
        unknown = sorted(set(changes) - set(LABEL_FIELDS))
        if unknown:
            raise ConfigError(f"labels have no field {unknown}; change {', '.join(LABEL_FIELDS)}")
        if "cls" in changes:
            _choice("label class", changes["cls"], LABEL_CLASSES)
        with self._tx() as s:
            row = self._get(s, Label, label_id, "label", lock=True)
            _check_span(changes.get("t0", row.t0), changes.get("t1", row.t1))
            _check_false_alarm(
                changes.get("cls", row.cls), changes.get("false_alarm", row.false_alarm)
            )
            diff = {k: [getattr(row, k), v] for k, v in changes.items() if getattr(row, k) != v}
            for k, v in changes.items():
                setattr(row, k, v)
            row.updated_by = by
            row.updated_at = utcnow()
            self._audit(s, by, "label.update", f"label:{row.id}", diff)
            s.flush()
            return self._label(row, self._names(s, [row.created_by, row.updated_by]))

    def delete_label(self, label_id: int, *, by: int | None) -> dict:
        """Delete a label; the audit row keeps what it was. Returns the deleted label."""
        with self._tx() as s:
            row = self._get(s, Label, label_id, "label", lock=True)
            gone = self._label(row, self._names(s, [row.created_by, row.updated_by]))
            s.delete(row)
            self._audit(s, by, "label.delete", f"label:{label_id}", gone)
            return gone


__all__ = ["ConflictError", "NotFoundError", "Store", "process_started_at"]
