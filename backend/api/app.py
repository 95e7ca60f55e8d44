"""The dashboard's FastAPI app (docs/dashboard.md): REST API, static pages, the ``/view/``
proxy when given one.

    app = create_app(settings=get_settings(), store=Store(settings.database_url), live=service)
    uvicorn.run(app, host=settings.host, port=settings.port)

At start (the app's lifespan) the database is migrated to the newest version, sessions left
``running`` by a dead process are marked ``ended_abnormally``, and on a database without users
an ``admin`` account is created whose random password is printed once on stderr.

Errors are always JSON ``{"detail": "..."}`` (:class:`~backend.api.models.Error`; a request
that fails validation adds ``errors``, one ``{loc, msg, type}`` per invalid part): 401 not
logged in, 403 wrong role or CSRF token, 404 unknown id, 409 a conflict with the stored state,
422 a path, query or body that breaks the documented rules, 429 too many logins, 503 no live
cell or no job runner, and 400 for any other :class:`~patchmon.errors.PatchmonError` (its
message; never a traceback). The OpenAPI lists each route's errors; docs for logged-in users
at ``/api/docs``.
"""

from __future__ import annotations

import logging
import sys
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from importlib import metadata
from pathlib import Path
from typing import Any

from fastapi import APIRouter, FastAPI, Request, Response, status
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.responses import HTMLResponse, JSONResponse
from fastapi.staticfiles import StaticFiles
from starlette.concurrency import run_in_threadpool
from starlette.exceptions import HTTPException as StarletteHTTPException

from backend.api.auth import CurrentUser, LoginThrottle
from backend.api.headers import SecurityHeaders, headers_for
from backend.api.models import Health
from backend.api.routes import agent as agent_routes
from backend.api.routes import auth as auth_routes
from backend.api.routes import cells as cell_routes
from backend.api.routes import data as data_routes
from backend.api.routes import live as live_routes
from backend.api.routes import monitors as monitor_routes
from backend.api.routes.deps import MaybeLiveDep, StoreDep
from backend.api.routes.pages import STATIC, pages_router
from backend.data.migrate import upgrade
from backend.data.store import ConflictError, NotFoundError, Store
from backend.runtime.fleet import Fleet
from patchmon.clock import SYSTEM_CLOCK, Clock
from patchmon.errors import PatchmonError
from patchmon.settings import Settings

log = logging.getLogger(__name__)


def _version() -> str:
    try:
        return metadata.version("patchmon")
    except metadata.PackageNotFoundError:  # pragma: no cover - a source tree without install
        return "unknown"


def _startup(store: Store) -> None:
    """Migrate, close abandoned sessions, create the first admin (blocking: in a thread)."""
    upgrade(store.url)
    abandoned = store.mark_abandoned()
    if abandoned:
        log.warning(
            "%d session(s) left running by a dead process marked ended_abnormally", abandoned
        )
    password = store.ensure_admin()
    if password is not None:
        print(
            f"patchmon: created the user 'admin' with the password {password} "
            "(shown once: log in and change it, or add users with `patchmon users add`)",
            file=sys.stderr,
            flush=True,
        )


def _validation_detail(exc: RequestValidationError) -> str:
    parts = []
    for e in exc.errors():
        loc = ".".join(str(p) for p in e.get("loc", ()))
        parts.append(f"{loc}: {e.get('msg', 'invalid')}" if loc else str(e.get("msg")))
    return "; ".join(parts) or "invalid request"


def _install_error_handlers(app: FastAPI) -> None:
    def reply(code: int, detail: str, headers: dict[str, str] | None = None) -> Response:
        if code < 200 or code in (204, 304):  # no body allowed
            return Response(status_code=code, headers=headers)
        return JSONResponse({"detail": detail}, status_code=code, headers=headers)

    @app.exception_handler(StarletteHTTPException)
    async def http_error(_: Request, exc: StarletteHTTPException) -> Response:
        detail = exc.detail if isinstance(exc.detail, str) else str(exc.detail)
        return reply(exc.status_code, detail, exc.headers)

    @app.exception_handler(RequestValidationError)
    async def bad_request(_: Request, exc: RequestValidationError) -> JSONResponse:
        # the errors without their "input" (it may be a password)
        errors = [{k: v for k, v in e.items() if k in ("loc", "msg", "type")} for e in exc.errors()]
        return JSONResponse(
            {"detail": _validation_detail(exc), "errors": jsonable_encoder(errors)},
            status_code=status.HTTP_422_UNPROCESSABLE_CONTENT,
        )

    @app.exception_handler(NotFoundError)
    async def not_found(_: Request, exc: NotFoundError) -> JSONResponse:
        return reply(status.HTTP_404_NOT_FOUND, str(exc))

    @app.exception_handler(ConflictError)
    async def conflict(_: Request, exc: ConflictError) -> JSONResponse:
        return reply(status.HTTP_409_CONFLICT, str(exc))

    @app.exception_handler(PatchmonError)
    async def patchmon_error(_: Request, exc: PatchmonError) -> JSONResponse:
        return reply(status.HTTP_400_BAD_REQUEST, str(exc))

    @app.exception_handler(Exception)
    async def bug(request: Request, exc: Exception) -> JSONResponse:
        log.error("unhandled error in %s %s", request.method, request.url.path, exc_info=exc)
        # answered by Starlette's outermost middleware, outside SecurityHeaders: add them here
        headers = headers_for(request.url.path)
        detail = "internal error; see the server log"
        return reply(status.HTTP_500_INTERNAL_SERVER_ERROR, detail, headers)


def _meta_router(app: FastAPI) -> APIRouter:
    router = APIRouter()

    @router.get(
        "/api/health",
        tags=["meta"],
        response_model=Health,
        responses={503: {"model": Health, "description": "The database does not answer."}},
    )
    def health(response: Response, store: StoreDep, live: MaybeLiveDep) -> dict[str, Any]:
        """Liveness for anyone: database and live cell."""
        db_ok = store.ping()
        running = False
        if live is not None:
            try:
                running = bool(live.status().get("running", False))
            except Exception:  # the service's trouble is reported by /api/live
                log.exception("live.status() failed in /api/health")
        response.status_code = 200 if db_ok else 503
        return {
            "status": "ok" if db_ok else "error",
            "db": "ok" if db_ok else "error",
            "live": {"running": running},
            "version": _version(),
        }

    @router.get("/api/openapi.json", include_in_schema=False)
    def openapi(_: CurrentUser) -> dict[str, Any]:
        return app.openapi()

    @router.get("/api/docs", include_in_schema=False)
    def docs(_: CurrentUser) -> HTMLResponse:
        return get_swagger_ui_html(openapi_url="/api/openapi.json", title="patchmon API")

    return router


def create_app(
    *,
    settings: Settings,
    store: Store,
    live: Any = None,
    jobs: Any = None,
    fleet: Fleet | None = None,
    view_proxy: APIRouter | None = None,
    static_dir: Path | None = None,
    clock: Clock = SYSTEM_CLOCK,
) -> FastAPI:
    """The dashboard app over ``store`` (not migrated yet: the app does it at start).

    ``live``: the LiveService (``backend.runtime.live``; None: the live routes answer 503);
    ``jobs``: the JobRunner (``backend.runtime.jobs``; None: the job routes answer 503);
    ``fleet``: the cell agents' :class:`~backend.runtime.fleet.Fleet` (None: one over ``store``
    and ``clock``);
    ``view_proxy``: the ``/view/`` router, included as given; ``static_dir``: the pages'
    folder (default ``frontend/static/`` of the repository); ``clock``: what the login throttle
    times its waits on. Every HTTP response gets the security headers of
    :mod:`backend.api.headers`."""

    @asynccontextmanager
    async def lifespan(_: FastAPI) -> AsyncIterator[None]:
        await run_in_threadpool(_startup, store)
        yield

    app = FastAPI(
        title="patchmon dashboard",
        version=_version(),
        lifespan=lifespan,
        docs_url=None,
        redoc_url=None,
        openapi_url=None,
    )
    app.state.settings = settings
    app.state.store = store
    app.state.live = live
    app.state.jobs = jobs
    app.state.fleet = fleet if fleet is not None else Fleet(store, clock)
    app.state.login_limiter = LoginThrottle(clock=clock)
    app.add_middleware(SecurityHeaders)
    _install_error_handlers(app)
    app.include_router(_meta_router(app))
    app.include_router(auth_routes.router)
    app.include_router(live_routes.router)
    app.include_router(data_routes.router)
    app.include_router(monitor_routes.router)
    app.include_router(cell_routes.router)
    app.include_router(agent_routes.router)
    if view_proxy is not None:
        app.include_router(view_proxy)
    pages = STATIC if static_dir is None else static_dir
    app.include_router(pages_router(pages))
    app.mount("/static", StaticFiles(directory=pages, check_dir=False), name="static")
    return app


__all__ = ["create_app"]
