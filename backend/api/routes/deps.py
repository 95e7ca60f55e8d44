"""Dependencies shared by the routes, as ``Annotated`` aliases: the store, the settings, the
login throttle, the live service and the fleet of cell agents of the app (``app.state``, set by
:func:`backend.api.app.create_app`)."""

from __future__ import annotations

from typing import Annotated, Any, Protocol

from fastapi import Depends, HTTPException, Request, status

from backend.api.auth import LoginThrottle
from backend.data.store import Store
from backend.runtime.fleet import Fleet
from patchmon.settings import Settings


class LiveControl(Protocol):
    """What the routes call on the live service (``backend.runtime.live.LiveService``).

    Each call returns the status dict (:class:`backend.api.models.LiveStatus`), approve and deny
    the closed intervention. ``inject``/``reconnect`` raise ``ConfigError`` for bad values;
    approve/deny ``LookupError`` for an unknown id and ``ValueError`` when it is not pending."""

    def status(self) -> dict[str, Any]: ...
    def start(self) -> dict[str, Any]: ...
    def stop(self) -> dict[str, Any]: ...
    def inject(self, scenario: str, arm: str | None, variant: str | None, **kw: Any) -> dict: ...
    def reconnect(self, arm: str | None, **kw: Any) -> dict[str, Any]: ...
    def approve(self, intervention_id: int, **kw: Any) -> dict[str, Any]: ...
    def deny(self, intervention_id: int, **kw: Any) -> dict[str, Any]: ...


def get_store(request: Request) -> Store:
    """The app's store."""
    return request.app.state.store


def get_settings_of_app(request: Request) -> Settings:
    """The app's settings."""
    return request.app.state.settings


def get_login_limiter(request: Request) -> LoginThrottle:
    """The app's throttle of failed logins."""
    return request.app.state.login_limiter


def get_live_or_none(request: Request) -> LiveControl | None:
    """The app's live service, or None when this process runs no live cell."""
    return request.app.state.live


def get_live(live: Annotated[LiveControl | None, Depends(get_live_or_none)]) -> LiveControl:
    """The app's live service; 503 when this process runs no live cell."""
    if live is None:
        raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, "no live cell in this process")
    return live


def get_fleet(request: Request) -> Fleet:
    """The app's fleet of cell agents."""
    return request.app.state.fleet


StoreDep = Annotated[Store, Depends(get_store)]
FleetDep = Annotated[Fleet, Depends(get_fleet)]
SettingsDep = Annotated[Settings, Depends(get_settings_of_app)]
LimiterDep = Annotated[LoginThrottle, Depends(get_login_limiter)]
MaybeLiveDep = Annotated[LiveControl | None, Depends(get_live_or_none)]
LiveDep = Annotated[LiveControl, Depends(get_live)]
