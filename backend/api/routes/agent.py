"""The cell agents' routes (``patchmon agent``; docs/deploy.md, "A fleet"): ``POST
/api/agent/sync`` and the long poll ``GET /api/agent/decisions``, over the app's
:class:`~backend.runtime.fleet.Fleet`.

Authenticated by a cell's bearer token (``Authorization: Bearer pmcell_...``), never by the login
cookie, so there is no CSRF check: 401 without a token or with an unknown or revoked one, 403
when the body's ``agent.name`` is not the token's cell, 422 for a body that breaks the wire's
bounds (``backend.runtime.fleet_wire``). A token is never logged or answered.
"""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Depends, HTTPException, Query, Request, status

from backend.api.models import error_responses
from backend.api.routes.deps import FleetDep
from backend.data.store_errors import ConflictError
from backend.runtime.fleet_wire import (
    DECISIONS_PATH,
    DECISIONS_WAIT_MAX_S,
    SYNC_PATH,
    DecisionsResponse,
    SyncRequest,
    SyncResponse,
)
from patchmon.errors import ConfigError

router = APIRouter(tags=["agent"])

BEARER = "bearer "


def _cell_of(request: Request, fleet: FleetDep) -> dict[str, Any]:
    header = request.headers.get("authorization", "")
    if not header.lower().startswith(BEARER):
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED,
            "a cell agent's request needs Authorization: Bearer <its token>",
            headers={"WWW-Authenticate": "Bearer"},
        )
    cell = fleet.authenticate(header[len(BEARER) :].strip())
    if cell is None:
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED,
            "unknown or revoked cell token; an admin issues one with `patchmon admin cell add`",
            headers={"WWW-Authenticate": "Bearer"},
        )
    return cell


AgentCell = Annotated[dict[str, Any], Depends(_cell_of)]

AGENT_ERRORS = error_responses(400, 401, 403, 409, 422)


@router.post(SYNC_PATH, response_model=SyncResponse, responses=AGENT_ERRORS)
def sync(body: SyncRequest, cell: AgentCell, fleet: FleetDep) -> SyncResponse:
    """One sync of a cell agent: its status, view frame, the rows the cursor says the dashboard
    lacks and the acks of applied decisions; the cursor (from the database) and the decisions
    it has not acked."""
    if body.agent.name != cell["name"]:
        raise HTTPException(
            status.HTTP_403_FORBIDDEN,
            f"this token is cell {cell['name']!r}'s, not {body.agent.name!r}'s",
        )
    try:
        return fleet.sync(cell["name"], body)
    except ConfigError as exc:
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, str(exc)) from None
    except ConflictError as exc:  # the agent's ids began again (a wiped data dir)
        raise HTTPException(status.HTTP_409_CONFLICT, str(exc)) from None


@router.get(DECISIONS_PATH, response_model=DecisionsResponse, responses=error_responses(401, 422))
def decisions(
    cell: AgentCell,
    fleet: FleetDep,
    wait_s: Annotated[float, Query(ge=0, le=DECISIONS_WAIT_MAX_S)] = 20.0,
) -> DecisionsResponse:
    """The cell's decisions not acked yet, as soon as there is one (``[]`` after ``wait_s``)."""
    return DecisionsResponse(decisions=fleet.wait_decisions(cell["name"], wait_s))
