"""The cells of this dashboard (docs/dashboard.md, "Cells"): its own live cell (``local``, when
the process runs one) and every registered cell agent (:mod:`backend.runtime.fleet`).

- ``GET /api/cells``: each cell's health (connected, last seen, state, pending interventions);
  a disconnected agent is listed with what the database holds of it.
- ``GET /api/cells/{name}``: its status; ``GET /api/cells/{name}/view.jpg``: an agent's newest
  view frame (404 none yet).
- ``POST /api/cells/{name}/start|stop|inject|reconnect`` (operator): relayed to the agent, which
  applies it and acks (409 with the agent's error, when it is not connected, or when no ack
  comes in time); on ``local`` the live service's own calls. Audited as ``cell.<action>``.
- Admin: ``POST /api/cells`` registers an agent and answers its token (shown this once),
  ``POST /api/cells/{name}/token`` rotates it, ``DELETE /api/cells/{name}/token`` revokes it
  (the store audits each).
"""

from __future__ import annotations

import socket
from typing import Annotated, Any

from fastapi import APIRouter, HTTPException, Path, Response, status
from pydantic import BaseModel, ConfigDict, Field

from backend.api.auth import AdminUser, CurrentUser, OperatorUser
from backend.api.models import CellPublic, CellStatus, CellSummary, CellToken, error_responses
from backend.api.routes.deps import FleetDep, LiveControl, MaybeLiveDep, StoreDep
from backend.api.routes.live import InjectBody, ReconnectBody
from backend.runtime.fleet import LOCAL_CELL, add_cell, decode_view, rotate_cell
from backend.runtime.fleet_wire import CELL_NAME_RE
from patchmon.errors import ConfigError, DriverError

router = APIRouter(prefix="/api/cells", tags=["cells"])

CellName = Annotated[str, Path(pattern=CELL_NAME_RE, description="A cell's name.")]

READ = error_responses(401, 404, 422)
ACT = error_responses(400, 401, 403, 404, 409, 422, 503)
ADMIN = error_responses(400, 401, 403, 404, 409, 422)


class CellCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")
    name: str = Field(pattern=CELL_NAME_RE, description="The agent's --name.")


def _local(live: LiveControl) -> dict[str, Any]:
    s = live.status()
    running = bool(s.get("running"))
    return {
        "name": LOCAL_CELL,
        "kind": "local",
        "connected": True,
        "last_seen": None,
        "age_s": None,
        "state": "error" if s.get("error") else ("running" if running else "idle"),
        "episode": s.get("episode") or {},
        "session_id": s.get("session_id"),
        "pending": len(s.get("pending") or []),
        "monitor_version_id": s.get("monitor_version_id"),
        "driver": str(s.get("driver") or ""),
        "host": socket.gethostname(),
        "revoked": False,
    }


def _target(name: str, live: LiveControl | None, fleet: FleetDep) -> Any:
    """The local live service (``local``) or the agent's :class:`RemoteCell`."""
    if name == LOCAL_CELL:
        if live is None:
            raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, "no live cell in this process")
        return live
    return fleet.cell(name)  # NotFoundError: 404


def _status(name: str, target: Any, result: dict[str, Any]) -> dict[str, Any]:
    if name == LOCAL_CELL:
        return {**result, "cell": LOCAL_CELL, "kind": "local", "link": None}
    return result


@router.get("", response_model=list[CellSummary], responses=error_responses(401))
def list_cells(_: CurrentUser, live: MaybeLiveDep, fleet: FleetDep) -> list[dict[str, Any]]:
    """The local cell (when this process runs one), then every registered agent by name."""
    return ([_local(live)] if live is not None else []) + fleet.summaries()


@router.post("", response_model=CellToken, status_code=201, responses=ADMIN)
def create_cell(body: CellCreate, user: AdminUser, store: StoreDep) -> dict[str, Any]:
    """Register a cell agent; its bearer token, shown this once (409: the name is taken)."""
    try:
        return add_cell(store, body.name, by=user["id"])
    except ConfigError as exc:
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, str(exc)) from None


@router.get("/{name}", response_model=CellStatus, responses=READ)
def cell_status(
    name: CellName, _: CurrentUser, live: MaybeLiveDep, fleet: FleetDep
) -> dict[str, Any]:
    """One cell's status (an agent's as of its last sync, with ``link``)."""
    if name == LOCAL_CELL and live is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, "no live cell in this process")
    target = _target(name, live, fleet)
    return _status(name, target, target.status())


@router.get(
    "/{name}/view.jpg",
    response_class=Response,
    responses={
        200: {"content": {"image/jpeg": {}}, "description": "The newest view frame."},
        **READ,
    },
)
def cell_view(name: CellName, _: CurrentUser, fleet: FleetDep) -> Response:
    """An agent cell's newest view frame (its top camera, JPEG; 404 when none came yet), with
    ``X-Frame-Time`` (session s), ``X-Frame-Wall`` (unix s when the cell made it) and
    ``X-Frame-Size`` (``WxH``)."""
    fleet.cell(name)
    frame = fleet.view(name)
    if frame is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"cell {name} sent no view frame yet")
    return Response(
        decode_view(frame),
        media_type="image/jpeg",
        headers={
            "Cache-Control": "no-store",
            "X-Frame-Time": f"{frame.t:.3f}",
            "X-Frame-Wall": f"{frame.wall:.3f}",
            "X-Frame-Size": f"{frame.width}x{frame.height}",
        },
    )


def _act(name: str, call: Any) -> dict[str, Any]:
    try:
        return call()
    except ConfigError as exc:
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, str(exc)) from None
    except DriverError as exc:
        raise HTTPException(status.HTTP_409_CONFLICT, f"reconnect failed: {exc}") from None
    except ValueError as exc:
        raise HTTPException(status.HTTP_409_CONFLICT, str(exc)) from None


def _audited(
    name: str, action: str, user: dict[str, Any], store: StoreDep, detail: dict[str, Any]
) -> None:
    store.audit(user_id=user["id"], action=f"cell.{action}", target=f"cell:{name}", detail=detail)


def _start_or_stop(
    verb: str, name: str, user: dict[str, Any], live, fleet, store: StoreDep
) -> dict[str, Any]:
    """Start or stop the cell (``verb``; relayed to an agent as the user) and audit it."""
    target = _target(name, live, fleet)
    kw = {} if name == LOCAL_CELL else {"user": user}
    result = _status(name, target, _act(name, lambda: getattr(target, verb)(**kw)))
    _audited(name, verb, user, store, {})
    return result


@router.post("/{name}/start", response_model=CellStatus, responses=ACT)
def cell_start(
    name: CellName, user: OperatorUser, live: MaybeLiveDep, fleet: FleetDep, store: StoreDep
) -> dict[str, Any]:
    """Start the cell (relayed to its agent)."""
    return _start_or_stop("start", name, user, live, fleet, store)


@router.post("/{name}/stop", response_model=CellStatus, responses=ACT)
def cell_stop(
    name: CellName, user: OperatorUser, live: MaybeLiveDep, fleet: FleetDep, store: StoreDep
) -> dict[str, Any]:
    """Stop the cell (relayed to its agent)."""
    return _start_or_stop("stop", name, user, live, fleet, store)


@router.post("/{name}/inject", response_model=CellStatus, responses=ACT)
def cell_inject(
    name: CellName,
    body: InjectBody,
    user: OperatorUser,
    live: MaybeLiveDep,
    fleet: FleetDep,
    store: StoreDep,
) -> dict[str, Any]:
    """End the cell's episode; the next runs this disturbance scenario (relayed)."""
    target = _target(name, live, fleet)
    extra = {"seed": body.seed} if body.seed is not None else {}
    result = _status(
        name,
        target,
        _act(
            name, lambda: target.inject(body.scenario, body.arm, body.variant, user=user, **extra)
        ),
    )
    if name != LOCAL_CELL:  # the local service audits an injection itself
        _audited(name, "inject", user, store, body.model_dump())
    return result


@router.post("/{name}/reconnect", response_model=CellStatus, responses=ACT)
def cell_reconnect(
    name: CellName,
    body: ReconnectBody,
    user: OperatorUser,
    live: MaybeLiveDep,
    fleet: FleetDep,
    store: StoreDep,
) -> dict[str, Any]:
    """Reconnect a rig's faulted arm (relayed; never automatic)."""
    target = _target(name, live, fleet)
    result = _status(name, target, _act(name, lambda: target.reconnect(body.arm, user=user)))
    if name != LOCAL_CELL:
        _audited(name, "reconnect", user, store, body.model_dump())
    return result


@router.post("/{name}/token", response_model=CellToken, responses=ADMIN)
def rotate_token(name: CellName, user: AdminUser, store: StoreDep) -> dict[str, Any]:
    """A new token for the cell (shown this once); the old one stops working."""
    return rotate_cell(store, name, by=user["id"])


@router.delete("/{name}/token", response_model=CellPublic, responses=ADMIN)
def revoke_token(name: CellName, user: AdminUser, store: StoreDep) -> dict[str, Any]:
    """Revoke the cell's token: its agent gets 401 (and holds its arms) until a rotate."""
    return store.revoke_cell(name, by=user["id"])
