"""The JSON the REST API answers with: one pydantic model per response shape.

The routes declare them as ``response_model``, so the OpenAPI at ``/api/openapi.json`` is the
contract the pages in ``frontend/static/`` and any other client read. Each model holds exactly
the keys the store (``backend.data.store``), the review and export modules and
``LiveService.status()`` produce: a key the source adds but a model lacks is refused
(``extra="forbid"``, a 500 the API tests catch) rather than silently dropped. Times are the
store's ISO-8601 UTC strings, kept as strings so the bytes on the wire do not change.

Also here: the bounded request types every route shares (:data:`Id`, :data:`Offset`), the one
error body (:class:`Error`) and :func:`error_responses`, which documents a route's errors.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, WithJsonSchema

from backend.data.db import (
    INTERVENTION_STATUSES,
    JOB_KINDS,
    JOB_STATUSES,
    LABEL_CLASSES,
    ROLES,
    SESSION_STATUSES,
    VERSION_KINDS,
)
from patchmon.contracts import DECISION_MODES

Role = Literal[ROLES]  # type: ignore[valid-type]
SessionStatus = Literal[SESSION_STATUSES]  # type: ignore[valid-type]
InterventionStatus = Literal[INTERVENTION_STATUSES]  # type: ignore[valid-type]
LabelClass = Literal[LABEL_CLASSES]  # type: ignore[valid-type]
Mode = Literal[DECISION_MODES]  # type: ignore[valid-type]
Timestamp = Annotated[str, Field(description="ISO-8601, UTC.")]
Box = Annotated[list[float], Field(description="Image box [x0, y0, x1, y1] (px).")]
JSONObject = dict[str, Any]

MAX_ID = 2**53 - 1
"""The largest row id, offset or count the API takes: the largest integer a browser's JSON keeps
exact (``Number.MAX_SAFE_INTEGER``), far inside SQLite's 64-bit integers."""
Id = Annotated[int, Field(ge=1, le=MAX_ID, description=f"A row id (1 .. {MAX_ID}).")]
Offset = Annotated[int, Field(ge=0, le=MAX_ID, description="How many rows to skip.")]


class _Out(BaseModel):
    model_config = ConfigDict(extra="forbid")


# --------------------------------------------------------------------------- meta, auth, users


class HealthLive(_Out):
    running: bool


class Health(_Out):
    status: Literal["ok", "error"]
    db: Literal["ok", "error"]
    live: HealthLive
    version: str


class UserPublic(_Out):
    """Who is logged in."""

    id: int
    username: str
    role: Role


class Account(UserPublic):
    """An account as admins manage it."""

    created_at: Timestamp
    disabled: bool


class LoginResult(_Out):
    user: UserPublic
    csrf_token: str = Field(description="Send it as X-CSRF-Token on every mutating request.")


class Me(LoginResult):
    expires_at: Timestamp


class Ok(_Out):
    ok: bool


class AuditEntry(_Out):
    id: int
    user_id: int | None = Field(description="None: the system or the local CLI.")
    username: str | None
    at: Timestamp
    action: str
    target: str
    detail: JSONObject


# --------------------------------------------------------------------------- sessions, review


class RunSession(_Out):
    """One live episode of the cell."""

    id: int
    started_at: Timestamp
    ended_at: Timestamp | None
    status: SessionStatus
    cell: str
    driver: str
    monitor: str
    checkpoint: str | None
    recording: str | None
    recording_pruned: str | None = Field(
        description="Why retention deleted the recording (None: not pruned)."
    )
    recording_pruned_at: Timestamp | None
    outcome: JSONObject | None
    episode: JSONObject
    pid: int
    host: str
    monitor_version_id: int | None = Field(
        None, description="The monitor version that ran it (None: not a registered one)."
    )


class SessionEvent(_Out):
    id: int
    t: float = Field(description="Session time (s).")
    arm: str | None
    kind: str
    data: JSONObject
    created_at: Timestamp


def _point(shape: Any, n: int, types: list[str], what: str) -> Any:
    """A timeline point, a fixed-length array validated as the tuple ``shape``. Its schema
    spells the items as one union of ``types`` rather than per-position ``prefixItems``, which
    schemathesis 4.32's response-schema checks cannot read; ``what`` names each position."""
    return Annotated[
        shape,
        WithJsonSchema(
            {
                "type": "array",
                "minItems": n,
                "maxItems": n,
                "items": {"type": types},
                "description": what,
            }
        ),
    ]


RhoPoint = _point(tuple[float, float | None], 2, ["number", "null"], "[t (s), rho or null]")
YPoint = _point(tuple[float, bool], 2, ["number", "boolean"], "[t (s), y]")
ModePoint = _point(tuple[float, str | None], 2, ["number", "string", "null"], "[t (s), mode]")
TruthPoint = _point(
    tuple[float, bool, bool], 3, ["number", "boolean"], "[t (s), present, in_corridor]"
)


class Timeline(_Out):
    """A recorded session's signals over time (points are ``[t, value...]``)."""

    t0: float
    t1: float
    n_frames: int
    rate_hz: float
    threshold: dict[str, float | None]
    rho: dict[str, list[RhoPoint]]
    y: dict[str, list[YPoint]]
    modes: dict[str, list[ModePoint]] = Field(description="Changes of mode.")
    truth: dict[str, list[TruthPoint]] = Field(
        description="Changes of (present, in_corridor); empty off the simulator."
    )
    events: list[JSONObject]
    episode: JSONObject
    monitor: str | None
    damaged: str | None = Field(description="Why the recording ends early, if it does.")


class LabelPublic(_Out):
    id: int
    session_id: int
    arm: str
    t0: float
    t1: float
    cls: LabelClass
    note: str
    false_alarm: bool = Field(
        False, description="The monitor triggered here and nothing needed a person (C1-C3)."
    )
    created_by: int | None
    created_by_name: str | None
    created_at: Timestamp
    updated_by: int | None
    updated_by_name: str | None
    updated_at: Timestamp


class ExportResult(_Out):
    path: str
    n_episodes: int
    n_windows: int
    splits: dict[str, int]


# --------------------------------------------------------------------------- live, interventions


class InterventionPublic(_Out):
    id: int
    session_id: int
    arm: str
    t: float
    mode: str
    box: Box | None
    status: InterventionStatus
    requested_at: Timestamp
    decided_by: int | None
    decided_by_name: str | None
    decided_at: Timestamp | None
    reason: str
    data: JSONObject


class LatchCounts(_Out):
    count_on: int
    count_off: int
    n_on: int
    n_off: int


class ArmStatus(_Out):
    """One arm in the live status: the router's decision and the monitor's signal."""

    mode: Mode
    skill: str | None
    actor: str | None
    reason: str
    rho: float | None
    threshold: float | None
    y: bool
    failsafe: bool
    box: Box | None
    latch: LatchCounts | None
    approval: str | None = Field(description="pending, approved or denied (human_int).")
    pending_intervention: int | None
    policy_step: int | None
    latched: bool = Field(description="The router holds a latched trigger for the arm.")
    triggered_at: float | None = Field(description="Session time the latched trigger rose (s).")
    clear_ticks: int | None = Field(description="While latched: consecutive clear ticks so far.")
    release_window: int | None = Field(description="While latched: clear ticks to resume.")
    progress: str = Field(
        description="Where the trigger stands, in words ('triggered at t = 4.1 s; clears after "
        "15 quiet ticks: 3/15'); empty when there is nothing to say."
    )
    state: str = Field(description="The arm's state in plain words ('waiting for a person').")
    state_term: str = Field(description="The precise term: mode, approval, fail-safe.")
    why: str = Field(description="The router's reason as a full sentence.")
    skill_text: str = Field(
        description="Who acts and with what; before an approval 'waiting for a person to "
        "approve (then: <skill> by <who>)'."
    )
    approve_means: str | None = Field(description="What Approve will do (while pending).")
    deny_means: str | None = Field(description="What Deny will do (while pending).")
    next_step: str = Field(description="What the operator should do next.")


class PendingIntervention(_Out):
    id: int
    arm: str
    session_id: int | None
    t: float
    mode: str
    box: Box | None
    skill: str | None
    status: str


class ResolvedIntervention(_Out):
    """A decided intervention of the running session (every operator's page shows it)."""

    id: int
    arm: str
    status: Literal["approved", "denied", "done"]
    by: str | None = Field(description="The deciding operator's name.")
    at: str = Field(description="When it was decided (ISO-8601, UTC).")


class LastTrigger(_Out):
    arm: str
    t: float
    session_id: int | None


class StoragePruned(_Out):
    """The newest retention run that deleted recordings."""

    at: Timestamp
    session_ids: list[int]
    freed_mb: float
    why: str = Field(description="What ran it: startup, session ended, disk low.")


class StorageStatus(_Out):
    """The data dir's storage (``backend.data.retention``): free space, the recordings' size,
    the limits, the newest pruning, and why the cell holds on a full disk."""

    data_dir: str
    free_mb: float | None = Field(description="Free MB on the data dir's disk (last check).")
    recordings_mb: float | None = Field(description="MB of the recordings under sessions/.")
    keep_gb: float = Field(description="Retention's size limit (0: none).")
    keep_days: float = Field(description="Retention's age limit (0: none).")
    min_free_mb: float = Field(description="Free space a session needs to begin and go on.")
    last_pruned: StoragePruned | None
    warning: str = Field(description="A limit still exceeded with only kept sessions left.")
    hold: str = Field(
        description="'holding: disk full (X MB free under DIR, need Y MB)' while no session "
        "may begin; empty otherwise."
    )


class LiveStatus(_Out):
    """``LiveService.status()``: the live cell, its arms and what waits for an operator."""

    running: bool
    session_id: int | None
    t: float | None = Field(description="Session time of the newest tick (s).")
    seq: int | None
    episode: JSONObject
    episodes: int
    arms: dict[str, ArmStatus]
    pending: list[PendingIntervention]
    resolved: list[ResolvedIntervention] = Field(
        description="The running session's decided interventions, who decided and when."
    )
    last_trigger: LastTrigger | None
    monitor: str
    monitor_version_id: int | None = Field(
        None,
        description="The monitor version the cell runs (GET /api/monitors; None: unregistered).",
    )
    loop_hz: float
    monitor_hz: float
    realtime_ratio: float | None = Field(
        description="Session seconds per wall second over the last 5 s (1: real time)."
    )
    monitor_age_s: float | None = Field(
        description="How far the newest monitor signal lags the newest frame (s)."
    )
    rate_notes: list[str] = Field(
        description="Plain sentences when the cell runs slower than real time "
        "(SLOWER_THAN_REALTIME) or the monitor falls behind (MONITOR_BEHIND_S)."
    )
    error: str
    ticks: int
    driver: str
    arm_faults: dict[str, str | None]
    sensor_problems: dict[str, str]
    storage: StorageStatus | None = Field(
        None, description="The data dir's storage; None: the service has no storage limits."
    )


# --------------------------------------------------------------------------- cells (the fleet)

CellKind = Literal["local", "agent"]


class CellLink(_Out):
    """How the dashboard sees a cell agent's connection."""

    connected: bool = Field(description="Its last sync is younger than DISCONNECTED_AFTER_S.")
    last_seen: Timestamp | None = Field(description="Its last sync (None: never).")
    age_s: float | None = Field(description="Seconds since its last sync (None: none yet).")
    agent: JSONObject = Field(description="What the agent said of itself (AgentInfo).")
    agent_link: JSONObject | None = Field(
        None, description="The agent's own view of the link (its status's ``link``)."
    )


class CellSummary(_Out):
    """One cell of ``GET /api/cells``: the dashboard's own (``local``) or an agent's."""

    name: str
    kind: CellKind
    connected: bool
    last_seen: Timestamp | None
    age_s: float | None
    state: Literal["running", "idle", "error", "disconnected", "revoked"]
    episode: JSONObject
    session_id: int | None = Field(description="The running session (the cell's own id).")
    pending: int = Field(description="Interventions waiting for an operator.")
    monitor_version_id: int | None
    driver: str
    host: str
    revoked: bool


class CellStatus(BaseModel):
    """A cell's live status (``LiveStatus``'s keys, as the cell sent them) with ``cell``,
    ``kind`` and, for an agent's cell, ``link``."""

    model_config = ConfigDict(extra="allow")
    cell: str
    kind: CellKind
    link: CellLink | None = None


class CellPublic(_Out):
    """A registered cell agent (its token is never shown again)."""

    id: int
    name: str
    created_by: int | None
    created_at: Timestamp
    last_seen_at: Timestamp | None
    agent: JSONObject
    revoked: bool
    revoked_at: Timestamp | None


class CellToken(_Out):
    """A cell and its new bearer token, shown this once."""

    cell: CellPublic
    token: str = Field(description="Give it to the agent (--token-file); only its hash is kept.")


# --------------------------------------------------------------------------- monitors, jobs

MonitorKind = Literal[VERSION_KINDS]  # type: ignore[valid-type]
JobKind = Literal[JOB_KINDS]  # type: ignore[valid-type]
JobStatus = Literal[JOB_STATUSES]  # type: ignore[valid-type]


class MonitorVersion(_Out):
    """A checkpoint the cell can run (``Store.register_version``)."""

    id: int
    sha256: str
    path: str
    monitor: str
    parent_id: int | None = Field(description="The version it was calibrated or trained from.")
    kind: MonitorKind
    note: str
    data: JSONObject = Field(description="What it was fitted or calibrated on.")
    metrics: JSONObject = Field(
        description="Its figures: ``calibration`` (a recalibration's report), ``train`` (a "
        "training summary), ``compare`` (compare results by the other version's id)."
    )
    created_by: int | None
    created_by_name: str | None
    created_at: Timestamp
    active: bool = Field(description="The version the live cell runs (or runs next episode).")


class Promotion(_Out):
    """One promotion or rollback of a monitor version (newest first)."""

    id: int
    version_id: int
    cell: str | None = Field(description="The cell it applies to (None: every cell).")
    at: Timestamp
    by: int | None
    by_name: str | None
    reason: str
    rollback: bool


class JobProgress(_Out):
    """Where a job stands (empty before it starts)."""

    stage: str = Field("", description="What it does now, in words.")
    done: float | None = None
    total: float | None = None
    message: str = ""
    eta_s: float | None = Field(None, description="Seconds left, estimated (None: unknown).")


class Job(_Out):
    """A background job (``backend.runtime.jobs.JobRunner``)."""

    id: int
    kind: JobKind
    status: JobStatus
    params: JSONObject
    estimate: JSONObject | None
    progress: JobProgress | None
    result: JSONObject | None = Field(
        description="When done: ``version_id`` of a new version, or a compare's report."
    )
    error: str | None
    work_dir: str | None
    pid: int | None
    host: str | None
    created_by: int | None
    created_by_name: str | None
    created_at: Timestamp
    started_at: Timestamp | None
    ended_at: Timestamp | None


class JobEstimate(_Out):
    """What a job would take before it starts (``JobRunner.estimate``): its size and time in
    a few numbers, and the runner's whole estimate in ``detail``."""

    kind: JobKind
    frames: int | None = Field(description="Recorded frames it reads (None: not known).")
    windows: int | None = Field(description="Windows it fits or scores (per arm).")
    sessions: int | None = Field(description="Sessions or episodes it reads.")
    seconds: float | None = Field(description="Its expected wall time on this server (s).")
    detail: JSONObject


# --------------------------------------------------------------------------- errors


class FieldError(_Out):
    """One invalid part of a request."""

    loc: list[str | int] = Field(description="Where: path, query or body, then the field.")
    msg: str
    type: str = Field(description="The kind of error (pydantic's error type).")


class Error(_Out):
    """The body of every error answer (4xx)."""

    detail: str = Field(description="What was wrong and what to do.")
    errors: list[FieldError] | None = Field(
        None,
        description="On a 422 for a request that breaks its schema: each invalid part (absent "
        "when the server's own rule refused it, e.g. an unknown scenario).",
    )


ERRORS: dict[int, str] = {
    400: "A body that cannot be parsed, or a value the server refuses (the detail says which).",
    401: "Not logged in, or the login expired: log in (POST /api/auth/login).",
    403: "The role is too weak, or a mutating request lacks the login's X-CSRF-Token.",
    404: "No such id, or what it names is gone.",
    409: "It conflicts with the stored state (a name taken, the last admin, not pending).",
    422: "A path, query or body that breaks the documented rules; ``errors`` names each part.",
    503: "No live cell in this process.",
}


def error_responses(*codes: int) -> dict[int | str, dict[str, Any]]:
    """The OpenAPI ``responses`` of a route's error answers (each an :class:`Error`)."""
    return {code: {"model": Error, "description": ERRORS[code]} for code in codes}


__all__ = [
    "ERRORS",
    "MAX_ID",
    "Account",
    "ArmStatus",
    "AuditEntry",
    "CellLink",
    "CellPublic",
    "CellStatus",
    "CellSummary",
    "CellToken",
    "Error",
    "ExportResult",
    "FieldError",
    "Health",
    "HealthLive",
    "Id",
    "InterventionPublic",
    "Job",
    "JobEstimate",
    "JobProgress",
    "LabelPublic",
    "LastTrigger",
    "LatchCounts",
    "LiveStatus",
    "LoginResult",
    "Me",
    "MonitorVersion",
    "Offset",
    "Ok",
    "PendingIntervention",
    "Promotion",
    "ResolvedIntervention",
    "RunSession",
    "SessionEvent",
    "StoragePruned",
    "StorageStatus",
    "Timeline",
    "UserPublic",
    "error_responses",
]
