"""The API's typed responses (backend/api/models.py): every JSON route in the OpenAPI names a
response model, and the main routes answer exactly what their sources produce — the store's
rows, the review of a real recorded live episode, the export, and the real ``LiveService``'s
status — so the models neither drop nor change a key the pages read."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
from fastapi.exceptions import ResponseValidationError
from pydantic import TypeAdapter

from backend.api import models as m
from backend.data.review import timeline
from backend.runtime.live import LiveConfig, LiveService
from drivers.sim.session import SimSource


def _json(x: Any) -> Any:
    return json.loads(json.dumps(x))


def _check(r, model: Any, source: Any, status: int = 200) -> Any:
    """The response has ``status``, validates against ``model`` and equals ``source``."""
    assert r.status_code == status, r.text
    body = r.json()
    TypeAdapter(model).validate_python(body)
    assert body == _json(source)
    return body


def _names_a_model(schema: dict, components: dict) -> bool:
    if schema.get("type") == "array":
        schema = schema.get("items", {})
    ref = schema.get("$ref", "")
    name = ref.removeprefix("#/components/schemas/")
    return bool(ref) and bool(components.get(name, {}).get("properties"))


def test_every_json_route_in_the_openapi_names_a_response_model(dash) -> None:
    spec = dash.client("vera").get("/api/openapi.json").json()
    components = spec["components"]["schemas"]
    seen, untyped = [], []
    for path, ops in spec["paths"].items():
        for method, op in ops.items():
            for code, resp in op["responses"].items():
                schema = resp.get("content", {}).get("application/json", {}).get("schema")
                if not code.startswith("2") or schema is None:
                    continue
                seen.append(f"{method.upper()} {path}")
                if not _names_a_model(schema, components):
                    untyped.append(f"{method.upper()} {path} {code}: {schema}")
    assert not untyped, "JSON routes without a response model:\n" + "\n".join(untyped)
    assert len(seen) >= 26 and "GET /api/live" in seen and "GET /api/health" in seen
    frame = spec["paths"]["/api/sessions/{session_id}/frame"]["get"]["responses"]["200"]
    assert list(frame["content"]) == ["image/jpeg"]


def test_every_response_model_forbids_unknown_keys() -> None:
    outs = [v for v in vars(m).values() if isinstance(v, type) and issubclass(v, m._Out)]
    assert len(outs) >= 19
    assert all(o.model_config.get("extra") == "forbid" for o in outs)


@pytest.fixture
def recorded(dash_factory, store, tmp_path: Path):
    """The app over the real LiveService after it ran one recorded 1 s episode (30 frames)."""
    svc = LiveService(
        store,
        tmp_path / "live",
        LiveConfig(
            source=SimSource.of(seed=7, seconds=1.0),
            monitor="none",
            realtime=False,
            max_episodes=1,
            pause_s=0,
        ),
    )
    svc.start()
    svc.join(120)
    assert not svc.running and svc.status()["error"] == ""
    (session,) = store.list_sessions()
    return dash_factory(live=svc), svc, session["id"]


def test_real_responses_are_their_sources(recorded, store) -> None:
    d, svc, sid = recorded
    vera, olga, ada = d.client("vera"), d.client("olga"), d.client("ada")

    r = d.anonymous.get("/api/health")
    health = {
        "status": "ok",
        "db": "ok",
        "live": {"running": False},
        "version": r.json()["version"],
    }
    _check(r, m.Health, health)
    live = _check(vera.get("/api/live"), m.LiveStatus, svc.status())
    assert (live["session_id"], live["seq"], sorted(live["arms"])) == (sid, 29, ["left", "right"])
    assert all(a["policy_step"] is not None for a in live["arms"].values())

    store.add_events(sid, [{"t": 0.5, "arm": "right", "kind": "trigger", "data": {"rho": 0.3}}])
    _check(vera.get("/api/sessions"), list[m.RunSession], store.list_sessions())
    session = _check(vera.get(f"/api/sessions/{sid}"), m.RunSession, store.get_session(sid))
    assert session["status"] == "ended" and session["recording"]
    events = _check(
        vera.get(f"/api/sessions/{sid}/events"), list[m.SessionEvent], store.list_events(sid)
    )
    assert [e["kind"] for e in events] == ["trigger"]
    tl = _check(
        vera.get(f"/api/sessions/{sid}/timeline"), m.Timeline, timeline(session["recording"])
    )
    assert tl["n_frames"] == 30 and tl["modes"]["left"][0] == [0.0, "run"]
    frame = vera.get(f"/api/sessions/{sid}/frame?t=0.5&layers=P,X")
    assert frame.status_code == 200 and frame.headers["content-type"] == "image/jpeg"
    assert frame.content[:2] == b"\xff\xd8"

    body = {"session_id": sid, "arm": "right", "t0": 0.1, "t1": 0.6, "cls": "C4", "note": "box"}
    r = olga.post("/api/labels", json=body)
    lid = r.json()["id"]
    _check(r, m.LabelPublic, store.get_label(lid), status=201)
    _check(
        olga.patch(f"/api/labels/{lid}", json={"note": "a box"}),
        m.LabelPublic,
        store.get_label(lid),
    )
    _check(vera.get("/api/labels"), list[m.LabelPublic], store.list_labels())
    r = olga.post("/api/export", json={"session_ids": [sid]})
    path = r.json().get("path")
    export = {"path": path, "n_episodes": 1, "n_windows": 1, "splits": {"eval": 1}}
    _check(r, m.ExportResult, export)
    assert (Path(path) / "manifest.json").is_file()
    gone = store.get_label(lid)
    _check(olga.delete(f"/api/labels/{lid}"), m.LabelPublic, gone)

    iid = store.open_intervention(
        session_id=sid, arm="left", t=0.4, mode="human_int", box=[1.0, 2.0, 30.0, 40.0], data={}
    )
    _check(vera.get("/api/interventions"), list[m.InterventionPublic], store.list_interventions())
    assert store.get_intervention(iid)["box"] == [1.0, 2.0, 30.0, 40.0]

    new = ada.post(
        "/api/users", json={"username": "nina", "password": "nina-pass-1", "role": "viewer"}
    )
    nid = new.json()["id"]
    _check(new, m.Account, store.get_user(nid), status=201)
    _check(
        ada.patch(f"/api/users/{nid}", json={"role": "operator"}), m.Account, store.get_user(nid)
    )
    _check(ada.get("/api/users"), list[m.Account], store.list_users())
    disabled = ada.delete(f"/api/users/{nid}")
    _check(disabled, m.Account, store.get_user(nid))
    assert disabled.json()["disabled"] is True
    _check(ada.get("/api/audit?limit=1000"), list[m.AuditEntry], store.list_audit(limit=1000))


def test_login_me_and_logout_answer_their_models(dash, h) -> None:
    c = dash.anonymous
    r = c.post("/api/auth/login", json={"username": "olga", "password": h.passwords["olga"]})
    login = m.LoginResult.model_validate(r.json())
    assert set(r.json()) == {"user", "csrf_token"}
    assert login.user.model_dump() == {"id": h.uid("olga"), "username": "olga", "role": "operator"}
    me = c.get("/api/auth/me")
    assert set(me.json()) == {"user", "csrf_token", "expires_at"}
    assert m.Me.model_validate(me.json()).csrf_token == login.csrf_token
    out = c.post("/api/auth/logout", headers={"X-CSRF-Token": login.csrf_token})
    assert out.json() == {"ok": True}


def test_the_live_desk_answers_its_models(dash, h, live) -> None:
    sid = h.session()
    a = dash.store.open_intervention(
        session_id=sid, arm="right", t=2.0, mode="human_int", box=None, data={}
    )
    b = dash.store.open_intervention(
        session_id=sid, arm="left", t=2.5, mode="human_int", box=None, data={}
    )
    olga = dash.client("olga")
    _check(
        olga.post(f"/api/interventions/{a}/approve"),
        m.InterventionPublic,
        dash.store.get_intervention(a),
    )
    denied = _check(
        olga.post(f"/api/interventions/{b}/deny", json={"reason": "unsafe"}),
        m.InterventionPublic,
        dash.store.get_intervention(b),
    )
    assert (denied["status"], denied["reason"], denied["decided_by_name"]) == (
        "denied",
        "unsafe",
        "olga",
    )
    for path in ("/api/live/start", "/api/live/stop"):
        _check(olga.post(path), m.LiveStatus, live.status())
    _check(
        olga.post("/api/live/inject", json={"scenario": "C4", "arm": "right"}),
        m.LiveStatus,
        live.status(),
    )


def test_a_key_the_source_adds_is_refused_not_dropped(dash, live) -> None:
    full = live.status()
    live.status = lambda: {**full, "surprise": 1}
    with pytest.raises(ResponseValidationError, match="surprise"):
        dash.client("vera").get("/api/live")
