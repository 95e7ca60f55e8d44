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


@pytest.fixture
def runner(store, settings):
    """The real job runner, whose job processes are ``/bin/false`` (they exit 1 at once):
    the routes' side of the runner without the monitor's work."""
    from backend.runtime.jobs import JobRunner

    r = JobRunner(store, settings.data_dir, db_url=store.url, python="/bin/false")
    yield r
    r.close()


@pytest.fixture
def jdash(dash_factory, runner):
    return dash_factory(jobs=runner)


def test_a_job_is_estimated_submitted_failed_resumed_and_cancelled(jdash, h, runner, versions):
    shipped, other = versions
    ada, vera = jdash.client("ada"), jdash.client("vera")
    body = {"kind": "compare", "params": {"candidate_id": other["id"]}}

    r = ada.post("/api/jobs/estimate", json=body)
    assert r.status_code == 200, r.text
    est = r.json()
    assert (est["kind"], est["frames"], est["sessions"]) == ("compare", 0, 0)
    assert est["detail"]["kind"] == "compare"
    assert jdash.store.list_jobs() == []  # an estimate starts nothing

    r = ada.post("/api/jobs", json=body)
    assert r.status_code == 201, r.text
    job = r.json()
    assert (job["kind"], job["status"], job["created_by_name"]) == ("compare", "queued", "ada")
    assert job["params"]["candidate_id"] == other["id"] and job["estimate"]["frames"] == 0
    runner.process(job["id"]).wait(timeout=30)
    listed = vera.get("/api/jobs").json()  # the read reaps the ended process
    assert [j["id"] for j in listed] == [job["id"]]
    assert listed[0]["status"] == "failed" and "exited with code 1" in listed[0]["error"]
    assert vera.get(f"/api/jobs/{job['id']}").json()["status"] == "failed"

    r = ada.post(f"/api/jobs/{job['id']}/resume")
    assert r.status_code == 200 and r.json()["status"] == "queued", r.text
    r = ada.post(f"/api/jobs/{job['id']}/cancel")  # queued: cancelled at once
    assert r.status_code == 200 and r.json()["status"] == "cancelled", r.text
    r = ada.post(f"/api/jobs/{job['id']}/cancel")
    assert r.status_code == 409 and "nothing to cancel" in r.json()["detail"]
    runner.process(job["id"]).wait(timeout=30)

    audit = [a for a in jdash.store.list_audit() if a["target"] == f"job:{job['id']}"]
    assert [a["action"] for a in audit] == ["job.cancel", "job.resume", "job.create"]
    assert {a["username"] for a in audit} == {"ada"}


def test_only_an_admin_starts_or_stops_jobs(jdash, h, versions) -> None:
    _, other = versions
    body = {"kind": "compare", "params": {"candidate_id": other["id"]}}
    job = jdash.store.create_job(kind="compare", params=body["params"], by=None)
    for name in ("vera", "olga"):
        c = jdash.client(name)
        assert c.post("/api/jobs/estimate", json=body).status_code == 403
        assert c.post("/api/jobs", json=body).status_code == 403
        assert c.post(f"/api/jobs/{job['id']}/cancel").status_code == 403
        assert c.post(f"/api/jobs/{job['id']}/resume").status_code == 403
        assert c.get("/api/jobs").status_code == 200
    assert [j["id"] for j in jdash.store.list_jobs()] == [job["id"]]


def test_bad_job_requests_are_422_or_404_and_start_nothing(jdash, h, versions) -> None:
    ada = jdash.client("ada")
    r = ada.post("/api/jobs", json={"kind": "bake", "params": {}})
    assert r.status_code == 422 and "kind" in r.json()["detail"]
    r = ada.post("/api/jobs", json={"kind": "compare", "params": {"candidate_id": 999}})
    assert r.status_code == 422, r.text
    r = ada.post("/api/jobs/estimate", json={"kind": "calibrate", "params": {"colour": "red"}})
    assert r.status_code == 422 and "colour" in r.json()["detail"], r.text
    assert jdash.store.list_jobs() == []
    assert ada.get("/api/jobs/999").status_code == 404
    assert ada.post("/api/jobs/999/cancel").status_code == 404
    assert ada.post("/api/jobs/999/resume").status_code == 404
    done = jdash.store.create_job(kind="compare", params={}, by=None)
    jdash.store.update_job(done["id"], status="done")
    r = ada.post(f"/api/jobs/{done['id']}/resume")
    assert r.status_code == 409 and "only a cancelled or failed job resumes" in r.json()["detail"]
    assert not [a for a in jdash.store.list_audit() if a["action"] == "job.resume"]


@pytest.mark.sqlite_only
def test_serve_builds_a_job_runner_that_recovers_a_dead_job(tmp_path: Path) -> None:
    """``build_server`` gives the app a JobRunner over its store and data folder; at start a
    job left running by a dead process is marked failed, so an admin can resume it."""
    import subprocess

    from backend.data.migrate import upgrade
    from backend.data.store import Store
    from backend.runtime.jobs import JobRunner
    from backend.runtime.live import LiveConfig, default_source
    from backend.serve import build_server
    from patchmon.settings import load_settings

    data = tmp_path / "data"
    data.mkdir()
    url = f"sqlite:///{data / 'patchmon.db'}"
    upgrade(url)
    dead = subprocess.Popen(["true"])
    dead.wait()
    store = Store(url)
    job = store.create_job(kind="compare", params={}, by=None)
    store.claim_job(job["id"], pid=dead.pid)
    store.close()
    settings = load_settings(data_dir=data, database_url=url)
    srv = build_server(
        settings, live_config=LiveConfig(source=default_source(), monitor="none"), view=False
    )
    try:
        assert isinstance(srv.app.state.jobs, JobRunner) and srv.jobs is srv.app.state.jobs
        assert (srv.jobs.data_dir, srv.jobs.db_url) == (data, url)
        row = srv.store.get_job(job["id"])
        srv.poll_jobs(every_s=0.05)  # the server's timer runs beside the routes' polls
        assert srv._poller[1].is_alive()
    finally:
        srv.close()
    assert row["status"] == "failed" and "interrupted" in row["error"]
    assert not srv._poller[1].is_alive()
