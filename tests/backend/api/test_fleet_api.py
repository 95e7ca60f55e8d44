"""The dashboard's side of the fleet through the real app on a real database (SQLite and
PostgreSQL): ``POST /api/agent/sync``, the long poll ``GET /api/agent/decisions``, the cells
routes and an approval routed to the cell that asked.

The test itself plays the cell agent, speaking the wire models of
``backend.runtime.fleet_wire`` over the app's HTTP API; the real agent process
(``patchmon agent``) against a real dashboard is the agent's own end-to-end test. The fleet runs
on a :class:`~patchmon.clock.SimulatedClock`: a cell's health and a decision's wait move only
when a test advances it."""

from __future__ import annotations

import base64
import io
import logging
import threading
from collections.abc import Callable
from typing import Any

import pytest
from fastapi.testclient import TestClient
from PIL import Image

from backend.data.store import Store
from backend.runtime.fleet_wire import (
    DECISION_WAIT_S,
    DECISIONS_PATH,
    DISCONNECTED_AFTER_S,
    MAX_ROWS,
    SYNC_PATH,
    Ack,
    AgentInfo,
    DecisionsResponse,
    EventRow,
    InterventionRow,
    SessionRow,
    SyncRequest,
    SyncResponse,
    ViewFrame,
)
from patchmon.clock import SimulatedClock

HOST = "robot-pc-2"


class WireAgent:
    """The test's stand-in for a cell agent: it sends the wire's models with its token."""

    def __init__(self, app: Any, name: str, token: str) -> None:
        self.name = name
        self.http = TestClient(app)
        self.http.headers["Authorization"] = f"Bearer {token}"
        self.info = AgentInfo(name=name, host=HOST, pid=4242, boot="ab12", driver="sim")

    def post(self, **kw: Any) -> Any:
        body = SyncRequest(agent=kw.pop("agent", self.info), **kw)
        return self.http.post(SYNC_PATH, json=body.model_dump(mode="json"))

    def sync(self, **kw: Any) -> SyncResponse:
        r = self.post(**kw)
        assert r.status_code == 200, r.text
        return SyncResponse.model_validate(r.json())

    def decisions(self, wait_s: float = 25.0) -> DecisionsResponse:
        r = self.http.get(DECISIONS_PATH, params={"wait_s": wait_s})
        assert r.status_code == 200, r.text
        return DecisionsResponse.model_validate(r.json())


def session(origin: int, status: str = "running", **kw: Any) -> SessionRow:
    return SessionRow(
        origin_id=origin,
        started_at="2026-12-25T01:00:00+00:00",
        ended_at=None if status == "running" else "2026-12-25T01:01:00+00:00",
        status=status,
        driver="sim",
        monitor="patch",
        recording=f"/agent/data/session_{origin}.mcap",
        episode={"scenario": "C4", "target_arm": "right"},
        **kw,
    )


def intervention(origin: int, sess: int, status: str = "pending", **kw: Any) -> InterventionRow:
    return InterventionRow(
        origin_id=origin,
        session_origin_id=sess,
        arm="right",
        t=2.5,
        mode="human_int",
        box=[1.0, 2.0, 3.0, 4.0],
        status=status,
        requested_at="2026-12-25T01:00:02+00:00",
        **kw,
    )


def event(origin: int, sess: int, kind: str = "trigger") -> EventRow:
    return EventRow(
        origin_id=origin, session_origin_id=sess, t=0.1 * origin, arm="right", kind=kind
    )


@pytest.fixture
def clock() -> SimulatedClock:
    return SimulatedClock()


@pytest.fixture
def fleet_dash(dash_factory, live, clock: SimulatedClock):
    """The app with a local live stand-in and a fleet on the simulated clock."""
    return dash_factory(live=live, clock=clock)


def _add(dash: Any, name: str) -> str:
    r = dash.client("ada").post("/api/cells", json={"name": name})
    assert r.status_code == 201, r.text
    assert r.json()["cell"]["name"] == name
    return r.json()["token"]


@pytest.fixture
def agent(fleet_dash) -> WireAgent:
    return WireAgent(fleet_dash.app, "cell2", _add(fleet_dash, "cell2"))


def _in_thread(call: Callable[[], Any]) -> tuple[threading.Thread, dict[str, Any]]:
    out: dict[str, Any] = {}

    def run() -> None:
        try:
            out["value"] = call()
        except BaseException as exc:  # noqa: BLE001 - handed back to the test
            out["error"] = exc

    t = threading.Thread(target=run, daemon=True)
    t.start()
    return t, out


def _result(thread: threading.Thread, out: dict[str, Any]) -> Any:
    """What the call in ``thread`` returned (it must end within a minute: a hang guard)."""
    thread.join(60)
    assert not thread.is_alive(), "the call did not end"
    if "error" in out:
        raise out["error"]
    return out["value"]


def test_sync_stores_the_agents_rows_once_and_the_cursor_comes_from_the_database(
    fleet_dash, agent: WireAgent, h
) -> None:
    first = agent.sync()
    assert first.cursor.model_dump() == {
        "sessions": 0,
        "open_sessions": [],
        "events": 0,
        "interventions": 0,
        "open_interventions": [],
    }
    batch = {
        "sessions": [session(1, "ended"), session(2)],
        "interventions": [intervention(1, 1, "done", decided_by="olga"), intervention(2, 2)],
        "events": [event(1, 1), event(2, 2), event(3, 2, "approval")],
    }
    cursor = agent.sync(**batch).cursor
    assert cursor.model_dump() == {
        "sessions": 2,
        "open_sessions": [2],
        "events": 3,
        "interventions": 2,
        "open_interventions": [2],
    }
    before = h.rows()
    assert agent.sync(**batch).cursor == cursor  # a re-sent batch changes nothing
    assert h.rows() == before
    rows = [s for s in h.store.list_sessions() if s["cell"] == "cell2"]
    assert [(s["status"], s["host"], s["pid"]) for s in rows] == [
        ("running", HOST, 4242),
        ("ended", HOST, 4242),
    ]
    assert rows[0]["recording"] == "/agent/data/session_2.mcap"
    assert [e["kind"] for e in h.store.list_events(rows[0]["id"])] == ["trigger", "approval"]
    done = next(i for i in h.store.list_interventions() if i["status"] == "done")
    assert done["decided_by"] == h.uid("olga")  # the agent names the user; the dashboard's id

    # an event whose session is not stored yet waits: the cursor does not pass it
    cursor = agent.sync(events=[event(4, 9), event(5, 2)]).cursor
    assert cursor.events == 3
    # the session ends on the agent: the dashboard's row follows, and no stale copy undoes it
    cursor = agent.sync(sessions=[session(2, "ended")]).cursor
    assert cursor.open_sessions == []
    assert agent.sync(sessions=[session(2, "running")]).cursor.open_sessions == []

    # a new app on the same database answers the same cursor (a restarted dashboard)
    other = Store(h.store.url)
    try:
        assert other.agent_cursor("cell2") == cursor.model_dump()
    finally:
        other.close()


def test_an_agents_session_gets_the_dashboards_version_of_its_monitor(
    fleet_dash, agent: WireAgent, h
) -> None:
    from monitor import DEFAULT_CHECKPOINT

    version = h.store.register_version(path=DEFAULT_CHECKPOINT, kind="shipped")
    rows = [session(1, monitor_sha256=version["sha256"]), session(2, monitor_sha256="f" * 64)]
    agent.sync(sessions=rows)
    got = [s["monitor_version_id"] for s in h.store.list_sessions() if s["cell"] == "cell2"]
    assert got == [None, version["id"]]  # newest first; an unknown checkpoint has no version


def test_the_agent_routes_refuse_a_missing_unknown_or_revoked_token_and_another_cells_name(
    fleet_dash, agent: WireAgent, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.DEBUG)
    first_token = agent.http.headers["Authorization"].split()[1]
    body = SyncRequest(agent=agent.info).model_dump(mode="json")
    anonymous = TestClient(fleet_dash.app)
    assert anonymous.post(SYNC_PATH, json=body).status_code == 401
    assert anonymous.get(DECISIONS_PATH).status_code == 401
    wrong = {"Authorization": "Bearer pmcell_not-a-token"}
    assert anonymous.post(SYNC_PATH, json=body, headers=wrong).status_code == 401
    # a logged-in user's cookie is no cell token
    assert fleet_dash.client("ada").post(SYNC_PATH, json=body).status_code == 401

    other = AgentInfo(name="cell1", host=HOST)
    r = agent.post(agent=other)
    assert r.status_code == 403 and "cell2" in r.json()["detail"]

    too_many = [session(i + 1) for i in range(MAX_ROWS + 1)]
    r = agent.http.post(SYNC_PATH, json={**body, "sessions": [s.model_dump() for s in too_many]})
    assert r.status_code == 422
    r = agent.http.post(SYNC_PATH, json={**body, "agent": {**body["agent"], "name": "Bad Name"}})
    assert r.status_code == 422
    r = agent.http.post(SYNC_PATH, json={**body, "unknown": 1})
    assert r.status_code == 422
    r = agent.post(sessions=[session(1, "exploded")])
    assert r.status_code == 422 and "exploded" in r.json()["detail"]
    assert agent.http.get(DECISIONS_PATH, params={"wait_s": 26}).status_code == 422

    ada = fleet_dash.client("ada")
    rotated = ada.post("/api/cells/cell2/token")
    assert rotated.status_code == 200
    new_token = rotated.json()["token"]
    assert agent.post().status_code == 401  # the old token stopped working
    agent.http.headers["Authorization"] = f"Bearer {new_token}"
    assert agent.post().status_code == 200
    revoked = ada.delete("/api/cells/cell2/token")
    assert revoked.status_code == 200 and revoked.json()["revoked"] is True
    assert agent.post().status_code == 401

    # the token shows nowhere but in the create and rotate answers
    seen = [
        ada.get("/api/cells").text,
        ada.get("/api/cells/cell2").text,
        ada.get("/api/audit").text,
        caplog.text,
    ]
    for token in (first_token, new_token):
        assert not any(token in text for text in seen)
    actions = [a["action"] for a in fleet_dash.store.list_audit() if a["target"] == "cell:cell2"]
    assert actions == ["cell.revoke", "cell.rotate", "cell.create"]


def test_only_an_admin_registers_a_cell_and_names_are_checked(fleet_dash) -> None:
    olga, ada = fleet_dash.client("olga"), fleet_dash.client("ada")
    assert olga.post("/api/cells", json={"name": "cell3"}).status_code == 403
    assert ada.post("/api/cells", json={"name": "Cell 3"}).status_code == 422
    assert ada.post("/api/cells", json={"name": "local"}).status_code == 422
    assert ada.post("/api/cells", json={"name": "cell3"}).status_code == 201
    r = ada.post("/api/cells", json={"name": "cell3"})
    assert r.status_code == 409 and "rotate" in r.json()["detail"]
    assert ada.post("/api/cells/nope/token").status_code == 404
    assert ada.get("/api/cells/nope").status_code == 404


def test_an_approval_goes_to_the_cell_that_asked_and_comes_back_as_the_dashboards_row(
    fleet_dash, agent: WireAgent, live, h
) -> None:
    agent.sync(sessions=[session(7)], interventions=[intervention(3, 7)])
    (row,) = h.store.list_interventions(status="pending")
    olga = fleet_dash.client("olga")
    thread, out = _in_thread(lambda: olga.post(f"/api/interventions/{row['id']}/approve"))
    (decision,) = agent.decisions().decisions
    assert (decision.kind, decision.intervention, decision.by) == ("approve", 3, "olga")
    # the agent applies it and acks in its next sync, with its own row
    applied = intervention(3, 7, "approved", decided_by="olga", decided_at="2026-12-25T01:00:03Z")
    ack = Ack(decision=decision.uid, ok=True, result=applied.model_dump())
    reply = agent.sync(interventions=[applied], acks=[ack])
    assert reply.decisions == []
    r = _result(thread, out)
    assert r.status_code == 200, r.text
    body = r.json()
    assert (body["id"], body["status"], body["decided_by"]) == (
        row["id"],
        "approved",
        h.uid("olga"),
    )
    assert body["decided_by_name"] == "olga" and body["decided_at"]
    assert live.calls == []  # the local cell saw nothing of it
    audit = [a for a in h.store.list_audit() if a["target"] == f"intervention:{row['id']}"]
    assert [(a["action"], a["user_id"], a["detail"]["cell"]) for a in audit] == [
        ("intervention.approved", h.uid("olga"), "cell2")
    ]
    assert reply.cursor.open_interventions == [3]  # approved stays open until done
    # a second decision on a row that is no longer pending is refused here
    r = olga.post(f"/api/interventions/{row['id']}/deny")
    assert r.status_code == 409 and "not pending" in r.json()["detail"]


def test_the_agents_refusal_reaches_the_operator_as_409(fleet_dash, agent: WireAgent, h) -> None:
    agent.sync(sessions=[session(1)], interventions=[intervention(1, 1)])
    (row,) = h.store.list_interventions(status="pending")
    olga = fleet_dash.client("olga")
    thread, out = _in_thread(
        lambda: olga.post(f"/api/interventions/{row['id']}/deny", json={"reason": "unsafe"})
    )
    (decision,) = agent.decisions().decisions
    assert (decision.kind, decision.reason) == ("deny", "unsafe")
    error = "intervention 1 is cancelled, not pending"
    agent.sync(acks=[Ack(decision=decision.uid, ok=False, error=error)])
    r = _result(thread, out)
    assert r.status_code == 409 and r.json()["detail"] == error
    assert h.store.get_intervention(row["id"])["status"] == "pending"


def test_two_operators_on_one_remote_intervention_the_first_wins(
    fleet_dash, agent: WireAgent, h
) -> None:
    agent.sync(sessions=[session(1)], interventions=[intervention(1, 1)])
    (row,) = h.store.list_interventions(status="pending")
    olga, ada = fleet_dash.client("olga"), fleet_dash.client("ada")
    barrier = threading.Barrier(2)

    def decide(client: TestClient, verb: str) -> Callable[[], Any]:
        def call() -> Any:
            barrier.wait()
            return client.post(f"/api/interventions/{row['id']}/{verb}")

        return call

    threads = [_in_thread(decide(olga, "approve")), _in_thread(decide(ada, "deny"))]
    (decision,) = agent.decisions().decisions
    status = "approved" if decision.kind == "approve" else "denied"
    agent.sync(
        interventions=[intervention(1, 1, status, decided_by=decision.by)],
        acks=[Ack(decision=decision.uid, ok=True)],
    )
    replies = [_result(t, out) for t, out in threads]
    assert sorted(r.status_code for r in replies) == [200, 409], [r.text for r in replies]
    won = next(r.json() for r in replies if r.status_code == 200)
    assert won["status"] == status and won["decided_by"] == h.uid(decision.by)
    assert h.store.get_intervention(row["id"])["status"] == status


def test_a_cell_that_stops_syncing_is_disconnected_and_decisions_for_it_are_refused(
    fleet_dash, agent: WireAgent, clock: SimulatedClock, h
) -> None:
    agent.sync(
        status={"running": True, "session_id": 1, "episode": {"scenario": "C4"}},
        sessions=[session(1)],
        interventions=[intervention(1, 1)],
    )
    vera = fleet_dash.client("vera")
    cells = {c["name"]: c for c in vera.get("/api/cells").json()}
    assert set(cells) == {"local", "cell2"}
    assert cells["cell2"]["connected"] is True and cells["cell2"]["state"] == "running"
    assert (cells["cell2"]["pending"], cells["cell2"]["host"]) == (1, HOST)
    clock.advance(DISCONNECTED_AFTER_S - 0.01)
    assert vera.get("/api/cells/cell2").json()["link"]["connected"] is True
    clock.advance(0.02)
    cells = {c["name"]: c for c in vera.get("/api/cells").json()}
    assert cells["cell2"]["connected"] is False and cells["cell2"]["state"] == "disconnected"
    assert cells["cell2"]["pending"] == 1 and cells["cell2"]["last_seen"]
    (row,) = h.store.list_interventions(status="pending")
    r = fleet_dash.client("olga").post(f"/api/interventions/{row['id']}/approve")
    assert r.status_code == 409 and "not connected" in r.json()["detail"]
    assert "arms stay held" in r.json()["detail"]
    r = fleet_dash.client("olga").post("/api/cells/cell2/stop")
    assert r.status_code == 409
    agent.sync()
    assert vera.get("/api/cells/cell2").json()["link"]["connected"] is True


def test_a_decision_nobody_takes_is_withdrawn(
    fleet_dash, agent: WireAgent, clock: SimulatedClock
) -> None:
    agent.sync()
    olga = fleet_dash.client("olga")
    thread, out = _in_thread(lambda: olga.post("/api/cells/cell2/start"))
    clock.settle(threads=1)  # the operator's call waits for an ack on the fleet's clock
    clock.advance(DECISION_WAIT_S - 0.1)
    clock.settle(threads=1)
    assert thread.is_alive()
    clock.advance(0.2)
    r = _result(thread, out)
    assert r.status_code == 409 and "withdrawn" in r.json()["detail"]
    assert agent.decisions(wait_s=0).decisions == []


def test_start_stop_inject_are_relayed_and_audited(fleet_dash, agent: WireAgent, h) -> None:
    agent.sync()
    olga = fleet_dash.client("olga")
    body = {"scenario": "C4", "arm": "right", "seed": 11}
    thread, out = _in_thread(lambda: olga.post("/api/cells/cell2/inject", json=body))
    (decision,) = agent.decisions().decisions
    assert decision.kind == "inject"
    assert decision.args == {"scenario": "C4", "arm": "right", "variant": None, "seed": 11}
    status = {"running": True, "episode": {"scenario": "C4"}, "link": {"connected": True}}
    agent.sync(acks=[Ack(decision=decision.uid, ok=True, result=status)])
    r = _result(thread, out)
    assert r.status_code == 200, r.text
    assert (r.json()["cell"], r.json()["running"], r.json()["link"]["connected"]) == (
        "cell2",
        True,
        True,
    )
    audit = [a for a in h.store.list_audit() if a["target"] == "cell:cell2"]
    assert (audit[0]["action"], audit[0]["user_id"]) == ("cell.inject", h.uid("olga"))
    assert fleet_dash.client("vera").post("/api/cells/cell2/start").status_code == 403


def test_the_newest_view_frame_is_served_as_jpeg(fleet_dash, agent: WireAgent) -> None:
    vera = fleet_dash.client("vera")
    agent.sync()
    assert vera.get("/api/cells/cell2/view.jpg").status_code == 404
    buf = io.BytesIO()
    Image.new("RGB", (32, 24), (200, 10, 10)).save(buf, format="JPEG")
    jpeg = buf.getvalue()
    frame = ViewFrame(
        t=1.5, wall=1.7e9, width=32, height=24, jpeg_b64=base64.b64encode(jpeg).decode()
    )
    agent.sync(view=frame)
    r = vera.get("/api/cells/cell2/view.jpg")
    assert r.status_code == 200 and r.headers["content-type"] == "image/jpeg"
    assert r.content == jpeg and Image.open(io.BytesIO(r.content)).size == (32, 24)
    assert (r.headers["x-frame-time"], r.headers["x-frame-wall"]) == ("1.500", "1700000000.000")
    assert vera.get("/api/cells/nope/view.jpg").status_code == 404


def test_two_agents_syncing_at_once_are_both_stored(fleet_dash, h) -> None:
    agents = [WireAgent(fleet_dash.app, n, _add(fleet_dash, n)) for n in ("cella", "cellb")]
    barrier = threading.Barrier(2)

    def run(a: WireAgent) -> Callable[[], Any]:
        def call() -> list[Any]:
            barrier.wait()
            return [
                a.post(sessions=[session(i), session(i + 1)], events=[event(i, i)])
                for i in range(1, 20, 2)
            ]

        return call

    threads = [_in_thread(run(a)) for a in agents]
    for t, out in threads:
        assert [r.status_code for r in _result(t, out)] == [200] * 10
    for a in agents:
        assert h.store.agent_cursor(a.name)["sessions"] == 20
        assert h.store.agent_cursor(a.name)["events"] == 19


def test_one_batch_sent_twice_at_once_is_stored_once(fleet_dash, agent: WireAgent, h) -> None:
    batch = {
        "sessions": [session(1), session(2)],
        "interventions": [intervention(1, 1), intervention(2, 2)],
        "events": [event(i, 1 + i % 2) for i in range(1, 30)],
    }
    barrier = threading.Barrier(2)

    def call() -> Any:
        barrier.wait()
        return agent.post(**batch)

    threads = [_in_thread(call) for _ in range(2)]
    assert [_result(t, out).status_code for t, out in threads] == [200, 200]
    rows = h.rows()
    assert len([r for r in rows["sessions"] if r.cell == "cell2"]) == 2
    assert len(rows["interventions"]) == 2 and len(rows["events"]) == 29


def test_a_dashboard_of_agents_only_has_no_local_cell(settings, h) -> None:
    """``patchmon serve --driver none``: the server's own assembly, without a live cell."""
    from backend.api.auth import COOKIE, CSRF_HEADER, new_csrf_token, token_digest
    from backend.api.auth import new_token as new_login
    from backend.serve import build_server

    srv = build_server(settings, driver="none", view=False)
    try:
        assert srv.live is None and srv.view is None
        assert srv.app.state.fleet is srv.fleet
        with TestClient(srv.app) as c:
            login, csrf = new_login(), new_csrf_token()
            srv.store.create_login(
                user_id=h.uid("ada"),
                token_sha256=token_digest(login),
                csrf_token=csrf,
                client="testclient",
                ttl_s=600,
            )
            c.cookies.set(COOKIE, login)
            c.headers[CSRF_HEADER] = csrf
            assert c.get("/api/live").status_code == 503
            assert c.get("/api/cells").json() == []
            assert c.post("/api/cells/local/start").status_code == 503
            token = c.post("/api/cells", json={"name": "cell1"}).json()["token"]
            agent = WireAgent(srv.app, "cell1", token)
            agent.sync(sessions=[session(1)], interventions=[intervention(1, 1)])
            (cell,) = c.get("/api/cells").json()
            assert (cell["name"], cell["connected"], cell["pending"]) == ("cell1", True, 1)
            (row,) = srv.store.list_interventions(status="pending")
            assert srv.store.remote_intervention(row["id"]) == ("cell1", 1)
    finally:
        srv.close()


def test_an_agent_whose_ids_began_again_is_refused_and_nothing_is_overwritten(
    fleet_dash, agent: WireAgent, h
) -> None:
    """A session's start never changes: an agent that sends session 1 with another start (its
    data dir was wiped, its ids began again) gets 409 saying so, and the dashboard keeps its
    rows as they were — nothing of that sync is stored."""
    agent.sync()
    agent.sync(sessions=[session(1, "ended")], events=[event(1, 1)])
    before = h.rows()
    reborn = session(1, "running").model_copy(update={"started_at": "2026-12-26T09:00:00+00:00"})
    r = agent.post(sessions=[reborn], events=[event(2, 1)])
    assert r.status_code == 409, r.text
    detail = r.json()["detail"]
    assert "wiped data dir" in detail and "patchmon admin cell add" in detail
    assert h.rows() == before
    # the same session re-sent as it was is still fine
    same = session(1, "ended")
    assert agent.sync(sessions=[same]).cursor.sessions == 1
