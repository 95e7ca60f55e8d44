"""The dashboard's REST API (docs/dashboard.md) through FastAPI's TestClient, over a real
migrated SQLite file.

The live routes are served by ``RecordingLive`` (tests/backend/conftest.py): it stands in for
the LiveService (``backend.runtime.live``, tested in tests/backend/runtime/); it implements the
protocol the API calls, records each call and closes interventions through the real store.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from fastapi import APIRouter

from backend.api.auth import COOKIE, CSRF_HEADER
from patchmon.errors import DriverError

# --------------------------------------------------------------------------- health, auth


def test_health_is_public(dash) -> None:
    r = dash.anonymous.get("/api/health")
    assert r.status_code == 200
    body = r.json()
    assert (body["status"], body["db"], body["live"]) == ("ok", "ok", {"running": False})
    assert body["version"]


def test_login_me_logout(dash, h) -> None:
    c = dash.anonymous
    r = c.post("/api/auth/login", json={"username": "olga", "password": h.passwords["olga"]})
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["user"] == {"id": h.uid("olga"), "username": "olga", "role": "operator"}
    csrf = body["csrf_token"]
    cookie = r.headers["set-cookie"]
    assert f"{COOKIE}=" in cookie and "HttpOnly" in cookie and "SameSite=strict" in cookie
    assert "Secure" not in cookie  # secure_cookies is off by default
    me = c.get("/api/auth/me")
    assert me.status_code == 200 and me.json()["csrf_token"] == csrf
    assert me.json()["user"]["username"] == "olga"
    assert c.post("/api/auth/logout").status_code == 403  # no CSRF header
    r = c.post("/api/auth/logout", headers={CSRF_HEADER: csrf})
    assert r.status_code == 200 and r.json() == {"ok": True}
    assert c.get("/api/auth/me").status_code == 401
    actions = [a["action"] for a in dash.store.list_audit()]
    assert actions[:2] == ["auth.logout", "auth.login"]


def test_secure_cookies_setting_marks_the_cookie_secure(dash_factory, settings, h) -> None:
    d = dash_factory(settings_=settings.model_copy(update={"secure_cookies": True}))
    r = d.anonymous.post(
        "/api/auth/login", json={"username": "vera", "password": h.passwords["vera"]}
    )
    assert r.status_code == 200 and "Secure" in r.headers["set-cookie"]


def test_a_wrong_password_is_401_and_audited(dash) -> None:
    r = dash.anonymous.post("/api/auth/login", json={"username": "olga", "password": "nope"})
    assert r.status_code == 401
    assert r.json() == {"detail": "wrong username or password"}
    assert COOKIE not in r.headers.get("set-cookie", "")
    assert dash.store.list_audit()[0]["action"] == "auth.login_failed"


def test_login_is_throttled_per_username_and_address(dash, h) -> None:
    c = dash.anonymous
    for _ in range(5):
        assert c.post("/api/auth/login", json={"username": "olga", "password": "x"}).status_code
    r = c.post("/api/auth/login", json={"username": "olga", "password": h.passwords["olga"]})
    assert r.status_code == 429, r.text
    assert 1 <= int(r.headers["Retry-After"]) <= 60
    assert "too many failed logins" in r.json()["detail"]
    # another name from the same address is not held back by olga's failures
    r = c.post("/api/auth/login", json={"username": "vera", "password": h.passwords["vera"]})
    assert r.status_code == 200


def test_malformed_json_and_bad_bodies_are_422(dash, h) -> None:
    c = dash.anonymous
    r = c.post(
        "/api/auth/login",
        content=b'{"username": "olga", "password": ',
        headers={"content-type": "application/json"},
    )
    assert r.status_code == 422 and "JSON" in r.json()["detail"]
    r = c.post("/api/auth/login", json={"username": "olga", "password": 12345678})
    assert r.status_code == 422
    assert "body.password" in r.json()["detail"]
    assert "12345678" not in r.text  # a bad value (maybe a password) is not echoed


def test_docs_are_for_logged_in_users(dash) -> None:
    assert dash.anonymous.get("/api/docs").status_code == 401
    viewer = dash.client("vera")
    assert viewer.get("/api/docs").status_code == 200
    paths = viewer.get("/api/openapi.json").json()["paths"]
    assert "/api/labels" in paths and "/api/interventions/{intervention_id}/approve" in paths


# --------------------------------------------------------------------------- users


def test_admins_manage_users(dash, h) -> None:
    admin = dash.client("ada")
    r = admin.post(
        "/api/users", json={"username": "nina", "password": "nina-pass-1", "role": "viewer"}
    )
    assert r.status_code == 201, r.text
    nina = r.json()
    assert (nina["username"], nina["role"], nina["disabled"]) == ("nina", "viewer", False)
    assert "password_hash" not in nina
    assert [u["username"] for u in admin.get("/api/users").json()] == [
        "ada",
        "olga",
        "vera",
        "nina",
    ]
    r = admin.post(
        "/api/users", json={"username": "nina", "password": "nina-pass-1", "role": "viewer"}
    )
    assert r.status_code == 409 and "exists" in r.json()["detail"]
    r = admin.patch(f"/api/users/{nina['id']}", json={"role": "operator"})
    assert r.status_code == 200 and r.json()["role"] == "operator"
    r = admin.delete(f"/api/users/{nina['id']}")
    assert r.status_code == 200 and r.json()["disabled"] is True
    assert admin.patch("/api/users/999", json={"role": "viewer"}).status_code == 404
    assert admin.patch(f"/api/users/{nina['id']}", json={"role": "boss"}).status_code == 422
    r = admin.post("/api/users", json={"username": "x1", "password": "short", "role": "viewer"})
    assert r.status_code == 422 and "at least 8" in r.json()["detail"]
    r = admin.delete(f"/api/users/{h.uid('ada')}")
    assert r.status_code == 409 and "last admin" in r.json()["detail"]
    audit = [(a["action"], a["username"]) for a in admin.get("/api/audit").json()]
    assert ("user.disable", "ada") in audit and ("user.create", "ada") in audit


def test_a_new_password_ends_that_users_logins(dash, h) -> None:
    vera = dash.client("vera")
    assert vera.get("/api/auth/me").status_code == 200
    r = dash.client("ada").patch(f"/api/users/{h.uid('vera')}", json={"password": "new-pass-12"})
    assert r.status_code == 200
    assert vera.get("/api/auth/me").status_code == 401


@pytest.mark.parametrize("name", ["olga", "vera"])
def test_only_admins_manage_users(dash, name) -> None:
    c = dash.client(name)
    assert c.get("/api/users").status_code == 403
    r = c.post("/api/users", json={"username": "x", "password": "x-pass-123", "role": "admin"})
    assert r.status_code == 403 and "admin" in r.json()["detail"]


# --------------------------------------------------------------------------- sessions


def test_sessions_list_get_and_events(dash, h) -> None:
    a = h.session(seed=1)
    b = h.session(seed=2)
    dash.store.end_session(a, outcome={"ok": True})
    dash.store.add_events(b, [{"t": 0.5, "arm": "left", "kind": "trigger", "data": {"rho": 0.2}}])
    c = dash.client("vera")
    listed = c.get("/api/sessions").json()
    assert [s["id"] for s in listed] == [b, a]
    assert listed[1]["status"] == "ended" and listed[1]["outcome"] == {"ok": True}
    assert [s["id"] for s in c.get("/api/sessions?limit=1&offset=1").json()] == [a]
    assert c.get("/api/sessions?limit=0").status_code == 422
    got = c.get(f"/api/sessions/{b}").json()
    assert got["episode"]["seed"] == 2 and got["status"] == "running"
    events = c.get(f"/api/sessions/{b}/events").json()
    assert [(e["t"], e["arm"], e["kind"], e["data"]) for e in events] == [
        (0.5, "left", "trigger", {"rho": 0.2})
    ]
    assert c.get("/api/sessions/999").status_code == 404
    assert c.get("/api/sessions/999").json() == {"detail": "session 999 not found"}
    assert c.get("/api/sessions/999/events").status_code == 404
    assert c.get("/api/sessions/abc").status_code == 422


def test_timeline_and_frame_of_a_session_without_recording_are_404(dash, h) -> None:
    sid = h.session()
    c = dash.client("vera")
    r = c.get(f"/api/sessions/{sid}/timeline")
    assert r.status_code == 404 and "no recording" in r.json()["detail"]
    assert c.get(f"/api/sessions/{sid}/frame?t=1.0&layers=P,X").status_code == 404
    assert c.get(f"/api/sessions/{sid}/frame?t=-1").status_code == 422
    assert c.get("/api/sessions/999/timeline").status_code == 404


# --------------------------------------------------------------------------- labels


def test_labels_crud_keeps_who_and_when_and_audits(dash, h) -> None:
    sid = h.session()
    olga, ada = dash.client("olga"), dash.client("ada")
    r = olga.post(
        "/api/labels",
        json={
            "session_id": sid,
            "arm": "right",
            "t0": 1.0,
            "t1": 2.0,
            "cls": "C4",
            "note": "a hand",
        },
    )
    assert r.status_code == 201, r.text
    label = r.json()
    assert (label["created_by"], label["created_by_name"], label["cls"]) == (
        h.uid("olga"),
        "olga",
        "C4",
    )
    r = ada.patch(f"/api/labels/{label['id']}", json={"cls": "C3", "note": "a towel"})
    assert r.status_code == 200
    changed = r.json()
    assert (changed["cls"], changed["note"], changed["t0"]) == ("C3", "a towel", 1.0)
    assert (changed["created_by_name"], changed["updated_by_name"]) == ("olga", "ada")
    assert changed["updated_at"] >= changed["created_at"]
    listed = dash.client("vera").get(f"/api/labels?session_id={sid}").json()
    assert [x["id"] for x in listed] == [label["id"]]
    assert dash.client("vera").get("/api/labels?session_id=999").json() == []
    r = olga.delete(f"/api/labels/{label['id']}")
    assert r.status_code == 200 and r.json()["cls"] == "C3"
    assert olga.get("/api/labels").json() == []
    audit = [a for a in dash.store.list_audit() if a["action"].startswith("label.")]
    assert [(a["action"], a["username"]) for a in audit] == [
        ("label.delete", "olga"),
        ("label.update", "ada"),
        ("label.create", "olga"),
    ]
    assert audit[1]["detail"] == {"cls": ["C4", "C3"], "note": ["a hand", "a towel"]}


@pytest.mark.parametrize(
    ("body", "needle"),
    [
        ({"arm": "middle"}, "body.arm"),
        ({"cls": "C9"}, "body.cls"),
        ({"t0": 3.0, "t1": 1.0}, "t1 (1) must not be before t0 (3)"),
        ({"t0": -1.0}, "body.t0"),
        ({"t1": "soon"}, "body.t1"),
        ({"colour": "red"}, "body.colour"),
    ],
)
def test_bad_label_bodies_are_422_and_write_nothing(dash, h, body, needle) -> None:
    sid = h.session()
    olga = dash.client("olga")
    before = h.rows()
    full = {"session_id": sid, "arm": "left", "t0": 0.0, "t1": 1.0, "cls": "C1", **body}
    r = olga.post("/api/labels", json=full)
    assert r.status_code == 422, r.text
    assert needle in r.json()["detail"]
    assert h.rows() == before


def test_label_errors(dash, h) -> None:
    sid = h.session()
    olga = dash.client("olga")
    r = olga.post(
        "/api/labels", json={"session_id": 999, "arm": "left", "t0": 0, "t1": 1, "cls": "C1"}
    )
    assert r.status_code == 404 and r.json() == {"detail": "session 999 not found"}
    assert olga.patch("/api/labels/999", json={"cls": "C2"}).status_code == 404
    assert olga.delete("/api/labels/999").status_code == 404
    label = olga.post(
        "/api/labels", json={"session_id": sid, "arm": "left", "t0": 1, "t1": 2, "cls": "C1"}
    ).json()
    r = olga.patch(f"/api/labels/{label['id']}", json={"t1": 0.5})  # before the stored t0
    assert r.status_code == 422 and "need 0 <= t0 <= t1" in r.json()["detail"]


# --------------------------------------------------------------------------- live, interventions


def test_live_status_start_stop_inject(dash, live) -> None:
    viewer, olga = dash.client("vera"), dash.client("olga")
    assert viewer.get("/api/live").json()["running"] is False
    assert olga.post("/api/live/start").json()["running"] is True
    assert dash.anonymous.get("/api/health").json()["live"] == {"running": True}
    r = olga.post("/api/live/inject", json={"scenario": "C4", "arm": "right", "variant": "box"})
    assert r.status_code == 200
    r = olga.post("/api/live/inject", json={"scenario": "C7"})
    assert r.status_code == 422 and r.json() == {
        "detail": "scenario 'C7' is unknown; choose one of C1..C4, rack"
    }
    assert olga.post("/api/live/inject", json={"arm": "left"}).status_code == 422
    assert olga.post("/api/live/stop").json()["running"] is False
    assert live.calls == [("start",), ("inject", "C4", "right", "box", "olga"), ("stop",)]
    actions = [a["action"] for a in dash.store.list_audit()[:2]]
    assert actions == ["live.stop", "live.start"]


def test_a_patchmon_error_of_the_service_is_400_with_its_message(dash, live) -> None:
    def broken() -> dict:
        raise DriverError("camera 'top' returned no frame for 0.5 s; check its cable")

    live.start = broken
    r = dash.client("olga").post("/api/live/start")
    assert r.status_code == 400
    assert r.json() == {"detail": "camera 'top' returned no frame for 0.5 s; check its cable"}


def test_interventions_list_approve_deny(dash, live, h) -> None:
    sid = h.session()
    a = dash.store.open_intervention(
        session_id=sid, arm="right", t=3.9, mode="human_int", box=[1, 2, 3, 4], data={}
    )
    b = dash.store.open_intervention(
        session_id=sid, arm="left", t=4.1, mode="human_int", box=None, data={}
    )
    viewer, olga = dash.client("vera"), dash.client("olga")
    pending = viewer.get("/api/interventions?status=pending").json()
    assert [(i["id"], i["arm"], i["box"], i["status"]) for i in pending] == [
        (a, "right", [1, 2, 3, 4], "pending"),
        (b, "left", None, "pending"),
    ]
    r = olga.post(f"/api/interventions/{a}/approve")
    assert r.status_code == 200, r.text
    assert (r.json()["status"], r.json()["decided_by"]) == ("approved", h.uid("olga"))
    r = olga.post(f"/api/interventions/{b}/deny", json={"reason": "the hand is still there"})
    assert r.status_code == 200 and r.json()["reason"] == "the hand is still there"
    r = olga.post(f"/api/interventions/{a}/deny")
    assert r.status_code == 409 and "approved" in r.json()["detail"]
    assert olga.post("/api/interventions/999/approve").status_code == 404
    assert viewer.get("/api/interventions?status=pending").json() == []
    assert [i["status"] for i in viewer.get("/api/interventions").json()] == ["approved", "denied"]
    assert viewer.get("/api/interventions?status=maybe").status_code == 422
    assert live.calls == [
        ("approved", a, "olga", ""),
        ("denied", b, "olga", "the hand is still there"),
        ("denied", a, "olga", ""),  # asked, and refused by the store
    ]
    audit = [(x["action"], x["username"]) for x in dash.store.list_audit()[:2]]
    assert audit == [("intervention.denied", "olga"), ("intervention.approved", "olga")]


def test_live_routes_are_503_without_a_live_cell(dash_without_live, h) -> None:
    sid = h.session()
    iid = dash_without_live.store.open_intervention(
        session_id=sid, arm="left", t=1.0, mode="human_int", box=None, data={}
    )
    olga = dash_without_live.client("olga")
    for method, path in [
        ("get", "/api/live"),
        ("post", "/api/live/start"),
        ("post", "/api/live/stop"),
        ("post", f"/api/interventions/{iid}/approve"),
        ("post", f"/api/interventions/{iid}/deny"),
    ]:
        r = getattr(olga, method)(path)
        assert r.status_code == 503, path
        assert r.json() == {"detail": "no live cell in this process"}
    r = olga.post("/api/live/inject", json={"scenario": "C1"})
    assert r.status_code == 503
    assert dash_without_live.store.get_intervention(iid)["status"] == "pending"
    assert olga.get("/api/interventions").status_code == 200  # the stored ones still list
    assert dash_without_live.anonymous.get("/api/health").json()["live"] == {"running": False}


def test_export_needs_an_operator(dash) -> None:
    r = dash.client("vera").post("/api/export", json={})
    assert r.status_code == 403
    assert dash.client("olga").post("/api/export", json={"session_ids": "all"}).status_code == 422


def test_unknown_routes_are_json_404(dash) -> None:
    r = dash.client("vera").get("/api/nothing")
    assert r.status_code == 404 and r.json() == {"detail": "Not Found"}


# --------------------------------------------------------------------------- pages, view proxy


def test_pages_redirect_to_login_when_logged_out(dash_factory, tmp_path: Path) -> None:
    static = tmp_path / "static"
    static.mkdir()
    for name in ("login", "live", "review"):
        (static / f"{name}.html").write_text(f"<title>{name}</title>")
    (static / "app.js").write_text("// app")
    d = dash_factory(static_dir=static)
    anon = d.anonymous
    r = anon.get("/", follow_redirects=False)
    assert r.status_code == 307 and r.headers["location"] == "/live"
    assert anon.get("/login").text == "<title>login</title>"
    for page in ("live", "review"):
        r = anon.get(f"/{page}", follow_redirects=False)
        assert r.status_code == 303 and r.headers["location"] == f"/login?next=/{page}"
        assert d.client("vera").get(f"/{page}").text == f"<title>{page}</title>"
    assert anon.get("/static/app.js").text == "// app"
    assert anon.get("/static/none.js").status_code == 404


def test_a_missing_page_is_a_clear_404(dash_factory, tmp_path: Path) -> None:
    d = dash_factory(static_dir=tmp_path / "nothing")
    r = d.anonymous.get("/login")
    assert r.status_code == 404 and "login.html is missing" in r.json()["detail"]


def test_the_view_proxy_router_is_included(dash_factory) -> None:
    proxy = APIRouter()

    @proxy.get("/view/ping")
    def ping() -> dict:
        return {"pong": True}

    d = dash_factory(view_proxy=proxy)
    assert d.anonymous.get("/view/ping").json() == {"pong": True}
