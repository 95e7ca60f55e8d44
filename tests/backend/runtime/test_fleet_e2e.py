"""Many cells, one dashboard, in separate processes: one ``patchmon serve --driver none`` on a
real PostgreSQL server (``tests/pg.py``) and two ``patchmon agent`` processes, each running a
simulated cell with the real PATCH monitor, its own SQLite store and its own recordings.

1. Both cells' sessions appear on the dashboard.
2. A C4 obstacle is injected in cell 2 through the dashboard's relay; once its episode runs the
   dashboard is killed (SIGKILL), so the episode's trigger and its request for a human happen
   with the dashboard down.
3. Both cells go on recording (their MCAP files grow); cell 2's arm stays held in
   ``human_int`` with its request pending (its ``agent_status.json`` says so, and that the link
   is down).
4. A new dashboard process on the same database: every event of both agents' local stores is
   on it (the injected session, its trigger and its request included), and the approval made
   there reaches cell 2 (its store holds the approval, by the operator) and not cell 1.

Waits are on what the processes report (the API, the status files, the stores), with generous
limits for a machine whose cores are shared; nothing is timed on the wall clock.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
from sqlalchemy import text

from backend.runtime.fleet_wire import VIEW_MAX_BYTES
from tests.pg import pg_server  # noqa: F401 - the fixture

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[3]
SEED = 9
"""The injected C4 episode (right arm, the seed's own obstacle): the live browser test's first
seed, on which the shipped PATCH triggers at 4.1 s of session time (the cell runs in lockstep,
so the episode's frames are the same on any machine up to the approval)."""
TRIGGER_S = 240.0
"""For an injected episode to begin and PATCH to ask for a human, on a busy machine."""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _patchmon() -> list[str]:
    script = Path(sys.executable).with_name("patchmon")
    return [str(script)] if script.is_file() else [sys.executable, "-m", "backend.cli"]


def _wait(pred, timeout: float, what: str, procs=(), step: float = 0.25):
    end = time.monotonic() + timeout
    last = None
    while time.monotonic() < end:
        for p in procs:
            if p.proc.poll() is not None:
                raise AssertionError(f"{p.name} exited ({p.proc.returncode}):\n{p.tail()}")
        last = pred()
        if last:
            return last
        time.sleep(step)
    raise AssertionError(f"timed out waiting for {what}; last: {last!r}")


class Proc:
    """A patchmon process with its output in a log file."""

    def __init__(self, name: str, args: list[str], env: dict[str, str], log: Path) -> None:
        self.name, self.log = name, log
        self._out = open(log, "ab")  # noqa: SIM115 - closed in stop()
        self.proc = subprocess.Popen(
            [*_patchmon(), *args], env=env, stdout=self._out, stderr=subprocess.STDOUT,
            cwd=ROOT, start_new_session=True,
        )  # fmt: skip

    def tail(self, n: int = 40) -> str:
        return "\n".join(self.log.read_text(errors="replace").splitlines()[-n:])

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 60.0) -> int | None:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        self._out.close()
        return self.proc.returncode


def _local(db: Path, sql: str) -> dict:
    import sqlite3

    con = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
    try:
        return dict(con.execute(sql).fetchall())
    finally:
        con.close()


def _status(data: Path) -> dict | None:
    try:
        return json.loads((data / "agent_status.json").read_text())
    except (OSError, ValueError):
        return None


def _newest_recording(data: Path) -> Path | None:
    files = sorted((data / "sessions").glob("*.mcap"), key=lambda p: p.stat().st_mtime)
    return files[-1] if files else None


@pytest.mark.xdist_group("browser")  # on the browser tests' worker: never beside them (CPU)
def test_two_agents_one_dashboard_on_postgresql(pg_server, tmp_path):  # noqa: F811
    from backend.api.auth import COOKIE, CSRF_HEADER, new_csrf_token, new_token, token_digest
    from backend.data.migrate import upgrade
    from backend.data.store import Store
    from backend.runtime.fleet import add_cell

    url = pg_server.database()
    upgrade(url)
    store = Store(url)
    olga = store.create_user(username="olga", password="operator-pass-1", role="operator")
    tokens = {c: add_cell(store, c, by=None)["token"] for c in ("cell1", "cell2")}
    login, csrf = new_token(), new_csrf_token()
    store.create_login(user_id=olga["id"], token_sha256=token_digest(login), csrf_token=csrf,
                       client="test", ttl_s=3600)  # fmt: skip

    port = _free_port()
    base = f"http://127.0.0.1:{port}"
    env = {
        **os.environ,
        "MUJOCO_GL": "egl",
        "PATCHMON_THREADS": "1",
        "PYTHONUNBUFFERED": "1",
    }
    env.pop("PATCHMON_AGENT_TOKEN", None)
    dash_env = {
        **env,
        "PATCHMON_DATABASE_URL": url,
        "PATCHMON_DATA_DIR": str(tmp_path / "dashboard"),
        "PATCHMON_VISER_PORT": str(_free_port()),
    }
    dash_args = ["serve", "--driver", "none", "--host", "127.0.0.1", "--port", str(port)]
    data = {c: tmp_path / c for c in tokens}
    procs: list[Proc] = []

    def start_dashboard() -> Proc:
        p = Proc("dashboard", dash_args, dash_env, tmp_path / "dashboard.log")
        procs.append(p)
        _wait(lambda: _healthy(base), 120, "the dashboard to answer", [p])
        return p

    http = httpx.Client(base_url=base, cookies={COOKIE: login}, headers={CSRF_HEADER: csrf},
                        timeout=30)  # fmt: skip
    try:
        dash = start_dashboard()
        agents = {}
        for cell, token in tokens.items():
            data[cell].mkdir()
            tf = tmp_path / f"{cell}.token"
            tf.write_text(token + "\n")
            tf.chmod(0o600)
            agents[cell] = Proc(
                cell,
                ["agent", "--dashboard", base, "--name", cell, "--token-file", str(tf),
                 "--data-dir", str(data[cell]), "--threads", "1", "--backoff-max", "2"],
                env, tmp_path / f"{cell}.log",
            )  # fmt: skip
            procs.append(agents[cell])
        running = [dash, *agents.values()]

        # 1. both cells' sessions appear on the dashboard
        def dash_sessions():
            with store.engine.connect() as c:
                return dict(c.execute(text(
                    "SELECT cell, count(*) FROM sessions WHERE origin_id IS NOT NULL GROUP BY cell"
                )).all())  # fmt: skip

        _wait(lambda: {"cell1", "cell2"} <= set(dash_sessions()), 180, "both cells' sessions",
              running)  # fmt: skip
        cells = {c["name"]: c for c in http.get("/api/cells").json()}
        assert cells["cell1"]["connected"] and cells["cell2"]["connected"], cells
        view = _wait(lambda: (lambda r: r if r.status_code == 200 else None)(
            http.get("/api/cells/cell2/view.jpg")), 60, "cell 2's view frame", running)  # fmt: skip
        assert view.content[:2] == b"\xff\xd8" and len(view.content) <= VIEW_MAX_BYTES

        # 2. a C4 injected in cell 2 through the relay; once its episode runs, the dashboard is
        # killed: the episode's trigger, its request for a human and its session row happen
        # with the dashboard down
        before = _status(data["cell2"])["session_id"]
        c4 = {"scenario": "C4", "arm": "right", "seed": SEED}
        r = http.post("/api/cells/cell2/inject", json=c4)
        assert r.status_code == 200, r.text
        _wait(lambda: (lambda s: s and s["session_id"] not in (None, before)
                       and s["episode"].get("scenario") == "C4" and s["ticks"] > 0)(
            _status(data["cell2"])), 120, "cell 2's injected episode to run", running)  # fmt: skip
        dash.stop(signal.SIGKILL)
        running = list(agents.values())
        # 3. both cells hold safely and record; cell 2 asks for a human and nobody approves
        st2 = _wait(lambda: (lambda s: s if s and s["pending"] else None)(_status(data["cell2"])),
                    TRIGGER_S, "cell 2 to ask for a human", running)  # fmt: skip
        held = st2["pending"][0]
        assert held["arm"] == "right"
        assert not st2["link"]["connected"]
        assert st2["link"]["state"].startswith("disconnected since")
        sizes = {c: _newest_recording(data[c]).stat().st_size for c in agents}
        ticks = st2["ticks"]
        st2 = _wait(lambda: (lambda s: s if s and s["ticks"] > ticks + 20 else None)(
            _status(data["cell2"])), 120, "cell 2 to run on", running)  # fmt: skip
        assert [p["id"] for p in st2["pending"]] == [held["id"]], st2["pending"]
        assert st2["arms"]["right"]["mode"] == "human_int", st2["arms"]["right"]
        assert not st2["link"]["connected"]
        _wait(lambda: all(_newest_recording(data[c]).stat().st_size > sizes[c] for c in agents),
              120, "both recordings to grow", running)  # fmt: skip
        for c in agents:
            assert _status(data[c])["running"], c
        assert _pending_of(store, "cell2") == []  # the request was made with the dashboard down

        # 4. a new dashboard on the same database: the agents re-send every event it lacks, and
        # the approval made there reaches cell 2, not cell 1
        dash = start_dashboard()
        running = [dash, *agents.values()]
        local = {c: _local(data[c] / "patchmon.db", "SELECT id, kind FROM events")
                 for c in agents}  # fmt: skip
        assert "trigger" in local["cell2"].values(), local["cell2"]

        def on_dashboard(cell):
            with store.engine.connect() as c:
                return dict(c.execute(text(
                    "SELECT e.origin_id, e.kind FROM events e JOIN sessions s "
                    "ON s.id = e.session_id WHERE s.cell = :c"), {"c": cell}).all())  # fmt: skip

        _wait(lambda: all(local[c].items() <= on_dashboard(c).items() for c in agents), 120,
              "every event of both agents on the dashboard", running)  # fmt: skip

        def sessions_missing(c):
            """The agent's sessions the dashboard lacks (one begun a moment ago comes with the
            next sync: waited for, as the events are)."""
            mine = set(_local(data[c] / "patchmon.db", "SELECT id, status FROM sessions"))
            with store.engine.connect() as conn:
                q = text("SELECT origin_id FROM sessions WHERE cell = :c")
                theirs = set(conn.execute(q, {"c": c}).scalars())
            return mine - theirs

        # and every session (cell 2's injected one began with it down)
        _wait(lambda: not any(sessions_missing(c) for c in agents), 60,
              "every session of both agents on the dashboard", running)  # fmt: skip
        _wait(lambda: all(c["connected"] for c in http.get("/api/cells").json()
                          if c["name"] in agents), 60, "both cells connected", running)  # fmt: skip
        pending = _wait(lambda: _pending_of(store, "cell2"), 60, "the held request listed", running)
        assert [p["origin"] for p in pending] == [held["id"]]
        assert _pending_of(store, "cell1") == []
        r = http.post(f"/api/interventions/{pending[0]['id']}/approve")
        assert r.status_code == 200, r.text
        assert r.json()["status"] == "approved"
        approvals = _local(data["cell2"] / "patchmon.db",
                           "SELECT id, data FROM events WHERE kind = 'approval'")  # fmt: skip
        assert [json.loads(d)["by"] for d in approvals.values()] == ["olga"]
        assert json.loads(next(iter(approvals.values())))["intervention"] == held["id"]
        assert _local(data["cell1"] / "patchmon.db",
                      "SELECT id, kind FROM events WHERE kind = 'approval'") == {}  # fmt: skip
        assert _local(data["cell1"] / "patchmon.db",
                      "SELECT id, status FROM interventions WHERE status IN "
                      "('approved', 'done')") == {}  # fmt: skip

        # the agents stop cleanly: the running session ends as stopped
        for c, p in agents.items():
            assert p.stop(signal.SIGTERM) == 0, p.tail()
            ends = _local(data[c] / "patchmon.db", "SELECT id, status FROM sessions")
            assert set(ends.values()) <= {"ended"}, ends
    finally:
        http.close()
        for p in procs:
            p.stop(signal.SIGKILL, timeout=10)
        store.close()
        pg_server.drop(url)
    leftovers = [p.proc.pid for p in procs if p.proc.poll() is None]
    assert leftovers == []


def _healthy(base: str) -> bool:
    try:
        return httpx.get(f"{base}/api/health", timeout=2).status_code == 200
    except httpx.HTTPError:
        return False


def _pending_of(store, cell: str) -> list[dict]:
    """The dashboard's pending interventions of ``cell`` (from its database): the dashboard's
    id and the agent's (``origin``)."""
    with store.engine.connect() as c:
        rows = c.execute(
            text(
                "SELECT i.id, i.origin_id, i.arm FROM interventions i JOIN sessions s "
                "ON s.id = i.session_id WHERE s.cell = :c AND i.status = 'pending' ORDER BY i.id"
            ),
            {"c": cell},
        ).all()
    return [{"id": i, "origin": o, "arm": a} for i, o, a in rows]
