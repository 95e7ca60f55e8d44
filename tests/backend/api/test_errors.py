"""The API's edges (backend/api/models.py's bounded types and error body, the routes'
``responses``): out-of-range ids, offsets and times, unknown frame layers and the rules of the
bodies are 422s that say what was wrong, never 500s; every error body is the documented
:class:`~backend.api.models.Error`; the OpenAPI shows the bounds, the rules and each route's
errors. Through FastAPI's TestClient over a real migrated SQLite file."""

from __future__ import annotations

from typing import Any

import pytest

from backend.api.models import MAX_ID, Error

OUT_OF_RANGE = (MAX_ID + 1, 2**63, 2**64, -(2**63) - 1)
"""Past the API's bound, past SQLite's INTEGER (the OverflowError of old) and below it."""


def _calls(n: int, sid: int) -> list[tuple[str, str, dict[str, Any] | None, str]]:
    """(method, url, body, the invalid field) of every route that takes a row id or offset."""
    label = {"session_id": n, "arm": "left", "t0": 0, "t1": 1, "cls": "C1"}
    return [
        ("GET", f"/api/sessions/{n}", None, "session_id"),
        ("GET", f"/api/sessions/{n}/events", None, "session_id"),
        ("GET", f"/api/sessions/{n}/timeline", None, "session_id"),
        ("GET", f"/api/sessions/{n}/frame?t=0", None, "session_id"),
        ("GET", f"/api/sessions?offset={n}", None, "offset"),
        ("GET", f"/api/audit?offset={n}", None, "offset"),
        ("GET", f"/api/labels?session_id={n}", None, "session_id"),
        ("POST", "/api/labels", label, "session_id"),
        ("PATCH", f"/api/labels/{n}", {"note": "x"}, "label_id"),
        ("DELETE", f"/api/labels/{n}", None, "label_id"),
        ("POST", f"/api/interventions/{n}/approve", None, "intervention_id"),
        ("POST", f"/api/interventions/{n}/deny", {"reason": "no"}, "intervention_id"),
        ("POST", "/api/export", {"session_ids": [sid, n]}, "session_ids"),
        ("PATCH", f"/api/users/{n}", {"role": "viewer"}, "user_id"),
        ("DELETE", f"/api/users/{n}", None, "user_id"),
    ]


def _validation_error(r: Any, field: str) -> None:
    assert r.status_code == 422, (r.request.method, r.request.url, r.status_code, r.text)
    body = Error.model_validate(r.json())
    assert body.errors and field in body.errors[0].loc, body
    assert field in body.detail


@pytest.mark.parametrize("n", OUT_OF_RANGE)
def test_an_id_or_offset_out_of_range_is_a_422_naming_it(dash, h, n) -> None:
    sid = h.session()
    ada = dash.client("ada")
    before = h.rows()
    for method, url, body, field in _calls(n, sid):
        _validation_error(ada.request(method, url, json=body), field)
    assert h.rows() == before


def test_the_bound_itself_is_a_valid_id(dash, h) -> None:
    ada = dash.client("ada")
    r = ada.get(f"/api/sessions/{MAX_ID}")
    assert r.status_code == 404 and r.json() == {"detail": f"session {MAX_ID} not found"}
    assert ada.get(f"/api/sessions?offset={MAX_ID}").json() == []
    assert ada.get(f"/api/audit?offset={MAX_ID}").json() == []
    _validation_error(ada.get("/api/sessions/0"), "session_id")


def test_unknown_frame_layers_are_a_422_naming_the_allowed_ones(dash, h) -> None:
    sid = h.session()  # no recording: the query is refused before the recording is looked up
    vera = dash.client("vera")
    for layers in ("Z", "P,Q", "PX", "P;X"):
        r = vera.get(f"/api/sessions/{sid}/frame", params={"t": 0, "layers": layers})
        _validation_error(r, "layers")
        assert "P, X, K" in r.json()["detail"]
    for layers in ("", "P", "P,X,K", " P , K "):
        r = vera.get(f"/api/sessions/{sid}/frame", params={"t": 0, "layers": layers})
        assert r.status_code == 404, (layers, r.text)  # valid layers; the recording is missing


def test_a_time_past_the_bound_is_a_422(dash, h) -> None:
    sid = h.session()
    olga = dash.client("olga")
    _validation_error(olga.get(f"/api/sessions/{sid}/frame?t=1e300"), "t")
    label = {"session_id": sid, "arm": "left", "t0": 0, "t1": 1e300, "cls": "C1"}
    _validation_error(olga.post("/api/labels", json=label), "t1")


def test_the_body_rules_are_422s(dash, h) -> None:
    sid = h.session()
    ada = dash.client("ada")
    before = h.rows()
    short = {"username": "nina", "password": "seven77", "role": "viewer"}
    _validation_error(ada.post("/api/users", json=short), "password")
    _validation_error(ada.patch(f"/api/users/{h.uid('vera')}", json={"password": "x"}), "password")
    spaced = {"username": "ni na", "password": "long enough", "role": "viewer"}
    _validation_error(ada.post("/api/users", json=spaced), "username")
    _validation_error(ada.post("/api/export", json={"session_ids": []}), "session_ids")
    backwards = {"session_id": sid, "arm": "left", "t0": 2, "t1": 1, "cls": "C1"}
    r = ada.post("/api/labels", json=backwards)
    assert r.status_code == 422 and "t1 (1) must not be before t0 (2)" in r.json()["detail"]
    assert Error.model_validate(r.json()).errors[0].loc == ["body"]
    assert h.rows() == before
    label = ada.post("/api/labels", json={**backwards, "t1": 3}).json()
    r = ada.patch(f"/api/labels/{label['id']}", json={"t0": 5, "t1": 4})
    assert r.status_code == 422 and "must not be before" in r.json()["detail"]


def test_every_error_body_is_the_documented_one(dash, dash_without_live, h) -> None:
    ada, vera = dash.client("ada"), dash.client("vera")
    answers = {
        400: ada.post(
            "/api/labels", content=b"\x80 not utf-8", headers={"Content-Type": "application/json"}
        ),
        401: dash.anonymous.get("/api/sessions"),
        403: vera.post("/api/labels", json={}),
        404: ada.get("/api/sessions/999"),
        409: ada.delete(f"/api/users/{h.uid('ada')}"),
        422: ada.post("/api/live/inject", json={"scenario": "C7"}),  # the service's own rule
        503: dash_without_live.client("ada").get("/api/live"),
    }
    for code, r in answers.items():
        assert r.status_code == code, (code, r.text)
        assert r.headers["content-type"] == "application/json"
        Error.model_validate(r.json())
    assert "errors" not in answers[422].json()


def _operations(openapi: dict) -> list[tuple[str, str, dict]]:
    return [
        (method, path, op)
        for path, item in openapi["paths"].items()
        for method, op in item.items()
        if method in ("get", "post", "patch", "put", "delete")
    ]


def test_the_openapi_documents_each_routes_errors_and_rules(dash) -> None:
    openapi = dash.app.openapi()
    schemas = openapi["components"]["schemas"]
    assert "HTTPValidationError" not in schemas  # every 422 is an Error
    error = {"$ref": "#/components/schemas/Error"}
    for method, path, op in _operations(openapi):
        codes = {int(c) for c in op["responses"] if c.startswith("4") or c.startswith("5")}
        if path != "/api/health":
            assert 401 in codes, (method, path)
        if method != "get":
            assert codes & {403, 422}, (method, path)
        for code in codes - {429}:
            if path == "/api/health":
                continue
            schema = op["responses"][str(code)]["content"]["application/json"]["schema"]
            assert schema == error, (method, path, code)
        for p in op.get("parameters", []):
            if p["name"].endswith("_id") or p["name"] == "offset":
                s = p["schema"].get("anyOf", [p["schema"]])[0]
                assert s["maximum"] == MAX_ID and s["minimum"] in (0, 1), (path, p)
    frame = openapi["paths"]["/api/sessions/{session_id}/frame"]["get"]
    (layers,) = [p for p in frame["parameters"] if p["name"] == "layers"]
    assert layers["schema"]["pattern"] == "^ *([PXK] *)?(, *([PXK] *)?)*$"
    assert schemas["NewUser"]["properties"]["password"]["minLength"] == 8
    assert schemas["UserChange"]["properties"]["password"]["anyOf"][0]["minLength"] == 8
    assert schemas["ExportBody"]["properties"]["session_ids"]["anyOf"][0]["minItems"] == 1
    assert (
        "t1" in schemas["NewLabel"]["description"] and "422" in schemas["NewLabel"]["description"]
    )
    assert {"404", "409", "503"} <= set(
        openapi["paths"]["/api/interventions/{intervention_id}/approve"]["post"]["responses"]
    )
