"""A real ``patchmon serve`` in a subprocess, for the benchmarks that measure one
(``bench dashboard``, ``bench soak``): its own data folder and free ports, started, waited on,
logged into, sampled from ``/proc``, killed.

:class:`Served` starts the server with ``PATCHMON_DATA_DIR`` / ``PATCHMON_VISER_PORT`` /
``PATCHMON_THREADS`` set (plus any extra settings), waits for ``/api/health``, and reads the
first-run admin password from the server's log; :meth:`Served.kill` sends ``SIGKILL`` to the
whole process group (a crash: nothing is flushed or closed), :meth:`Served.stop` ``SIGTERM``
(a clean shutdown). :class:`WireClient` speaks viser's websocket through the authenticated
``/view`` proxy and renders nothing.
"""

from __future__ import annotations

import atexit
import contextlib
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx

from patchmon.errors import ConfigError

WALL_RE = re.compile(rb"1[0-9]{9}\.[0-9]{6}")
"""A frame's wall time as the live view publishes it (seconds since the epoch, 6 decimals)."""
_PASSWORD_RE = re.compile(r"'admin' with password (\S+)")


def free_port() -> int:
    """A TCP port free on loopback right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def proc_sample(pid: int) -> tuple[float, int]:
    """(CPU seconds used so far, resident bytes) of a process, from /proc."""
    stat = Path(f"/proc/{pid}/stat").read_text()
    fields = stat[stat.rindex(")") + 2 :].split()
    ticks = os.sysconf("SC_CLK_TCK")
    cpu = (int(fields[11]) + int(fields[12])) / ticks
    rss = 0
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            rss = int(line.split()[1]) * 1024
    return cpu, rss


def open_files(pid: int) -> int:
    """File descriptors a process holds open (files, sockets, pipes), from /proc."""
    return len(os.listdir(f"/proc/{pid}/fd"))


class Served:
    """One ``patchmon serve`` subprocess (see the module docstring)."""

    def __init__(
        self,
        data: Path,
        log: Path,
        *,
        monitor: str = "patch",
        threads: int = 1,
        settings: dict[str, str] | None = None,
        args: tuple[str, ...] = (),
    ) -> None:
        self.data = Path(data)
        self.log = Path(log)
        self.port = free_port()
        self.viser_port = free_port()
        self.base = f"http://127.0.0.1:{self.port}"
        self.monitor = monitor
        self.env = {
            **os.environ,
            "PATCHMON_DATA_DIR": str(self.data),
            "PATCHMON_VISER_PORT": str(self.viser_port),
            "PATCHMON_THREADS": str(threads),
            "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"),
            **(settings or {}),
        }
        self.args = tuple(args)
        self.proc: subprocess.Popen | None = None
        self.password: str | None = None
        self.starts = 0

    @property
    def pid(self) -> int:
        if self.proc is None:
            raise RuntimeError("the server is not running")
        return self.proc.pid

    def start(self, timeout_s: float = 300.0) -> float:
        """Start the server and wait until it answers ``/api/health``; the seconds it took."""
        cmd = [sys.executable, "-c", "from backend.cli import main; main()", "serve"]
        cmd += ["--port", str(self.port), "--monitor", self.monitor, *self.args]
        with self.log.open("a") as fh:
            fh.write(f"\n===== start {self.starts + 1} at {time.strftime('%H:%M:%S')}\n")
        t0 = time.monotonic()
        self.proc = subprocess.Popen(
            cmd,
            env=self.env,
            stdout=self.log.open("a"),
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
        self.starts += 1
        atexit.register(self._reap, self.proc)
        while True:
            try:
                if httpx.get(f"{self.base}/api/health", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if self.proc.poll() is not None or time.monotonic() - t0 > timeout_s:
                self.kill()  # never leave a half-started server behind
                raise ConfigError(f"the server did not start; see {self.log}")
            time.sleep(0.5)
        if self.password is None:
            m = _PASSWORD_RE.search(self.log.read_text())
            if m is None:
                raise ConfigError(f"no first-run password in {self.log}")
            self.password = m.group(1)
        return time.monotonic() - t0

    def login(self, username: str = "admin", password: str | None = None) -> httpx.Client:
        """A client logged in as ``username`` (the first-run admin by default), sending the
        login's CSRF token on every request."""
        api = httpx.Client(base_url=self.base, timeout=15)
        r = api.post(
            "/api/auth/login",
            json={"username": username, "password": password or self.password},
        )
        r.raise_for_status()
        api.headers["X-CSRF-Token"] = r.json()["csrf_token"]
        return api

    @staticmethod
    def _reap(proc: subprocess.Popen) -> None:
        """At the benchmark's exit (also after an error in it): a server still running is
        killed with its process group."""
        if proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)

    def kill(self) -> None:
        """``SIGKILL`` to the server's process group (a crash), and reap it."""
        if self.proc is None:
            return
        os.killpg(self.proc.pid, signal.SIGKILL)
        self.proc.wait(60)
        self.proc = None

    def stop(self, timeout_s: float = 60.0) -> int | None:
        """``SIGTERM`` (a clean shutdown; ``SIGKILL`` after ``timeout_s``); its exit code."""
        if self.proc is None:
            return None
        proc, self.proc = self.proc, None
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            return proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(30)
            return None


class WireClient:
    """A client that speaks viser's websocket through the authenticated proxy and renders
    nothing: it finds the frame wall time in each message batch it receives (the value travels
    as text inside viser's msgpack), so it measures the server and the transport alone."""

    def __init__(self, url: str, cookie: str) -> None:
        import viser
        from websockets.sync.client import connect

        self.points: list[tuple[float, float]] = []
        self.messages = 0
        self.bytes = 0
        self._ws = connect(
            url,
            additional_headers={"Cookie": cookie},
            subprotocols=[f"viser-v{viser.__version__}"],
            max_size=None,
        )
        self._stop = False
        self._last = b""
        self.closed = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        try:
            while not self._stop:
                try:
                    msg = self._ws.recv(timeout=1.0)
                except TimeoutError:
                    continue
                except Exception:
                    return
                now = time.time()
                if isinstance(msg, str):
                    msg = msg.encode()
                self.messages += 1
                self.bytes += len(msg)
                found = WALL_RE.findall(msg)
                if found and found[-1] != self._last:
                    self._last = found[-1]
                    self.points.append((now, float(found[-1])))
        finally:
            self.closed.set()

    def take(self) -> list[tuple[float, float]]:
        pts, self.points = self.points, []
        return pts

    def close(self) -> None:
        self._stop = True
        with contextlib.suppress(Exception):
            self._ws.close()
        self._thread.join(5)


def cookie_header(api: httpx.Client) -> str:
    """The ``Cookie`` header of a logged-in client (for a websocket)."""
    return "; ".join(f"{k}={v}" for k, v in api.cookies.items())


__all__ = [
    "Served",
    "WireClient",
    "cookie_header",
    "free_port",
    "open_files",
    "proc_sample",
]
