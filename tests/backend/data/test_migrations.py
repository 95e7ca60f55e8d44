"""The Alembic versions against the ORM models, on a real SQLite file and a real PostgreSQL
database (``tests/pg.py``): upgrade from empty, the schema equals the models' metadata
(alembic's ``compare_metadata``), downgrade to base, upgrade again."""

from __future__ import annotations

from pathlib import Path

import pytest
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import Column, Integer, MetaData, String, Table, inspect

from backend.data.db import Base, make_engine
from backend.data.migrate import MIGRATIONS, alembic_config, current, downgrade, head, upgrade
from patchmon.errors import ConfigError

TABLES = {
    "alembic_version",
    "audit_log",
    "cells",
    "events",
    "interventions",
    "labels",
    "jobs",
    "monitor_promotions",
    "monitor_versions",
    "login_sessions",
    "sessions",
    "users",
}


def _diff(url: str, metadata: MetaData) -> list:
    engine = make_engine(url)
    try:
        with engine.connect() as conn:
            ctx = MigrationContext.configure(conn, opts={"compare_type": True})
            return compare_metadata(ctx, metadata)
    finally:
        engine.dispose()


def _tables(url: str) -> set[str]:
    engine = make_engine(url)
    try:
        return set(inspect(engine).get_table_names())
    finally:
        engine.dispose()


@pytest.fixture
def url(empty_url: str) -> str:
    """An empty database: on SQLite a file (and folder) not made yet."""
    return empty_url


def test_upgrade_downgrade_upgrade(url: str) -> None:
    assert current(url) is None
    upgrade(url)
    assert current(url) == head() == "0004"
    assert _tables(url) == TABLES
    assert _diff(url, Base.metadata) == []
    downgrade(url, "base")
    assert current(url) is None
    assert _tables(url) == {"alembic_version"}
    upgrade(url)
    assert current(url) == "0004"
    assert _diff(url, Base.metadata) == []


def test_the_comparison_sees_a_schema_that_differs(url: str) -> None:
    """The check above can fail: a model table with one more column is a difference."""
    upgrade(url)
    other = MetaData()
    for table in Base.metadata.sorted_tables:
        table.to_metadata(other)
    Table("users", other, Column("nickname", String(32)), extend_existing=True)
    Table("extra", other, Column("id", Integer, primary_key=True))
    kinds = {d[0] if isinstance(d, tuple) else d[0][0] for d in _diff(url, other)}
    assert {"add_column", "add_table"} <= kinds


def test_one_linear_history() -> None:
    script = ScriptDirectory.from_config(alembic_config())
    assert Path(script.dir) == MIGRATIONS
    assert script.get_heads() == ["0004"]
    assert [r.revision for r in script.walk_revisions()] == ["0004", "0003", "0002", "0001"]


def test_an_unknown_revision_is_a_clear_error(url: str) -> None:
    with pytest.raises(ConfigError, match="cannot upgrade the database to 'nope'"):
        upgrade(url, "nope")


def test_foreign_keys_are_enforced_after_upgrade(url: str) -> None:
    upgrade(url)
    engine = make_engine(url)
    try:
        with pytest.raises(Exception, match="(?i)foreign key"), engine.begin() as conn:
            conn.exec_driver_sql(
                "INSERT INTO events (session_id, t, kind, data, created_at) "
                "VALUES (42, 0.0, 'fault', '{}', '2026-01-01 00:00:00')"
            )
    finally:
        engine.dispose()


def test_an_unreachable_server_is_a_clear_error(tmp_path: Path) -> None:
    pytest.importorskip("psycopg")
    url = f"postgresql+psycopg://patchmon@/patchmon?host={tmp_path / 'no-server'}"
    with pytest.raises(ConfigError, match="cannot use the database .*check that the server runs"):
        upgrade(url)
    with pytest.raises(ConfigError, match="check that the server runs"):
        current(url)
