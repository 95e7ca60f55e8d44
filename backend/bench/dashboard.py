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

With ``--cells N`` (:func:`run_cells`) it measures a fleet instead: the dashboard alone
(``--driver none``), N cell tokens issued by its admin (``POST /api/cells``) and N real
``patchmon agent`` processes with simulated cells (each its own data folder and the shipped
PATCH monitor). Once every agent is connected and running, for ``--minutes`` it samples each
cell's ``GET /api/cells/{name}`` (~4 Hz) and ``view.jpg`` (~2 Hz), and reports per cell:

- status age = how old the dashboard's copy of the agent's status is when an operator reads it
  (``link.age_s``: the dashboard's clock since that sync arrived), p50 / p95;
- frame → dashboard = the newest frame's wall time at the agent (``link.agent_link.
  frame_wall``) → the sync that carried it arriving at the dashboard (``link.last_seen``; same
  machine, same clock), per distinct sync, p50 / p95;
- sync rate = distinct ``link.last_seen`` values per second (a lower bound above the sample
  rate);
- view-frame rate = distinct frames per second, and their age when first read = the bench's
  clock − the frame's wall time at the agent (``X-Frame-Wall``; same machine, same clock), or,
  where the dashboard gives only the frame's session time (``X-Frame-Time``), estimated from
  the newest status (``view_age_estimated``), p50 / p95;
- the approval round trip = an operator's ``POST /api/interventions/{id}/approve`` → its
  answer, which returns once the agent acked the decision: a C4 on the right arm is injected
  through the relay (``POST /api/cells/{name}/inject``) again and again, each request it
  raises approved as soon as it is seen;
- CPU (% of one core) and resident memory of the dashboard and of each agent, every 5 s.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import json
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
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


# --------------------------------------------------------------------------- a fleet

AGENT_UP_S = 600.0
"""For every agent to import torch, MuJoCo and the PATCH checkpoint, sync and run a session."""
APPROVE_SEEDS = (9, 7, 8)
"""The injected C4 episodes' seeds, in turn (seed 9 triggers at t = 4.1 s; tests/browser)."""
INJECT_EVERY_S = 45.0
"""A cell whose injected episode asked no person within this long gets the next one."""


class _Agent:
    """One ``patchmon agent`` subprocess with a simulated cell: its own process group, data
    folder, token file and log; killed with its group at the benchmark's exit."""

    def __init__(self, name: str, token: str, base: str, folder: Path, logs: Path, *,
                 monitor: str, threads: int) -> None:  # fmt: skip
        self.name = name
        self.data = folder / name
        self.data.mkdir(parents=True, exist_ok=True)
        token_file = self.data / "cell.token"
        token_file.write_text(token + "\n")
        token_file.chmod(0o600)
        self.log = logs / f"agent-{name}.log"
        cmd = [sys.executable, "-c", "from backend.cli import main; main()", "agent"]
        cmd += ["--dashboard", base, "--name", name, "--token-file", str(token_file)]
        cmd += ["--driver", "sim", "--data-dir", str(self.data), "--monitor", monitor]
        cmd += ["--threads", str(threads)]
        env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
        env.pop("PATCHMON_DATA_DIR", None)
        with self.log.open("ab") as fh:
            self.proc = subprocess.Popen(
                cmd, env=env, stdin=subprocess.DEVNULL, stdout=fh, stderr=subprocess.STDOUT,
                start_new_session=True,
            )  # fmt: skip

    def stop(self) -> None:
        """SIGTERM (the agent ends its session and flushes), SIGKILL after 30 s."""
        if self.proc.poll() is not None:
            return
        with contextlib.suppress(ProcessLookupError):
            os.killpg(self.proc.pid, signal.SIGTERM)
        try:
            self.proc.wait(30)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait(30)


class _CellProbe:
    """What the benchmark sees of one cell through the dashboard (see :func:`run_cells`)."""

    def __init__(self, name: str) -> None:
        self.name = name
        self.status_age: list[float] = []
        self.syncs: set[str] = set()
        self.frame_to_dash: list[float] = []
        self.frames: dict[float, float] = {}  # frame wall time -> its age when first read
        self.approvals: list[float] = []
        self.injected = 0
        self.errors: list[str] = []
        self.status: dict[str, Any] = {}
        self.estimated = False

    def sample_status(self, api) -> None:
        r = api.get(f"/api/cells/{self.name}")
        if r.status_code != 200:
            self.errors.append(f"GET /api/cells/{self.name}: {r.status_code}")
            return
        self.status = r.json()
        link = self.status.get("link") or {}
        if isinstance(link.get("age_s"), (int, float)):
            self.status_age.append(float(link["age_s"]))
        seen = link.get("last_seen")
        if seen and str(seen) not in self.syncs:
            self.syncs.add(str(seen))
            wall = (link.get("agent_link") or {}).get("frame_wall")
            if isinstance(wall, (int, float)):
                got = dt.datetime.fromisoformat(str(seen)).timestamp()
                self.frame_to_dash.append(max(0.0, got - float(wall)))

    def sample_view(self, api) -> None:
        r = api.get(f"/api/cells/{self.name}/view.jpg")
        now = time.time()
        if r.status_code != 200:
            return
        wall, t = r.headers.get("X-Frame-Wall"), r.headers.get("X-Frame-Time")
        key = wall if wall is not None else t
        if key is None or key in self.frames:
            return
        if wall is not None:
            self.frames[key] = now - float(wall)
            return
        # no wall time: estimated from the newest status (its session time past the frame's,
        # at the cell's real-time ratio, plus the status's age at the dashboard)
        st = self.status
        ratio = st.get("realtime_ratio") or 1.0
        if isinstance(st.get("t"), (int, float)) and t is not None:
            age = (float(st["t"]) - float(t)) / max(float(ratio), 0.01)
            self.frames[key] = max(0.0, age) + float((st.get("link") or {}).get("age_s") or 0.0)
            self.estimated = True

    def report(self, seconds: float) -> dict[str, Any]:
        ages = list(self.frames.values())
        ms = [1e3 * x for x in self.approvals]
        return {
            "cell": self.name,
            "status_age_s_p50": _pct(self.status_age, 0.5),
            "status_age_s_p95": _pct(self.status_age, 0.95),
            "status_samples": len(self.status_age),
            "frame_to_dashboard_s_p50": _pct(self.frame_to_dash, 0.5),
            "frame_to_dashboard_s_p95": _pct(self.frame_to_dash, 0.95),
            "sync_hz": len(self.syncs) / seconds,
            "view_hz": len(ages) / seconds,
            "view_age_s_p50": _pct(ages, 0.5),
            "view_age_s_p95": _pct(ages, 0.95),
            "view_age_estimated": self.estimated,
            "approvals": len(ms),
            "approve_ms_p50": _pct(ms, 0.5),
            "approve_ms_max": max(ms) if ms else None,
            "approve_ms": [round(x, 1) for x in ms],
            "injected": self.injected,
            "errors": self.errors[:20],
        }


def _approver(api, probes: dict[str, _CellProbe], stop: threading.Event) -> None:
    """Inject C4 on the right arm of each cell through the relay, and approve each request a
    cell raises as soon as it is seen, timing the approve call (it returns on the agent's ack)."""
    session_cell: dict[int, str] = {}
    tried: set[int] = set()
    next_inject = dict.fromkeys(probes, 0.0)
    seeds = dict.fromkeys(probes, 0)
    while not stop.wait(0.25):
        now = time.monotonic()
        for name, probe in probes.items():
            if now < next_inject[name]:
                continue
            seed = APPROVE_SEEDS[seeds[name] % len(APPROVE_SEEDS)]
            seeds[name] += 1
            r = api.post(
                f"/api/cells/{name}/inject", json={"scenario": "C4", "arm": "right", "seed": seed}
            )
            if r.status_code == 200:
                probe.injected += 1
            else:
                probe.errors.append(f"inject: {r.status_code} {r.text[:200]}")
            next_inject[name] = now + INJECT_EVERY_S
        rows = api.get("/api/interventions", params={"status": "pending"})
        if rows.status_code != 200:
            continue
        for iv in rows.json():
            sid = iv["session_id"]
            if sid not in session_cell:
                run = api.get(f"/api/sessions/{sid}")
                session_cell[sid] = run.json().get("cell", "") if run.status_code == 200 else ""
            probe = probes.get(session_cell[sid])
            if probe is None or iv["id"] in tried:
                continue
            tried.add(iv["id"])
            t0 = time.monotonic()
            r = api.post(f"/api/interventions/{iv['id']}/approve")
            dt = time.monotonic() - t0
            if r.status_code == 200:
                probe.approvals.append(dt)
                next_inject[probe.name] = time.monotonic() + 10.0  # the arm resumes first
            else:
                probe.errors.append(f"approve {iv['id']}: {r.status_code} {r.text[:200]}")


def run_cells(
    *,
    cells: int,
    minutes: float = 2.0,
    out: Path,
    monitor: str = "patch",
    threads: int = 1,
    dashboard_args: tuple[str, ...] = ("--driver", "none"),
    echo=print,
) -> dict[str, Any]:
    """The fleet benchmark (see the module docstring); returns what it writes.
    ``dashboard_args``: the dashboard's ``serve`` options (a cell of its own is stopped)."""
    if cells < 1 or minutes <= 0:
        raise ConfigError("--cells must be ≥ 1 and --minutes > 0")
    out.mkdir(parents=True, exist_ok=True)
    data = Path(tempfile.mkdtemp(prefix="patchmon-bench-fleet-"))
    (data / "dashboard").mkdir()
    served = Served(data / "dashboard", out / "serve.log", monitor="none", threads=threads,
                    args=dashboard_args)  # fmt: skip
    agents: list[_Agent] = []
    probes: dict[str, _CellProbe] = {}
    samples: list[dict[str, Any]] = []
    stop = threading.Event()
    try:
        served.start()
        admin = served.login()
        if admin.get("/api/live").status_code == 200:  # a dashboard with a cell of its own
            admin.post("/api/live/stop")
        for i in range(1, cells + 1):
            name = f"cell-{i}"
            r = admin.post("/api/cells", json={"name": name})
            if r.status_code not in (200, 201):
                raise ConfigError(f"issuing {name}'s token failed: {r.status_code} {r.text}")
            agents.append(_Agent(name, r.json()["token"], served.base, data, out,
                                 monitor=monitor, threads=threads))  # fmt: skip
            probes[name] = _CellProbe(name)
        echo(f"started the dashboard and {cells} agent(s); waiting for every cell to run")
        t0 = time.monotonic()
        while True:
            rows = {c["name"]: c for c in admin.get("/api/cells").json()}
            up = [n for n in probes if rows.get(n, {}).get("state") == "running"]
            if len(up) == len(probes):
                break
            dead = [a.name for a in agents if a.proc.poll() is not None]
            if dead or time.monotonic() - t0 > AGENT_UP_S:
                why = f"agent(s) {dead} exited" if dead else f"not running after {AGENT_UP_S:.0f} s"
                raise ConfigError(f"the fleet did not come up ({why}); see the logs in {data}")
            time.sleep(1.0)
        echo(f"every cell runs after {time.monotonic() - t0:.0f} s; measuring {minutes:g} min")
        approver = threading.Thread(
            target=_approver, args=(served.login(), probes, stop), daemon=True
        )
        approver.start()
        pids = {"dashboard": served.pid, **{a.name: a.proc.pid for a in agents}}
        last = {k: (proc_sample(pid)[0], time.monotonic()) for k, pid in pids.items()}
        start = time.monotonic()
        next_proc = start + 5.0
        k = 0
        while time.monotonic() - start < 60.0 * minutes:
            time.sleep(0.25)
            k += 1
            for probe in probes.values():
                probe.sample_status(admin)
                if k % 2 == 0:
                    probe.sample_view(admin)
            now = time.monotonic()
            if now >= next_proc:
                next_proc = now + 5.0
                row: dict[str, Any] = {"t": now - start}
                for key, pid in pids.items():
                    try:
                        cpu, rss = proc_sample(pid)
                    except OSError:  # it exited: said once, its samples stop
                        if key in probes and not any("exited" in e for e in probes[key].errors):
                            probes[key].errors.append(f"the agent exited; see {out}")
                        continue
                    row[key] = {
                        "cpu_pct": 100.0 * (cpu - last[key][0]) / (now - last[key][1]),
                        "rss_mb": rss / 2**20,
                    }
                    last[key] = (cpu, now)
                samples.append(row)
        seconds = time.monotonic() - start
        stop.set()
        approver.join(30)
    finally:
        stop.set()
        for a in agents:
            a.stop()
        served.stop()

    def proc_report(key: str) -> dict[str, Any]:
        rows = [s[key] for s in samples if key in s]
        return {
            "cpu_pct_mean": statistics.fmean(r["cpu_pct"] for r in rows) if rows else None,
            "rss_mb_max": max((r["rss_mb"] for r in rows), default=None),
        }

    result = {
        "cells": cells,
        "minutes": minutes,
        "monitor": monitor,
        "threads": threads,
        "seconds": round(seconds, 1),
        "dashboard": proc_report("dashboard"),
        "per_cell": [{**p.report(seconds), **proc_report(n)} for n, p in probes.items()],
        "samples": samples,
        "machine": f"{os.cpu_count()} cores",
        "date": time.strftime("%Y-%m-%d"),
    }
    (out / "dashboard.json").write_text(json.dumps(result, indent=1))
    return result


__all__ = ["run", "run_cells"]
