"""Login, logout, the current user; user administration and the audit log (admins)."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from fastapi import APIRouter, HTTPException, Query, Request, Response, status
from pydantic import BaseModel, ConfigDict, Field

from backend.api.auth import (
    COOKIE,
    AdminUser,
    Login,
    clear_login_cookie,
    client_address,
    cookie_secure,
    new_csrf_token,
    new_token,
    set_login_cookie,
    token_digest,
    too_many,
)
from backend.api.models import (
    Account,
    AuditEntry,
    Error,
    Id,
    LoginResult,
    Me,
    Offset,
    Ok,
    error_responses,
)
from backend.api.routes.deps import LimiterDep, SettingsDep, StoreDep
from backend.data.db import ROLES
from backend.data.security import MIN_PASSWORD
from backend.data.store import USERNAME

router = APIRouter(prefix="/api", tags=["auth"])

Role = Literal[ROLES]  # type: ignore[valid-type]


class LoginBody(BaseModel):
    model_config = ConfigDict(extra="forbid")
    username: str = Field(min_length=1, max_length=64)
    password: str = Field(min_length=1, max_length=1024)


Password = Annotated[
    str, Field(min_length=MIN_PASSWORD, max_length=1024, description="At least 8 characters.")
]


class NewUser(BaseModel):
    model_config = ConfigDict(extra="forbid")
    username: str = Field(pattern=USERNAME.pattern, description="1-64 letters, digits and . _ - @")
    password: Password
    role: Role


class UserChange(BaseModel):
    model_config = ConfigDict(extra="forbid")
    role: Role | None = None
    password: Password | None = None


def _public(user: dict[str, Any]) -> dict[str, Any]:
    return {k: user[k] for k in ("id", "username", "role")}


_TOO_MANY = {
    429: {
        "model": Error,
        "description": "Too many failed logins of this name from this address, or from this "
        "address on any names: wait ``Retry-After`` seconds.",
        "headers": {
            "Retry-After": {
                "description": "Seconds until this name may try again from this address.",
                "schema": {"type": "integer", "minimum": 1},
            }
        },
    }
}


@router.post(
    "/auth/login",
    response_model=LoginResult,
    responses={**_TOO_MANY, **error_responses(400, 401, 422)},
)
def login(
    body: LoginBody,
    request: Request,
    response: Response,
    store: StoreDep,
    settings: SettingsDep,
    limiter: LimiterDep,
) -> dict[str, Any]:
    """Log in: sets the ``patchmon_session`` cookie; returns the user and the CSRF token to
    send as ``X-CSRF-Token`` on every mutating request. 401 for a wrong name or password; 429
    (``Retry-After``, the password not checked) while this name waits after repeated failures
    from this address, or while this address has failed on too many names."""
    client = client_address(request)
    wait = limiter.retry_after(client, body.username)
    if wait is not None:
        raise too_many(wait)
    user = store.authenticate(username=body.username, password=body.password)
    if user is None:
        limiter.failed(client, body.username)
        store.login_failed(username=body.username, client=client)
        raise HTTPException(status.HTTP_401_UNAUTHORIZED, "wrong username or password")
    limiter.succeeded(client, body.username)
    token, csrf = new_token(), new_csrf_token()
    store.create_login(
        user_id=user["id"],
        token_sha256=token_digest(token),
        csrf_token=csrf,
        client=client,
        ttl_s=settings.session_ttl_s,
    )
    set_login_cookie(response, token, ttl_s=settings.session_ttl_s, secure=cookie_secure(request))
    return {"user": _public(user), "csrf_token": csrf}


@router.post("/auth/logout", response_model=Ok, responses=error_responses(401, 403))
def logout(login: Login, request: Request, response: Response, store: StoreDep) -> dict[str, bool]:
    """End this login and clear its cookie."""
    store.delete_login(token_sha256=token_digest(request.cookies[COOKIE]), by=login["user"]["id"])
    clear_login_cookie(response, secure=cookie_secure(request))
    return {"ok": True}


@router.get("/auth/me", response_model=Me, responses=error_responses(401))
def me(login: Login) -> dict[str, Any]:
    """The logged-in user and the login's CSRF token (for a page reload)."""
    return {
        "user": _public(login["user"]),
        "csrf_token": login["csrf_token"],
        "expires_at": login["expires_at"],
    }


@router.get(
    "/users", tags=["users"], response_model=list[Account], responses=error_responses(401, 403)
)
def list_users(_: AdminUser, store: StoreDep) -> list[dict[str, Any]]:
    """All accounts."""
    return store.list_users()


@router.post(
    "/users",
    tags=["users"],
    status_code=status.HTTP_201_CREATED,
    response_model=Account,
    responses=error_responses(400, 401, 403, 409, 422),
)
def create_user(body: NewUser, admin: AdminUser, store: StoreDep) -> dict[str, Any]:
    """A new account (409 when the name is taken)."""
    return store.create_user(
        username=body.username, password=body.password, role=body.role, by=admin["id"]
    )


@router.patch(
    "/users/{user_id}",
    tags=["users"],
    response_model=Account,
    responses=error_responses(400, 401, 403, 404, 409, 422),
)
def update_user(user_id: Id, body: UserChange, admin: AdminUser, store: StoreDep) -> dict[str, Any]:
    """Change a role and/or a password (a new password ends that user's logins; 409 when it
    would leave no admin)."""
    return store.update_user(user_id, by=admin["id"], role=body.role, password=body.password)


@router.delete(
    "/users/{user_id}",
    tags=["users"],
    response_model=Account,
    responses=error_responses(401, 403, 404, 409, 422),
)
def delete_user(user_id: Id, admin: AdminUser, store: StoreDep) -> dict[str, Any]:
    """Disable an account: it can no longer log in, its logins end, and what it did keeps its
    name (labels, decisions, audit). 409 for the last admin."""
    return store.disable_user(user_id, by=admin["id"])


@router.get(
    "/audit",
    tags=["users"],
    response_model=list[AuditEntry],
    responses=error_responses(401, 403, 422),
)
def audit_log(
    _: AdminUser,
    store: StoreDep,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
    offset: Offset = 0,
) -> list[dict[str, Any]]:
    """The audit log, newest first: who did what, when."""
    return store.list_audit(limit=limit, offset=offset)
