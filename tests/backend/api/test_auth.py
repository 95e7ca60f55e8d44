"""Who may do what (docs/dashboard.md, "Roles" and "Auth"): anonymous users and viewers cannot
approve, relabel or inject, and their refused requests change nothing; CSRF; expiry; what is
stored of passwords and login tokens; the cookie check of websockets; the login throttle.

The live routes are served by ``RecordingLive`` (tests/backend/conftest.py), which stands in
for the LiveService (tested in tests/backend/runtime/) and records every call it gets.
"""

from __future__ import annotations

import datetime as dt
import hashlib
from pathlib import Path

import pytest
from fastapi import APIRouter, WebSocket
from sqlalchemy import text, update
from starlette.websockets import WebSocketDisconnect

from backend.api.auth import COOKIE, CSRF_HEADER, LoginThrottle, user_from_connection
from backend.data.db import LoginSession
from patchmon.clock import SimulatedClock


def _mutations(sid: int, iid: int, label_id: int) -> list[tuple[str, str, dict | None]]:
    """The operator actions: approve, deny, label create/change/delete, inject, start, stop."""
    return [
        ("post", f"/api/interventions/{iid}/approve", None),
        ("post", f"/api/interventions/{iid}/deny", {"reason": "no"}),
        ("post", "/api/labels", {"session_id": sid, "arm": "left", "t0": 0, "t1": 1, "cls": "C2"}),
        ("patch", f"/api/labels/{label_id}", {"cls": "C3"}),
        ("delete", f"/api/labels/{label_id}", None),
        ("post", "/api/live/inject", {"scenario": "C4", "arm": "right"}),
        ("post", "/api/live/start", None),
        ("post", "/api/live/stop", None),
    ]


@pytest.fixture
def world(dash, h) -> tuple[int, int, int]:
    """A session with a pending intervention and a label."""
    sid = h.session()
    iid = dash.store.open_intervention(
        session_id=sid, arm="right", t=2.0, mode="human_int", box=None, data={}
    )
    label = dash.store.create_label(
        by=h.uid("olga"), session_id=sid, arm="right", t0=1, t1=2, cls="C1"
    )
    return sid, iid, label["id"]


def _send(client, method: str, path: str, body: dict | None):
    if body is None:
        return getattr(client, method)(path)
    return client.request(method.upper(), path, json=body)


@pytest.mark.parametrize("who", ["anonymous", "vera"])
def test_anonymous_and_viewers_cannot_approve_relabel_or_inject(dash, h, live, world, who):
    client = dash.anonymous if who == "anonymous" else dash.client("vera")
    expected = 401 if who == "anonymous" else 403
    before = h.rows()
    for method, path, body in _mutations(*world):
        r = _send(client, method, path, body)
        assert r.status_code == expected, (method, path, r.text)
        assert "detail" in r.json()
    assert h.rows() == before
    assert live.calls == []
    assert dash.store.get_intervention(world[1])["status"] == "pending"


def test_a_viewer_may_read_everything(dash, world) -> None:
    vera = dash.client("vera")
    sid = world[0]
    for path in (
        "/api/live",
        "/api/interventions",
        "/api/sessions",
        f"/api/sessions/{sid}",
        f"/api/sessions/{sid}/events",
        "/api/labels",
        "/api/auth/me",
    ):
        assert vera.get(path).status_code == 200, path


def test_anonymous_gets_401_on_reads_too(dash, world) -> None:
    for path in (
        "/api/live",
        "/api/interventions",
        "/api/sessions",
        "/api/labels",
        "/api/users",
        "/api/auth/me",
        f"/api/sessions/{world[0]}/timeline",
    ):
        r = dash.anonymous.get(path)
        assert r.status_code == 401, path
        assert r.json() == {"detail": "not logged in; log in first"}


@pytest.mark.parametrize("header", [None, "wrong-token"])
def test_a_mutation_without_the_csrf_token_is_403_and_changes_nothing(dash, h, live, world, header):
    olga = dash.client("olga", csrf=False)
    if header is not None:
        olga.headers[CSRF_HEADER] = header
    before = h.rows()
    for method, path, body in _mutations(*world):
        r = _send(olga, method, path, body)
        assert r.status_code == 403, (method, path, r.text)
        assert CSRF_HEADER in r.json()["detail"]
    assert h.rows() == before and live.calls == []
    assert olga.get("/api/labels").status_code == 200  # reads need no CSRF token


def test_an_operator_with_the_csrf_token_may(dash, live, world) -> None:
    olga = dash.client("olga")
    for method, path, body in _mutations(*world):
        r = _send(olga, method, path, body)
        assert r.status_code in (200, 201, 409), (method, path, r.text)  # deny after approve
    assert [c[0] for c in live.calls] == ["approved", "denied", "inject", "start", "stop"]


def test_an_expired_login_is_401(dash, h) -> None:
    vera = dash.client("vera")
    assert vera.get("/api/auth/me").status_code == 200
    past = dt.datetime.now(dt.UTC) - dt.timedelta(seconds=1)
    with dash.store._tx() as s:
        s.execute(update(LoginSession).values(expires_at=past))
    r = vera.get("/api/auth/me")
    assert r.status_code == 401 and r.json() == {"detail": "login expired; log in again"}


def test_a_disabled_users_login_ends_and_they_cannot_log_in(dash, h) -> None:
    vera = dash.client("vera")
    dash.client("ada").delete(f"/api/users/{h.uid('vera')}")
    assert vera.get("/api/sessions").status_code == 401
    r = dash.anonymous.post(
        "/api/auth/login", json={"username": "vera", "password": h.passwords["vera"]}
    )
    assert r.status_code == 401


def _database_bytes(db_url: str) -> bytes:
    path = Path(db_url.removeprefix("sqlite:///"))
    return b"".join(p.read_bytes() for p in (path, Path(f"{path}-wal")) if p.exists())


def test_passwords_and_tokens_are_stored_hashed_only(dash, h, db_url) -> None:
    r = dash.anonymous.post(
        "/api/auth/login", json={"username": "olga", "password": h.passwords["olga"]}
    )
    token = r.cookies[COOKIE]
    with dash.store.engine.connect() as conn:
        hashes = dict(conn.execute(text("SELECT username, password_hash FROM users")).all())
        stored = conn.execute(text("SELECT token_sha256 FROM login_sessions")).scalars().all()
    assert set(hashes) == set(h.passwords)
    for name, password_hash in hashes.items():
        assert password_hash.startswith("$argon2id$"), password_hash
        assert h.passwords[name] not in password_hash
    assert stored == [hashlib.sha256(token.encode()).hexdigest()]
    raw = _database_bytes(db_url)
    for secret in (*h.passwords.values(), token):
        assert secret.encode() not in raw


def test_user_from_connection_checks_the_cookie_of_a_websocket(dash_factory, h) -> None:
    proxy = APIRouter()

    @proxy.websocket("/view/ws")
    async def ws(websocket: WebSocket) -> None:
        user = await user_from_connection(websocket)
        if user is None:
            await websocket.close(code=4401)
            return
        await websocket.accept()
        await websocket.send_text(user["username"])
        await websocket.close()

    d = dash_factory(view_proxy=proxy)
    with pytest.raises(WebSocketDisconnect) as refused, d.anonymous.websocket_connect("/view/ws"):
        pass
    assert refused.value.code == 4401
    with d.client("vera").websocket_connect("/view/ws") as conn:
        assert conn.receive_text() == "vera"


def test_the_throttle_backs_off_per_address_and_name_and_caps_an_address() -> None:
    clock = SimulatedClock()
    t = LoginThrottle(clock=clock, free_failures=3, base_s=5, max_wait_s=30, address_failures=7)
    for _ in range(2):
        t.failed("1.2.3.4", "olga")
    assert t.retry_after("1.2.3.4", "olga") is None  # 2 failures cost nothing
    t.failed("1.2.3.4", "Olga ")  # the same name
    assert t.retry_after("1.2.3.4", "olga") == pytest.approx(5.0)
    assert t.retry_after("5.6.7.8", "olga") is None  # another address: not delayed
    assert t.retry_after("1.2.3.4", "vera") is None  # another name: not delayed
    clock.advance(5.0)
    assert t.retry_after("1.2.3.4", "olga") is None
    waits = []
    for _ in range(3):  # each further failure doubles the wait: 10, 20, then the 30 s cap
        t.failed("1.2.3.4", "olga")
        waits.append(t.retry_after("1.2.3.4", "olga"))
    assert waits == [pytest.approx(10.0), pytest.approx(20.0), pytest.approx(30.0)]
    t.succeeded("1.2.3.4", "olga")  # a good login clears the pair
    assert t.retry_after("1.2.3.4", "olga") is None
    t.failed("1.2.3.4", "vera")  # its 7th failure in 10 min: the address sprays names
    assert t.retry_after("1.2.3.4", "zoe") == pytest.approx(600.0 - 5.0)
    assert t.retry_after("5.6.7.8", "zoe") is None
    clock.advance(600.0 - 5.0)
    assert t.retry_after("1.2.3.4", "zoe") is None


def test_the_throttle_forgets_old_failures_and_keeps_a_bounded_table() -> None:
    clock = SimulatedClock()
    t = LoginThrottle(clock=clock, free_failures=2, forget_s=100, max_pairs=3)
    t.failed("a", "olga")
    clock.advance(101)
    t.failed("a", "olga")  # the first one was forgotten: this is the first again
    assert t.retry_after("a", "olga") is None
    for name in ("p", "q", "r", "s"):
        t.failed("b", name)
    assert len(t._pairs) <= 3
    with pytest.raises(ValueError, match="free_failures"):
        LoginThrottle(free_failures=0)
