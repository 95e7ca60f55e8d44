"""Browser tests: the real ``patchmon serve`` in a subprocess, driven by headless Chromium.

One server per test session (its own data folder and free ports); an operator account made
by the admin the server created on its first start; Playwright with the system's Chromium
(Debian's ``chromium-headless-shell``, or ``chromium``; ``PATCHMON_CHROMIUM`` names another).
Screenshots go to ``tests/browser/artifacts/``; with ``PATCHMON_SAVE_FIGURES=1`` the three
dashboard figures also go to ``docs/figures/``.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import httpx
import pytest

from backend.bench.chromium import CHROMIUM_ARGS, chromium_executable

ROOT = Path(__file__).resolve().parents[2]
ARTIFACTS = Path(__file__).resolve().parent / "artifacts"
FIGURES = ROOT / "docs" / "figures"

VIEWPORT = {"width": 1280, "height": 800}
DEFAULT_TIMEOUT_MS = 60_000
"""For any one page action or expectation (the machine running the server is busy: pinned to
one core beside a second test worker, a click on the live page waited more than 20 s for the
software-rendered 3D view to let the page settle)."""

STARTUP_TIMEOUT_S = 240.0
"""The server imports torch, MuJoCo and the PATCH checkpoint before it answers (slow on a busy
2-core machine)."""

OPERATOR = ("operator", "op-browser-test-pw-1")


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def patchmon_command() -> list[str]:
    """The ``patchmon`` console script of this interpreter's environment."""
    script = Path(sys.executable).with_name("patchmon")
    if script.is_file():
        return [str(script)]
    return [sys.executable, "-c", "from backend.cli import main; main()"]


@dataclass
class Server:
    url: str
    data_dir: Path
    log_path: Path
    proc: subprocess.Popen
    operator: tuple[str, str]

    def log_tail(self, n: int = 60) -> str:
        try:
            lines = self.log_path.read_text(errors="replace").splitlines()
        except OSError:
            return "(no server log)"
        return "\n".join(lines[-n:])


def _wait_healthy(url: str, proc: subprocess.Popen, log_path: Path) -> None:
    deadline = time.monotonic() + STARTUP_TIMEOUT_S
    last = "no answer yet"
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            tail = log_path.read_text(errors="replace")[-4000:]
            pytest.fail(f"patchmon serve exited with {proc.returncode} before it was up:\n{tail}")
        try:
            r = httpx.get(f"{url}/api/health", timeout=2.0)
            if r.status_code == 200 and r.json().get("status") == "ok":
                return
            last = f"HTTP {r.status_code}: {r.text[:200]}"
        except httpx.HTTPError as err:
            last = repr(err)
        time.sleep(0.5)
    tail = log_path.read_text(errors="replace")[-4000:]
    pytest.fail(f"patchmon serve not healthy after {STARTUP_TIMEOUT_S:.0f} s ({last}):\n{tail}")


def _first_admin_password(log_path: Path, timeout_s: float = 10.0) -> str | None:
    """The admin password the first start prints once (on stdout or stderr)."""
    pattern = re.compile(r"'admin'\s+with\s+(?:the\s+)?password\s+(\S+)")
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        m = pattern.search(log_path.read_text(errors="replace"))
        if m:
            return m.group(1).rstrip(").,;")
        time.sleep(0.2)
    return None


def _make_operator(url: str, admin_password: str, operator: tuple[str, str]) -> None:
    """The admin creates the operator account through the API (as an admin would)."""
    with httpx.Client(base_url=url, timeout=10.0) as c:
        r = c.post("/api/auth/login", json={"username": "admin", "password": admin_password})
        r.raise_for_status()
        csrf = r.json()["csrf_token"]
        name, password = operator
        r = c.post(
            "/api/users",
            json={"username": name, "password": password, "role": "operator"},
            headers={"X-CSRF-Token": csrf},
        )
        if r.status_code not in (200, 201):
            pytest.fail(f"creating the operator account failed: {r.status_code} {r.text}")
        c.post("/api/auth/logout", headers={"X-CSRF-Token": csrf})


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is not None:
        return
    proc.send_signal(signal.SIGINT)  # uvicorn shuts down; serve() closes the live service
    try:
        proc.wait(timeout=30)
        return
    except subprocess.TimeoutExpired:
        pass
    proc.terminate()
    try:
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout=10)


@pytest.fixture(scope="session")
def chromium_path() -> str:
    path = chromium_executable()
    if path is None:
        pytest.skip(
            "no Chromium binary (looked for /usr/bin/chromium-headless-shell, /usr/bin/chromium, "
            "$PATCHMON_CHROMIUM); `apt-get install chromium-headless-shell` (.ci/run does)"
        )
    return path


@pytest.fixture(scope="session")
def server(tmp_path_factory: pytest.TempPathFactory, chromium_path: str) -> Iterator[Server]:
    """``patchmon serve`` on free loopback ports over a fresh data folder."""
    data = tmp_path_factory.mktemp("patchmon-data")
    port, viser_port = free_port(), free_port()
    while viser_port == port:
        viser_port = free_port()
    env = {
        **os.environ,
        "PATCHMON_DATA_DIR": str(data),
        "PATCHMON_VISER_PORT": str(viser_port),
        "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"),
        "PYTHONUNBUFFERED": "1",
        "COLUMNS": "240",  # one line per message in the server's console output
        "NO_COLOR": "1",
    }
    log_path = data / "serve.log"
    url = f"http://127.0.0.1:{port}"
    with open(log_path, "wb") as log:
        proc = subprocess.Popen(
            [*patchmon_command(), "serve", "--host", "127.0.0.1", "--port", str(port)],
            cwd=ROOT,
            env=env,
            stdin=subprocess.DEVNULL,
            stdout=log,
            stderr=subprocess.STDOUT,
        )
    srv = Server(url, data, log_path, proc, OPERATOR)
    try:
        _wait_healthy(url, proc, log_path)
        password = _first_admin_password(log_path)
        if password is None:
            pytest.fail(f"the first start printed no admin password:\n{srv.log_tail()}")
        _make_operator(url, password, OPERATOR)
        yield srv
    finally:
        _stop(proc)
        with contextlib.suppress(OSError):
            shutil.copy(log_path, _artifacts() / "serve.log")


def _artifacts() -> Path:
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    return ARTIFACTS


@pytest.fixture(scope="session")
def browser(chromium_path: str):
    from playwright.sync_api import expect, sync_playwright

    expect.set_options(timeout=DEFAULT_TIMEOUT_MS)
    with sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=chromium_path, args=CHROMIUM_ARGS)
        try:
            yield b
        finally:
            b.close()


@pytest.fixture
def page(browser, server: Server, request: pytest.FixtureRequest):
    """A fresh browser context (no cookies) at 1280×800 on the server; console errors and the
    last screenshot kept under artifacts/ when the test fails."""
    ctx = browser.new_context(viewport=VIEWPORT, base_url=server.url)
    ctx.set_default_timeout(DEFAULT_TIMEOUT_MS)
    pg = ctx.new_page()
    problems: list[str] = []
    pg.on("pageerror", lambda e: problems.append(f"pageerror: {e}"))

    def on_console(msg) -> None:
        if msg.type == "error":
            problems.append(f"console error: {msg.text}")

    pg.on("console", on_console)
    pg.problems = problems  # type: ignore[attr-defined]
    yield pg
    failed = getattr(request.node, "rep_call", None)
    if failed is not None and failed.failed:
        with contextlib.suppress(Exception):
            pg.screenshot(path=str(_artifacts() / f"FAILED_{request.node.name}.png"))
        (_artifacts() / f"FAILED_{request.node.name}.console.txt").write_text(
            "\n".join(problems) + "\n\n--- server log ---\n" + server.log_tail(200)
        )
        (_artifacts() / f"FAILED_{request.node.name}.api.json").write_text(_api_state(server))
    ctx.close()


def _api_state(server: Server) -> str:
    """The live status, the sessions and the newest sessions' events (for a failed test)."""
    out: dict = {}
    try:
        with httpx.Client(base_url=server.url, timeout=10.0) as c:
            name, password = server.operator
            c.post("/api/auth/login", json={"username": name, "password": password})
            out["live"] = c.get("/api/live").json()
            out["sessions"] = c.get("/api/sessions?limit=20").json()
            out["interventions"] = c.get("/api/interventions").json()
            out["events"] = {
                s["id"]: c.get(f"/api/sessions/{s['id']}/events").json()
                for s in out["sessions"][:4]
            }
    except Exception as err:  # the server may be the thing that failed
        out["error"] = repr(err)
    return json.dumps(out, indent=1, default=str)


@pytest.hookimpl(wrapper=True, tryfirst=True)
def pytest_runtest_makereport(item, call):
    rep = yield
    if rep.when == "call":
        item.rep_call = rep
    return rep


def _screenshot(page, name: str, figure: str | None = None) -> Path:
    """Save a screenshot under artifacts/ (and, with PATCHMON_SAVE_FIGURES=1, as
    docs/figures/<figure>)."""
    path = _artifacts() / f"{name}.png"
    page.screenshot(path=str(path))
    if figure and os.environ.get("PATCHMON_SAVE_FIGURES") == "1":
        FIGURES.mkdir(parents=True, exist_ok=True)
        shutil.copy(path, FIGURES / figure)
    return path


def _log_in(page, username: str, password: str, next_path: str = "/live") -> None:
    """Log in through the login page and wait to land on ``next_path``."""
    page.goto(f"/login?next={next_path}")
    page.get_by_test_id("login-username").fill(username)
    page.get_by_test_id("login-password").fill(password)
    page.get_by_test_id("login-submit").click()
    page.wait_for_url(f"**{next_path}")
    page.get_by_test_id("user-name").filter(has_text=username).wait_for()


@pytest.fixture
def shot():
    """``shot(page, name, figure=None)``: a screenshot under artifacts/ (and docs/figures/)."""
    return _screenshot


@pytest.fixture
def login():
    """``login(page, username, password, next_path="/live")`` through the login page."""
    return _log_in
