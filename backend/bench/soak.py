"""``patchmon bench soak``: a real ``patchmon serve`` worked hard for ``--minutes``, crashed on
purpose, and every session it ran accounted for at the end.

What it does (one data folder, the simulated cell at 30 Hz, the shipped PATCH monitor):

- sessions back to back: an operator client injects a disturbance every ``inject_every_s``
  (C1–C4 and the rack, on both arms, in turn), which ends the running episode and starts the
  next; it approves the human interventions the router asks for after ``approve_after_s``
  (every ``deny_every``-th one it denies instead);
- two browser-less clients: that operator (``GET /api/live`` twice a second, plus the injects
  and decisions) and a viewer account that reads what an operator reviewing the past would (the
  session list, the newest sessions' events and timelines, a recorded frame) and watches the
  live 3D view over viser's websocket through the ``/view`` proxy;
- every ``kill_every_s`` the server's process group gets ``SIGKILL`` right after the operator
  read the newest tick's session time, and the server is started again on the same data folder
  (the clients log in again when their login is gone);
- every ``sample_s``: the server's resident memory, open file descriptors and CPU, the database's
  size (with its WAL) and the recordings' count and bytes.

At the end the server is stopped cleanly and the data folder is audited (:func:`audit`): no
session left ``running``; every session the clients saw is in the database; each killed
session is ``ended_abnormally`` and its recording reads back (after the restart's recovery)
up to within ``loss_bound_s`` of the newest tick the operator saw before the kill; every other
recording reads back whole (or was pruned by retention, which the database says); every
decision the operator made is in the database with that status, and every injection is in
the audit log. Any HTTP 5xx a client got is counted. It prints a table and writes
``OUT/soak.json``.
"""

from __future__ import annotations

import json
import os
import sqlite3
import statistics
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import httpx

from backend.bench.served import Served, WireClient, cookie_header, open_files, proc_sample
from backend.data.store import TRANSITIONS
from patchmon.errors import ConfigError

SCENARIOS = (("C4", "left"), ("C1", "right"), ("C2", "left"), ("C3", "right"), ("rack", None))
"""The disturbances injected, in turn (scenario, target arm)."""
PRUNED_MARKS = ("recording_pruned", "pruned")
"""A session whose recording retention deleted says so in one of these (column or outcome)."""


@dataclass
class SoakConfig:
    minutes: float = 60.0
    kill_every_s: float = 360.0
    inject_every_s: float = 45.0
    approve_after_s: float = 2.0
    deny_every: int = 4
    sample_s: float = 10.0
    loss_bound_s: float = 0.6
    """Recording lost at a kill, at most: the writer's 0.5 s flush bound plus two ticks."""
    monitor: str = "patch"
    threads: int = 1
    settings: dict[str, str] = field(default_factory=dict)
    """Extra server settings (``PATCHMON_*``), e.g. a retention limit."""

    def check(self) -> None:
        if not 0 < self.minutes <= 24 * 60:
            raise ConfigError(f"--minutes must be in (0, 1440], got {self.minutes}")
        for name in ("kill_every_s", "inject_every_s", "sample_s"):
            if getattr(self, name) < 5:
                raise ConfigError(f"{name} must be at least 5 s, got {getattr(self, name)}")


@dataclass
class _Kill:
    at_s: float
    session_id: int | None
    t_seen: float | None
    seq_seen: int | None
    trigger_seen: dict | None
    restart_s: float = 0.0


class _Log:
    """What the clients did and saw (shared between their threads and the main loop)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.sessions_seen: set[int] = set()
        self.injects: list[dict] = []
        self.decisions: dict[int, str] = {}
        self.errors_5xx: list[str] = []
        self.errors_other: list[str] = []
        self.requests = 0
        self.last_status: dict | None = None
        self.view_messages = 0
        self.view_bytes = 0
        self.view_connects = 0
        self.reads = 0

    def note(self, r: httpx.Response) -> None:
        with self.lock:
            self.requests += 1
            if r.status_code >= 500:
                self.errors_5xx.append(f"{r.request.method} {r.request.url.path} → {r.status_code}")


class _Client(threading.Thread):
    """A logged-in client that survives server restarts (it logs in again on 401 or a dropped
    connection and waits while the server is down)."""

    def __init__(self, served: Served, log: _Log, login: Callable[[], httpx.Client]) -> None:
        super().__init__(daemon=True)
        self.served, self.log, self._login = served, log, login
        self.api: httpx.Client | None = None
        self.stop = threading.Event()

    def call(self, method: str, path: str, **kw) -> httpx.Response | None:
        for _ in range(2):
            try:
                if self.api is None:
                    self.api = self._login()
                r = self.api.request(method, path, **kw)
            except httpx.HTTPError:
                self.api = None  # the server is down or restarting: try again later
                return None
            if r.status_code == 401:
                self.api = None
                continue
            self.log.note(r)
            return r
        return None

    def run(self) -> None:
        while not self.stop.is_set():
            try:
                self.step()
            except Exception as exc:  # noqa: BLE001 — a client's bug is a finding, not a crash
                with self.log.lock:
                    self.log.errors_other.append(f"{type(self).__name__}: {exc!r}")
                self.stop.wait(1.0)

    def step(self) -> None:  # pragma: no cover - overridden
        raise NotImplementedError


class _Operator(_Client):
    """Reads the live status, injects on schedule, decides pending interventions."""

    def __init__(self, served: Served, log: _Log, cfg: SoakConfig) -> None:
        super().__init__(served, log, served.login)
        self.cfg = cfg
        self.next_inject = time.monotonic() + cfg.inject_every_s
        self.n_inject = 0
        self.first_seen: dict[int, float] = {}
        self.n_decided = 0

    def status(self) -> dict | None:
        r = self.call("GET", "/api/live")
        if r is None or r.status_code != 200:
            return None
        st = r.json()
        with self.log.lock:
            self.log.last_status = st
            if st.get("session_id") is not None:
                self.log.sessions_seen.add(int(st["session_id"]))
        return st

    def step(self) -> None:
        st = self.status()
        now = time.monotonic()
        if st is not None:
            for p in st.get("pending") or []:
                iid = int(p["id"])
                self.first_seen.setdefault(iid, now)
                waited = now - self.first_seen[iid]
                if iid in self.log.decisions or waited < self.cfg.approve_after_s:
                    continue
                self.n_decided += 1
                deny = self.cfg.deny_every > 0 and self.n_decided % self.cfg.deny_every == 0
                verb = "deny" if deny else "approve"
                r = self.call("POST", f"/api/interventions/{iid}/{verb}")
                if r is not None and r.status_code == 200:
                    with self.log.lock:
                        self.log.decisions[iid] = r.json()["status"]
            if now >= self.next_inject and st.get("running"):
                scenario, arm = SCENARIOS[self.n_inject % len(SCENARIOS)]
                r = self.call("POST", "/api/live/inject", json={"scenario": scenario, "arm": arm})
                if r is not None and r.status_code == 200:
                    self.n_inject += 1
                    with self.log.lock:
                        self.log.injects.append({"scenario": scenario, "arm": arm})
                self.next_inject = now + self.cfg.inject_every_s
        self.stop.wait(0.5)


class _Viewer(_Client):
    """A viewer reviewing the past (sessions, events, timeline, a frame) and watching the live
    3D view over viser's websocket."""

    def __init__(self, served: Served, log: _Log, username: str, password: str) -> None:
        super().__init__(served, log, lambda: served.login(username, password))
        self.wire: WireClient | None = None
        self.counted = (0, 0)

    def _watch(self) -> None:
        w = self.wire
        if w is not None and not w.closed.is_set():
            return
        if w is not None:
            with self.log.lock:
                self.log.view_messages += w.messages - self.counted[0]
                self.log.view_bytes += w.bytes - self.counted[1]
            w.close()
            self.wire = None
        if self.api is None:
            return
        try:
            url = f"ws://127.0.0.1:{self.served.port}/view"
            self.wire = WireClient(url, cookie_header(self.api))
        except Exception:  # noqa: BLE001 — the server is restarting: the next step tries again
            return
        self.counted = (0, 0)
        with self.log.lock:
            self.log.view_connects += 1

    def tally(self) -> None:
        w = self.wire
        if w is not None:
            with self.log.lock:
                self.log.view_messages += w.messages - self.counted[0]
                self.log.view_bytes += w.bytes - self.counted[1]
            self.counted = (w.messages, w.bytes)

    def step(self) -> None:
        r = self.call("GET", "/api/sessions", params={"limit": 5})
        self._watch()
        self.tally()
        if r is not None and r.status_code == 200:
            for s in r.json():
                with self.log.lock:
                    self.log.sessions_seen.add(int(s["id"]))
            ended = [s for s in r.json() if s["status"] != "running" and s.get("recording")]
            if ended:
                sid = ended[0]["id"]
                for path in (f"/api/sessions/{sid}/events", f"/api/sessions/{sid}/timeline"):
                    self.call("GET", path)
                self.call("GET", f"/api/sessions/{sid}/frame", params={"t": 1.0, "layers": "P"})
                with self.log.lock:
                    self.log.reads += 1
        self.stop.wait(2.0)

    def close(self) -> None:
        self.tally()
        if self.wire is not None:
            self.wire.close()


def _dir_bytes(folder: Path, pattern: str) -> tuple[int, int]:
    files = [p for p in folder.glob(pattern) if p.is_file()]
    return len(files), sum(p.stat().st_size for p in files)


def _db_bytes(data: Path) -> int:
    return sum(p.stat().st_size for p in data.glob("patchmon.db*") if p.is_file())


def _last_frame_t(path: Path) -> tuple[int, float | None, str | None]:
    """(frames, newest frame t, damage) of a recording read back without images."""
    from patchmon.recording import RecordingReader

    reader = RecordingReader(path)
    n, last = 0, None
    for rf in reader.frames(images=False):
        n += 1
        last = float(rf.frame.t)
    return n, last, (str(reader.error) if reader.error is not None else None)


def audit(data: Path, log: _Log, kills: list[_Kill], loss_bound_s: float) -> dict[str, Any]:
    """Every session accounted for (see the module docstring); a dict of findings, with
    ``problems`` listing everything that does not hold."""
    problems: list[str] = []
    db = sqlite3.connect(f"file:{data / 'patchmon.db'}?mode=ro", uri=True)
    db.row_factory = sqlite3.Row
    sessions = {int(r["id"]): dict(r) for r in db.execute("SELECT * FROM sessions")}
    by_status: dict[str, int] = {}
    for s in sessions.values():
        by_status[s["status"]] = by_status.get(s["status"], 0) + 1
    if by_status.get("running"):
        problems.append(f"{by_status['running']} session(s) left running")
    unseen = sorted(log.sessions_seen - set(sessions))
    if unseen:
        problems.append(f"sessions the clients saw are not in the database: {unseen}")
    events = {sid: n for sid, n in db.execute("SELECT session_id, COUNT(*) FROM events GROUP BY 1")}
    triggers = {
        sid: n
        for sid, n in db.execute(
            "SELECT session_id, COUNT(*) FROM events WHERE kind = 'trigger' GROUP BY 1"
        )
    }
    killed = {k.session_id: k for k in kills if k.session_id is not None}
    losses: list[float] = []
    frames_total = 0
    pruned = 0
    unreadable: list[str] = []
    for sid, s in sorted(sessions.items()):
        outcome = json.loads(s.get("outcome") or "null") or {}
        k = killed.get(sid)
        if k is not None:  # what the restart kept, from the database (retention may prune it)
            kept = outcome.get("recovered") or {}
            if s["status"] != "ended_abnormally":
                problems.append(f"killed session {sid} is {s['status']}, not ended_abnormally")
            if not kept or "error" in kept:
                problems.append(
                    f"killed session {sid}: the restart did not recover its recording "
                    f"({kept.get('error', 'no outcome.recovered')})"
                )
            elif k.t_seen is not None:
                loss = max(0.0, k.t_seen - float(kept.get("t_end") or 0.0))
                losses.append(loss)
                if loss > loss_bound_s:
                    problems.append(
                        f"killed session {sid}: recording ends at t={kept.get('t_end')} s, the "
                        f"operator saw t={k.t_seen:.3f} s — {loss:.3f} s lost "
                        f"(bound {loss_bound_s} s)"
                    )
        rec = s.get("recording")
        if not rec:
            continue
        path = Path(rec) if Path(rec).is_absolute() else data / rec
        if not path.exists():
            if any(s.get(m) or outcome.get(m) for m in PRUNED_MARKS):
                pruned += 1
            else:
                problems.append(f"session {sid}: recording {rec} is missing")
            continue
        try:
            n, last, damage = _last_frame_t(path)
        except Exception as exc:  # noqa: BLE001 — an unreadable recording is a finding
            unreadable.append(f"session {sid}: {exc}")
            continue
        frames_total += n
        if damage:
            unreadable.append(f"session {sid}: {damage}")
        if k is None:
            continue
        kept_t = (outcome.get("recovered") or {}).get("t_end")
        if kept_t is not None and last is not None and abs(last - float(kept_t)) > 1e-6:
            problems.append(f"killed session {sid}: reads to t={last}, recovery said {kept_t}")
        if k.trigger_seen and not triggers.get(sid):
            problems.append(f"killed session {sid}: the trigger the operator saw is not stored")
    problems += unreadable
    stored = {int(r["id"]): r["status"] for r in db.execute("SELECT id, status FROM interventions")}
    left_open = [
        int(r["id"])
        for r in db.execute(
            "SELECT i.id FROM interventions i JOIN sessions s ON s.id = i.session_id "
            "WHERE s.status != 'running' AND i.status IN ('pending', 'approved')"
        )
    ]
    if left_open:
        problems.append(f"interventions left open in ended sessions: {left_open}")
    for iid, st in sorted(log.decisions.items()):  # what the decision may have become since
        if stored.get(iid) != st and stored.get(iid) not in TRANSITIONS.get(st, ()):
            problems.append(f"intervention {iid}: decided {st}, stored {stored.get(iid)}")
    q = "SELECT COUNT(*) FROM audit_log WHERE action = 'inject'"
    n_inject_audit = db.execute(q).fetchone()[0]
    if n_inject_audit < len(log.injects):
        problems.append(f"{len(log.injects)} injections made, {n_inject_audit} audited")
    if log.errors_5xx:
        problems.append(f"{len(log.errors_5xx)} HTTP 5xx answers: {log.errors_5xx[:5]}")
    db.close()
    return {
        "sessions": len(sessions),
        "by_status": by_status,
        "events": int(sum(events.values())),
        "triggers": int(sum(triggers.values())),
        "interventions": len(stored),
        "decided_by_client": len(log.decisions),
        "injects": len(log.injects),
        "recorded_frames": frames_total,
        "pruned_recordings": pruned,
        "kills": len(kills),
        "kill_loss_s": losses,
        "kill_loss_s_max": max(losses) if losses else None,
        "problems": problems,
    }


def run(cfg: SoakConfig, out: Path, echo: Callable[[str], None] = print) -> dict[str, Any]:
    """Run the soak (see the module docstring); returns what it writes to ``out/soak.json``."""
    cfg.check()
    out.mkdir(parents=True, exist_ok=True)
    data = Path(tempfile.mkdtemp(prefix="patchmon-soak-"))
    served = Served(
        data, out / "serve.log", monitor=cfg.monitor, threads=cfg.threads, settings=cfg.settings
    )
    log = _Log()
    kills: list[_Kill] = []
    samples: list[dict[str, Any]] = []
    lifetimes: list[dict[str, Any]] = []
    t0 = time.monotonic()
    end = t0 + 60.0 * cfg.minutes
    echo(f"soak: {cfg.minutes:g} min, data in {data}, log in {out / 'serve.log'}")
    first_start = served.start()
    admin = served.login()
    viewer_pw = "soak-viewer-" + os.urandom(6).hex()
    admin.post(
        "/api/users", json={"username": "viewer", "password": viewer_pw, "role": "viewer"}
    ).raise_for_status()
    op = _Operator(served, log, cfg)
    op.api = admin
    viewer = _Viewer(served, log, "viewer", viewer_pw)
    op.start()
    viewer.start()
    life = {"start_s": 0.0, "startup_s": first_start, "samples": []}
    next_kill = t0 + cfg.kill_every_s
    next_sample = t0
    try:
        while True:
            now = time.monotonic()
            if now >= end:
                break
            if now >= next_sample:
                cpu, rss = proc_sample(served.pid)
                n_rec, rec_bytes = _dir_bytes(data, "**/*.mcap")
                sample = {
                    "t_s": round(now - t0, 1),
                    "rss_mb": rss / 2**20,
                    "open_files": open_files(served.pid),
                    "cpu_s": cpu,
                    "db_mb": _db_bytes(data) / 2**20,
                    "recordings": n_rec,
                    "recordings_mb": rec_bytes / 2**20,
                    "sessions_seen": len(log.sessions_seen),
                    "loop_hz": (log.last_status or {}).get("loop_hz"),
                }
                samples.append(sample)
                life["samples"].append(sample)
                next_sample = now + cfg.sample_s
            if now >= next_kill and end - now > 60:
                st = op.status()  # the newest tick, read right before the kill
                served.kill()
                k = _Kill(
                    at_s=round(time.monotonic() - t0, 1),
                    session_id=(st or {}).get("session_id"),
                    t_seen=(st or {}).get("t"),
                    seq_seen=(st or {}).get("seq"),
                    trigger_seen=(st or {}).get("last_trigger")
                    if ((st or {}).get("last_trigger") or {}).get("session_id")
                    == (st or {}).get("session_id")
                    else None,
                )
                lifetimes.append(life)
                echo(f"  {k.at_s / 60:5.1f} min: kill -9 (session {k.session_id} at t={k.t_seen})")
                k.restart_s = served.start()
                kills.append(k)
                life = {"start_s": k.at_s, "startup_s": k.restart_s, "samples": []}
                next_kill = time.monotonic() + cfg.kill_every_s
                continue
            time.sleep(1.0)
    finally:
        op.stop.set()
        viewer.stop.set()
        op.join(30)
        viewer.join(30)
        viewer.close()
        lifetimes.append(life)
        code = served.stop(timeout_s=120)
    found = audit(data, log, kills, cfg.loss_bound_s)
    if code not in (0, None):
        found["problems"].append(f"the server's clean shutdown exited {code}")
    lives = []
    for lf in lifetimes:
        ss = lf["samples"]
        if len(ss) < 2:
            continue
        span_h = (ss[-1]["t_s"] - ss[0]["t_s"]) / 3600
        lives.append(
            {
                "start_min": round(lf["start_s"] / 60, 1),
                "startup_s": round(lf["startup_s"], 1),
                "minutes": round(span_h * 60, 1),
                "rss_mb_first": round(ss[0]["rss_mb"], 1),
                "rss_mb_last": round(ss[-1]["rss_mb"], 1),
                "rss_mb_max": round(max(s["rss_mb"] for s in ss), 1),
                "open_files_first": ss[0]["open_files"],
                "open_files_last": ss[-1]["open_files"],
                "open_files_max": max(s["open_files"] for s in ss),
            }
        )
    n_rec, rec_bytes = _dir_bytes(data, "**/*.mcap")
    result = {
        "config": asdict(cfg),
        "minutes_run": round((time.monotonic() - t0) / 60, 1),
        "machine": f"{os.cpu_count()} cores",
        "date": time.strftime("%Y-%m-%d"),
        "data_dir": str(data),
        "requests": log.requests,
        "http_5xx": len(log.errors_5xx),
        "client_errors": log.errors_other[:20],
        "viewer_reads": log.reads,
        "view_messages": log.view_messages,
        "view_mb": round(log.view_bytes / 2**20, 1),
        "view_connects": log.view_connects,
        "kills_detail": [asdict(k) for k in kills],
        "decisions": {str(k): v for k, v in sorted(log.decisions.items())},
        "lifetimes": lives,
        "db_mb_end": round(_db_bytes(data) / 2**20, 2),
        "recordings_end": n_rec,
        "recordings_mb_end": round(rec_bytes / 2**20, 1),
        "loop_hz_median": statistics.median(
            [s["loop_hz"] for s in samples if s.get("loop_hz")] or [0.0]
        ),
        **found,
        "samples": samples,
    }
    (out / "soak.json").write_text(json.dumps(result, indent=1, default=str))
    return result


__all__ = ["SoakConfig", "audit", "run"]
