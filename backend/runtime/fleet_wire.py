"""What a cell agent and its dashboard say to each other (docs/deploy.md, "A fleet").

The agent (``patchmon agent``, :mod:`backend.runtime.agent`) runs a whole cell on its robot PC
and keeps its own store; the dashboard (:mod:`backend.runtime.fleet`) holds a copy that it can
always rebuild, because every upload is an idempotent upsert keyed by the agent's own ids
(``origin_id``) and the dashboard's :class:`Cursor` is computed from its database.

- ``POST SYNC_PATH`` (:class:`SyncRequest` → :class:`SyncResponse`), at most ``sync_hz`` a
  second: the agent's status, a bounded-rate view frame, the rows the cursor says the dashboard
  lacks, and the acks of the decisions it applied.
- ``GET DECISIONS_PATH?wait_s=W`` (→ :class:`DecisionsResponse`): a long poll that answers as
  soon as an operator's decision for this cell is queued.

Authentication: ``Authorization: Bearer <token>``, one token per cell, issued by an admin
(``TOKEN_PREFIX`` + 32 random bytes, URL-safe); the dashboard stores only its SHA-256.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

SYNC_PATH = "/api/agent/sync"
DECISIONS_PATH = "/api/agent/decisions"
MAX_ROWS = 50
"""Sessions, and interventions, per sync."""
MAX_EVENTS = 500
"""Events per sync."""
VIEW_MAX_BYTES = 256 * 1024
"""A view frame's JPEG, at most (base64 adds a third)."""
TOKEN_PREFIX = "pmcell_"
CELL_NAME_RE = r"^[a-z0-9][a-z0-9_-]{0,63}$"
DISCONNECTED_AFTER_S = 5.0
"""The dashboard calls a cell disconnected after this long without a sync."""
DECISION_WAIT_S = 10.0
"""How long an operator's call waits for the cell to apply a decision."""
DECISIONS_WAIT_MAX_S = 25.0
"""The longest long poll the dashboard holds open."""

DecisionKind = Literal["approve", "deny", "inject", "start", "stop", "reconnect"]

_TEXT = 4096
_PATH = 1024


class _Wire(BaseModel):
    model_config = ConfigDict(extra="forbid")


class AgentInfo(_Wire):
    name: str = Field(pattern=CELL_NAME_RE)
    host: str = Field("", max_length=255)
    pid: int = Field(0, ge=0)
    boot: str = Field("", max_length=64, description="Random hex, new at every agent start.")
    started_at: str = Field("", max_length=64, description="ISO-8601 UTC.")
    driver: str = Field("", max_length=64)
    version: str = Field("", max_length=64, description="patchmon's version.")


class SessionRow(_Wire):
    origin_id: int = Field(ge=1)
    started_at: str | None = Field(None, max_length=64)
    ended_at: str | None = Field(None, max_length=64)
    status: str = Field(max_length=24)
    driver: str = Field("", max_length=64)
    monitor: str = Field("", max_length=64)
    checkpoint: str | None = Field(None, max_length=_PATH)
    recording: str | None = Field(
        None, max_length=_PATH, description="The agent-side URL or path of its MCAP."
    )
    outcome: dict[str, Any] | None = None
    episode: dict[str, Any] = Field(default_factory=dict)
    monitor_sha256: str | None = Field(None, max_length=64)


class InterventionRow(_Wire):
    origin_id: int = Field(ge=1)
    session_origin_id: int = Field(ge=1)
    arm: str = Field(max_length=16)
    t: float
    mode: str = Field(max_length=32)
    box: list[Any] | None = None
    status: str = Field(max_length=16)
    requested_at: str | None = Field(None, max_length=64)
    decided_by: str | None = Field(None, max_length=64, description="The deciding user's name.")
    decided_at: str | None = Field(None, max_length=64)
    reason: str = Field("", max_length=_TEXT)
    data: dict[str, Any] = Field(default_factory=dict)


class EventRow(_Wire):
    origin_id: int = Field(ge=1)
    session_origin_id: int = Field(ge=1)
    t: float
    arm: str | None = Field(None, max_length=16)
    kind: str = Field(max_length=32)
    data: dict[str, Any] = Field(default_factory=dict)
    created_at: str | None = Field(None, max_length=64)


class Ack(_Wire):
    decision: str = Field(min_length=1, max_length=64, description="The decision's uid.")
    ok: bool
    error: str = Field("", max_length=_TEXT)
    result: dict[str, Any] = Field(default_factory=dict)


class ViewFrame(_Wire):
    t: float = Field(description="Session time, s.")
    wall: float = Field(description="Unix time at which the cell produced the frame.")
    width: int = Field(ge=1, le=8192)
    height: int = Field(ge=1, le=8192)
    jpeg_b64: str = Field(max_length=(VIEW_MAX_BYTES * 4) // 3 + 4)


class SyncRequest(_Wire):
    agent: AgentInfo
    status: dict[str, Any] | None = None
    view: ViewFrame | None = None
    sessions: list[SessionRow] = Field(default_factory=list, max_length=MAX_ROWS)
    interventions: list[InterventionRow] = Field(default_factory=list, max_length=MAX_ROWS)
    events: list[EventRow] = Field(default_factory=list, max_length=MAX_EVENTS)
    acks: list[Ack] = Field(default_factory=list, max_length=MAX_ROWS)


class Cursor(_Wire):
    sessions: int = Field(0, ge=0, description="The highest session origin_id stored.")
    open_sessions: list[int] = Field(default_factory=list, description="Stored as running.")
    events: int = Field(0, ge=0, description="The highest event origin_id stored.")
    interventions: int = Field(0, ge=0, description="The highest intervention origin_id stored.")
    open_interventions: list[int] = Field(
        default_factory=list, description="Stored as pending or approved."
    )


class Decision(_Wire):
    uid: str = Field(min_length=1, max_length=64, description="uuid4 hex; applied at most once.")
    kind: DecisionKind
    intervention: int | None = Field(None, ge=1, description="The agent's id (approve, deny).")
    by: str | None = Field(None, max_length=64, description="The dashboard user's name.")
    reason: str = Field("", max_length=_TEXT)
    args: dict[str, Any] = Field(default_factory=dict)


class SyncResponse(_Wire):
    cursor: Cursor
    decisions: list[Decision] = Field(default_factory=list)
    server_time: float


class DecisionsResponse(_Wire):
    decisions: list[Decision] = Field(default_factory=list)


__all__ = [
    "CELL_NAME_RE",
    "DECISIONS_PATH",
    "DECISIONS_WAIT_MAX_S",
    "DECISION_WAIT_S",
    "DISCONNECTED_AFTER_S",
    "MAX_EVENTS",
    "MAX_ROWS",
    "SYNC_PATH",
    "TOKEN_PREFIX",
    "VIEW_MAX_BYTES",
    "Ack",
    "AgentInfo",
    "Cursor",
    "Decision",
    "DecisionKind",
    "DecisionsResponse",
    "EventRow",
    "InterventionRow",
    "SessionRow",
    "SyncRequest",
    "SyncResponse",
    "ViewFrame",
]
