"""The dashboard's side of the fleet: the cell agents it knows, their last word, and the operator
decisions it relays to them (docs/deploy.md, "A fleet").

One :class:`Fleet` per dashboard process, over its store and a clock. Each agent
(``patchmon agent``, :mod:`backend.runtime.agent`) syncs through :meth:`Fleet.sync` (the route
``POST /api/agent/sync``) and keeps a long poll open on :meth:`Fleet.wait_decisions`
(``GET /api/agent/decisions``). What it uploads goes to the store in one transaction
(``Store.upsert_agent_rows``); its newest status and view frame stay in memory here.

A :class:`RemoteCell` (``Fleet.cell(name)``) is what the routes call for an agent's cell: the
same calls as the local live service (``backend.api.routes.deps.LiveControl``). Each decision
(approve, deny, inject, start, stop, reconnect) is queued with a fresh uid, handed to the agent
by the long poll or the next sync, and waited for until the agent acks it (at most
``decision_wait_s``); the agent applies each uid at most once. A cell is connected while its
last sync is younger than ``disconnected_after_s`` on the fleet's clock; a decision for a
disconnected cell is refused, and the agent holds its arms until one reaches it.
"""

from __future__ import annotations

import base64
import datetime as dt
import logging
import re
import secrets
import threading
import uuid
from dataclasses import dataclass, field
from typing import Any

from backend.data.store import Store
from backend.runtime.fleet_wire import (
    CELL_NAME_RE,
    DECISION_WAIT_S,
    DECISIONS_WAIT_MAX_S,
    DISCONNECTED_AFTER_S,
    TOKEN_PREFIX,
    Ack,
    Cursor,
    Decision,
    SyncRequest,
    SyncResponse,
    ViewFrame,
)
from patchmon.clock import SYSTEM_CLOCK, Clock
from patchmon.errors import ConfigError

log = logging.getLogger(__name__)

CELL_NAME = re.compile(CELL_NAME_RE)
LOCAL_CELL = "local"
"""The name ``GET /api/cells`` gives the dashboard process's own cell (no agent may take it)."""


def new_token() -> str:
    """A fresh cell token: ``TOKEN_PREFIX`` + 32 random bytes, URL-safe base64."""
    return TOKEN_PREFIX + secrets.token_urlsafe(32)


def check_cell_name(name: str) -> str:
    """``name`` when it may name an agent's cell, else a :class:`ConfigError` saying why."""
    if not isinstance(name, str) or not CELL_NAME.match(name):
        raise ConfigError(
            f"cell name {name!r} is not valid; use 1-64 lowercase letters, digits, _ and -, "
            "starting with a letter or digit"
        )
    if name == LOCAL_CELL:
        raise ConfigError(f"the cell name {LOCAL_CELL!r} is the dashboard's own; choose another")
    return name


def add_cell(store: Store, name: str, *, by: int | None) -> dict[str, Any]:
    """Register the agent cell ``name``: ``{"cell": ..., "token": ...}`` (shown this once)."""
    token = new_token()
    return {
        "cell": store.create_cell(name=check_cell_name(name), token=token, by=by),
        "token": token,
    }


def rotate_cell(store: Store, name: str, *, by: int | None) -> dict[str, Any]:
    """A new token for cell ``name`` (the old one stops working): ``{"cell", "token"}``."""
    token = new_token()
    return {"cell": store.rotate_cell_token(name, token=token, by=by), "token": token}


@dataclass
class _Pending:
    """A queued decision, until its ack (or the operator's wait) ends it."""

    decision: Decision
    intervention_id: int | None = None
    user_id: int | None = None
    delivered: bool = False
    ack: Ack | None = None
    result: dict[str, Any] | None = None
    done: threading.Event = field(default_factory=threading.Event)
    """Set with ``ack``: an Event, not a Condition, so a wait on a polling clock cannot miss it."""


@dataclass
class _CellState:
    """What the dashboard process keeps in memory of one agent's cell."""

    status: dict[str, Any] | None = None
    view: ViewFrame | None = None
    agent: dict[str, Any] = field(default_factory=dict)
    seen_mono: float | None = None
    seen_wall: float | None = None
    queue: dict[str, _Pending] = field(default_factory=dict)
    fresh: threading.Event = field(default_factory=threading.Event)
    """Set while a decision waits that no long poll has handed out yet."""


class Fleet:
    """The agents' cells of one dashboard (see the module docstring)."""

    def __init__(
        self,
        store: Store,
        clock: Clock = SYSTEM_CLOCK,
        *,
        decision_wait_s: float = DECISION_WAIT_S,
        disconnected_after_s: float = DISCONNECTED_AFTER_S,
    ) -> None:
        self.store = store
        self.clock = clock
        self.decision_wait_s = float(decision_wait_s)
        self.disconnected_after_s = float(disconnected_after_s)
        self._lock = threading.Lock()
        self._state: dict[str, _CellState] = {}

    def _cell_state(self, name: str) -> _CellState:
        state = self._state.get(name)
        if state is None:
            state = self._state[name] = _CellState()
        return state

    # ------------------------------------------------------------------ agents

    def authenticate(self, token: str) -> dict[str, Any] | None:
        """The registered, unrevoked cell of a bearer token, or None."""
        if not token.startswith(TOKEN_PREFIX) or len(token) > 256:
            return None
        return self.store.cell_by_token(token)

    def sync(self, name: str, request: SyncRequest) -> SyncResponse:
        """One sync of the agent of cell ``name`` (authenticated by the caller): store its rows
        and acks, keep its status and view, answer the cursor and the decisions it lacks."""
        with self._lock:
            state = self._cell_state(name)
            acked = [(a, state.queue.get(a.decision)) for a in request.acks]
        decisions = [
            {
                "intervention_id": p.intervention_id,
                "status": "approved" if p.decision.kind == "approve" else "denied",
                "user_id": p.user_id,
                "reason": p.decision.reason,
            }
            for a, p in acked
            if p is not None and a.ok and p.intervention_id is not None
        ]
        counts = self.store.upsert_agent_rows(
            name,
            agent=request.agent.model_dump(),
            sessions=[r.model_dump() for r in request.sessions],
            interventions=[r.model_dump() for r in request.interventions],
            events=[r.model_dump() for r in request.events],
            decisions=decisions,
        )
        cursor = Cursor(**self.store.agent_cursor(name))
        with self._lock:
            state = self._cell_state(name)
            state.seen_mono = self.clock.monotonic()
            state.seen_wall = self.clock.time()
            state.agent = request.agent.model_dump()
            if request.status is not None:
                state.status = request.status
            if request.view is not None:
                state.view = request.view
            for ack, p in acked:
                if p is None:
                    continue  # a decision of an earlier dashboard process, or one withdrawn
                p.ack = ack
                p.result = counts["decided"].get(p.intervention_id)
                state.queue.pop(ack.decision, None)
                p.done.set()
            if not state.queue:
                state.fresh.clear()
            out = self._deliver(state)
        if counts["skipped"]:
            log.info("cell %s: %d row(s) wait for their session", name, counts["skipped"])
        return SyncResponse(cursor=cursor, decisions=out, server_time=self.clock.time())

    def _deliver(self, state: _CellState) -> list[Decision]:
        for p in state.queue.values():
            p.delivered = True
        return [p.decision for p in state.queue.values()]

    def wait_decisions(self, name: str, wait_s: float) -> list[Decision]:
        """The cell's decisions not acked yet, as soon as one is queued that no long poll
        handed out before (the sync answers every unacked one), or ``[]`` after
        ``wait_s`` (at most ``DECISIONS_WAIT_MAX_S``) seconds on the fleet's clock."""
        wait_s = min(max(0.0, float(wait_s)), DECISIONS_WAIT_MAX_S)
        with self._lock:
            state = self._cell_state(name)
        deadline = self.clock.monotonic() + wait_s
        while True:
            with self._lock:
                if state.fresh.is_set():
                    state.fresh.clear()
                    return self._deliver(state)
            left = deadline - self.clock.monotonic()
            if left <= 0:
                return []
            self.clock.wait(state.fresh, left)

    # ------------------------------------------------------------------ the dashboard's view

    def cell(self, name: str) -> RemoteCell:
        """The cell of the registered agent ``name`` (``LookupError`` when there is none)."""
        self.store.get_cell(name)  # NotFoundError (a LookupError) for an unknown name
        return RemoteCell(self, name)

    def link(self, name: str, cell: dict[str, Any] | None = None) -> dict[str, Any]:
        """How the dashboard sees the agent of ``name``: ``connected``, ``last_seen`` (ISO),
        ``age_s`` (since its last sync; None: none since this process started), ``agent``."""
        with self._lock:
            state = self._cell_state(name)
            mono, wall, agent = state.seen_mono, state.seen_wall, dict(state.agent)
        if mono is None:
            cell = cell if cell is not None else self.store.get_cell(name)
            return {
                "connected": False,
                "last_seen": cell.get("last_seen_at"),
                "age_s": None,
                "agent": cell.get("agent") or {},
            }
        age = max(0.0, self.clock.monotonic() - mono)
        return {
            "connected": age < self.disconnected_after_s,
            "last_seen": dt.datetime.fromtimestamp(wall or 0.0, dt.UTC).isoformat(),
            "age_s": round(age, 3),
            "agent": agent,
        }

    def last_status(self, name: str) -> dict[str, Any] | None:
        """The agent's newest status (None: none since this process started)."""
        with self._lock:
            status = self._cell_state(name).status
            return None if status is None else dict(status)

    def view(self, name: str) -> ViewFrame | None:
        """The agent's newest view frame (None: none since this process started)."""
        with self._lock:
            return self._cell_state(name).view

    def summaries(self) -> list[dict[str, Any]]:
        """Every registered agent's cell, for ``GET /api/cells``."""
        out = []
        for cell in self.store.list_cells():
            link = self.link(cell["name"], cell)
            status = self.last_status(cell["name"]) or {}
            agent = link["agent"] or {}
            out.append(
                {
                    "name": cell["name"],
                    "kind": "agent",
                    "connected": link["connected"],
                    "last_seen": link["last_seen"],
                    "age_s": link["age_s"],
                    "state": _state(link["connected"], status, cell["revoked"]),
                    "episode": status.get("episode") or {},
                    "session_id": status.get("session_id"),
                    "pending": cell["pending"],
                    "monitor_version_id": status.get("monitor_version_id"),
                    "driver": str(agent.get("driver") or status.get("driver") or ""),
                    "host": str(agent.get("host") or ""),
                    "revoked": cell["revoked"],
                }
            )
        return out

    # ------------------------------------------------------------------ decisions

    def decide(
        self,
        name: str,
        kind: str,
        *,
        user: dict[str, Any] | None,
        intervention_id: int | None = None,
        origin_id: int | None = None,
        reason: str = "",
        args: dict[str, Any] | None = None,
    ) -> tuple[Ack, dict[str, Any] | None]:
        """Queue one decision for cell ``name`` and wait for the agent's ack: ``(ack, the
        dashboard's updated intervention row or None)``. ``ValueError`` (409 for the routes)
        when the cell is not connected, the intervention has a decision in flight already, or
        no ack came within ``decision_wait_s``."""
        link = self.link(name)
        if not link["connected"]:
            raise ValueError(
                f"cell {name} is not connected (last seen {link['last_seen'] or 'never'}); "
                "its arms stay held"
            )
        decision = Decision(
            uid=uuid.uuid4().hex,
            kind=kind,  # type: ignore[arg-type]
            intervention=origin_id,
            by=(user or {}).get("username"),
            reason=reason,
            args=args or {},
        )
        p = _Pending(decision, intervention_id, (user or {}).get("id"))
        with self._lock:
            state = self._cell_state(name)
            if intervention_id is not None and any(
                q.intervention_id == intervention_id for q in state.queue.values()
            ):
                raise ValueError(
                    f"intervention {intervention_id} has a decision on its way to cell {name} "
                    "already; the first one wins"
                )
            state.queue[decision.uid] = p
            state.fresh.set()
        deadline = self.clock.monotonic() + self.decision_wait_s
        while not p.done.is_set():
            left = deadline - self.clock.monotonic()
            if left <= 0:
                break
            self.clock.wait(p.done, left)
        with self._lock:
            if p.ack is None:
                state.queue.pop(decision.uid, None)
                if not state.queue:
                    state.fresh.clear()
                if p.delivered:
                    raise ValueError(
                        f"cell {name} did not confirm the {kind} within "
                        f"{self.decision_wait_s:g} s; it may still apply it, see its status"
                    )
                raise ValueError(
                    f"cell {name} did not take the {kind} within {self.decision_wait_s:g} s; "
                    "it was withdrawn"
                )
        if not p.ack.ok:
            raise ValueError(p.ack.error or f"cell {name} refused the {kind}")
        return p.ack, p.result


def _state(connected: bool, status: dict[str, Any], revoked: bool) -> str:
    if revoked:
        return "revoked"
    if not connected:
        return "disconnected"
    if status.get("error"):
        return "error"
    return "running" if status.get("running") else "idle"


class RemoteCell:
    """An agent's cell as the routes see it (``LiveControl``): its calls become decisions the
    agent applies; approve and deny return the dashboard's intervention row."""

    def __init__(self, fleet: Fleet, name: str) -> None:
        self.fleet = fleet
        self.name = name

    def status(self) -> dict[str, Any]:
        """The agent's newest status with ``cell`` and ``link`` (how the dashboard sees it)."""
        link = self.fleet.link(self.name)
        status = self.fleet.last_status(self.name) or {}
        agent_link = status.pop("link", None)
        return {
            **status,
            "cell": self.name,
            "kind": "agent",
            "link": {**link, "agent_link": agent_link},
        }

    def _relay(self, kind: str, user: Any, args: dict[str, Any] | None = None) -> dict[str, Any]:
        ack, _ = self.fleet.decide(self.name, kind, user=user, args=args)
        status = dict(ack.result or {})
        status.pop("link", None)
        return {**status, "cell": self.name, "kind": "agent", "link": self.fleet.link(self.name)}

    def start(self, *, user: dict[str, Any] | None = None) -> dict[str, Any]:
        return self._relay("start", user)

    def stop(self, *, user: dict[str, Any] | None = None) -> dict[str, Any]:
        return self._relay("stop", user)

    def inject(
        self,
        scenario: str,
        arm: str | None,
        variant: str | None,
        *,
        user: dict[str, Any] | None = None,
        seed: int | None = None,
    ) -> dict[str, Any]:
        args = {"scenario": scenario, "arm": arm, "variant": variant, "seed": seed}
        return self._relay("inject", user, args)

    def reconnect(self, arm: str | None, *, user: dict[str, Any] | None = None) -> dict[str, Any]:
        return self._relay("reconnect", user, {"arm": arm})

    def _close(self, intervention_id: int, kind: str, user: Any, reason: str) -> dict[str, Any]:
        row = self.fleet.store.get_intervention(intervention_id)
        remote = self.fleet.store.remote_intervention(intervention_id)
        if row is None or remote is None or remote[0] != self.name:
            raise LookupError(f"intervention {intervention_id} not found in cell {self.name}")
        if row["status"] != "pending":
            raise ValueError(f"intervention {intervention_id} is {row['status']}, not pending")
        _, result = self.fleet.decide(
            self.name,
            kind,
            user=user,
            intervention_id=intervention_id,
            origin_id=remote[1],
            reason=reason,
        )
        return result if result is not None else self.fleet.store.get_intervention(intervention_id)

    def approve(self, intervention_id: int, *, user: dict[str, Any] | None = None) -> dict:
        return self._close(intervention_id, "approve", user, "")

    def deny(
        self, intervention_id: int, *, user: dict[str, Any] | None = None, reason: str = ""
    ) -> dict:
        return self._close(intervention_id, "deny", user, reason)


def decode_view(frame: ViewFrame) -> bytes:
    """A view frame's JPEG bytes (``ConfigError`` when it is not base64)."""
    try:
        return base64.b64decode(frame.jpeg_b64, validate=True)
    except ValueError:
        raise ConfigError("the cell's view frame is not base64") from None


__all__ = [
    "LOCAL_CELL",
    "Fleet",
    "RemoteCell",
    "add_cell",
    "check_cell_name",
    "decode_view",
    "new_token",
    "rotate_cell",
]
