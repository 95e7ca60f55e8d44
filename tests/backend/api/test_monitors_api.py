"""The monitor versions, promotions and jobs of the REST API (docs/dashboard.md, "Monitors")
and the false-alarm flag of labels, through FastAPI's TestClient over a real migrated
database: a viewer reads, an admin changes; promote and rollback move ``active`` and land in
the audit log; a job goes through the app's job runner."""

from __future__ import annotations

from pathlib import Path

import pytest


def _checkpoint(tmp_path: Path, name: str, body: bytes) -> Path:
    path = tmp_path / "checkpoints" / name
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(body)
    return path


@pytest.fixture
def versions(dash, tmp_path: Path) -> tuple[dict, dict]:
    """A shipped version (promoted, so the cell runs it) and an imported candidate."""
    store = dash.store
    shipped = store.register_version(
        path=_checkpoint(tmp_path, "shipped.pt", b"shipped"), kind="shipped", note="as shipped"
    )
    store.promote_version(shipped["id"], by=None, reason="first start")
    other = store.register_version(
        path=_checkpoint(tmp_path, "other.pt", b"other"),
        kind="imported",
        parent_id=shipped["id"],
        data={"sessions": [1, 2]},
    )
    return shipped, other


# --------------------------------------------------------------------------- versions


def test_everyone_logged_in_reads_the_versions_newest_first(dash, versions) -> None:
    shipped, other = versions
    assert dash.anonymous.get("/api/monitors").status_code == 401
    r = dash.client("vera").get("/api/monitors")
    assert r.status_code == 200, r.text
    rows = r.json()
    assert [v["id"] for v in rows] == [other["id"], shipped["id"]]
    assert [v["active"] for v in rows] == [False, True]
    assert rows[0]["parent_id"] == shipped["id"] and rows[0]["data"] == {"sessions": [1, 2]}
    assert rows[1]["kind"] == "shipped" and rows[1]["note"] == "as shipped"
    one = dash.client("vera").get(f"/api/monitors/{other['id']}")
    assert one.status_code == 200 and one.json() == rows[0]


def test_an_unknown_version_is_404(dash, versions) -> None:
    ada = dash.client("ada")
    assert ada.get("/api/monitors/999").status_code == 404
    r = ada.post("/api/monitors/999/promote", json={})
    assert r.status_code == 404 and "999" in r.json()["detail"]
    assert ada.get("/api/monitors/0").status_code == 422


def test_only_an_admin_promotes_or_rolls_back(dash, h, versions) -> None:
    _, other = versions
    before = dash.store.list_promotions()
    for name in ("vera", "olga"):
        c = dash.client(name)
        assert c.post(f"/api/monitors/{other['id']}/promote", json={}).status_code == 403
        assert c.post("/api/monitors/rollback").status_code == 403
    no_csrf = dash.client("ada", csrf=False)
    assert no_csrf.post(f"/api/monitors/{other['id']}/promote", json={}).status_code == 403
    assert dash.store.list_promotions() == before
    assert dash.store.active_version()["id"] == versions[0]["id"]


def test_promote_then_roll_back_moves_active_and_is_audited(dash, h, versions) -> None:
    shipped, other = versions
    ada = dash.client("ada")
    r = ada.post(f"/api/monitors/{other['id']}/promote", json={"reason": "fewer false alarms"})
    assert r.status_code == 200, r.text
    assert (r.json()["id"], r.json()["active"]) == (other["id"], True)
    rows = {v["id"]: v["active"] for v in ada.get("/api/monitors").json()}
    assert rows == {other["id"]: True, shipped["id"]: False}
    promo = dash.client("vera").get("/api/monitors/promotions").json()
    assert promo[0]["version_id"] == other["id"] and promo[0]["by_name"] == "ada"
    assert (promo[0]["reason"], promo[0]["rollback"]) == ("fewer false alarms", False)

    r = ada.post("/api/monitors/rollback")
    assert r.status_code == 200, r.text
    assert (r.json()["id"], r.json()["active"]) == (shipped["id"], True)
    assert dash.store.active_version()["id"] == shipped["id"]
    assert dash.client("vera").get("/api/monitors/promotions").json()[0]["rollback"] is True
    actions = [a["action"] for a in dash.store.list_audit() if a["user_id"] == h.uid("ada")]
    assert actions[:2] == ["monitor.rollback", "monitor.promote"]


def test_nothing_to_roll_back_to_is_409(dash, tmp_path: Path) -> None:
    ada = dash.client("ada")
    r = ada.post("/api/monitors/rollback")
    assert r.status_code == 409 and "nothing to roll back" in r.json()["detail"]
    only = dash.store.register_version(path=_checkpoint(tmp_path, "a.pt", b"a"), kind="shipped")
    assert ada.post(f"/api/monitors/{only['id']}/promote").status_code == 200
    r = ada.post("/api/monitors/rollback")
    assert r.status_code == 409 and "nothing to roll back to" in r.json()["detail"]


# --------------------------------------------------------------------------- labels


def test_a_false_alarm_label_is_saved_shown_and_changed(dash, h) -> None:
    sid = h.session()
    olga = dash.client("olga")
    body = {"session_id": sid, "arm": "left", "t0": 1.0, "t1": 2.5, "cls": "C2"}
    r = olga.post("/api/labels", json={**body, "false_alarm": True})
    assert r.status_code == 201, r.text
    label = r.json()
    assert label["false_alarm"] is True
    plain = olga.post("/api/labels", json={**body, "t0": 3.0, "t1": 4.0}).json()
    assert plain["false_alarm"] is False
    listed = {x["id"]: x["false_alarm"] for x in olga.get(f"/api/labels?session_id={sid}").json()}
    assert listed == {label["id"]: True, plain["id"]: False}
    r = olga.patch(f"/api/labels/{plain['id']}", json={"false_alarm": True})
    assert r.status_code == 200 and r.json()["false_alarm"] is True
    r = olga.patch(f"/api/labels/{label['id']}", json={"false_alarm": False})
    assert r.status_code == 200 and r.json()["false_alarm"] is False


def test_a_false_alarm_of_class_c4_is_refused(dash, h) -> None:
    sid = h.session()
    olga = dash.client("olga")
    before = h.rows()
    body = {"session_id": sid, "arm": "right", "t0": 1.0, "t1": 2.0, "cls": "C4"}
    r = olga.post("/api/labels", json={**body, "false_alarm": True})
    assert r.status_code == 422 and "false alarm" in r.json()["detail"], r.text
    assert h.rows() == before
    fa = olga.post("/api/labels", json={**body, "cls": "C1", "false_alarm": True}).json()
    # to C4 while the stored label is a false alarm: refused by the store's rule
    r = olga.patch(f"/api/labels/{fa['id']}", json={"cls": "C4"})
    assert r.status_code == 422 and "false alarm" in r.json()["detail"], r.text
    r = olga.patch(f"/api/labels/{fa['id']}", json={"cls": "C4", "false_alarm": True})
    assert r.status_code == 422
    # a C4 label cannot become a false alarm either
    c4 = olga.post("/api/labels", json=body).json()
    r = olga.patch(f"/api/labels/{c4['id']}", json={"false_alarm": True})
    assert r.status_code == 422 and "false alarm" in r.json()["detail"], r.text
    assert dash.store.list_labels(session_id=sid)[0]["cls"] == "C1"


# --------------------------------------------------------------------------- jobs


def test_without_a_job_runner_the_job_routes_are_503(dash) -> None:
    ada = dash.client("ada")
    assert ada.get("/api/jobs").status_code == 503
    r = ada.post("/api/jobs", json={"kind": "calibrate", "params": {}})
    assert r.status_code == 503 and r.json() == {"detail": "no job runner in this process"}
    assert dash.store.list_jobs() == []
