"""The static pages (``frontend/static/``): ``/`` → ``/live``; ``/login`` for anyone; ``/live``,
``/review`` and ``/monitors`` for a logged-in user (others are sent to ``/login?next=...``);
``/static/*`` (the pages' scripts and styles, public so the login page can load them)."""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter, HTTPException, Request, status
from fastapi.responses import FileResponse, RedirectResponse, Response

from backend.api.auth import user_from_connection

STATIC = Path(__file__).resolve().parents[3] / "frontend" / "static"
"""The pages' folder in the repository (written by the frontend)."""


def pages_router(static_dir: Path) -> APIRouter:
    """The page routes over the HTML files in ``static_dir``."""
    router = APIRouter(include_in_schema=False)

    def page(name: str) -> FileResponse:
        path = static_dir / f"{name}.html"
        if not path.is_file():
            raise HTTPException(
                status.HTTP_404_NOT_FOUND, f"page {name}.html is missing from {static_dir}"
            )
        return FileResponse(path, media_type="text/html", headers={"Cache-Control": "no-store"})

    async def logged_in_page(request: Request, name: str) -> Response:
        if await user_from_connection(request) is None:
            return RedirectResponse(f"/login?next=/{name}", status.HTTP_303_SEE_OTHER)
        return page(name)

    @router.get("/")
    def root() -> RedirectResponse:
        return RedirectResponse("/live", status.HTTP_307_TEMPORARY_REDIRECT)

    @router.get("/login")
    def login_page() -> FileResponse:
        return page("login")

    @router.get("/live")
    async def live_page(request: Request) -> Response:
        return await logged_in_page(request, "live")

    @router.get("/review")
    async def review_page(request: Request) -> Response:
        return await logged_in_page(request, "review")

    @router.get("/monitors")
    async def monitors_page(request: Request) -> Response:
        return await logged_in_page(request, "monitors")

    return router
