"""Apply the Alembic versions in ``migrations/`` to a database (alembic's Python API).

``patchmon db upgrade|downgrade|current`` call these, and the app runs :func:`upgrade` at
start. ``alembic.ini`` is not needed: the script location is the repository's ``migrations/``
folder. Each call opens its own engine (:func:`backend.data.db.make_engine`, so SQLite gets WAL and
foreign keys) and runs the versions on that connection in one transaction.
"""

from __future__ import annotations

from pathlib import Path

from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from alembic.util import CommandError

from backend.data.db import make_engine
from patchmon.errors import ConfigError

MIGRATIONS = Path(__file__).resolve().parents[2] / "migrations"
"""The Alembic environment (``env.py``, ``versions/``)."""


def alembic_config() -> Config:
    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS))
    return cfg


def _run(url: str, action: str, rev: str) -> None:
    cfg = alembic_config()
    engine = make_engine(url)
    try:
        with engine.begin() as conn:
            cfg.attributes["connection"] = conn
            getattr(command, action)(cfg, rev)
    except CommandError as exc:
        raise ConfigError(
            f"cannot {action} the database to {rev!r}: {exc}; "
            f"see `patchmon db current` and the versions in {MIGRATIONS / 'versions'}"
        ) from None
    finally:
        engine.dispose()


def upgrade(url: str, rev: str = "head") -> None:
    """Bring the database at ``url`` up to revision ``rev`` (default: the newest)."""
    _run(url, "upgrade", rev)


def downgrade(url: str, rev: str) -> None:
    """Take the database at ``url`` down to revision ``rev`` (``base``: no tables)."""
    _run(url, "downgrade", rev)


def current(url: str) -> str | None:
    """The database's revision (None: not migrated yet)."""
    engine = make_engine(url)
    try:
        with engine.connect() as conn:
            return MigrationContext.configure(conn).get_current_revision()
    finally:
        engine.dispose()


def head() -> str:
    """The newest revision in ``migrations/versions``."""
    head_rev = ScriptDirectory.from_config(alembic_config()).get_current_head()
    if head_rev is None:  # pragma: no cover - the repository ships versions
        raise ConfigError(f"no migration versions in {MIGRATIONS / 'versions'}")
    return head_rev


__all__ = ["MIGRATIONS", "alembic_config", "current", "downgrade", "head", "upgrade"]
