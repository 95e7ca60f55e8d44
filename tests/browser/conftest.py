"""Browser tests: the real ``patchmon serve`` in a subprocess, driven by headless Chromium.

One server per test session (its own data folder and free ports); an operator account made
by the admin the server created on its first start; Playwright with the system's Chromium
(Debian's ``chromium-headless-shell``, or ``chromium``; ``PATCHMON_CHROMIUM`` names another).
Screenshots go to ``tests/browser/artifacts/``; with ``PATCHMON_SAVE_FIGURES=1`` the
dashboard figures also go to ``docs/figures/``.

A hung server fails a test, it does not hang the suite: every HTTP call here has a timeout, and
a per-test watchdog (``TEST_WATCHDOG_S``, on SIGALRM in the main thread) asks the server for
its Python stacks (``patchmon serve`` dumps them on SIGUSR1), saves them under artifacts/ and
fails the test with that path.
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
import threading
import time
import warnings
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
SECOND_OPERATOR = ("alice", "op-browser-test-pw-2")
"""A second operator (two people watching the same cell)."""

TEST_WATCHDOG_S = float(os.environ.get("PATCHMON_TEST_WATCHDOG_S", "900"))
"""The longest one browser test may run (setup, call and teardown) before the watchdog fails
it with the server's stacks (the live cycle's worst case, three injected episodes on a
starved machine, stays well inside it)."""
TEARDOWN_GRACE_S = 120.0
"""After the watchdog fired: the longest the test's teardown may take."""

_SERVERS: list[Server] = []
"""The running servers (the watchdog dumps their stacks)."""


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
    second_operator: tuple[str, str] = SECOND_OPERATOR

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


def _make_operators(url: str, admin_password: str, *operators: tuple[str, str]) -> None:
    """The admin creates the operator accounts through the API (as an admin would)."""
    with httpx.Client(base_url=url, timeout=10.0) as c:
        r = c.post("/api/auth/login", json={"username": "admin", "password": admin_password})
        r.raise_for_status()
        csrf = r.json()["csrf_token"]
        for name, password in operators:
            r = c.post(
                "/api/users",
                json={"username": name, "password": password, "role": "operator"},
                headers={"X-CSRF-Token": csrf},
            )
            if r.status_code not in (200, 201):
                pytest.fail(f"creating the operator {name!r} failed: {r.status_code} {r.text}")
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
        _make_operators(url, password, OPERATOR, SECOND_OPERATOR)
        _SERVERS.append(srv)
        yield srv
    finally:
        if srv in _SERVERS:
            _SERVERS.remove(srv)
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


def _dump_server_stacks(name: str) -> Path:
    """Ask every running server for its threads' Python stacks (SIGUSR1: ``patchmon serve``'s
    faulthandler writes them to its log) and save them with the log's tail under artifacts/."""
    out = _artifacts() / f"HUNG_{name}.stacks.txt"
    parts = []
    for srv in list(_SERVERS):

        def log_bytes(srv=srv) -> bytes:
            return srv.log_path.read_bytes() if srv.log_path.exists() else b""

        before = len(log_bytes())  # bytes: the log holds multi-byte box drawing
        alive = srv.proc.poll() is None
        if alive:
            with contextlib.suppress(OSError):
                os.kill(srv.proc.pid, signal.SIGUSR1)
            deadline = time.monotonic() + 5.0
            while time.monotonic() < deadline:  # faulthandler writes at once, from C
                time.sleep(0.2)
                if b"most recent call first" in log_bytes()[before:]:
                    time.sleep(0.5)
                    break
        raw = log_bytes()
        stacks = raw[before:].decode(errors="replace")
        earlier = raw[max(0, before - 20_000) : before].decode(errors="replace")
        parts.append(
            f"=== patchmon serve pid {srv.proc.pid} ({'running' if alive else 'exited'}) "
            f"at {srv.url}\n--- its stacks (SIGUSR1) ---\n{stacks}\n"
            f"--- its log before ---\n{earlier}\n"
        )
    out.write_text("\n".join(parts) or "no server was running\n")
    return out


@pytest.fixture(autouse=True)
def watchdog(request: pytest.FixtureRequest):
    """Fail a test that runs past ``TEST_WATCHDOG_S`` (its fixtures' setup and teardown too),
    with the servers' Python stacks saved; then ``TEARDOWN_GRACE_S`` for its teardown."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    name = request.node.name

    def expired(signum, frame) -> None:
        signal.setitimer(signal.ITIMER_REAL, TEARDOWN_GRACE_S)  # bound the teardown too
        path = _dump_server_stacks(name)
        pytest.fail(
            f"{name} ran past the watchdog's {TEST_WATCHDOG_S:.0f} s (a hung server or "
            f"browser?); the server's Python stacks: {path}",
            pytrace=False,
        )

    previous = signal.signal(signal.SIGALRM, expired)
    signal.setitimer(signal.ITIMER_REAL, TEST_WATCHDOG_S)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


def _new_page(browser, server: Server, viewport: dict[str, int]):
    """A fresh browser context (no cookies) at ``viewport`` on the server; its page collects
    page errors and console errors in ``page.problems``."""
    ctx = browser.new_context(viewport=viewport, base_url=server.url)
    ctx.set_default_timeout(DEFAULT_TIMEOUT_MS)
    pg = ctx.new_page()
    problems: list[str] = []
    pg.on("pageerror", lambda e: problems.append(f"pageerror: {e}"))

    def on_console(msg) -> None:
        if msg.type == "error":
            problems.append(f"console error: {msg.text}")

    pg.on("console", on_console)
    pg.problems = problems  # type: ignore[attr-defined]
    return pg


def _close_pages(
    pages, server: Server, request: pytest.FixtureRequest, sized: bool = False
) -> None:
    """Close the pages' contexts; when the test failed, keep each page's screenshot and
    console, the server's log and the API's state under artifacts/."""
    failed = getattr(request.node, "rep_call", None)
    failed = failed is not None and failed.failed
    name = request.node.name
    for pg in pages:
        if failed:
            size = pg.viewport_size or VIEWPORT
            tag = f"{name}_{size['width']}x{size['height']}" if sized else name
            with contextlib.suppress(Exception):
                pg.screenshot(path=str(_artifacts() / f"FAILED_{tag}.png"))
            (_artifacts() / f"FAILED_{tag}.console.txt").write_text(
                "\n".join(pg.problems) + "\n\n--- server log ---\n" + server.log_tail(200)
            )
        with contextlib.suppress(Exception):
            pg.context.close()
    if failed:
        (_artifacts() / f"FAILED_{name}.api.json").write_text(_api_state(server))


@pytest.fixture
def page(browser, server: Server, request: pytest.FixtureRequest):
    """A fresh browser context (no cookies) at 1280×800 on the server; console errors and the
    last screenshot kept under artifacts/ when the test fails."""
    pg = _new_page(browser, server, VIEWPORT)
    yield pg
    _close_pages([pg], server, request)


@pytest.fixture
def new_page(browser, server: Server, request: pytest.FixtureRequest):
    """``new_page(viewport)``: another fresh context's page (another person's browser), kept
    and closed like ``page``."""
    pages = []

    def make(viewport: dict[str, int]):
        pg = _new_page(browser, server, viewport)
        pages.append(pg)
        return pg

    yield make
    _close_pages(pages, server, request, sized=True)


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


SHOT_TIMEOUT_MS = 120_000
"""For one screenshot: Chromium waits for a new frame, which two pages drawing their 3D scenes in
software WebGL on a machine with both cores busy can hold up past Playwright's 30 s default (a
CI run of test_view did)."""


def _screenshot(page, name: str, figure: str | None = None) -> Path:
    """Save a screenshot under artifacts/ (and, with PATCHMON_SAVE_FIGURES=1, as
    docs/figures/<figure>).

    A screenshot is a record for a person, not one of the test's checks: one that still times
    out is reported (a warning, and ``<name>.png.txt`` with the error beside where it would
    be) and the test goes on with its checks. Saving figures for the docs, it fails."""
    from playwright.sync_api import TimeoutError as PlaywrightTimeout

    path = _artifacts() / f"{name}.png"
    saving = bool(figure) and os.environ.get("PATCHMON_SAVE_FIGURES") == "1"
    try:
        page.screenshot(path=str(path), timeout=SHOT_TIMEOUT_MS, animations="disabled")
    except PlaywrightTimeout as err:
        if saving:
            raise
        note = path.with_name(path.name + ".txt")
        note.write_text(f"no screenshot: {err}\n")
        warnings.warn(
            f"screenshot {name} timed out ({SHOT_TIMEOUT_MS} ms); see {note}", stacklevel=2
        )
        return note
    if saving:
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
