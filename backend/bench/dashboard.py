"""``patchmon bench dashboard``: what the dashboard costs and how fresh its view is.

Starts the real ``patchmon serve`` (its own data folder and free ports, the shipped PATCH
monitor, the simulated cell at 30 Hz), logs in, and opens browser clients (headless Chromium
through Playwright) on the live page's view (``/view/``, through the authenticated proxy).
Each client reads the view's ``Frame wall time`` field (the ``time.time()`` at which the cell
produced the frame, published in the same message batch as the images) every time it changes:

- frame-to-browser latency = the browser's clock at the change − the frame's wall time
  (same machine, same clock), p50 / p95 per phase;
- sustained image rate = changes per second seen by each client;
- control-loop rate and monitor rate = ``GET /api/live`` (``loop_hz``, ``monitor_hz``), sampled;
- backend CPU (% of one core, from ``/proc/<pid>/stat``) and resident memory (``VmRSS``),
  sampled every few seconds over the whole run.

The browsers run at ``nice 19`` by default (``nice=False`` to turn it off): they stand in for
operators' machines, and their software WebGL would otherwise take the server's cores.

Phases run back to back: for ``--clients 1,3`` the first half of ``--minutes`` with one
client, the second half with three. It prints a table and writes ``OUT/dashboard.json``.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx

from backend.bench.chromium import CHROMIUM_ARGS, chromium_executable
from patchmon.errors import ConfigError

# in the page: watch every text input; each time the one holding the frame's wall time changes,
# record (browser time, frame wall time)
WATCH_JS = """
() => {
  window.__lat = [];
  let last = null;
  const tick = () => {
    for (const el of document.querySelectorAll('input')) {
      const v = el.value;
      if (/^1[0-9]{9}\\.[0-9]{6}$/.test(v)) {
        if (v !== last) { last = v; window.__lat.push([Date.now() / 1000, parseFloat(v)]); }
        break;
      }
    }
    requestAnimationFrame(tick);
  };
  requestAnimationFrame(tick);
}
"""


WALL_RE = re.compile(rb"1[0-9]{9}\.[0-9]{6}")


class _BrowserClient:
    """A headless Chromium page on ``/view/`` that notes every change of the frame wall time."""

    def __init__(self, browser, base: str, cookies: list[dict], viewport: tuple[int, int]) -> None:
        ctx = browser.new_context(viewport={"width": viewport[0], "height": viewport[1]})
        ctx.add_cookies(cookies)
        self.page = ctx.new_page()
        self.page.goto(f"{base}/view/")
        self.page.evaluate(WATCH_JS)

    def take(self) -> list[tuple[float, float]]:
        return [
            tuple(x)
            for x in self.page.evaluate(
                "() => { const l = window.__lat; window.__lat = []; return l; }"
            )
        ]


class _WireClient:
    """A client that speaks viser's websocket through the authenticated proxy and renders
    nothing: it finds the frame wall time in each message batch it receives (the value travels
    as text inside viser's msgpack), so it measures the server and the transport alone."""

    def __init__(self, url: str, cookie: str) -> None:
        import threading

        import viser
        from websockets.sync.client import connect

        self.points: list[tuple[float, float]] = []
        self._ws = connect(
            url,
            additional_headers={"Cookie": cookie},
            subprotocols=[f"viser-v{viser.__version__}"],
            max_size=None,
        )
        self._stop = False
        self._last = b""
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()

    def _loop(self) -> None:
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
            found = WALL_RE.findall(msg)
            if found and found[-1] != self._last:
                self._last = found[-1]
                self.points.append((now, float(found[-1])))

    def take(self) -> list[tuple[float, float]]:
        pts, self.points = self.points, []
        return pts

    def close(self) -> None:
        self._stop = True
        self._ws.close()
        self._thread.join(5)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _proc_sample(pid: int) -> tuple[float, int]:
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


def _pct(xs: list[float], q: float) -> float | None:
    if not xs:
        return None
    xs = sorted(xs)
    k = min(len(xs) - 1, max(0, int(round(q * (len(xs) - 1)))))
    return xs[k]


def _niced(exe: str, folder: Path) -> str:
    """A launcher that runs Chromium at the lowest CPU priority (the clients stand in for
    browsers on other machines: on this box they may take only what the server leaves)."""
    path = folder / "chromium-nice"
    path.write_text(f'#!/bin/sh\nexec nice -n 19 "{exe}" "$@"\n')
    path.chmod(0o755)
    return str(path)


def run(
    *,
    minutes: float = 10.0,
    viewport: tuple[int, int] = (1280, 800),
    nice: bool = True,
    client: str = "browser",
    clients: tuple[int, ...] = (1, 3),
    out: Path,
    monitor: str = "patch",
    threads: int = 1,
    echo=print,
) -> dict[str, Any]:
    """Run the benchmark (see the module docstring); returns what it writes."""
    try:
        from playwright.sync_api import sync_playwright
    except ImportError as exc:
        raise ConfigError(
            "the dashboard benchmark needs playwright (`pip install -e '.[dev]'`)"
        ) from exc
    exe = chromium_executable()
    if exe is None and client == "browser":
        raise ConfigError(
            "no Chromium found: install Debian's chromium-headless-shell "
            "(`apt-get install chromium-headless-shell`)"
        )
    if client not in ("browser", "wire"):
        raise ConfigError(f"--client must be browser or wire, got {client!r}")
    if minutes <= 0 or not clients or min(clients) < 1:
        raise ConfigError("--minutes must be > 0 and --clients a list of counts ≥ 1")
    out.mkdir(parents=True, exist_ok=True)
    data = Path(tempfile.mkdtemp(prefix="patchmon-bench-dash-"))
    launcher = (_niced(exe, data) if nice else exe) if exe else None
    port, viser = _free_port(), _free_port()
    base = f"http://127.0.0.1:{port}"
    log = out / "serve.log"
    env = {
        **os.environ,
        "PATCHMON_DATA_DIR": str(data),
        "PATCHMON_VISER_PORT": str(viser),
        "PATCHMON_THREADS": str(threads),
        "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"),
    }
    cmd = [sys.executable, "-c", "from backend.cli import main; main()", "serve"]
    proc = subprocess.Popen(
        [*cmd, "--port", str(port), "--monitor", monitor],
        env=env,
        stdout=log.open("w"),
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )
    phases: list[dict[str, Any]] = []
    samples: list[dict[str, float]] = []
    try:
        t0 = time.monotonic()
        while True:
            try:
                if httpx.get(f"{base}/api/health", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if proc.poll() is not None or time.monotonic() - t0 > 300:
                raise ConfigError(f"the server did not start; see {log}")
            time.sleep(0.5)
        m = re.search(r"'admin' with password (\S+)", log.read_text())
        if m is None:
            raise ConfigError(f"no first-run password in {log}")
        api = httpx.Client(base_url=base, timeout=10)
        r = api.post("/api/auth/login", json={"username": "admin", "password": m.group(1)})
        r.raise_for_status()
        cookies = [
            {"name": k, "value": v, "domain": "127.0.0.1", "path": "/"}
            for k, v in api.cookies.items()
        ]
        phase_s = 60.0 * minutes / len(clients)
        cpu0, _ = _proc_sample(proc.pid)
        w0 = time.monotonic()
        with contextlib.ExitStack() as stack:
            browser = None
            if client == "browser":
                pw = stack.enter_context(sync_playwright())
                browser = pw.chromium.launch(executable_path=launcher, args=CHROMIUM_ARGS)
                stack.callback(browser.close)
            watchers: list[Any] = []
            for n in clients:
                while len(watchers) < n:
                    if browser is not None:
                        watchers.append(_BrowserClient(browser, base, cookies, viewport))
                    else:
                        jar = "; ".join(f"{k}={v}" for k, v in api.cookies.items())
                        w = _WireClient(f"ws://127.0.0.1:{port}/view", jar)
                        stack.callback(w.close)
                        watchers.append(w)
                for w in watchers:
                    w.take()
                echo(f"phase: {n} {client} client(s) for {phase_s / 60:.1f} min")
                start = time.monotonic()
                live: list[dict[str, Any]] = []
                last = (cpu0, w0)
                while time.monotonic() - start < phase_s:
                    time.sleep(5.0)
                    cpu, rss = _proc_sample(proc.pid)
                    now = time.monotonic()
                    st = api.get("/api/live").json()
                    live.append(st)
                    samples.append(
                        {
                            "t": now - w0,
                            "clients": n,
                            "cpu_pct": 100.0 * (cpu - last[0]) / (now - last[1]),
                            "rss_mb": rss / 2**20,
                            "loop_hz": float(st.get("loop_hz") or 0.0),
                            "monitor_hz": float(st.get("monitor_hz") or 0.0),
                        }
                    )
                    last = (cpu, now)
                dur = time.monotonic() - start
                lat: list[float] = []
                rates: list[float] = []
                for w in watchers:
                    pts = w.take()
                    lat += [1e3 * (b - fw) for b, fw in pts]
                    rates.append(len(pts) / dur)
                ph = [s for s in samples if s["clients"] == n]
                phases.append(
                    {
                        "clients": n,
                        "seconds": round(dur, 1),
                        "latency_ms_p50": _pct(lat, 0.5),
                        "latency_ms_p95": _pct(lat, 0.95),
                        "latency_samples": len(lat),
                        "image_hz_per_client": [round(x, 2) for x in rates],
                        "loop_hz_mean": statistics.fmean(s["loop_hz"] for s in ph),
                        "loop_hz_min": min(s["loop_hz"] for s in ph),
                        "monitor_hz_mean": statistics.fmean(s["monitor_hz"] for s in ph),
                        "cpu_pct_mean": statistics.fmean(s["cpu_pct"] for s in ph),
                        "rss_mb_first": ph[0]["rss_mb"],
                        "rss_mb_last": ph[-1]["rss_mb"],
                        "episodes": live[-1].get("episodes"),
                    }
                )
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(60)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
    result = {
        "minutes": minutes,
        "monitor": monitor,
        "threads": threads,
        "viewport": list(viewport),
        "client": client,
        "browsers_niced": nice if client == "browser" else None,
        "phases": phases,
        "samples": samples,
        "rss_mb_min": min(s["rss_mb"] for s in samples),
        "rss_mb_max": max(s["rss_mb"] for s in samples),
        "machine": f"{os.cpu_count()} cores",
        "date": time.strftime("%Y-%m-%d"),
    }
    (out / "dashboard.json").write_text(json.dumps(result, indent=1))
    return result


__all__ = ["run"]
