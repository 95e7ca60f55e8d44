"""Alembic environment: the schema of ``backend.data.db``'s models.

Run through :mod:`backend.data.migrate` (``patchmon db upgrade``; the app applies it at
start), which hands over an open connection in ``config.attributes["connection"]``; without
one the URL comes from the option ``sqlalchemy.url`` or, failing that, the ``database_url``
setting. SQLite runs in batch mode (``render_as_batch``), so later versions can alter columns
there.
"""

from __future__ import annotations

from alembic import context
from sqlalchemy.engine import Connection

from backend.data.db import Base, make_engine
from patchmon.settings import get_settings

config = context.config
target_metadata = Base.metadata


def _configure(connection: Connection) -> None:
    context.configure(
        connection=connection,
        target_metadata=target_metadata,
        render_as_batch=connection.dialect.name == "sqlite",
        compare_type=True,
    )
    with context.begin_transaction():
        context.run_migrations()


def _url() -> str:
    return config.get_main_option("sqlalchemy.url") or get_settings().database_url


def run_migrations_offline() -> None:
    """Emit the SQL instead of running it (``alembic upgrade --sql``)."""
    context.configure(
        url=_url(), target_metadata=target_metadata, literal_binds=True, render_as_batch=True
    )
    with context.begin_transaction():
        context.run_migrations()


def run_migrations_online() -> None:
    """Run the versions on the given connection, or on a new engine for the URL."""
    connection = config.attributes.get("connection")
    if connection is not None:
        _configure(connection)
        return
    engine = make_engine(_url())
    try:
        with engine.connect() as conn:
            _configure(conn)
    finally:
        engine.dispose()


if context.is_offline_mode():
    run_migrations_offline()
else:
    run_migrations_online()
