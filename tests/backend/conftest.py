"""Fixtures of the dashboard's storage, auth and API tests: a real SQLite file per test (a
copy of one migrated template holding three users, so argon2 runs once per user per test
run), a :class:`~backend.data.store.Store` on it, and the app with logged-in test clients."""

from __future__ import annotations

import os
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import text

from backend.api.app import create_app
from backend.api.auth import COOKIE, CSRF_HEADER, new_csrf_token, new_token, token_digest
from backend.data.migrate import upgrade
from backend.data.store import Store
from patchmon.errors import ConfigError
from patchmon.settings import Settings, load_settings

PASSWORDS = {"ada": "admin-pass-1", "olga": "operator-pass-1", "vera": "viewer-pass-1"}
ROLE_OF = {"ada": "admin", "olga": "operator", "vera": "viewer"}
TABLES = (
    "users",
    "login_sessions",
    "sessions",
    "events",
    "interventions",
    "labels",
    "audit_log",
    "monitor_versions",
    "monitor_promotions",
    "jobs",
)


@pytest.fixture(scope="session")
def template_db(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A migrated database file with the users of :data:`ROLE_OF`."""
    path = tmp_path_factory.mktemp("template") / "patchmon.db"
    url = f"sqlite:///{path}"
    upgrade(url)
    store = Store(url)
    for name, role in ROLE_OF.items():
        store.create_user(username=name, password=PASSWORDS[name], role=role)
    store.close()  # the last connection checkpoints the WAL into the file
    return path


@pytest.fixture
def db_url(tmp_path: Path, template_db: Path) -> str:
    """This test's own copy of the template database."""
    path = tmp_path / "patchmon.db"
    for suffix in ("", "-wal"):
        if Path(f"{template_db}{suffix}").exists():
            shutil.copyfile(f"{template_db}{suffix}", f"{path}{suffix}")
    return f"sqlite:///{path}"


@pytest.fixture
def empty_store(tmp_path: Path) -> Iterator[Store]:
    """A freshly migrated store with no account at all (the live-service and export tests)."""
    url = f"sqlite:///{tmp_path / 'empty.db'}"
    upgrade(url)
    st = Store(url)
    yield st
    st.close()


@pytest.fixture
def store(db_url: str) -> Iterator[Store]:
    s = Store(db_url)
    yield s
    s.close()


class Helpers:
    """Small helpers over a test's store (a fixture: test modules cannot import conftest)."""

    passwords = PASSWORDS

    def __init__(self, store: Store) -> None:
        self.store = store

    def uid(self, name: str) -> int:
        """The id of the user ``name``."""
        return next(u["id"] for u in self.store.list_users() if u["username"] == name)

    def rows(self) -> dict[str, list[tuple[Any, ...]]]:
        """Every row of every table (to show a refused request changed nothing)."""
        with self.store.engine.connect() as conn:
            return {t: conn.execute(text(f"SELECT * FROM {t} ORDER BY id")).all() for t in TABLES}

    def session(self, **episode: Any) -> int:
        """A new running session of this process (no recording)."""
        return self.store.begin_session(
            cell="sim_two_piper",
            driver="sim",
            monitor="patch",
            checkpoint=None,
            recording=None,
            episode={"scenario": "C4", "target_arm": "right", **episode},
            pid=os.getpid(),
        )


@pytest.fixture
def h(store: Store) -> Helpers:
    return Helpers(store)


class RecordingLive:
    """Stands in for the LiveService (``backend.runtime.live``; its own tests are the lead's): a
    small real object with the protocol the API calls, which records every call and closes
    interventions through the real store like the service does."""

    SCENARIOS = ("C1", "C2", "C3", "C4", "rack")

    def __init__(self, store: Store) -> None:
        self.store = store
        self.calls: list[tuple[Any, ...]] = []
        self.running = False

    def status(self) -> dict[str, Any]:
        return {"running": self.running, "session_id": None, "arms": {}, "pending": []}

    def start(self) -> dict[str, Any]:
        self.calls.append(("start",))
        self.running = True
        return self.status()

    def stop(self) -> dict[str, Any]:
        self.calls.append(("stop",))
        self.running = False
        return self.status()

    def inject(
        self, scenario: str, arm: str | None, variant: str | None, *, user: dict
    ) -> dict[str, Any]:
        if scenario not in self.SCENARIOS:
            raise ConfigError(f"scenario {scenario!r} is unknown; choose one of C1..C4, rack")
        if arm not in (None, "left", "right"):
            raise ConfigError(f"arm {arm!r} is unknown; choose left or right")
        self.calls.append(("inject", scenario, arm, variant, user["username"]))
        return self.status()

    def _close(self, intervention_id: int, status: str, user: dict, reason: str) -> dict:
        if self.store.get_intervention(intervention_id) is None:
            raise LookupError(f"no intervention {intervention_id}")
        self.calls.append((status, intervention_id, user["username"], reason))
        return self.store.close_intervention(
            intervention_id, status=status, user_id=user["id"], reason=reason
        )

    def approve(self, intervention_id: int, *, user: dict) -> dict:
        return self._close(intervention_id, "approved", user, "")

    def deny(self, intervention_id: int, *, user: dict, reason: str) -> dict:
        return self._close(intervention_id, "denied", user, reason)


class Dashboard:
    """The app over a test's store, and clients logged in as its users."""

    def __init__(self, app: Any, store: Store, settings: Settings) -> None:
        self.app = app
        self.store = store
        self.settings = settings
        self.anonymous = TestClient(app)

    def client(self, name: str, *, csrf: bool = True, ttl_s: int = 3600) -> TestClient:
        """A client with a fresh login of ``name`` (made through the store, not the login
        route, so no argon2 verify per test), sending the CSRF header unless ``csrf=False``."""
        token, csrf_token = new_token(), new_csrf_token()
        self.store.create_login(
            user_id=Helpers(self.store).uid(name),
            token_sha256=token_digest(token),
            csrf_token=csrf_token,
            client="testclient",
            ttl_s=ttl_s,
        )
        c = TestClient(self.app)
        c.cookies.set(COOKIE, token)
        if csrf:
            c.headers[CSRF_HEADER] = csrf_token
        return c


@pytest.fixture
def settings(tmp_path: Path, db_url: str) -> Settings:
    return load_settings(data_dir=tmp_path / "data", database_url=db_url)


def _dashboard(store: Store, settings: Settings, live: Any, **kw: Any) -> Iterator[Dashboard]:
    app = create_app(settings=settings, store=store, live=live, **kw)
    with TestClient(app):  # runs the lifespan: migrate, mark abandoned, ensure an admin
        yield Dashboard(app, store, settings)


@pytest.fixture
def live(store: Store) -> RecordingLive:
    return RecordingLive(store)


@pytest.fixture
def dash(store: Store, settings: Settings, live: RecordingLive) -> Iterator[Dashboard]:
    """The app with a :class:`RecordingLive`."""
    yield from _dashboard(store, settings, live)


@pytest.fixture
def dash_without_live(store: Store, settings: Settings) -> Iterator[Dashboard]:
    yield from _dashboard(store, settings, None)


@pytest.fixture
def dash_factory(store: Store, settings: Settings):
    """Build a dashboard with other arguments (``static_dir``, ``view_proxy``, settings)."""
    stack: list[Iterator[Dashboard]] = []

    def make(*, live: Any = None, settings_: Settings | None = None, **kw: Any) -> Dashboard:
        gen = _dashboard(store, settings_ or settings, live, **kw)
        stack.append(gen)
        return next(gen)

    yield make
    for gen in reversed(stack):
        gen.close()
