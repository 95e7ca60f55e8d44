"""Authentication for the dashboard (docs/dashboard.md, "Auth" and "Roles").

- Passwords: argon2 hashes through ``pwdlib`` (:func:`hash_password`, :func:`verify_password`).
- Logins: a random token (``secrets.token_urlsafe``) in the HttpOnly, SameSite=Strict cookie
  ``patchmon_session``; the database keeps only its SHA-256 (:func:`token_digest`), with an
  expiry (setting ``session_ttl_s``) and the login's CSRF token.
- CSRF (double submit): a mutating request (POST/PUT/PATCH/DELETE) authenticated by the cookie
  must carry the login's CSRF token in ``X-CSRF-Token``; otherwise 403.
- Login attempts are rate limited per client address and per username (:class:`RateLimiter`).
- Route dependencies: :data:`CurrentUser` (any logged-in role), :data:`OperatorUser`,
  :data:`AdminUser` (401 when anonymous, 403 when the role is too weak) and :data:`Login` (the
  login session itself); :func:`user_from_connection` checks the cookie of a plain HTTP request
  or a websocket (the ``/view/`` proxy).

The app keeps the store in ``app.state.store`` and the settings in ``app.state.settings``
(``backend.api.app.create_app``); this module reaches them through the request, so it imports no
store (the store imports the password functions from here).
"""

from __future__ import annotations

import hashlib
import math
import secrets
import threading
import time
from collections import deque
from collections.abc import Iterable
from typing import Annotated, Any

from fastapi import Depends, HTTPException, Request, Response, status
from starlette.concurrency import run_in_threadpool
from starlette.requests import HTTPConnection

from backend.data.db import ROLES
from backend.data.security import MIN_PASSWORD, hash_password, verify_password

COOKIE = "patchmon_session"
"""The login cookie's name."""
CSRF_HEADER = "X-CSRF-Token"
MUTATING = frozenset({"POST", "PUT", "PATCH", "DELETE"})

# --------------------------------------------------------------------------- passwords, tokens


def new_token() -> str:
    """A fresh random login token (the cookie's value)."""
    return secrets.token_urlsafe(32)


def new_csrf_token() -> str:
    """A fresh random CSRF token (the login response's ``csrf_token``)."""
    return secrets.token_urlsafe(24)


def token_digest(token: str) -> str:
    """The SHA-256 (hex) of a login token: what the database stores and looks up."""
    return hashlib.sha256(token.encode()).hexdigest()


def role_at_least(role: str, minimum: str) -> bool:
    """Whether ``role`` may do what ``minimum`` may (viewer < operator < admin)."""
    return role in ROLES and ROLES.index(role) >= ROLES.index(minimum)


# --------------------------------------------------------------------------- rate limit


class RateLimiter:
    """Failed logins per key in a sliding window: after ``max_failures`` within ``window_s``
    the key is blocked until its oldest failure leaves the window. Thread-safe, in memory (one
    process; a restart forgets)."""

    def __init__(self, max_failures: int = 5, window_s: float = 60.0) -> None:
        self.max_failures = max_failures
        self.window_s = window_s
        self._failures: dict[str, deque[float]] = {}
        self._lock = threading.Lock()

    def _recent(self, key: str, now: float) -> deque[float]:
        times = self._failures.setdefault(key, deque())
        while times and times[0] <= now - self.window_s:
            times.popleft()
        return times

    def retry_after(self, keys: Iterable[str], now: float | None = None) -> float | None:
        """Seconds until the most blocked of ``keys`` may try again (None: none is blocked)."""
        now = time.monotonic() if now is None else now
        waits = []
        with self._lock:
            for key in keys:
                times = self._recent(key, now)
                if len(times) >= self.max_failures:
                    waits.append(times[-self.max_failures] + self.window_s - now)
        return max(waits) if waits else None

    def fail(self, keys: Iterable[str], now: float | None = None) -> None:
        """Count one failed attempt against each of ``keys``."""
        now = time.monotonic() if now is None else now
        with self._lock:
            for key in keys:
                self._recent(key, now).append(now)

    def clear(self, keys: Iterable[str]) -> None:
        """Forget the failures of ``keys`` (after a successful login)."""
        with self._lock:
            for key in keys:
                self._failures.pop(key, None)


def limiter_keys(client: str, username: str) -> tuple[str, str]:
    """The rate limiter's keys of one attempt: its client address and its username."""
    return f"client:{client}", f"user:{username.strip().lower()}"


def too_many(retry_after: float) -> HTTPException:
    """429 with ``Retry-After`` (whole seconds, at least 1)."""
    seconds = max(1, math.ceil(retry_after))
    return HTTPException(
        status.HTTP_429_TOO_MANY_REQUESTS,
        f"too many failed logins; try again in {seconds} s",
        headers={"Retry-After": str(seconds)},
    )


# --------------------------------------------------------------------------- cookies


def set_login_cookie(response: Response, token: str, *, ttl_s: int, secure: bool) -> None:
    """Put the login token in the ``patchmon_session`` cookie (HttpOnly, SameSite=Strict)."""
    response.set_cookie(
        COOKIE, token, max_age=ttl_s, path="/", httponly=True, samesite="strict", secure=secure
    )


def clear_login_cookie(response: Response, *, secure: bool) -> None:
    """Remove the login cookie from the browser."""
    response.delete_cookie(COOKIE, path="/", httponly=True, samesite="strict", secure=secure)


def client_address(conn: HTTPConnection) -> str:
    """The peer's address (the direct peer: a proxy in front must be trusted to rate limit)."""
    return conn.client.host if conn.client else "unknown"


# --------------------------------------------------------------------------- dependencies


def _login_of(conn: HTTPConnection) -> dict[str, Any] | None:
    token = conn.cookies.get(COOKIE)
    if not token:
        return None
    return conn.app.state.store.get_login(token_sha256=token_digest(token))


async def user_from_connection(conn: HTTPConnection) -> dict[str, Any] | None:
    """The logged-in user of a request or websocket (by its cookie), or None: no cookie, an
    unknown or expired login, or a disabled account. Checks no CSRF token (a websocket upgrade
    is a GET; SameSite=Strict keeps other sites' pages from sending the cookie)."""
    login = await run_in_threadpool(_login_of, conn)
    return None if login is None else login["user"]


def current_login(request: Request) -> dict[str, Any]:
    """The request's login session (``{"id", "user", "csrf_token", "expires_at", ...}``).

    401 without a valid cookie; 403 for a mutating request whose ``X-CSRF-Token`` is not the
    login's CSRF token."""
    login = _login_of(request)
    if login is None:
        expired = request.cookies.get(COOKIE) is not None
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED,
            "login expired; log in again" if expired else "not logged in; log in first",
        )
    if request.method in MUTATING:
        sent = request.headers.get(CSRF_HEADER, "")
        if not secrets.compare_digest(sent.encode(), login["csrf_token"].encode()):
            raise HTTPException(
                status.HTTP_403_FORBIDDEN,
                f"missing or wrong {CSRF_HEADER} header; send the csrf_token of "
                "/api/auth/login or /api/auth/me",
            )
    return login


Login = Annotated[dict[str, Any], Depends(current_login)]
"""The current login session (401 without one; CSRF checked on mutating requests)."""


def _require(minimum: str) -> Any:
    def dependency(login: Login) -> dict[str, Any]:
        user = login["user"]
        if not role_at_least(user["role"], minimum):
            raise HTTPException(
                status.HTTP_403_FORBIDDEN,
                f"this needs the role {minimum} or above; {user['username']} is {user['role']}",
            )
        return user

    dependency.__name__ = f"require_{minimum}"
    return dependency


CurrentUser = Annotated[dict[str, Any], Depends(_require("viewer"))]
"""Any logged-in user (viewer, operator, admin)."""
OperatorUser = Annotated[dict[str, Any], Depends(_require("operator"))]
"""An operator or an admin."""
AdminUser = Annotated[dict[str, Any], Depends(_require("admin"))]
"""An admin."""

__all__ = [
    "COOKIE",
    "CSRF_HEADER",
    "MIN_PASSWORD",
    "AdminUser",
    "CurrentUser",
    "Login",
    "OperatorUser",
    "RateLimiter",
    "hash_password",
    "new_csrf_token",
    "new_token",
    "role_at_least",
    "token_digest",
    "user_from_connection",
    "verify_password",
]
