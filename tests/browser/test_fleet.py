"""The dashboard with a cell agent, in a real headless Chromium: the test session's
``patchmon serve`` (its local simulated cell) and one real ``patchmon agent`` process running a
simulated cell of its own (the real PATCH monitor), registered by the admin with a cell token.

An operator's live page lists both cells with their health; selecting the agent's cell shows
its status and its newest view frame with the frame's age; a C4 injected through the relay
makes the agent's cell ask for a person, and the request appears with the cell's name. While
the agent is frozen (SIGSTOP: its link drops) the page says the cell is not connected and its
Approve is disabled with that reason; once it runs again, approving from the page reaches the
agent (its ``agent_status.json`` shows the request decided). Killed, the agent's cell shows
disconnected within seconds.

The local cell is stopped while the agent's cell works (two PATCH monitors on a small machine
would starve each other) and started again at the end."""

from __future__ import annotations

import contextlib
import json
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from playwright.sync_api import expect

from backend.bench.served import Served, free_port

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[2]
CELL = "cell-2"
AGENT_UP_MS = 300_000
"""For the agent to import torch, MuJoCo and the PATCH checkpoint and sync (a busy machine)."""
TRIGGER_MS = 300_000
"""For an injected episode to begin on the agent's cell and its monitor to trigger."""
LINK_MS = 30_000
"""For the page to see a change of the agent's link (disconnected after 5 s without a sync,
the cell list read about once a second)."""
SEEDS = (9, 7, 8)
"""Injected C4 episodes on the right arm (test_live.py's seeds: 9 triggers at t = 4.1 s)."""
_PASSWORD_RE = re.compile(r"'admin'\s+with\s+(?:the\s+)?password\s+(\S+)")


@contextlib.contextmanager
def _client(server, username: str, password: str) -> Iterator[httpx.Client]:
    """An API client logged in as ``username`` (sending its CSRF token)."""
    with httpx.Client(base_url=server.url, timeout=30.0) as c:
        r = c.post("/api/auth/login", json={"username": username, "password": password})
        r.raise_for_status()
        c.headers["X-CSRF-Token"] = r.json()["csrf_token"]
        yield c


def _admin_password(server) -> str:
    m = _PASSWORD_RE.search(server.log_path.read_text(errors="replace"))
    assert m is not None, "the server's first start printed no admin password"
    return m.group(1).rstrip(").,;")


class Agent:
    """One ``patchmon agent`` subprocess (its own process group, data dir and log)."""

    def __init__(self, server, token: str, folder: Path) -> None:
        self.data = folder / "agent-data"
        self.data.mkdir(parents=True, exist_ok=True)
        token_file = folder / "cell.token"
        token_file.write_text(token + "\n")
        token_file.chmod(0o600)
        self.log = folder / "agent.log"
        env = {
            **os.environ,
            "PATCHMON_VISER_PORT": str(free_port()),
            "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"),
            "PYTHONUNBUFFERED": "1",
            "NO_COLOR": "1",
        }
        env.pop("PATCHMON_DATA_DIR", None)
        cmd = [sys.executable, "-c", "from backend.cli import main; main()", "agent"]
        cmd += ["--dashboard", server.url, "--name", CELL, "--token-file", str(token_file)]
        cmd += ["--driver", "sim", "--data-dir", str(self.data)]
        with self.log.open("wb") as fh:
            self.proc = subprocess.Popen(
                cmd,
                cwd=ROOT,
                env=env,
                stdin=subprocess.DEVNULL,
                stdout=fh,
                stderr=subprocess.STDOUT,
                start_new_session=True,
            )

    def signal(self, sig: int) -> None:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(self.proc.pid, sig)

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.signal(signal.SIGCONT)
            self.signal(signal.SIGKILL)
        self.proc.wait(30)

    def status(self) -> dict:
        """Its ``agent_status.json`` ({} while there is none, or mid-write)."""
        try:
            return json.loads((self.data / "agent_status.json").read_text())
        except (OSError, ValueError):
            return {}

    def tail(self, n: int = 80) -> str:
        try:
            return "\n".join(self.log.read_text(errors="replace").splitlines()[-n:])
        except OSError:
            return "(no agent log)"


@pytest.fixture
def agent(server, tmp_path):
    """The cell ``cell-2`` registered by the admin (its token shown once) and its agent
    running; the agent is killed and the local cell started again afterwards."""
    with _client(server, "admin", _admin_password(server)) as admin:
        r = admin.post("/api/cells", json={"name": CELL})
        assert r.status_code in (200, 201), r.text
        token = r.json()["token"]
        # the local cell rests while the agent's cell works (one PATCH monitor per core)
        r = admin.post("/api/live/stop")
        assert r.status_code == 200, r.text
    a = Agent(server, token, tmp_path)
    try:
        yield a
    finally:
        a.kill()
        print(f"--- agent log ---\n{a.tail()}")
        # the browser tests share this server: a cell left registered would put the cell list
        # on every later live page (a revoked one is not listed)
        with _client(server, "admin", _admin_password(server)) as admin:
            admin.delete(f"/api/cells/{CELL}/token")
        with _client(server, *server.operator) as op:
            if not op.get("/api/live").json().get("running"):
                op.post("/api/live/start")


NEW_C4_EPISODE = """([before]) => {
  const sid = document.querySelector('[data-testid="live-session"]').textContent;
  const ep = document.querySelector('[data-testid="live-episode"]').textContent;
  return sid !== before && sid !== "–" && ep.startsWith("C4");
}"""
ASKS_OR_NEXT_EPISODE = """([cell, sid]) => {
  const asks = document.querySelector(`[data-testid^="intervention-"][data-cell="${cell}"]`);
  const now = document.querySelector('[data-testid="live-session"]').textContent;
  return asks !== null || now !== sid;
}"""


def _inject_c4_right(page, seed: int) -> str:
    """Inject C4 on the right arm's path of the selected cell; its episode's session id."""
    before = page.get_by_test_id("live-session").text_content()
    page.get_by_test_id("inject-scenario").select_option("C4")
    page.get_by_test_id("inject-arm").select_option("right")
    page.get_by_test_id("inject-seed").fill(str(seed))
    page.get_by_test_id("inject-submit").click()
    expect(page.get_by_test_id("inject-result")).to_be_visible()
    page.wait_for_function(NEW_C4_EPISODE, arg=[before], timeout=TRIGGER_MS)
    return page.get_by_test_id("live-session").text_content()


def _pending_of(page, cell: str):
    return page.locator(f'[data-testid^="intervention-"][data-cell="{cell}"]')


def test_cell_list_agent_view_approve_and_disconnect(page, server, agent, login, shot):
    name, password = server.operator
    login(page, name, password)
    with _client(server, name, password) as op:
        cells = op.get("/api/cells").json()
        local = next(c["name"] for c in cells if c["kind"] == "local")
        # the list shows both cells, each with its kind and health in words (not only a colour)
        expect(page.get_by_test_id("cells")).to_be_visible()
        expect(page.get_by_test_id(f"cell-kind-{local}")).to_have_text("local")
        expect(page.get_by_test_id(f"cell-health-{local}")).to_have_text("this server")
        expect(page.get_by_test_id(f"cell-kind-{CELL}")).to_have_text("agent")
        expect(page.get_by_test_id(f"cell-{CELL}")).to_have_attribute(
            "data-connected", "true", timeout=AGENT_UP_MS
        )
        expect(page.get_by_test_id(f"cell-health-{CELL}")).to_have_text("connected")
        expect(page.get_by_test_id(f"cell-{local}")).to_have_attribute("aria-pressed", "true")
        expect(page.get_by_test_id(f"cell-info-{local}")).to_contain_text("idle")

    # the agent's cell: its status, its view frame (an image, its age), and its controls
    page.get_by_test_id(f"cell-{CELL}").click()
    expect(page.get_by_test_id(f"cell-{CELL}")).to_have_attribute("aria-pressed", "true")
    expect(page.get_by_test_id("view-frame")).to_have_count(0)
    expect(page.get_by_test_id("cell-view")).to_be_visible()
    expect(page.get_by_test_id("cell-view-age")).to_have_text(
        re.compile(rf"^{CELL}: frame (≈ )?\d+(\.\d)? s old"), timeout=AGENT_UP_MS
    )
    expect(page.get_by_test_id("cell-view-img")).to_have_attribute("src", re.compile("^blob:"))
    expect(page.get_by_test_id("live-running")).to_have_attribute("data-running", "true")

    pending = _pending_of(page, CELL)
    for attempt, seed in enumerate(SEEDS, 1):
        sid = _inject_c4_right(page, seed)
        page.wait_for_function(ASKS_OR_NEXT_EPISODE, arg=[CELL, sid], timeout=TRIGGER_MS)
        if pending.count():
            break
        print(f"attempt {attempt}: session {sid} (seed {seed}) ended without asking a person")
    else:
        pytest.fail(f"no injected C4 on {CELL} asked for a person:\n{agent.tail()}")

    item = pending.first
    iv_id = item.get_attribute("data-testid").removeprefix("intervention-")
    expect(page.get_by_test_id(f"intervention-cell-{iv_id}")).to_have_text(f"cell {CELL}")
    approve = item.get_by_test_id("approve-right")
    expect(approve).to_be_enabled()
    shot(page, "fleet_pending")

    # the agent freezes (its link drops): the page says so and Approve waits with the reason
    agent.signal(signal.SIGSTOP)
    offline = re.compile(
        rf"^{CELL} is not connected \(last seen \d+ s ago\); its arms stay held\.$"
    )
    expect(page.get_by_test_id(f"cell-{CELL}")).to_have_attribute(
        "data-connected", "false", timeout=LINK_MS
    )
    expect(page.get_by_test_id(f"cell-health-{CELL}")).to_contain_text("disconnected · last seen")
    expect(page.get_by_test_id("cell-offline")).to_have_text(offline)
    expect(approve).to_be_disabled()
    expect(page.get_by_test_id(f"offline-{iv_id}")).to_have_text(offline)
    assert approve.get_attribute("aria-describedby") == f"offline-{iv_id}"
    shot(page, "fleet_offline")

    # it runs again: approving from the page reaches the agent
    agent.signal(signal.SIGCONT)
    expect(page.get_by_test_id(f"cell-{CELL}")).to_have_attribute(
        "data-connected", "true", timeout=LINK_MS
    )
    expect(page.get_by_test_id("cell-offline")).to_be_hidden()
    expect(approve).to_be_enabled(timeout=LINK_MS)
    approve.click()
    expect(page.get_by_test_id("notice")).to_contain_text(f"approved (cell {CELL})")
    expect(pending).to_have_count(0)
    deadline = time.monotonic() + 60
    decided = None
    while time.monotonic() < deadline and decided is None:
        st = agent.status()
        decided = next(
            (r for r in st.get("resolved") or [] if r.get("arm") == "right"),
            None,
        )
        time.sleep(0.5)
    assert decided is not None, f"the agent's status never showed the decision: {agent.status()}"
    assert decided["status"] in ("approved", "done"), decided
    assert decided.get("by") == name, decided

    # killed: the page shows the cell disconnected within seconds
    agent.kill()
    expect(page.get_by_test_id(f"cell-{CELL}")).to_have_attribute(
        "data-connected", "false", timeout=LINK_MS
    )
    expect(page.get_by_test_id("cell-offline")).to_have_text(offline)
    expect(page.get_by_test_id("inject-submit")).to_be_disabled()

    # the admin revokes the gone cell's token: the page is this server's one cell again
    with _client(server, "admin", _admin_password(server)) as admin:
        r = admin.delete(f"/api/cells/{CELL}/token")
        assert r.status_code == 200 and r.json()["revoked"] is True, r.text
    expect(page.get_by_test_id("cells")).to_be_hidden(timeout=LINK_MS)
    expect(page.get_by_test_id("cell-offline")).to_be_hidden()
    assert not [p for p in page.problems if p.startswith("pageerror")], page.problems


@pytest.fixture
def dashboard_only(tmp_path):
    """``patchmon serve --driver none`` (a dashboard of cell agents only, none registered)."""
    served = Served(tmp_path / "data", tmp_path / "serve.log", monitor="none",
                    args=("--driver", "none"))  # fmt: skip
    (tmp_path / "data").mkdir()
    try:
        served.start()
        yield served
    finally:
        served.stop()


def test_a_dashboard_without_cells_says_how_to_add_one(browser, dashboard_only, login):
    """No local cell and no agent yet: the cell list says how to add one; the page asks no
    local route (which would answer 503) and raises no error."""
    ctx = browser.new_context(viewport={"width": 1280, "height": 800}, base_url=dashboard_only.base)
    try:
        page = ctx.new_page()
        problems: list[str] = []
        page.on("pageerror", lambda e: problems.append(f"pageerror: {e}"))
        page.on("response", lambda r: r.status >= 400 and problems.append(f"{r.status} {r.url}"))
        login(page, "admin", dashboard_only.password)
        view = f"{dashboard_only.base}/view/"
        expect(page.get_by_test_id("cells")).to_be_visible()
        expect(page.get_by_test_id("cells-empty")).to_contain_text("patchmon admin cell add NAME")
        expect(page.get_by_test_id("cells-summary")).to_have_text("0 cells")
        expect(page.get_by_test_id("conn-status")).to_have_text("no cell")
        expect(page.get_by_test_id("view-frame")).to_have_count(0)
        expect(page.get_by_test_id("cell-view-age")).to_have_text("No cell to show.")
        page.wait_for_timeout(2000)  # a few polls
        # 401: /api/auth/me before the login; the page's /view/ iframe asks once before the
        # first poll finds no local cell (404 on a dashboard without one) and removes it
        unexpected = [p for p in problems if not p.startswith("401 ") and p != f"404 {view}"]
        assert not unexpected, problems
    finally:
        ctx.close()
