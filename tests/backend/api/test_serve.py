"""``patchmon serve`` as a user runs it: a real server process on free ports, its first-run admin
password, the session list surviving a SIGKILL (the killed session shows as ended abnormally
after a restart, and its recording still reads), and clear errors for a port in use."""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from patchmon.recording import RecordingReader

pytestmark = pytest.mark.slow


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _start(data: Path, port: int, viser: int, log: Path) -> subprocess.Popen:
    env = {
        **os.environ,
        "PATCHMON_DATA_DIR": str(data),
        "PATCHMON_VISER_PORT": str(viser),
        "PATCHMON_THREADS": "1",
        "MUJOCO_GL": "egl",
    }
    cmd = [sys.executable, "-c", "from backend.cli import main; main()"]
    return subprocess.Popen(
        [*cmd, "serve", "--port", str(port), "--monitor", "none"],
        env=env,
        stdout=log.open("w"),
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )


def _wait(pred, timeout: float, what: str):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        try:
            v = pred()
        except httpx.HTTPError:
            v = None
        if v:
            return v
        time.sleep(0.2)
    raise AssertionError(f"timed out waiting for {what}")


def _login(base: str, user: str, password: str) -> httpx.Client:
    c = httpx.Client(base_url=base, timeout=10)
    r = c.post("/api/auth/login", json={"username": user, "password": password})
    assert r.status_code == 200, r.text
    c.headers["X-CSRF-Token"] = r.json()["csrf_token"]
    return c


def test_a_killed_server_leaves_its_session_ended_abnormally(tmp_path):
    data = tmp_path / "data"
    port, viser = _free_port(), _free_port()
    base = f"http://127.0.0.1:{port}"
    log = tmp_path / "serve.log"
    proc = _start(data, port, viser, log)
    try:
        _wait(lambda: httpx.get(f"{base}/api/health").status_code == 200, 180, "the server")
        m = _wait(
            lambda: re.search(r"'admin' with password (\S+)", log.read_text()), 10, "the password"
        )
        c = _login(base, "admin", m.group(1))
        running = _wait(
            lambda: [s for s in c.get("/api/sessions").json() if s["status"] == "running"],
            60,
            "a running session",
        )
        sid, rec = running[0]["id"], Path(running[0]["recording"])
        _wait(lambda: rec.exists() and rec.stat().st_size > 100_000, 60, "recorded frames")
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(30)
    # the recording of the killed session reads up to where it stopped
    assert RecordingReader(rec).n_frames > 10

    proc = _start(data, port, viser, tmp_path / "serve2.log")
    try:
        _wait(lambda: httpx.get(f"{base}/api/health").status_code == 200, 180, "the restart")
        assert "'admin' with password" not in (tmp_path / "serve2.log").read_text()
        c = _login(base, "admin", m.group(1))  # the first password still works: stored hash
        killed = c.get(f"/api/sessions/{sid}").json()
        assert killed["status"] == "ended_abnormally" and killed["ended_at"] is not None
        # the port of a running server is refused with a clear message, nothing else happens
        out = subprocess.run(
            [
                sys.executable,
                "-c",
                "from backend.cli import main; main()",
                "serve",
                "--port",
                str(port),
            ],
            env={**os.environ, "PATCHMON_DATA_DIR": str(tmp_path / "other")},
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert out.returncode == 2 and f"port {port}" in out.stderr and "in use" in out.stderr
        assert not (tmp_path / "other").exists()
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(60)
