"""Dependencies shared by the routes: the store, the settings and the live service of the app
(``app.state``, set by :func:`backend.api.app.create_app`)."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import Depends, HTTPException, Request, status

from backend.data.store import Store
from patchmon.settings import Settings


def get_store(request: Request) -> Store:
    """The app's store."""
    return request.app.state.store


def get_settings_of_app(request: Request) -> Settings:
    """The app's settings."""
    return request.app.state.settings


def get_live(request: Request) -> Any:
    """The app's LiveService; 503 when this process runs no live cell."""
    live = request.app.state.live
    if live is None:
        raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, "no live cell in this process")
    return live


StoreDep = Annotated[Store, Depends(get_store)]
SettingsDep = Annotated[Settings, Depends(get_settings_of_app)]
LiveDep = Annotated[Any, Depends(get_live)]
"""The LiveService (status/start/stop/inject/approve/deny; see ``backend.api.routes.live``)."""
