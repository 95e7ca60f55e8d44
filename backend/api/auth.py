"""Authentication for the dashboard (docs/dashboard.md, "Auth" and "Roles").

- Passwords: argon2 hashes through ``pwdlib`` (:func:`hash_password`, :func:`verify_password`).
- Logins: a random token (``secrets.token_urlsafe``) in the HttpOnly, SameSite=Strict cookie
  ``patchmon_session``; the database keeps only its SHA-256 (:func:`token_digest`), with an
  expiry (setting ``session_ttl_s``) and the login's CSRF token.
- CSRF (double submit): a mutating request (POST/PUT/PATCH/DELETE) authenticated by the cookie
  must carry the login's CSRF token in ``X-CSRF-Token``; otherwise 403.
- Failed logins are throttled per (client address, username) with a growing wait, and capped
  per address across usernames (:class:`LoginThrottle`); failures from elsewhere never lock an
  account out.
- The cookie is ``Secure`` over HTTPS and whenever the app is not bound to loopback
  (:func:`cookie_secure`).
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
import ipaddress
import math
import secrets
import threading
from collections import deque
from dataclasses import dataclass
from typing import Annotated, Any

from fastapi import Depends, HTTPException, Request, Response, status
from starlette.concurrency import run_in_threadpool
from starlette.requests import HTTPConnection

from backend.data.db import ROLES
from backend.data.security import MIN_PASSWORD, hash_password, verify_password
from patchmon.clock import SYSTEM_CLOCK, Clock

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


# --------------------------------------------------------------------------- login throttle


@dataclass
class _Pair:
    """One (address, account)'s run of failures."""

    failures: int = 0
    last: float = 0.0
    until: float = 0.0


class LoginThrottle:
    """Failed logins, throttled per (address, account) with backoff and capped per address.

    - (address, account): the first ``free_failures`` - 1 failures cost nothing; from the
      ``free_failures``-th on, each failure makes that pair wait ``base_s * 2**k`` seconds
      (k = 0, 1, 2, ...; at most ``max_wait_s``). A successful login clears the pair; a pair
      with no failure for ``forget_s`` is forgotten.
    - address: more than ``address_failures`` failures within ``address_window_s`` on any
      accounts (one address spraying names) block that address until the oldest leaves the
      window.

    An account is never locked as such: failures from other addresses never delay a login
    from this one. In memory (one ``serve`` process; a restart forgets, the audit log keeps
    every failure), thread-safe, timed on ``clock`` (a test passes a SimulatedClock); at most
    ``max_pairs`` pairs are kept, the stalest dropped first.
    """

    def __init__(
        self,
        *,
        clock: Clock = SYSTEM_CLOCK,
        free_failures: int = 5,
        base_s: float = 5.0,
        max_wait_s: float = 300.0,
        forget_s: float = 3600.0,
        address_failures: int = 20,
        address_window_s: float = 600.0,
        max_pairs: int = 10_000,
    ) -> None:
        if free_failures < 1 or address_failures < 1 or base_s <= 0 or max_wait_s < base_s:
            raise ValueError(
                "LoginThrottle needs free_failures, address_failures >= 1 and "
                "0 < base_s <= max_wait_s"
            )
        self.clock = clock
        self.free_failures = free_failures
        self.base_s = base_s
        self.max_wait_s = max_wait_s
        self.forget_s = forget_s
        self.address_failures = address_failures
        self.address_window_s = address_window_s
        self.max_pairs = max_pairs
        self._pairs: dict[tuple[str, str], _Pair] = {}
        self._addresses: dict[str, deque[float]] = {}
        self._lock = threading.Lock()

    @staticmethod
    def _key(address: str, username: str) -> tuple[str, str]:
        return address, username.strip().lower()

    def _recent(self, address: str, now: float) -> deque[float]:
        times = self._addresses.get(address)
        if times is None:
            return deque()
        while times and times[0] <= now - self.address_window_s:
            times.popleft()
        if not times:
            del self._addresses[address]
        return times

    def retry_after(self, address: str, username: str) -> float | None:
        """Seconds until ``username`` may try again from ``address`` (None: now)."""
        now = self.clock.monotonic()
        waits = []
        with self._lock:
            pair = self._pairs.get(self._key(address, username))
            if pair is not None and pair.until > now:
                waits.append(pair.until - now)
            times = self._recent(address, now)
            if len(times) >= self.address_failures:
                waits.append(times[-self.address_failures] + self.address_window_s - now)
        return max(waits) if waits else None

    def failed(self, address: str, username: str) -> None:
        """Count one failed login of ``username`` from ``address``."""
        now = self.clock.monotonic()
        with self._lock:
            key = self._key(address, username)
            pair = self._pairs.get(key)
            if pair is None or now - pair.last > self.forget_s:
                pair = self._pairs[key] = _Pair()
            pair.failures += 1
            pair.last = now
            k = pair.failures - self.free_failures
            if k >= 0:
                pair.until = now + min(self.max_wait_s, self.base_s * 2.0 ** min(k, 64))
            self._recent(address, now)
            self._addresses.setdefault(address, deque()).append(now)
            if len(self._pairs) > self.max_pairs:
                self._prune(now)

    def succeeded(self, address: str, username: str) -> None:
        """A successful login: forget that pair's failures (not the address's)."""
        with self._lock:
            self._pairs.pop(self._key(address, username), None)

    def _prune(self, now: float) -> None:
        for key in [k for k, p in self._pairs.items() if now - p.last > self.forget_s]:
            del self._pairs[key]
        excess = len(self._pairs) - self.max_pairs
        if excess > 0:
            stalest = sorted(self._pairs, key=lambda k: self._pairs[k].last)[:excess]
            for key in stalest:
                del self._pairs[key]
        for address in list(self._addresses):
            self._recent(address, now)


def too_many(retry_after: float) -> HTTPException:
    """429 with ``Retry-After`` (whole seconds, at least 1)."""
    seconds = max(1, math.ceil(retry_after))
    return HTTPException(
        status.HTTP_429_TOO_MANY_REQUESTS,
        f"too many failed logins; try again in {seconds} s",
        headers={"Retry-After": str(seconds)},
    )


# --------------------------------------------------------------------------- cookies


def is_loopback(host: str) -> bool:
    """Whether the bind address ``host`` is this machine only (127.0.0.0/8, ::1, localhost)."""
    if host.strip().lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def cookie_secure(request: Request) -> bool:
    """Whether the login cookie gets ``Secure``: with the setting ``secure_cookies``, over
    HTTPS (as uvicorn sees the request: its own TLS, or ``X-Forwarded-Proto: https`` from a
    trusted proxy), and whenever the app is bound to a non-loopback address (browsers then
    send the cookie back only over HTTPS)."""
    settings = request.app.state.settings
    return (
        bool(settings.secure_cookies)
        or request.url.scheme == "https"
        or not is_loopback(str(settings.host))
    )


def set_login_cookie(response: Response, token: str, *, ttl_s: int, secure: bool) -> None:
    """Put the login token in the ``patchmon_session`` cookie (HttpOnly, SameSite=Strict)."""
    response.set_cookie(
        COOKIE, token, max_age=ttl_s, path="/", httponly=True, samesite="strict", secure=secure
    )


def clear_login_cookie(response: Response, *, secure: bool) -> None:
    """Remove the login cookie from the browser."""
    response.delete_cookie(COOKIE, path="/", httponly=True, samesite="strict", secure=secure)


def client_address(conn: HTTPConnection) -> str:
    """The client's address as uvicorn reports it: the direct peer, or the ``X-Forwarded-For``
    client when ``serve --proxy-headers`` trusts the proxy it came through."""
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
    "LoginThrottle",
    "OperatorUser",
    "hash_password",
    "new_csrf_token",
    "new_token",
    "cookie_secure",
    "is_loopback",
    "role_at_least",
    "token_digest",
    "user_from_connection",
    "verify_password",
]
