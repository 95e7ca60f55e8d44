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
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

from backend.bench.chromium import CHROMIUM_ARGS, chromium_executable
from backend.bench.served import Served, WireClient, cookie_header, proc_sample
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
    served = Served(data, out / "serve.log", monitor=monitor, threads=threads)
    base, port = served.base, served.port
    phases: list[dict[str, Any]] = []
    samples: list[dict[str, float]] = []
    try:
        served.start()
        proc = served.proc
        api = served.login()
        cookies = [
            {"name": k, "value": v, "domain": "127.0.0.1", "path": "/"}
            for k, v in api.cookies.items()
        ]
        phase_s = 60.0 * minutes / len(clients)
        cpu0, _ = proc_sample(proc.pid)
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
                        w = WireClient(f"ws://127.0.0.1:{port}/view", cookie_header(api))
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
                    cpu, rss = proc_sample(proc.pid)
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
        served.stop()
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
