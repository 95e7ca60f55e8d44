"""The dashboard's ORM models (SQLAlchemy 2.x) and the engine factory.

Tables: ``users``, ``login_sessions`` (hashed login tokens), ``sessions`` (one row per live
episode: :class:`RunSession`), ``events``, ``interventions``, ``labels``, ``audit_log``, the
fleet's ``cells`` (agents with their hashed tokens; a row an agent uploaded keeps the agent's
own id as ``origin_id``), and the
monitor's life cycle: ``monitor_versions`` (every checkpoint the cell can run),
``monitor_promotions`` (which one runs, since when) and ``jobs`` (recalibrate, retrain,
compare: background work with its progress).
The schema is written by the Alembic versions in ``migrations/`` (``backend.data.migrate``),
never by ``create_all``; ``tests/backend/data/test_migrations.py`` checks that both agree.

Times are timezone-aware UTC (:class:`UTCDateTime`); ``t``, ``t0`` and ``t1`` are seconds on the
session clock. The models use portable types only (``JSON``, ``DateTime(timezone=True)``, strings
with named CHECK constraints), so the URL setting ``database_url`` may point at PostgreSQL
(``postgresql+psycopg://``, psycopg 3: the extra ``patchmon[postgres]``); the SQLite specifics
(WAL, foreign keys, busy timeout, ``BEGIN IMMEDIATE`` for writes) live in :func:`make_engine`
only, and the store's row locks for PostgreSQL in ``backend.data.store``.
"""

from __future__ import annotations

import datetime as dt
import sqlite3
from pathlib import Path
from typing import Any

from sqlalchemy import (
    JSON,
    Boolean,
    CheckConstraint,
    DateTime,
    Engine,
    Float,
    ForeignKey,
    Index,
    Integer,
    MetaData,
    String,
    Text,
    TypeDecorator,
    UniqueConstraint,
    create_engine,
    event,
)
from sqlalchemy.engine import URL, Dialect, make_url
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column

from patchmon.errors import ConfigError

ROLES = ("viewer", "operator", "admin")
"""Dashboard roles, weakest first: each may do what the ones before it may."""
SESSION_STATUSES = ("running", "ended", "ended_abnormally")
INTERVENTION_STATUSES = ("pending", "approved", "denied", "done", "cancelled")
LABEL_CLASSES = ("C1", "C2", "C3", "C4")
FALSE_ALARM_CLASSES = ("C1", "C2", "C3")
"""Classes a false-alarm label may have: what was there when the monitor triggered for nothing."""
VERSION_KINDS = ("shipped", "imported", "calibrated", "trained")
"""Where a monitor version came from: the package's checkpoint, a file someone gave, a
recalibration from labels, a retraining."""
JOB_KINDS = ("calibrate", "train", "compare")
JOB_STATUSES = ("queued", "running", "done", "failed", "cancelled")
BUSY_TIMEOUT_MS = 5000
"""How long a SQLite connection waits for another writer before 'database is locked'."""

NAMING = {
    "ix": "ix_%(column_0_label)s",
    "uq": "uq_%(table_name)s_%(column_0_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}
"""Constraint names fixed by convention, so migrations can name what they alter or drop."""


def utcnow() -> dt.datetime:
    """Now, timezone-aware UTC."""
    return dt.datetime.now(dt.UTC)


class UTCDateTime(TypeDecorator[dt.datetime]):
    """``DateTime(timezone=True)`` that always hands back aware UTC datetimes.

    SQLite keeps no offset: values are stored converted to UTC and read back tagged as UTC.
    A naive datetime is refused (it would be ambiguous)."""

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: dt.datetime | None, dialect: Dialect) -> dt.datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            raise ValueError(f"naive datetime {value!r}: give an aware (UTC) datetime")
        return value.astimezone(dt.UTC)

    def process_result_value(
        self, value: dt.datetime | None, dialect: Dialect
    ) -> dt.datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            return value.replace(tzinfo=dt.UTC)
        return value.astimezone(dt.UTC)


def _one_of(column: str, values: tuple[str, ...], name: str) -> CheckConstraint:
    allowed = ", ".join(f"'{v}'" for v in values)
    return CheckConstraint(f"{column} IN ({allowed})", name=name)


class Base(DeclarativeBase):
    """Declarative base: the metadata Alembic compares against."""

    metadata = MetaData(naming_convention=NAMING)
    type_annotation_map = {dt.datetime: UTCDateTime(), dict[str, Any]: JSON, list[Any]: JSON}


class User(Base):
    """A dashboard account. ``password_hash`` is an argon2 hash (``backend.api.auth``)."""

    __tablename__ = "users"
    __table_args__ = (_one_of("role", ROLES, "role"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    username: Mapped[str] = mapped_column(String(64), unique=True)
    password_hash: Mapped[str] = mapped_column(String(255))
    role: Mapped[str] = mapped_column(String(16))
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    disabled: Mapped[bool] = mapped_column(Boolean, default=False)


class LoginSession(Base):
    """A browser login: only the SHA-256 of the cookie's token is stored."""

    __tablename__ = "login_sessions"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    token_sha256: Mapped[str] = mapped_column(String(64), unique=True)
    user_id: Mapped[int] = mapped_column(ForeignKey("users.id", ondelete="CASCADE"), index=True)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    expires_at: Mapped[dt.datetime] = mapped_column(index=True)
    csrf_token: Mapped[str] = mapped_column(String(64))
    client: Mapped[str] = mapped_column(String(255), default="")


class RunSession(Base):
    """One live episode of the cell (table ``sessions``; "run" to keep it apart from logins)."""

    __tablename__ = "sessions"
    __table_args__ = (
        _one_of("status", SESSION_STATUSES, "status"),
        UniqueConstraint("cell", "origin_id", name="uq_sessions_cell_origin_id"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    started_at: Mapped[dt.datetime] = mapped_column(default=utcnow, index=True)
    ended_at: Mapped[dt.datetime | None] = mapped_column()
    status: Mapped[str] = mapped_column(String(24), default="running")
    cell: Mapped[str] = mapped_column(String(128))
    driver: Mapped[str] = mapped_column(String(64))
    monitor: Mapped[str] = mapped_column(String(64))
    checkpoint: Mapped[str | None] = mapped_column(String(1024))
    recording: Mapped[str | None] = mapped_column(String(1024))
    recording_pruned_at: Mapped[dt.datetime | None] = mapped_column()
    """When retention deleted the recording file (``recording`` keeps its path)."""
    recording_pruned: Mapped[str | None] = mapped_column(String(255))
    """Why it was deleted (``backend.data.retention``)."""
    outcome: Mapped[dict[str, Any] | None] = mapped_column()
    episode: Mapped[dict[str, Any]] = mapped_column(default=dict)
    pid: Mapped[int] = mapped_column(Integer)
    host: Mapped[str] = mapped_column(String(255))
    monitor_version_id: Mapped[int | None] = mapped_column(
        ForeignKey("monitor_versions.id", ondelete="SET NULL"), index=True
    )
    """The monitor version that ran it (None: an unregistered monitor, or before versions)."""
    origin_id: Mapped[int | None] = mapped_column(Integer)
    """The session's id in the store of the cell agent that ran it (None: this process's
    own cell); unique per ``cell``."""


class Event(Base):
    """Something that happened in a session at session time ``t`` (trigger, decision, ...)."""

    __tablename__ = "events"
    __table_args__ = (
        Index("ix_events_session_id_t", "session_id", "t"),
        UniqueConstraint("session_id", "origin_id", name="uq_events_session_id_origin_id"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    session_id: Mapped[int] = mapped_column(ForeignKey("sessions.id", ondelete="CASCADE"))
    t: Mapped[float] = mapped_column(Float)
    arm: Mapped[str | None] = mapped_column(String(16))
    kind: Mapped[str] = mapped_column(String(32))
    data: Mapped[dict[str, Any]] = mapped_column(default=dict)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    origin_id: Mapped[int | None] = mapped_column(Integer)
    """The event's id in its cell agent's store (None: this process's own cell)."""


class Intervention(Base):
    """A human intervention the router asked for, and what an operator decided."""

    __tablename__ = "interventions"
    __table_args__ = (
        _one_of("status", INTERVENTION_STATUSES, "status"),
        UniqueConstraint("session_id", "origin_id", name="uq_interventions_session_id_origin_id"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    session_id: Mapped[int] = mapped_column(
        ForeignKey("sessions.id", ondelete="CASCADE"), index=True
    )
    arm: Mapped[str] = mapped_column(String(16))
    t: Mapped[float] = mapped_column(Float)
    mode: Mapped[str] = mapped_column(String(32))
    box: Mapped[list[Any] | None] = mapped_column()
    status: Mapped[str] = mapped_column(String(16), default="pending", index=True)
    requested_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    decided_by: Mapped[int | None] = mapped_column(ForeignKey("users.id", ondelete="SET NULL"))
    decided_at: Mapped[dt.datetime | None] = mapped_column()
    reason: Mapped[str] = mapped_column(Text, default="")
    data: Mapped[dict[str, Any]] = mapped_column(default=dict)
    origin_id: Mapped[int | None] = mapped_column(Integer)
    """The intervention's id in its cell agent's store (None: this process's own cell)."""


class Label(Base):
    """An operator's label of a time span of one arm in a session (class C1..C4)."""

    __tablename__ = "labels"
    __table_args__ = (
        _one_of("cls", LABEL_CLASSES, "cls"),
        CheckConstraint("t1 >= t0", name="span"),
        CheckConstraint("NOT false_alarm OR cls <> 'C4'", name="false_alarm_cls"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    session_id: Mapped[int] = mapped_column(
        ForeignKey("sessions.id", ondelete="CASCADE"), index=True
    )
    arm: Mapped[str] = mapped_column(String(16))
    t0: Mapped[float] = mapped_column(Float)
    t1: Mapped[float] = mapped_column(Float)
    cls: Mapped[str] = mapped_column(String(4))
    note: Mapped[str] = mapped_column(Text, default="")
    false_alarm: Mapped[bool] = mapped_column(Boolean, default=False)
    """The monitor triggered in this span and nothing needed a person (class C1–C3 only)."""
    created_by: Mapped[int | None] = mapped_column(ForeignKey("users.id", ondelete="SET NULL"))
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    updated_by: Mapped[int | None] = mapped_column(ForeignKey("users.id", ondelete="SET NULL"))
    updated_at: Mapped[dt.datetime] = mapped_column(default=utcnow)


class AuditLog(Base):
    """Who did what, when: one row per mutation (``user_id`` None: the system or the CLI)."""

    __tablename__ = "audit_log"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    user_id: Mapped[int | None] = mapped_column(
        ForeignKey("users.id", ondelete="SET NULL"), index=True
    )
    at: Mapped[dt.datetime] = mapped_column(default=utcnow, index=True)
    action: Mapped[str] = mapped_column(String(64))
    target: Mapped[str] = mapped_column(String(255))
    detail: Mapped[dict[str, Any]] = mapped_column(default=dict)


class MonitorVersion(Base):
    """A checkpoint the cell can run: its file's SHA-256, where it came from (``parent_id``,
    ``kind``), what it was fitted or calibrated on (``data``) and its figures (``metrics``)."""

    __tablename__ = "monitor_versions"
    __table_args__ = (_one_of("kind", VERSION_KINDS, "kind"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    sha256: Mapped[str] = mapped_column(String(64), unique=True)
    path: Mapped[str] = mapped_column(String(1024))
    monitor: Mapped[str] = mapped_column(String(64), default="patch")
    parent_id: Mapped[int | None] = mapped_column(
        ForeignKey("monitor_versions.id", ondelete="SET NULL")
    )
    kind: Mapped[str] = mapped_column(String(16))
    note: Mapped[str] = mapped_column(Text, default="")
    data: Mapped[dict[str, Any]] = mapped_column(default=dict)
    metrics: Mapped[dict[str, Any]] = mapped_column(default=dict)
    created_by: Mapped[int | None] = mapped_column(ForeignKey("users.id", ondelete="SET NULL"))
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)


class MonitorPromotion(Base):
    """One promotion: from ``at`` the cell ``cell`` (None: every cell) runs ``version_id``.
    The newest row of a cell is what it runs; a rollback is a promotion of the one before."""

    __tablename__ = "monitor_promotions"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    version_id: Mapped[int] = mapped_column(
        ForeignKey("monitor_versions.id", ondelete="CASCADE"), index=True
    )
    cell: Mapped[str | None] = mapped_column(String(128))
    at: Mapped[dt.datetime] = mapped_column(default=utcnow, index=True)
    by: Mapped[int | None] = mapped_column(ForeignKey("users.id", ondelete="SET NULL"))
    reason: Mapped[str] = mapped_column(Text, default="")
    rollback: Mapped[bool] = mapped_column(Boolean, default=False)


class Job(Base):
    """Background work on the monitor (recalibrate, retrain, compare), run in its own process:
    its parameters, the estimate shown before it started, its progress and its result."""

    __tablename__ = "jobs"
    __table_args__ = (
        _one_of("kind", JOB_KINDS, "kind"),
        _one_of("status", JOB_STATUSES, "status"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    kind: Mapped[str] = mapped_column(String(16))
    status: Mapped[str] = mapped_column(String(16), default="queued", index=True)
    params: Mapped[dict[str, Any]] = mapped_column(default=dict)
    estimate: Mapped[dict[str, Any] | None] = mapped_column()
    progress: Mapped[dict[str, Any]] = mapped_column(default=dict)
    result: Mapped[dict[str, Any] | None] = mapped_column()
    error: Mapped[str] = mapped_column(Text, default="")
    work_dir: Mapped[str | None] = mapped_column(String(1024))
    pid: Mapped[int | None] = mapped_column(Integer)
    host: Mapped[str | None] = mapped_column(String(255))
    created_by: Mapped[int | None] = mapped_column(ForeignKey("users.id", ondelete="SET NULL"))
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    started_at: Mapped[dt.datetime | None] = mapped_column()
    ended_at: Mapped[dt.datetime | None] = mapped_column()


class Cell(Base):
    """A cell agent registered with this dashboard (``patchmon admin cell add``): its name,
    the SHA-256 of its bearer token (None: revoked), when it last synced and what it said of
    itself (``agent``: the last :class:`backend.runtime.fleet_wire.AgentInfo`)."""

    __tablename__ = "cells"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(64), unique=True)
    token_sha256: Mapped[str | None] = mapped_column(String(64), unique=True)
    created_by: Mapped[int | None] = mapped_column(ForeignKey("users.id", ondelete="SET NULL"))
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    last_seen_at: Mapped[dt.datetime | None] = mapped_column()
    agent: Mapped[dict[str, Any]] = mapped_column(default=dict)
    revoked_at: Mapped[dt.datetime | None] = mapped_column()


# --------------------------------------------------------------------------- engine


DIALECTS = ("sqlite", "postgresql")
"""Databases the models are written for (portable types only; the SQLite specifics below)."""
POSTGRES_DRIVER = "psycopg"
"""The PostgreSQL driver patchmon installs and tests (``postgresql+psycopg://``)."""
SQLITE_HEADER = b"SQLite format 3\x00"
"""The first 16 bytes of every non-empty SQLite database file."""


def parse_url(url: str) -> URL:
    """``url`` parsed, of a supported dialect (else a :class:`ConfigError` saying what to give)."""
    try:
        parsed = make_url(url)
    except Exception as exc:  # sqlalchemy.exc.ArgumentError; keep the message, not the type
        raise ConfigError(
            f"database_url {url!r} is not a SQLAlchemy URL ({exc}); "
            "give e.g. sqlite:///data/patchmon.db (PATCHMON_DATABASE_URL)"
        ) from None
    backend = parsed.get_backend_name()
    if backend not in DIALECTS:
        raise ConfigError(
            f"database_url {parsed.render_as_string()!r}: the dialect {backend!r} is not "
            f"supported ({', '.join(DIALECTS)}); give e.g. sqlite:///data/patchmon.db"
        )
    return parsed


def sqlite_file(url: str | URL) -> Path | None:
    """The file of a SQLite URL (None: another dialect, an in-memory database or a ``file:``
    URI, which SQLite resolves itself)."""
    parsed = parse_url(url) if isinstance(url, str) else url
    database = parsed.database or ""
    if parsed.get_backend_name() != "sqlite" or database in ("", ":memory:"):
        return None
    return None if database.startswith("file:") else Path(database)


def check_sqlite_file(path: Path) -> None:
    """Refuse a path that is a folder, or a file that is not a SQLite database (an empty file or
    no file is fine: SQLite makes a database of it)."""
    if path.is_dir():
        raise ConfigError(f"the database path {path} is a folder; give a file (sqlite:///FILE)")
    if not path.exists():
        return
    # SQLite reads the header itself: a plain open() + close() of the file would drop every
    # POSIX lock this process's open connections hold on it (locks belong to the process, and
    # any close of the inode releases them), and another process closing its last connection
    # would then checkpoint and delete the WAL under ours. SQLite's own close is deferred while
    # other connections of the process hold locks on the same file. ``immutable``: no locks
    # taken, and no -wal / -shm made beside a file that may not become a database.
    try:
        conn = sqlite3.connect(f"{path.resolve().as_uri()}?mode=ro&immutable=1", uri=True)
    except sqlite3.Error:
        return  # unreadable here: the engine's first connection says why
    try:
        conn.execute("PRAGMA schema_version").fetchone()
        not_sqlite = False
    except sqlite3.DatabaseError as exc:
        not_sqlite = "not a database" in str(exc)
    finally:
        conn.close()
    if not_sqlite:
        raise ConfigError(
            f"{path} is not a SQLite database (its first bytes are not SQLite's header); "
            "move it away or give another database URL (--url, PATCHMON_DATABASE_URL)"
        )


def make_engine(url: str) -> Engine:
    """An engine for ``url``. For SQLite files: the file is checked to be a database (or new),
    the parent folder is created, and every connection runs in WAL mode with foreign keys on
    and a busy timeout; transactions begin with ``BEGIN IMMEDIATE`` when the connection's
    execution option ``sqlite_immediate`` is set (the store's writes), so a read-then-write
    never fails with 'database is locked' because another writer committed in between. A URL
    of an unknown dialect or a driver that is not installed is a :class:`ConfigError`."""
    parsed = parse_url(url)
    if parsed.get_backend_name() != "sqlite":
        try:
            return create_engine(url, pool_pre_ping=True)
        except ImportError as exc:
            hint = ""
            if parsed.get_backend_name() == "postgresql":
                hint = (
                    f"; patchmon uses psycopg 3: give postgresql+{POSTGRES_DRIVER}://... "
                    "and install it with pip install 'patchmon[postgres]'"
                )
            raise ConfigError(
                f"database_url {parsed.render_as_string()!r}: its driver is not installed "
                f"({exc}){hint}; or give e.g. sqlite:///data/patchmon.db"
            ) from None
    path = sqlite_file(parsed)
    if path is not None:
        check_sqlite_file(path)
        path.parent.mkdir(parents=True, exist_ok=True)
    engine = create_engine(url, connect_args={"check_same_thread": False})

    @event.listens_for(engine, "connect")
    def _on_connect(dbapi_connection: Any, _record: Any) -> None:
        dbapi_connection.isolation_level = None  # transactions are begun by _on_begin
        cursor = dbapi_connection.cursor()
        cursor.execute(f"PRAGMA busy_timeout={BUSY_TIMEOUT_MS}")
        cursor.execute("PRAGMA foreign_keys=ON")
        cursor.execute("PRAGMA journal_mode=WAL")
        cursor.close()

    @event.listens_for(engine, "begin")
    def _on_begin(conn: Any) -> None:
        immediate = conn.get_execution_options().get("sqlite_immediate", False)
        conn.exec_driver_sql("BEGIN IMMEDIATE" if immediate else "BEGIN")

    return engine


__all__ = [
    "DIALECTS",
    "FALSE_ALARM_CLASSES",
    "INTERVENTION_STATUSES",
    "JOB_KINDS",
    "JOB_STATUSES",
    "VERSION_KINDS",
    "Job",
    "MonitorPromotion",
    "MonitorVersion",
    "POSTGRES_DRIVER",
    "LABEL_CLASSES",
    "ROLES",
    "SESSION_STATUSES",
    "AuditLog",
    "Base",
    "Cell",
    "Event",
    "Intervention",
    "Label",
    "LoginSession",
    "RunSession",
    "User",
    "check_sqlite_file",
    "make_engine",
    "parse_url",
    "sqlite_file",
    "utcnow",
]
