"""The cell agent (backend/runtime/agent.py) on real parts: its own SQLite store with real
session rows, a real LiveService on the simulated cell, and the dashboard's real app served by
uvicorn in a thread on a real SQLite file.

Timing rules (the backoff schedule, the sync rate) run on a :class:`SimulatedClock`; the
end-to-end link test waits on what the agent and the dashboard report, never on a fixed sleep.
"""

from __future__ import annotations

import json
import random
import socket
import threading
import time

import numpy as np
import pytest

from backend.runtime.agent import (
    Agent,
    AgentConfig,
    Backoff,
    DecisionLog,
    LinkError,
    encode_view,
    outbox,
    plain,
)
from backend.runtime.fleet_wire import MAX_EVENTS, VIEW_MAX_BYTES, Ack, Cursor, Decision
from backend.runtime.live import LiveConfig, LiveService
from drivers.sim.session import SimSource
from patchmon.clock import SimulatedClock
from patchmon.errors import ConfigError


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _config(url: str = "http://127.0.0.1:9", **kw) -> AgentConfig:
    return AgentConfig(dashboard=url, token="pmcell_test-token", name="cell-a", **kw)


def _live(store, tmp_path, **kw) -> LiveService:
    source = SimSource.of(seed=7, seconds=kw.pop("seconds", 1.0), render=kw.pop("render", False))
    cfg = LiveConfig(source=source, monitor="none", realtime=False, pause_s=0, **kw)
    return LiveService(store, tmp_path / "agent", cfg)


def _wait(pred, timeout=90.0, step=0.05):
    t0 = time.monotonic()
    v = None
    while time.monotonic() - t0 < timeout:
        v = pred()
        if v:
            return v
        time.sleep(step)
    raise AssertionError(f"timed out waiting; last: {v!r}")


# --------------------------------------------------------------------------- configuration


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        ({"dashboard": "ftp://host"}, "http"),
        ({"dashboard": "http://"}, "http"),
        ({"dashboard": "http://h:70000"}, "malformed"),
        ({"dashboard": "https://u:p@h"}, "credentials"),
        ({"name": "Cell A"}, "cell name"),
        ({"name": "-a"}, "cell name"),
        ({"token": "  "}, "token is empty"),
        ({"token": "pmcell_a b"}, "spaces"),
        ({"sync_hz": 0}, "sync_hz"),
        ({"backoff_min_s": 5.0, "backoff_max_s": 1.0}, "below"),
        ({"verify": "/nonexistent/ca.pem"}, "CA certificate"),
    ],
)
def test_a_bad_agent_config_is_a_clear_error(kw, match):
    base = {"dashboard": "https://dash.lab", "token": "pmcell_x", "name": "cell-a"}
    with pytest.raises(ConfigError, match=match):
        AgentConfig(**{**base, **kw})


def test_the_token_never_shows_in_the_config_repr():
    cfg = AgentConfig(dashboard="https://dash.lab/", token="pmcell_secret", name="a")
    assert "pmcell_secret" not in repr(cfg) and cfg.dashboard == "https://dash.lab"


# --------------------------------------------------------------------------- backoff


def test_backoff_is_exponential_with_full_jitter_and_resets():
    b = Backoff(0.5, 30.0, random.Random(3))
    caps, waits = [], []
    for _ in range(10):
        waits.append(b.next())
        caps.append(b.cap())
    assert caps == [0.5, 1.0, 2.0, 4.0, 8.0, 16.0, 30.0, 30.0, 30.0, 30.0]
    assert all(0.5 <= w <= c for w, c in zip(waits, caps, strict=True))
    assert len(set(waits)) == len(waits)  # jittered, not a fixed ladder
    rng = random.Random(3)
    assert waits == [rng.uniform(0.5, c) for c in caps]  # the draw is the documented one
    b.reset()
    assert b.failures == 0 and b.cap() == 0.5 and b.next() <= 0.5


def test_the_link_retries_on_the_backoff_schedule(empty_store, tmp_path):
    """A dashboard that refuses connections: the agent's attempts follow the seeded backoff on
    the simulated clock, and its status says disconnected with the reason."""
    clock = SimulatedClock()
    live = _live(empty_store, tmp_path)
    tries: list[float] = []

    class Counting(Agent):
        def sync_once(self, client):
            tries.append(clock.monotonic())
            return super().sync_once(client)

    url = f"http://127.0.0.1:{_free_port()}"
    agent = Counting(live, empty_store, _config(url), clock=clock, rng=random.Random(11))
    expected = Backoff(0.5, 30.0, random.Random(11))
    waits = [expected.next() for _ in range(8)]
    agent.start()
    try:
        step = 0.05
        while len(tries) <= len(waits):
            clock.settle(threads=2)
            clock.advance(step)
        clock.settle(threads=2)
        # each try comes its drawn wait after the one before (within one step of the test's)
        gaps = np.diff(tries[: len(waits) + 1])
        assert np.allclose(gaps, waits, atol=step + 1e-6), (gaps, waits)
        assert max(waits) > 5 * min(waits)  # it backs off
        link = agent.link_status()
        assert link["connected"] is False and link["failures"] >= 8
        assert "Connection refused" in link["last_error"] or "ConnectError" in link["last_error"]
        assert link["state"].startswith("disconnected since ")
        on_disk = json.loads(agent.status_path.read_text())
        assert on_disk["link"]["connected"] is False and on_disk["agent"]["name"] == "cell-a"
    finally:
        agent.close()


def test_an_agent_refuses_to_approve_by_itself(empty_store, tmp_path):
    live = _live(empty_store, tmp_path, approve_after_s=1.0)
    with pytest.raises(ConfigError, match="never approves by itself"):
        Agent(live, empty_store, _config())


# --------------------------------------------------------------------------- the outbox


def _session_with_rows(store, n_events=3, running=False):
    sid = store.begin_session(
        cell="sim", driver="sim", monitor="none", checkpoint=None, recording=None,
        episode={"seed": 1}, pid=1,
    )  # fmt: skip
    store.add_events(sid, [{"t": 0.1 * i, "kind": "trigger", "data": {}} for i in range(n_events)])
    iid = store.open_intervention(session_id=sid, arm="right", t=0.2, mode="human_int", box=None,
                                  data={})  # fmt: skip
    if not running:
        store.close_intervention(iid, status="cancelled", user_id=None, reason="ended")
        store.end_session(sid, outcome={"end": "timeout"})
    return sid, iid


def test_the_outbox_sends_what_the_cursor_lacks(empty_store):
    st = empty_store
    s1, i1 = _session_with_rows(st)
    s2, i2 = _session_with_rows(st)
    s3, i3 = _session_with_rows(st, running=True)
    # a dashboard that has nothing: everything, ascending
    sessions, ivs, events = outbox(st, Cursor(), running=s3)
    assert [s.origin_id for s in sessions] == [s1, s2, s3]
    assert [s.status for s in sessions] == ["ended", "ended", "running"]
    assert [i.origin_id for i in ivs] == [i1, i2, i3]
    assert [i.session_origin_id for i in ivs] == [s1, s2, s3]
    assert [e.origin_id for e in events] == sorted(e.origin_id for e in events)
    assert len(events) == 9 and {e.session_origin_id for e in events} == {s1, s2, s3}
    # a dashboard with everything of s1 and s2: only the running session and what is newer
    last_ev2 = max(e.origin_id for e in events if e.session_origin_id == s2)
    cur = Cursor(sessions=s2, events=last_ev2, interventions=i2)
    sessions, ivs, events = outbox(st, cur, running=s3)
    assert [s.origin_id for s in sessions] == [s3]
    assert [i.origin_id for i in ivs] == [i3]
    assert {e.session_origin_id for e in events} == {s3} and len(events) == 3
    # up to date, but it still has s3 and i3 open: they are sent again (their status changes)
    cur = Cursor(sessions=s3, events=max(e.origin_id for e in events), interventions=i3,
                 open_sessions=[s3], open_interventions=[i3])  # fmt: skip
    sessions, ivs, events = outbox(st, cur, running=None)
    assert [s.origin_id for s in sessions] == [s3] and [i.origin_id for i in ivs] == [i3]
    assert events == []
    st.close_intervention(i3, status="approved", user_id=None)
    st.add_events(s3, [{"t": 1.0, "arm": "right", "kind": "approval",
                        "data": {"intervention": i3, "approved": True, "by": "olga"}}])  # fmt: skip
    st.end_session(s3, outcome={"end": "stopped"})
    sessions, ivs, events = outbox(st, cur, running=None)
    assert sessions[0].status == "ended" and sessions[0].ended_at is not None
    assert ivs[0].status == "approved" and ivs[0].decided_by == "olga"
    assert [e.kind for e in events] == ["approval"]
    # a dashboard that has it all, closed: nothing
    full = Cursor(sessions=s3, events=events[0].origin_id, interventions=i3)
    assert outbox(st, full, running=None) == ([], [], [])


def test_the_outbox_is_bounded_and_never_passes_a_session_not_sent(empty_store):
    st = empty_store
    s1, _ = _session_with_rows(st, n_events=MAX_EVENTS + 20)
    _, _, events = outbox(st, Cursor(), running=None)
    assert len(events) == MAX_EVENTS
    # the dashboard lacks s1 itself but has a higher event id of another session: nothing of s1
    # is sent as an event before s1 is (the rows it would skip)
    sessions, ivs, events = outbox(st, Cursor(sessions=0, events=0), running=None)
    assert sessions and sessions[0].origin_id == s1 and events  # s1 goes in the same sync
    st2_sid, _ = _session_with_rows(st, n_events=2)
    sessions, ivs, events = outbox(st, Cursor(sessions=s1, events=10**6), running=None)
    assert [s.origin_id for s in sessions] == [st2_sid] and events == []


def test_plain_makes_numpy_and_nan_json():
    out = plain({"a": np.float32(1.5), "b": np.arange(3), "c": float("nan"), 4: (1, 2)})
    assert out == {"a": 1.5, "b": [0, 1, 2], "c": None, "4": [1, 2]}
    json.dumps(out, allow_nan=False)


def test_the_view_frame_fits_its_bound():
    rng = np.random.default_rng(0)
    noisy = rng.integers(0, 256, size=(720, 1280, 3), dtype=np.uint8)  # JPEG's worst case
    jpeg, w, h = encode_view(noisy)
    assert len(jpeg) <= VIEW_MAX_BYTES and jpeg[:2] == b"\xff\xd8"
    assert w < 1280 and h < 720 and abs(w / h - 1280 / 720) < 0.05
    small = np.zeros((240, 320, 3), np.uint8)
    jpeg, w, h = encode_view(small)
    assert (w, h) == (320, 240)
    with pytest.raises(ValueError, match="uint8"):
        encode_view(np.zeros((10, 10), np.float32))


# --------------------------------------------------------------------------- decisions


def test_each_decision_is_applied_once_even_across_a_restart(empty_store, tmp_path):
    live = _live(empty_store, tmp_path, max_episodes=1)
    agent = Agent(live, empty_store, _config())
    args = {"scenario": "C4", "arm": "right", "variant": "box", "seed": 5}
    inject = Decision(uid="a" * 32, kind="inject", by="olga", args=args)
    try:
        ack = agent.apply(inject)
        assert ack is not None and ack.ok, ack
        assert agent.apply(inject) is None  # the same uid again (poll and sync both carry it)
        assert agent.live.join(120)
    finally:
        live.stop()
    injects = [a for a in empty_store.list_audit() if a["action"] == "inject"]
    assert len(injects) == 1
    bad = agent.apply(Decision(uid="b" * 32, kind="approve", intervention=999, by="olga"))
    assert bad is not None and not bad.ok and "no intervention 999" in bad.error
    none = agent.apply(Decision(uid="c" * 32, kind="approve", by="olga"))
    assert none is not None and not none.ok and "names no intervention" in none.error
    assert [a.decision for a in agent.decisions.unsent()] == ["a" * 32, "b" * 32, "c" * 32]
    agent.decisions.sent(["a" * 32])
    # a restarted agent on the same data dir: applied uids are remembered, unsent acks kept
    again = Agent(live, empty_store, _config())
    assert again.apply(inject) is None
    assert [a.decision for a in again.decisions.unsent()] == ["b" * 32, "c" * 32]
    assert len([a for a in empty_store.list_audit() if a["action"] == "inject"]) == 1


def test_a_damaged_decision_log_starts_a_new_one(tmp_path):
    path = tmp_path / "agent_decisions.json"
    path.write_text("{not json")
    log = DecisionLog(path)
    assert log.unsent() == []
    log.add(Ack(decision="u1", ok=True))
    assert DecisionLog(path).seen("u1")


class _BadDashboard:
    """A real HTTP server (stdlib, in a thread) that answers every request with ``answer``:
    ``(status, body)``, or ``"hang"`` (no answer for a while)."""

    def __init__(self) -> None:
        from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

        outer = self
        self.answer: tuple[int, bytes] | str = (200, b"{}")
        self.auth: list[str] = []
        self.release = threading.Event()

        class Handler(BaseHTTPRequestHandler):
            def do_POST(self):  # noqa: N802
                self.rfile.read(int(self.headers.get("Content-Length", 0)))
                outer.auth.append(self.headers.get("Authorization", ""))
                if outer.answer == "hang":
                    outer.release.wait(10)
                    return
                code, body = outer.answer
                self.send_response(code)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)

            def log_message(self, *args):
                pass

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.server.server_address[1]}"
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)
        self.thread.start()

    def close(self) -> None:
        self.release.set()
        self.server.shutdown()
        self.server.server_close()


def test_link_errors_say_what_went_wrong(empty_store, tmp_path):
    """A dashboard that answers badly: each answer is one clear reason, and the token is in
    the request's header only."""
    import httpx

    live = _live(empty_store, tmp_path)
    dash = _BadDashboard()
    agent = Agent(live, empty_store, _config(dash.url, timeout_s=0.3))
    client = httpx.Client(base_url=dash.url, timeout=0.3)
    try:
        for answer, match in (
            ((401, b'{"detail": "unknown token"}'),
             "HTTP 401 unknown token: the dashboard refuses this cell's token"),
            ((403, b'{"detail": "not your cell"}'), "HTTP 403 not your cell"),
            ((503, b"<html>busy</html>"), "HTTP 503 <html>busy</html>"),
            ((200, b"{not json"), "a malformed answer"),
            ((200, b'{"cursor": {"sessions": -1}, "server_time": 1}'),
             "a malformed answer .* at cursor.sessions"),
            ("hang", "no answer within the timeout"),
        ):  # fmt: skip
            dash.answer = answer
            with pytest.raises(LinkError, match=match) as info:
                agent.sync_once(client)
            assert info.value.auth == (answer != "hang" and answer[0] in (401, 403))
            assert "pmcell_test-token" not in str(info.value)
        assert set(dash.auth) == {"Bearer pmcell_test-token"}
    finally:
        client.close()
        dash.close()


# --------------------------------------------------------------------------- against the dashboard


class _Served:
    """The dashboard's real app (no live cell of its own) under uvicorn in a thread, on the
    database of ``settings``; :meth:`stop` shuts it down as a restart would."""

    def __init__(self, settings, port: int) -> None:
        import uvicorn

        from backend.api.app import create_app
        from backend.data.store import Store

        self.store = Store(settings.database_url)
        self.app = create_app(settings=settings, store=self.store, live=None)
        config = uvicorn.Config(
            self.app, host="127.0.0.1", port=port, log_level="warning",
            timeout_graceful_shutdown=1,
        )  # fmt: skip
        self.server = uvicorn.Server(config)
        self.url = f"http://127.0.0.1:{port}"
        self.thread = threading.Thread(target=self.server.run, daemon=True)
        self.thread.start()
        _wait(lambda: self.server.started or not self.thread.is_alive(), timeout=30)
        assert self.server.started, "the dashboard did not start"

    def operator(self, name: str = "olga"):
        """An httpx client logged in as ``name`` (a login made through the store)."""
        import httpx

        from backend.api.auth import COOKIE, CSRF_HEADER, new_csrf_token, new_token, token_digest

        uid = next(u["id"] for u in self.store.list_users() if u["username"] == name)
        token, csrf = new_token(), new_csrf_token()
        self.store.create_login(user_id=uid, token_sha256=token_digest(token), csrf_token=csrf,
                                client="test", ttl_s=3600)  # fmt: skip
        return httpx.Client(base_url=self.url, cookies={COOKIE: token},
                            headers={CSRF_HEADER: csrf}, timeout=30)  # fmt: skip

    def cell_rows(self, cell: str) -> dict[str, dict[int, str]]:
        """The dashboard's copy of ``cell``: origin id → status (sessions, interventions) and
        origin id → kind (events)."""
        from sqlalchemy import text

        q = {
            "sessions": "SELECT origin_id, status FROM sessions WHERE cell = :c",
            "interventions": "SELECT i.origin_id, i.status FROM interventions i "
            "JOIN sessions s ON s.id = i.session_id WHERE s.cell = :c",
            "events": "SELECT e.origin_id, e.kind FROM events e "
            "JOIN sessions s ON s.id = e.session_id WHERE s.cell = :c",
        }
        with self.store.engine.connect() as c:
            return {k: dict(c.execute(text(v), {"c": cell}).all()) for k, v in q.items()}

    def stop(self) -> None:
        self.server.should_exit = True
        self.thread.join(30)
        assert not self.thread.is_alive(), "the dashboard did not stop"
        self.store.close()


def _local_rows(store) -> dict[str, dict[int, str]]:
    from sqlalchemy import text

    q = {
        "sessions": "SELECT id, status FROM sessions",
        "interventions": "SELECT id, status FROM interventions",
        "events": "SELECT id, kind FROM events",
    }
    with store.engine.connect() as c:
        return {k: dict(c.execute(text(v)).all()) for k, v in q.items()}


def test_an_agent_against_the_real_dashboard(empty_store, settings, tmp_path):
    """An approval made on the dashboard reaches the agent's arm; with the dashboard down the
    agent holds the next arm that needs a human and keeps recording, its status file says
    disconnected; a new dashboard process on the same database gets every row re-sent."""
    from backend.data.store import Store
    from backend.runtime.fleet import add_cell
    from tests.backend.runtime.test_executor import TruthMonitor

    dash_store = Store(settings.database_url)
    token = add_cell(dash_store, "cell-a", by=None)["token"]
    dash_store.close()
    port = _free_port()
    dash = _Served(settings, port)

    source = SimSource.of(scenario="C4", seed=4, seconds=35.0, render=False)
    source.modes = ("human_int",)  # no robot-side skill: every trigger asks for a human
    source.plan_next("C4", "right", "box")
    cfg = LiveConfig(source=source, realtime=False, pause_s=0)
    live = LiveService(empty_store, tmp_path / "agent", cfg, monitor_factory=TruthMonitor)
    config = AgentConfig(dashboard=dash.url, token=token, name="cell-a", sync_hz=5.0,
                         backoff_min_s=0.2, backoff_max_s=1.0)  # fmt: skip
    agent = Agent(live, empty_store, config)
    agent.start()
    olga = dash.operator()
    try:
        _wait(lambda: agent.link_status()["connected"], timeout=30)
        live.start()
        # the arm asks for a human: the dashboard lists its copy of the request
        pending = _wait(
            lambda: [i for i in olga.get("/api/interventions", params={"status": "pending"})
                     .json() if i["session_id"] is not None], timeout=120,
        )  # fmt: skip
        local = live.status()["pending"]
        assert len(local) == 1 and local[0]["arm"] == "right"
        assert live.status()["arms"]["right"]["mode"] == "human_int"
        r = olga.post(f"/api/interventions/{pending[0]['id']}/approve")
        assert r.status_code == 200, r.text
        assert r.json()["status"] == "approved"
        row = empty_store.get_intervention(local[0]["id"])
        assert row["status"] in ("approved", "done")
        approvals = [e for e in empty_store.list_events(row["session_id"], kind="approval")]
        assert [(e["data"]["by"], e["data"]["approved"]) for e in approvals] == [("olga", True)]
        first_iid = local[0]["id"]

        # the dashboard goes away
        dash.stop()
        _wait(lambda: not agent.link_status()["connected"], timeout=30)
        n_sessions = len(empty_store.list_sessions())
        # the cell goes on: a later session asks for a human and nobody can approve it
        held = _wait(
            lambda: [p for p in live.status()["pending"] if p["id"] != first_iid], timeout=180
        )
        arm = held[0]["arm"]
        ticks = live.status()["ticks"]
        _wait(lambda: live.status()["ticks"] > ticks + 60, timeout=120)
        st = live.status()
        assert [p["id"] for p in st["pending"]] == [held[0]["id"]]
        assert st["arms"][arm]["mode"] == "human_int"
        assert empty_store.get_intervention(held[0]["id"])["status"] == "pending"
        assert len(empty_store.list_sessions()) > n_sessions  # new sessions, recorded
        on_disk = _wait(lambda: (lambda d: d if d["pending"] else None)(
            json.loads(agent.status_path.read_text())), timeout=10)  # fmt: skip
        assert on_disk["link"]["connected"] is False
        assert on_disk["link"]["state"].startswith("disconnected since")
        assert on_disk["arms"][arm]["mode"] == "human_int"

        # a new dashboard process on the same database: the agent re-sends what it lacks
        dash = _Served(settings, port)
        _wait(lambda: agent.link_status()["connected"], timeout=60)
        assert agent.link_status()["failures"] == 0  # the backoff was reset
        live.stop()
        assert agent.flush(60), agent.link_status()
        mine, theirs = _local_rows(empty_store), dash.cell_rows("cell-a")
        assert mine["events"] and theirs == mine
        assert theirs["interventions"][first_iid] == "done"
        assert set(theirs["sessions"].values()) == {"ended"}
    finally:
        olga.close()
        live.stop()
        agent.close()
        if dash.thread.is_alive():
            dash.stop()


def test_a_recording_moved_after_its_session_was_sent_is_sent_again(
    empty_store, settings, tmp_path
):
    """A session uploaded while its recording was local, then moved to ``recordings_url``:
    the next sync sends it again and the dashboard names the new place; a restarted agent
    sends every moved session once more (its last-sent move is not kept on disk)."""
    from backend.data.store import Store
    from backend.runtime.fleet import add_cell

    dash_store = Store(settings.database_url)
    token = add_cell(dash_store, "cell-a", by=None)["token"]
    dash_store.close()
    dash = _Served(settings, _free_port())
    live = _live(empty_store, tmp_path)
    sid, _ = _session_with_rows(empty_store)
    local = str(tmp_path / "agent" / "sessions" / "s1.mcap")
    with empty_store.engine.begin() as c:  # the row as a finished session leaves it: local
        from sqlalchemy import text

        c.execute(text("UPDATE sessions SET recording = :r WHERE id = :i"), {"r": local, "i": sid})

    def dashboard_recording() -> str | None:
        from sqlalchemy import text

        with dash.store.engine.connect() as c:
            return c.execute(
                text("SELECT recording FROM sessions WHERE cell = 'cell-a' AND origin_id = :i"),
                {"i": sid},
            ).scalar()

    cfg = AgentConfig(dashboard=dash.url, token=token, name="cell-a")
    agents = []
    try:
        agent = Agent(live, empty_store, cfg)
        agents.append(agent)
        client = agent._client(10.0)
        agent.sync_once(client)  # learns the cursor
        agent.sync_once(client)  # sends the session
        assert dashboard_recording() == local
        url = "memory://fleet-test/cell-a/s1.mcap"
        empty_store.move_recording(sid, was=local, now=url)
        assert not agent.drained()
        agent.sync_once(client)
        assert dashboard_recording() == url
        sessions, _, _ = outbox(empty_store, agent._cursor, None, ())
        assert sessions == []  # nothing else to send: the move went once
        # a restarted agent sends the moved session once more, and then nothing
        again = Agent(live, empty_store, cfg)
        agents.append(again)
        c2 = again._client(10.0)
        again.sync_once(c2)
        assert again.store.outbox_moved(after=again._moved_after, limit=10) != []
        again.sync_once(c2)
        assert again.store.outbox_moved(after=again._moved_after, limit=10) == []
        assert dashboard_recording() == url
    finally:
        for a in agents:
            a.close()
        dash.stop()


# --------------------------------------------------------------------------- the command line


def _cli(capsys, *args, env=None, monkeypatch=None):
    from backend.cli import main

    if monkeypatch is not None:
        monkeypatch.delenv("PATCHMON_AGENT_TOKEN", raising=False)
        for k, v in (env or {}).items():
            monkeypatch.setenv(k, v)
    capsys.readouterr()
    try:
        main([str(a) for a in args])
        code = 0
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else 1
    out, err = capsys.readouterr()
    return code, out, err


def test_the_agent_command_refuses_bad_input_with_one_line(capsys, monkeypatch, tmp_path):
    good = tmp_path / "token"
    good.write_text("pmcell_abc\n")
    good.chmod(0o600)
    empty = tmp_path / "empty"
    empty.write_text("\n")
    base = ["agent", "--data-dir", tmp_path / "d"]
    cases = [
        (["--dashboard", "ftp://x", "--name", "a", "--token-file", good], "http(s) URL"),
        (["--dashboard", "http://h:99999", "--name", "a", "--token-file", good], "malformed"),
        (["--dashboard", "http://h", "--name", "A b", "--token-file", good], "cell name"),
        (["--dashboard", "http://h", "--name", "a"], "no token"),
        (["--dashboard", "http://h", "--name", "a", "--token-file", tmp_path / "no"],
         "does not exist"),
        (["--dashboard", "http://h", "--name", "a", "--token-file", empty], "is empty"),
        (["--dashboard", "http://h", "--name", "a", "--token-file", good, "--driver", "x"],
         "--driver"),
        (["--dashboard", "http://h", "--name", "a", "--token-file", good, "--ca-cert", good],
         "https"),
        (["--dashboard", "https://h", "--name", "a", "--token-file", good, "--ca-cert",
          tmp_path / "ca.pem"], "does not exist"),
        (["--dashboard", "http://h", "--name", "a", "--token-file", good, "--recording", good],
         "--driver replay"),
    ]  # fmt: skip
    for args, needle in cases:
        code, _, err = _cli(capsys, *base, *args, monkeypatch=monkeypatch)
        lines = [x for x in err.splitlines() if x.strip()]
        assert code == 2 and len(lines) == 1 and lines[0].startswith("error: "), (args, err)
        assert needle in lines[0], (needle, lines[0])
        assert "pmcell_abc" not in err
    assert not (tmp_path / "d").exists()  # nothing was created


def test_the_token_file_mode_is_checked(capsys, tmp_path):
    from backend.cli.agent import read_token

    tf = tmp_path / "token"
    tf.write_text("pmcell_abc\n")
    tf.chmod(0o644)
    capsys.readouterr()
    assert read_token(tf, env={}) == "pmcell_abc"
    err = capsys.readouterr().err
    assert "may be read by its group or others" in err and "chmod 600" in err
    tf.chmod(0o600)
    assert read_token(tf, env={}) == "pmcell_abc"
    assert "warning" not in capsys.readouterr().err
    assert read_token(None, env={"PATCHMON_AGENT_TOKEN": " pmcell_env "}) == "pmcell_env"


def test_the_agent_help_names_every_option(capsys):
    code, out, _ = _cli(capsys, "agent", "--help")
    assert code == 0
    for opt in ("--dashboard", "--name", "--token-file", "--ca-cert", "--driver", "--cell",
                "--data-dir", "--monitor", "--ckpt", "--max-episodes", "--sync-hz", "--view-hz",
                "--backoff-max", "PATCHMON_AGENT_TOKEN"):  # fmt: skip
        assert opt in out, opt


def test_a_refused_token_is_retried_at_the_longest_backoff(empty_store, tmp_path):
    """401 (a wrong or revoked token): the agent keeps trying, every ``backoff_max_s`` (an admin
    may rotate the token), and says why."""
    clock = SimulatedClock()
    dash = _BadDashboard()
    dash.answer = (401, b'{"detail": "unknown or revoked cell token"}')
    tries: list[float] = []

    class Counting(Agent):
        def sync_once(self, client):
            tries.append(clock.monotonic())
            return super().sync_once(client)

    cfg = _config(dash.url, backoff_max_s=4.0)
    agent = Counting(_live(empty_store, tmp_path), empty_store, cfg, clock=clock)
    agent.start()
    try:
        while len(tries) < 4:
            clock.settle(threads=2)
            clock.advance(0.25)
        clock.settle(threads=2)
        assert np.allclose(np.diff(tries[:4]), 4.0, atol=0.25 + 1e-6), tries
        link = agent.link_status()
        assert not link["connected"] and "refuses this cell's token" in link["last_error"]
        assert link["backoff_s"] == 4.0
    finally:
        agent.close()
        dash.close()
