"""The cell agent: a whole cell on its robot PC, linked to a dashboard (``patchmon agent``).

The agent runs the cell through an unchanged :class:`~backend.runtime.live.LiveService` — the
executor, monitor, router and recording — with its own store (the cell's durable truth) and
its recordings under its data dir. Every safety decision stays here. A link thread talks to
the dashboard (:mod:`backend.runtime.fleet_wire`):

- ``POST SYNC_PATH`` at most ``sync_hz`` a second: the status (with ``link``), a view frame
  (the top camera as JPEG, at most ``view_hz``), the rows the dashboard's cursor says it lacks
  (:func:`outbox`) and the acks of the decisions applied since the last sync. The first sync
  after a (re)connect carries no rows: the agent does not know the cursor yet.
- ``GET DECISIONS_PATH`` kept open as a long poll in its own thread, so an operator's approval
  reaches the arm in well under a second (the sync's answer carries the decisions too).

Each decision is applied on the LiveService once per uid (the uids applied are kept in
``data_dir/agent_decisions.json`` across restarts) and acked in the next sync, ok or with the
error. A failed exchange (refused, a timeout, HTTP 5xx, a malformed answer) is logged as one
line and retried after an exponential backoff with full jitter (:class:`Backoff`); 401 / 403
(a wrong or revoked token) retry at ``backoff_max_s``, since an admin may rotate the token.

While the link is down the cell goes on: sessions run and record, and an arm that needs a human
stays held in ``human_int``, because only an operator's decision approves it — an agent refuses
``approve_after_s`` (a cell that approves by itself) outright. ``data_dir/agent_status.json``
(the LiveService's status with ``link`` and ``agent``) is replaced about once a second, so a
supervisor sees the cell with the dashboard down.
"""

from __future__ import annotations

import base64
import contextlib
import datetime as dt
import json
import logging
import math
import os
import random
import re
import secrets
import socket
import threading
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

from pydantic import ValidationError

from backend.runtime.fleet_wire import (
    CELL_NAME_RE,
    DECISIONS_PATH,
    DECISIONS_WAIT_MAX_S,
    MAX_EVENTS,
    MAX_ROWS,
    SYNC_PATH,
    VIEW_MAX_BYTES,
    Ack,
    AgentInfo,
    Cursor,
    Decision,
    DecisionsResponse,
    EventRow,
    InterventionRow,
    SessionRow,
    SyncRequest,
    SyncResponse,
    ViewFrame,
)
from patchmon.clock import SYSTEM_CLOCK, Clock
from patchmon.errors import ConfigError, PatchmonError

log = logging.getLogger(__name__)

STATUS_FILE = "agent_status.json"
DECISIONS_FILE = "agent_decisions.json"
STATUS_EVERY_S = 1.0
"""How often ``agent_status.json`` is replaced."""
POLL_WAIT_S = 20.0
"""The long poll's ``wait_s``."""
KEEP_UIDS = 2000
"""Applied decision uids remembered (the newest)."""
MAX_WAIT_S = 3600.0


def _iso(t: float) -> str:
    return dt.datetime.fromtimestamp(t, dt.UTC).isoformat().replace("+00:00", "Z")


def _version() -> str:
    try:
        from importlib.metadata import version

        return version("patchmon")[:64]
    except Exception:  # an uninstalled checkout
        return ""


def plain(value: Any) -> Any:
    """``value`` in JSON's types: numpy scalars and arrays as numbers and lists, a NaN or an
    infinity as None, anything else unknown as its str."""
    if value is None or isinstance(value, bool | str):
        return value
    if isinstance(value, int):
        return int(value)
    if isinstance(value, float):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, dict):
        return {str(k): plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple | set | frozenset):
        return [plain(v) for v in value]
    if hasattr(value, "tolist"):  # numpy
        return plain(value.tolist())
    return str(value)


# --------------------------------------------------------------------------- configuration


@dataclass
class AgentConfig:
    """How the agent reaches its dashboard (``patchmon agent``'s options).

    ``dashboard``: the dashboard's base URL (http or https); ``token``: the cell's token
    (``patchmon admin cell add NAME``); ``name``: the cell's name there; ``verify``: https
    certificates are checked (True), against a private CA's bundle (a path), or not (False:
    tests only)."""

    dashboard: str
    token: str = field(repr=False)
    name: str
    sync_hz: float = 2.0
    view_hz: float = 1.0
    backoff_min_s: float = 0.5
    backoff_max_s: float = 30.0
    timeout_s: float = 5.0
    verify: bool | str | Path = True

    def __post_init__(self) -> None:
        self.dashboard = check_dashboard_url(self.dashboard)
        if not isinstance(self.name, str) or not re.match(CELL_NAME_RE, self.name):
            raise ConfigError(
                f"cell name {self.name!r} is not valid: lowercase letters, digits, '-' and '_', "
                "at most 64, starting with a letter or digit"
            )
        if not isinstance(self.token, str) or not self.token.strip():
            raise ConfigError(
                "the cell's token is empty (--token-file FILE or PATCHMON_AGENT_TOKEN; "
                "`patchmon admin cell add NAME` issues one)"
            )
        self.token = self.token.strip()
        if any(c.isspace() for c in self.token) or not self.token.isascii():
            raise ConfigError(
                "the cell's token holds spaces or non-ASCII characters; copy it again"
            )
        for what, v, lo, hi in (
            ("sync_hz", self.sync_hz, 0.01, 50.0),
            ("view_hz", self.view_hz, 0.0, 30.0),
            ("backoff_min_s", self.backoff_min_s, 0.01, MAX_WAIT_S),
            ("backoff_max_s", self.backoff_max_s, 0.01, MAX_WAIT_S),
            ("timeout_s", self.timeout_s, 0.1, 600.0),
        ):
            if not (isinstance(v, int | float) and lo <= v <= hi):
                raise ConfigError(f"{what} must be in [{lo}, {hi}], got {v!r}")
        if self.backoff_max_s < self.backoff_min_s:
            raise ConfigError(
                f"backoff_max_s ({self.backoff_max_s}) is below backoff_min_s "
                f"({self.backoff_min_s})"
            )
        if isinstance(self.verify, str | Path) and not isinstance(self.verify, bool):
            path = Path(self.verify)
            if not path.is_file():
                raise ConfigError(f"the CA certificate {path} does not exist (--ca-cert)")
            self.verify = str(path)


def check_dashboard_url(url: str) -> str:
    """The dashboard's base URL, without a trailing slash; a ConfigError if it is not an
    http(s) URL with a host."""
    try:
        parts = urlsplit(str(url).strip())
        port = parts.port  # a bad port raises
    except ValueError as exc:
        raise ConfigError(f"dashboard URL {url!r} is malformed: {exc}") from None
    if parts.scheme not in ("http", "https") or not parts.hostname:
        raise ConfigError(
            f"dashboard URL {url!r} is not an http(s) URL with a host "
            "(e.g. https://dashboard.lab:8000)"
        )
    if parts.query or parts.fragment or parts.username or parts.password:
        raise ConfigError(
            f"dashboard URL {url!r} must not carry a query, fragment or credentials "
            "(the token goes in --token-file)"
        )
    del port
    return str(url).strip().rstrip("/")


# --------------------------------------------------------------------------- backoff


class Backoff:
    """Exponential backoff with full jitter: after the n-th failure in a row the wait is drawn
    uniformly from ``[min_s, min(max_s, min_s · 2ⁿ⁻¹)]``; :meth:`reset` after a success."""

    def __init__(self, min_s: float, max_s: float, rng: random.Random | None = None) -> None:
        self.min_s, self.max_s = float(min_s), float(max_s)
        self.rng = rng or random.Random()
        self.failures = 0

    def cap(self) -> float:
        """The longest wait after the failures so far."""
        n = max(0, self.failures - 1)
        return min(self.max_s, self.min_s * 2.0 ** min(n, 64))

    def next(self) -> float:
        """One more failure: the wait before the next try."""
        self.failures += 1
        return self.rng.uniform(self.min_s, self.cap())

    def reset(self) -> None:
        self.failures = 0


# --------------------------------------------------------------------------- the outbox


def outbox(
    store, cursor: Cursor, running: int | None, moved: tuple[int, ...] = ()
) -> tuple[list[SessionRow], list[InterventionRow], list[EventRow]]:
    """What one sync uploads for the dashboard's ``cursor`` (``running``: the session running
    now; ``moved``: sessions whose recording moved since they were sent): sessions after
    ``cursor.sessions``, those it has as running, the running one and the moved ones;
    interventions after ``cursor.interventions``, those it has open and the running session's;
    events after ``cursor.events``, ascending. Interventions and events stop before the first
    whose session the dashboard neither has nor gets in this sync (it would skip them, and the
    next cursor would pass them)."""
    named = [*cursor.open_sessions, running, *moved]
    sessions = [
        SessionRow.model_validate(plain(r))
        for r in store.outbox_sessions(after=cursor.sessions, ids=named, limit=MAX_ROWS)
    ]
    known = {s.origin_id for s in sessions}

    def has(sid: int) -> bool:
        return sid <= cursor.sessions or sid in known

    ivs = []
    for r in store.outbox_interventions(
        after=cursor.interventions,
        ids=cursor.open_interventions,
        session_id=running,
        limit=MAX_ROWS,
    ):
        if not has(r["session_origin_id"]):
            if r["origin_id"] > cursor.interventions:
                break
            continue
        ivs.append(InterventionRow.model_validate(plain(r)))
    events = []
    for r in store.outbox_events(after=cursor.events, limit=MAX_EVENTS):
        if not has(r["session_origin_id"]):
            break
        events.append(EventRow.model_validate(plain(r)))
    return sessions, ivs, events


def encode_view(top, max_bytes: int = VIEW_MAX_BYTES, quality: int = 80) -> tuple[bytes, int, int]:
    """The top camera's image ``(H, W, 3)`` uint8 RGB as JPEG of at most ``max_bytes``
    (downscaled until it fits); ``(jpeg, width, height)``."""
    import cv2
    import numpy as np

    img = np.ascontiguousarray(np.asarray(top)[..., ::-1])  # RGB -> BGR
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise ValueError(f"the top image is not (H, W, 3) uint8: {img.shape} {img.dtype}")
    while True:
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
        if not ok:
            raise ValueError("OpenCV could not encode the top image as JPEG")
        data = buf.tobytes()
        h, w = img.shape[:2]
        if len(data) <= max_bytes or min(h, w) <= 16:
            if len(data) > max_bytes:
                raise ValueError(f"the view frame does not fit {max_bytes} bytes")
            return data, w, h
        img = cv2.resize(img, (max(8, int(w * 0.7)), max(8, int(h * 0.7))), cv2.INTER_AREA)


# --------------------------------------------------------------------------- decisions


class DecisionLog:
    """The decision uids applied, each with its ack, kept in ``path`` (JSON, atomic replace):
    a decision is applied at most once, even across an agent restart; the acks not yet
    delivered are sent with the next sync."""

    def __init__(self, path: Path | None) -> None:
        self.path = path
        self._lock = threading.Lock()
        self._done: OrderedDict[str, dict[str, Any]] = OrderedDict()
        self._unsent: list[str] = []
        if path is not None and path.is_file():
            try:
                raw = json.loads(path.read_text())
                for uid, entry in raw.get("applied", {}).items():
                    self._done[str(uid)] = dict(entry)
                self._unsent = [u for u in raw.get("unsent", []) if u in self._done]
            except (OSError, ValueError, AttributeError) as exc:
                log.warning("%s cannot be read (%s); starting a new decision log", path, exc)

    def seen(self, uid: str) -> bool:
        with self._lock:
            return uid in self._done

    def add(self, ack: Ack) -> None:
        with self._lock:
            self._done[ack.decision] = ack.model_dump()
            self._unsent.append(ack.decision)
            while len(self._done) > KEEP_UIDS:
                old, _ = self._done.popitem(last=False)
                if old in self._unsent:
                    self._unsent.remove(old)
            self._save()

    def unsent(self, limit: int = MAX_ROWS) -> list[Ack]:
        with self._lock:
            return [Ack.model_validate(self._done[u]) for u in self._unsent[:limit]]

    def sent(self, uids: list[str]) -> None:
        if not uids:
            return
        with self._lock:
            gone = set(uids)
            self._unsent = [u for u in self._unsent if u not in gone]
            self._save()

    def _save(self) -> None:
        if self.path is None:
            return
        tmp = self.path.with_name(self.path.name + ".tmp")
        tmp.write_text(json.dumps({"applied": self._done, "unsent": self._unsent}))
        os.replace(tmp, self.path)


class LinkError(Exception):
    """One failed exchange with the dashboard (``auth``: the token was refused)."""

    def __init__(self, message: str, *, auth: bool = False) -> None:
        super().__init__(message)
        self.auth = auth


# --------------------------------------------------------------------------- the agent


class Agent:
    """See the module docstring. ``live``: the cell's LiveService (its ``store`` is the
    agent's own); ``store``: that store; ``clock``: the link's pacing, backoff and status file;
    ``http``: an ``httpx.Client`` to use (None: one per thread from ``config``); ``rng``: the
    backoff's jitter (seeded in tests)."""

    def __init__(
        self,
        live,
        store,
        config: AgentConfig,
        *,
        clock: Clock = SYSTEM_CLOCK,
        http=None,
        rng: random.Random | None = None,
    ) -> None:
        if live.config.approve_after_s is not None:
            raise ConfigError(
                "a cell agent never approves by itself (approve_after_s is set): an arm that "
                "needs a human stays held until an operator decides, even with the dashboard "
                "down"
            )
        self.live = live
        self.store = store
        self.config = config
        self.clock = clock
        self._http = http
        self.backoff = Backoff(config.backoff_min_s, config.backoff_max_s, rng)
        data = Path(live.data_dir)
        data.mkdir(parents=True, exist_ok=True)
        self.status_path = data / STATUS_FILE
        self.decisions = DecisionLog(data / DECISIONS_FILE)
        self.info = AgentInfo(
            name=config.name,
            host=socket.gethostname()[:255],
            pid=os.getpid(),
            boot=secrets.token_hex(8),
            started_at=_iso(clock.time()),
            driver=str(live.config.driver)[:64],
            version=_version(),
        )
        self._stop = threading.Event()
        self._connected = threading.Event()
        self._apply_lock = threading.Lock()
        self._lock = threading.Lock()
        self._threads: list[threading.Thread] = []
        self._clients: list[Any] = []
        self._cursor: Cursor | None = None
        self._moved_after = 0
        """The last ``recording.move`` audit row sent (0 at start: every moved session is sent
        once again, so a dashboard never keeps a recording's old place)."""
        self._since = clock.time()
        self._last_sync: float | None = None
        self._last_error = ""
        self._wait_s = 0.0
        self._next_view = 0.0
        self._view_seq: int | None = None
        self._uploaded = {"sessions": 0, "interventions": 0, "events": 0, "views": 0, "acks": 0}
        self._next_status = 0.0

    # ------------------------------------------------------------------ control
    def start(self) -> None:
        """Start the link (the LiveService is started by its owner)."""
        if self._threads:
            return
        self._stop.clear()
        for name, target in (
            ("patchmon-agent-link", self._link),
            ("patchmon-agent-poll", self._poll),
        ):
            t = threading.Thread(target=target, name=name, daemon=True)
            self._threads.append(t)
            t.start()

    def close(self, timeout: float = 5.0) -> None:
        """Stop the link (the LiveService is left to its owner) and write the status once more."""
        self._stop.set()
        for c in list(self._clients):
            with contextlib.suppress(Exception):  # best-effort; the threads are daemons
                c.close()
        for t in self._threads:
            t.join(timeout)
        self._threads = []
        self._set_connected(False, "the agent stopped")
        self.write_status()

    @property
    def connected(self) -> bool:
        return self._connected.is_set()

    def drained(self) -> bool:
        """Whether the dashboard, by its last cursor, has every row and ack (with the cell
        stopped: no running session)."""
        cursor = self._cursor
        if cursor is None or not self._connected.is_set() or self.decisions.unsent(1):
            return False
        running = self.live.desk.session_id if self.live.running else None
        if self.store.outbox_moved(after=self._moved_after, limit=1):
            return False
        return not any(outbox(self.store, cursor, running))

    def flush(self, timeout: float) -> bool:
        """Wait up to ``timeout`` s (on the clock) until :meth:`drained`; whether it is."""
        end = self.clock.monotonic() + timeout
        while not self.drained():
            if self.clock.monotonic() >= end or not self._threads or not self.connected:
                return False
            self.clock.wait(self._stop, 0.1)
        return True

    # ------------------------------------------------------------------ status
    def link_status(self) -> dict[str, Any]:
        snap = self.live.board.current
        with self._lock:
            connected = self._connected.is_set() and not self._stop.is_set()
            since = _iso(self._since)
            return {
                "connected": connected,
                "since": since,
                "state": ("connected" if connected else "disconnected") + f" since {since}",
                "dashboard": self.config.dashboard,
                "failures": self.backoff.failures,
                "backoff_s": round(self._wait_s, 3),
                "last_error": self._last_error,
                "last_sync": _iso(self._last_sync) if self._last_sync is not None else None,
                "uploaded": dict(self._uploaded),
                "frame_wall": snap.wall if snap is not None else None,
                "sent_wall": self.clock.time(),
            }

    def status(self) -> dict[str, Any]:
        """The LiveService's status with ``link`` (what the dashboard and the file get)."""
        return plain({**self.live.status(), "link": self.link_status()})

    def write_status(self) -> None:
        """Replace ``agent_status.json`` (atomically) with the status and the agent's info."""
        body = {
            **self.status(),
            "agent": self.info.model_dump(),
            "written_at": _iso(self.clock.time()),
        }
        tmp = self.status_path.with_name(self.status_path.name + ".tmp")
        try:
            tmp.write_text(json.dumps(body, indent=1))
            os.replace(tmp, self.status_path)
        except OSError as exc:  # a full disk: the cell holds for it; the link goes on
            log.warning("could not write %s: %s", self.status_path, exc)

    def _set_connected(self, up: bool, why: str = "") -> None:
        with self._lock:
            was = self._connected.is_set()
            if up != was:
                self._since = self.clock.time()
                if up:
                    self._connected.set()
                else:
                    self._connected.clear()
                    self._cursor = None
                    log.warning(
                        "link to %s down: %s; arms that need a human stay held",
                        self.config.dashboard,
                        why,
                    )
            if up and not was:
                log.warning("link to %s up", self.config.dashboard)

    # ------------------------------------------------------------------ http
    def _client(self, timeout: float):
        if self._http is not None:
            return self._http
        import httpx

        c = httpx.Client(
            base_url=self.config.dashboard,
            timeout=timeout,
            verify=self.config.verify,
            headers={"Authorization": f"Bearer {self.config.token}"},
            follow_redirects=False,
        )
        self._clients.append(c)
        return c

    def _headers(self) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.config.token}"}

    # ------------------------------------------------------------------ the sync
    def sync_once(self, client) -> SyncResponse:
        """One sync (see the module docstring); raises LinkError."""
        cursor = self._cursor
        running = self.live.desk.session_id if self.live.running else None
        moves = (
            []
            if cursor is None
            else self.store.outbox_moved(after=self._moved_after, limit=MAX_ROWS // 2)
        )
        moved = tuple(sid for _, sid in moves)
        sessions, ivs, events = (
            ([], [], []) if cursor is None else outbox(self.store, cursor, running, moved)
        )
        acks = self.decisions.unsent()
        req = SyncRequest(
            agent=self.info,
            status=self.status(),
            view=self._view(),
            sessions=sessions,
            interventions=ivs,
            events=events,
            acks=acks,
        )
        resp = self._post_sync(client, req)
        self.decisions.sent([a.decision for a in acks])
        with self._lock:
            self._cursor = resp.cursor
            self._last_sync = self.clock.time()
            if moves:  # the moved sessions went with this sync
                self._moved_after = max(aid for aid, _ in moves)
            up = self._uploaded
            up["sessions"] += len(sessions)
            up["interventions"] += len(ivs)
            up["events"] += len(events)
            up["acks"] += len(acks)
            up["views"] += req.view is not None
        self.apply_all(resp.decisions)
        return resp

    def _post_sync(self, client, req: SyncRequest) -> SyncResponse:
        import httpx

        path = SYNC_PATH
        try:
            resp = client.post(
                path,
                content=req.model_dump_json(),
                headers={**self._headers(), "Content-Type": "application/json"},
            )
        except httpx.TimeoutException:
            raise LinkError(f"POST {path}: no answer within the timeout") from None
        except httpx.HTTPError as exc:
            raise LinkError(f"POST {path}: {type(exc).__name__}: {exc}") from None
        return self._answer("POST", path, resp, SyncResponse)

    def _answer(self, method: str, path: str, resp, model):
        if resp.status_code in (401, 403):
            raise LinkError(
                f"{method} {path}: HTTP {resp.status_code} {_detail(resp)}: the dashboard "
                f"refuses this cell's token (wrong, revoked, or not cell {self.config.name!r}); "
                "an admin issues a new one (`patchmon admin cell rotate NAME`)",
                auth=True,
            )
        if resp.status_code != 200:
            raise LinkError(f"{method} {path}: HTTP {resp.status_code} {_detail(resp)}")
        try:
            return model.model_validate_json(resp.content)
        except ValidationError as exc:
            first = exc.errors()[0] if exc.errors() else {}
            where = ".".join(str(p) for p in first.get("loc", ()))
            raise LinkError(
                f"{method} {path}: a malformed answer ({first.get('msg', 'invalid')}"
                + (f" at {where}" if where else "")
                + ")"
            ) from None

    def _view(self) -> ViewFrame | None:
        hz = self.config.view_hz
        snap = self.live.latest()
        now = self.clock.monotonic()
        if hz <= 0 or snap is None or now < self._next_view or snap.seq == self._view_seq:
            return None
        top = getattr(snap.frame, "top", None)
        if top is None:
            return None
        try:
            jpeg, w, h = encode_view(top)
        except ValueError as exc:
            log.debug("no view frame: %s", exc)
            return None
        self._next_view = now + 1.0 / hz
        self._view_seq = snap.seq
        return ViewFrame(
            t=float(snap.t),
            wall=float(snap.wall),
            width=w,
            height=h,
            jpeg_b64=base64.b64encode(jpeg).decode("ascii"),
        )

    def _link(self) -> None:
        client = self._client(self.config.timeout_s)
        period = 1.0 / self.config.sync_hz
        while not self._stop.is_set():
            started = self.clock.monotonic()
            try:
                self.sync_once(client)
            except LinkError as exc:
                wait = self.backoff.next() if not exc.auth else self.config.backoff_max_s
                if exc.auth:
                    self.backoff.failures += 1
                with self._lock:
                    self._last_error = str(exc)
                    self._wait_s = wait
                log.warning("sync failed (%s); next try in %.1f s", exc, wait)
                self._set_connected(False, str(exc))
            except Exception as exc:  # a bug: said, and the link goes on
                wait = self.backoff.next()
                with self._lock:
                    self._last_error = f"{type(exc).__name__}: {exc}"
                    self._wait_s = wait
                log.exception("sync failed; next try in %.1f s", wait)
                self._set_connected(False, self._last_error)
            else:
                self.backoff.reset()
                with self._lock:
                    self._last_error = ""
                    self._wait_s = 0.0
                self._set_connected(True)
                wait = max(0.0, period - (self.clock.monotonic() - started))
            self._pause(wait)

    def _pause(self, seconds: float) -> None:
        """Wait ``seconds`` (or until closed), writing the status file every STATUS_EVERY_S."""
        end = self.clock.monotonic() + seconds
        while not self._stop.is_set():
            now = self.clock.monotonic()
            if now >= self._next_status:
                self._next_status = now + STATUS_EVERY_S
                self.write_status()
            left = end - now
            if left <= 0:
                return
            if self.clock.wait(self._stop, min(left, max(0.0, self._next_status - now))):
                return

    # ------------------------------------------------------------------ decisions
    def _poll(self) -> None:
        client = self._client(POLL_WAIT_S + self.config.timeout_s)
        wait_s = min(POLL_WAIT_S, DECISIONS_WAIT_MAX_S)
        while not self._stop.is_set():
            if not self._connected.is_set():
                self.clock.wait(self._connected, 1.0)
                continue
            import httpx

            try:
                resp = client.get(
                    DECISIONS_PATH, params={"wait_s": wait_s}, headers=self._headers()
                )
                got = self._answer("GET", DECISIONS_PATH, resp, DecisionsResponse)
            except httpx.HTTPError as exc:
                if self._stop.is_set():
                    return
                log.info("decision poll failed (%s: %s)", type(exc).__name__, exc)
                self.clock.wait(self._stop, self.config.backoff_min_s)
                continue
            except LinkError as exc:
                log.info("decision poll failed (%s)", exc)
                self.clock.wait(self._stop, self.config.backoff_min_s)
                continue
            self.apply_all(got.decisions)

    def apply_all(self, decisions: list[Decision]) -> None:
        for d in decisions:
            self.apply(d)

    def apply(self, d: Decision) -> Ack | None:
        """Apply one decision on the LiveService, once per uid (None: applied before); its
        ack goes with the next sync."""
        with self._apply_lock:
            if self.decisions.seen(d.uid):
                return None
            ack = self._apply(d)
            self.decisions.add(ack)
        log.info("decision %s (%s by %s): %s", d.uid, d.kind, d.by, "ok" if ack.ok else ack.error)
        return ack

    def _apply(self, d: Decision) -> Ack:
        live = self.live
        user = {"id": None, "username": d.by}
        args = d.args
        try:
            if d.kind in ("approve", "deny"):
                if d.intervention is None:
                    raise ValueError(f"a {d.kind} names no intervention")
                if d.kind == "approve":
                    live.approve(d.intervention, user=user)
                else:
                    live.deny(d.intervention, user=user, reason=d.reason)
                (row,) = self.store.outbox_interventions(after=2**62, ids=[d.intervention], limit=1)
                return Ack(decision=d.uid, ok=True, result=plain(row))
            if d.kind == "inject":
                seed = args.get("seed")
                st = live.inject(
                    str(args.get("scenario", "")),
                    args.get("arm"),
                    args.get("variant"),
                    user=user,
                    seed=int(seed) if seed is not None else None,
                )
            elif d.kind == "start":
                st = live.start()
            elif d.kind == "stop":
                st = live.stop()
            else:  # reconnect
                st = live.reconnect(args.get("arm"), user=user)
            return Ack(decision=d.uid, ok=True, result=plain(st))
        except (PatchmonError, ValueError, LookupError, TypeError, OSError) as exc:
            return Ack(decision=d.uid, ok=False, error=" ".join(str(exc).split())[:4000])


def _detail(resp) -> str:
    """The answer's ``detail`` (FastAPI's error body) or its first bytes, one line."""
    try:
        body = resp.json()
        text = body.get("detail", body) if isinstance(body, dict) else body
    except ValueError:
        text = resp.text[:200]
    return " ".join(str(text).split())[:300]


__all__ = [
    "Agent",
    "AgentConfig",
    "Backoff",
    "DecisionLog",
    "LinkError",
    "check_dashboard_url",
    "encode_view",
    "outbox",
]
