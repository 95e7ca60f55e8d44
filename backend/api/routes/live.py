"""The live cell (status, start, stop, inject, reconnect) and the interventions (list, approve,
deny), over the live service given to :func:`backend.api.app.create_app` as ``live``
(:class:`~backend.api.routes.deps.LiveControl`; without one they answer 503). An intervention
of a session a cell agent uploaded is decided by that agent's cell
(:class:`~backend.runtime.fleet.RemoteCell`), the others by the live service.

Errors: a bad scenario, arm or driver 422; no rig session or a failed reconnect 409; an unknown
intervention 404, one that is not pending 409. Starting and stopping are audited here; the
service audits an injection itself, and the store audits approving and denying when the
service closes the intervention (``Store.close_intervention``).
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from fastapi import APIRouter, HTTPException, Query, status
from pydantic import BaseModel, ConfigDict, Field

from backend.api.auth import CurrentUser, OperatorUser
from backend.api.models import Id, InterventionPublic, LiveStatus, error_responses
from backend.api.routes.deps import FleetDep, LiveControl, LiveDep, MaybeLiveDep, StoreDep
from backend.data.db import INTERVENTION_STATUSES
from patchmon.errors import ConfigError, DriverError

router = APIRouter(prefix="/api", tags=["live"])

StatusFilter = Literal[INTERVENTION_STATUSES]  # type: ignore[valid-type]

STATUS = error_responses(401, 503)
CONTROL = error_responses(401, 403, 503)
ACT = error_responses(400, 401, 403, 409, 422, 503)
DECIDE = error_responses(401, 403, 404, 409, 422, 503)


class InjectBody(BaseModel):
    model_config = ConfigDict(extra="forbid")
    scenario: str = Field(min_length=1, max_length=32, description="C1, C2, C3, C4 or rack.")
    arm: str | None = Field(None, max_length=16, description="left or right (the target arm).")
    variant: str | None = Field(None, max_length=64)
    seed: int | None = Field(
        None, ge=0, le=2**31 - 1, description="The episode's seed (default: the next one)."
    )


class ReconnectBody(BaseModel):
    model_config = ConfigDict(extra="forbid")
    arm: str | None = Field(
        None, max_length=16, description="left or right (default: every faulted arm)."
    )


class DenyBody(BaseModel):
    model_config = ConfigDict(extra="forbid")
    reason: str = Field("", max_length=1000)


@router.get("/live", response_model=LiveStatus, responses=STATUS)
def live_status(_: CurrentUser, live: LiveDep) -> dict[str, Any]:
    """The LiveService's status (docs/dashboard.md, "Live status")."""
    return live.status()


@router.post("/live/start", response_model=LiveStatus, responses=CONTROL)
def live_start(user: OperatorUser, live: LiveDep, store: StoreDep) -> dict[str, Any]:
    """Start the live cell; its status."""
    result = live.start()
    store.audit(user_id=user["id"], action="live.start", target="live", detail={})
    return result


@router.post("/live/stop", response_model=LiveStatus, responses=CONTROL)
def live_stop(user: OperatorUser, live: LiveDep, store: StoreDep) -> dict[str, Any]:
    """Stop the live cell; its status."""
    result = live.stop()
    store.audit(user_id=user["id"], action="live.stop", target="live", detail={})
    return result


@router.post("/live/inject", response_model=LiveStatus, responses=ACT)
def live_inject(body: InjectBody, user: OperatorUser, live: LiveDep) -> dict[str, Any]:
    """End the current episode; the next one runs this disturbance scenario. 422 for a
    scenario or arm the cell does not know."""
    try:
        extra = {"seed": body.seed} if body.seed is not None else {}
        return live.inject(body.scenario, body.arm, body.variant, user=user, **extra)
    except ConfigError as exc:
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, str(exc)) from None


@router.post("/live/reconnect", response_model=LiveStatus, responses=ACT)
def live_reconnect(body: ReconnectBody, user: OperatorUser, live: LiveDep) -> dict[str, Any]:
    """Reconnect a real rig's faulted arm (after its watchdog fired or an e-stop): never
    automatic, always an operator's action (audited). 422 off a rig, 409 with no session."""
    try:
        return live.reconnect(body.arm, user=user)
    except ConfigError as exc:
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, str(exc)) from None
    except DriverError as exc:  # the driver could not reconnect: say why, the arm stays faulted
        raise HTTPException(status.HTTP_409_CONFLICT, f"reconnect failed: {exc}") from None
    except ValueError as exc:
        raise HTTPException(status.HTTP_409_CONFLICT, str(exc)) from None


@router.get(
    "/interventions",
    tags=["interventions"],
    response_model=list[InterventionPublic],
    responses=error_responses(401, 422),
)
def list_interventions(
    _: CurrentUser,
    store: StoreDep,
    status_: Annotated[StatusFilter | None, Query(alias="status")] = None,
) -> list[dict[str, Any]]:
    """Interventions, oldest first (``?status=pending``: the ones waiting for an operator)."""
    return store.list_interventions(status=status_)


def _decider(
    intervention_id: int, live: LiveControl | None, fleet: FleetDep, store: StoreDep
) -> LiveControl:
    """Who decides an intervention: the agent's cell that asked (its session came from an
    agent), else this process's live cell (503 when there is none)."""
    remote = store.remote_intervention(intervention_id)
    if remote is not None:
        return fleet.cell(remote[0])
    if live is None:
        raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, "no live cell in this process")
    return live


def _decide(call: Any, intervention_id: int) -> dict[str, Any]:
    try:
        return call()
    except LookupError:
        raise HTTPException(
            status.HTTP_404_NOT_FOUND, f"intervention {intervention_id} not found"
        ) from None
    except ValueError as exc:  # ConfigError is a ValueError too
        raise HTTPException(status.HTTP_409_CONFLICT, str(exc)) from None


@router.post(
    "/interventions/{intervention_id}/approve",
    tags=["interventions"],
    response_model=InterventionPublic,
    responses=DECIDE,
)
def approve(
    intervention_id: Id, user: OperatorUser, live: MaybeLiveDep, fleet: FleetDep, store: StoreDep
) -> dict[str, Any]:
    """Approve a pending human intervention (404 unknown, 409 not pending); one of an agent's
    cell is relayed to that cell (409 when it is not connected or does not confirm)."""
    cell = _decider(intervention_id, live, fleet, store)
    return _decide(lambda: cell.approve(intervention_id, user=user), intervention_id)


@router.post(
    "/interventions/{intervention_id}/deny",
    tags=["interventions"],
    response_model=InterventionPublic,
    responses={**DECIDE, **error_responses(400)},
)
def deny(
    intervention_id: Id,
    user: OperatorUser,
    live: MaybeLiveDep,
    fleet: FleetDep,
    store: StoreDep,
    body: DenyBody | None = None,
) -> dict[str, Any]:
    """Deny a pending human intervention, with an optional reason (404 unknown, 409 not
    pending); one of an agent's cell is relayed to that cell."""
    reason = body.reason if body is not None else ""
    cell = _decider(intervention_id, live, fleet, store)
    return _decide(lambda: cell.deny(intervention_id, user=user, reason=reason), intervention_id)
