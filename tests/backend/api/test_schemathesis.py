"""The REST API against its own OpenAPI, fuzzed by schemathesis: every operation of
``/api/openapi.json`` gets schema-valid and schema-invalid requests (a fixed seed, a few
examples each), sent in-process to the real app over a real migrated SQLite file that holds a
recorded session (a real MuJoCo episode and its MCAP), its events, a label and a pending
intervention. A response must never be a 5xx, and its status, content type, headers and body
must be the ones the OpenAPI documents.

Every request is an admin's: a fresh login (cookie + ``X-CSRF-Token``) per request, on the
account ``ada`` set back to an enabled admin first, so a generated logout, password change,
demotion or disabling of that account does not log the rest of the run out.

Checks: ``not_a_server_error``, ``status_code_conformance``, ``content_type_conformance``,
``response_schema_conformance`` and ``response_headers_conformance``. Not run:
``positive_data_acceptance`` — a few rules cannot be written in JSON Schema (a label's
``t1 >= t0``, a label change that must agree with the label's stored span, a name that is
taken, an unknown id); the OpenAPI documents their 4xx instead, and the conformance checks
hold those answers to it. No operation is excluded: none stops this server and none streams.
"""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

import pytest
import schemathesis
from fastapi.testclient import TestClient
from hypothesis import HealthCheck
from hypothesis import settings as hypothesis_settings
from schemathesis.checks import not_a_server_error
from schemathesis.config import SchemathesisConfig
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    response_headers_conformance,
    response_schema_conformance,
    status_code_conformance,
)
from sqlalchemy import text

from backend.api.app import create_app
from backend.api.auth import COOKIE, CSRF_HEADER, new_csrf_token, new_token, token_digest
from backend.data.store import Store
from backend.runtime.jobs import JobRunner
from backend.runtime.live import LiveConfig, LiveService
from drivers.sim.session import SimSource
from patchmon.settings import Settings

CHECKS = [
    not_a_server_error,
    status_code_conformance,
    content_type_conformance,
    response_schema_conformance,
    response_headers_conformance,
]
CONFIG = {
    "seed": 20240601,
    # now and then an integer past SQLite's 64-bit INTEGER: a 422, never a query
    "dictionaries": {"edges": {"values": [2**63, 2**64, -(2**63) - 1]}},
    "generation": {
        "mode": "all",
        "max-examples": 12,
        "deterministic": True,
        "database": "none",
        "dictionaries": {"integer": {"dictionary": "edges", "probability": 0.25}},
    },
    "phases": {"stateful": {"enabled": False}},
}
OPENAPI = create_app(settings=Settings(), store=None).openapi()  # what /api/openapi.json serves
schema = schemathesis.openapi.from_dict(OPENAPI, config=SchemathesisConfig.from_dict(CONFIG))


@pytest.fixture(scope="module")
def template_db(template_db: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The test users' database with one real recorded episode of the simulated cell (0.5 s,
    no monitor, its MCAP beside it), its events, a label and a pending intervention: each test
    below gets its own copy (``db_url``)."""
    folder = tmp_path_factory.mktemp("fuzzed")
    path = folder / "patchmon.db"
    for suffix in ("", "-wal"):
        if Path(f"{template_db}{suffix}").exists():
            shutil.copyfile(f"{template_db}{suffix}", f"{path}{suffix}")
    store = Store(f"sqlite:///{path}")
    svc = LiveService(
        store,
        folder / "data",
        LiveConfig(
            source=SimSource.of(seed=7, seconds=0.5),
            monitor="none",
            realtime=False,
            max_episodes=1,
            pause_s=0,
        ),
    )
    svc.start()
    svc.join(120)
    (session,) = store.list_sessions()
    assert session["status"] == "ended" and Path(session["recording"]).is_file(), session
    sid, olga = session["id"], _uid(store, "olga")
    store.add_events(sid, [{"t": 0.1, "arm": "right", "kind": "trigger", "data": {"rho": 0.4}}])
    store.create_label(by=olga, session_id=sid, arm="right", t0=0.1, t1=0.3, cls="C4")
    store.open_intervention(session_id=sid, arm="right", t=0.2, mode="human_int", box=None, data={})
    store.close()
    return path


def _uid(store: Store, name: str) -> int:
    return next(u["id"] for u in store.list_users() if u["username"] == name)


@pytest.fixture
def api(store: Store, settings: Settings, live: Any, tmp_path: Path) -> Any:
    """The app over this test's copy of the database, with ``login(name)``: a fresh admin's."""
    inject = live.inject

    def inject_any_seed(scenario: str, arm: Any, variant: Any, *, user: dict, **_: Any) -> Any:
        return inject(scenario, arm, variant, user=user)  # the stand-in draws no seed

    live.inject = inject_any_seed
    # the stand-in has no reconnect: an idle simulated cell's own answers it (422, not a rig)
    live.reconnect = LiveService(None, tmp_path / "idle", LiveConfig()).reconnect
    # the real job runner; its job processes are /bin/false (a submitted job fails at once)
    jobs = JobRunner(store, settings.data_dir, db_url=store.url, python="/bin/false")
    app = create_app(settings=settings, store=store, live=live, jobs=jobs)

    def login(name: str = "ada") -> dict[str, Any]:
        """A fresh login of ``name``, set back to an enabled admin: its cookie and header."""
        uid = _uid(store, name)
        with store.engine.begin() as conn:
            conn.execute(
                text("UPDATE users SET disabled = false, role = 'admin' WHERE id = :id"),
                {"id": uid},
            )
        token, csrf = new_token(), new_csrf_token()
        store.create_login(
            user_id=uid,
            token_sha256=token_digest(token),
            csrf_token=csrf,
            client="schemathesis",
            ttl_s=3600,
        )
        return {"cookies": {COOKIE: token}, "headers": {CSRF_HEADER: csrf}}

    app.state.test_login = login
    return app


def test_the_fuzzed_schema_is_the_served_one(api: Any) -> None:
    """The document fuzzed below is the one a logged-in user reads at /api/openapi.json."""
    auth = api.state.test_login()
    with TestClient(api, cookies=auth["cookies"]) as client:
        r = client.get("/api/openapi.json")
    assert r.status_code == 200 and r.json() == OPENAPI


# One explicit parameter: pytest 9.2 builds a schemathesis item's node id from its
# parametrization alone, so without one every operation had the same id and pytest-xdist
# (`make test`) ran only one of them.
@schema.parametrize()
@pytest.mark.parametrize("account", ["ada"])
@hypothesis_settings(suppress_health_check=[HealthCheck.function_scoped_fixture])  # an app each
def test_every_operation_answers_as_documented(case: Any, api: Any, account: str) -> None:
    auth = api.state.test_login(account)
    case.call_and_validate(app=api, headers=auth["headers"], cookies=auth["cookies"], checks=CHECKS)
