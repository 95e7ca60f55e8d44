"""Security headers on every HTTP response of the app (docs/dashboard.md, "Security").

Every response gets ``X-Content-Type-Options: nosniff``, ``Referrer-Policy: no-referrer`` and a
``Content-Security-Policy`` chosen by path:

- the pages (``/login``, ``/live``, ``/review``, ``/static/*``): scripts and styles from the app
  only (inline ``style`` attributes allowed), images also ``data:``/``blob:`` (the review frame),
  the ``/view/`` iframe from the app, nothing may frame them (``frame-ancestors 'none'``,
  ``X-Frame-Options: DENY``);
- ``/view/*`` (viser's client, through the proxy): its single-file page decodes itself with an
  inline script and WebAssembly, injects its bundle inline, and the bundle evaluates a string
  as code, so inline scripts/styles, ``unsafe-eval`` and ``wasm-unsafe-eval`` are allowed
  there (a logged-in user's frame of the app's own page); only the app's own pages may frame
  it (``frame-ancestors 'self'``, ``X-Frame-Options: SAMEORIGIN``: ``/live`` embeds it);
- ``/api/docs`` (Swagger UI): its inline start script and its assets from the jsDelivr CDN;
- everything else (the JSON API): ``default-src 'none'; frame-ancestors 'none'``.

A header a route sets itself is kept. Websocket handshakes are left alone.
"""

from __future__ import annotations

from starlette.types import ASGIApp, Message, Receive, Scope, Send

PAGE_CSP = (
    "default-src 'self'; script-src 'self'; style-src 'self' 'unsafe-inline'; "
    "img-src 'self' data: blob:; connect-src 'self'; frame-src 'self'; "
    "frame-ancestors 'none'; base-uri 'none'; form-action 'self'; object-src 'none'"
)
VIEW_CSP = (
    "default-src 'self'; script-src 'self' 'unsafe-inline' 'unsafe-eval' 'wasm-unsafe-eval'; "
    "style-src 'self' 'unsafe-inline'; img-src 'self' data: blob:; font-src 'self' data:; "
    "connect-src 'self' data: blob:; worker-src 'self' blob:; media-src 'self' data: blob:; "
    "frame-ancestors 'self'; base-uri 'none'; form-action 'none'; object-src 'none'"
)
DOCS_CSP = (
    "default-src 'self'; script-src 'self' 'unsafe-inline' https://cdn.jsdelivr.net; "
    "style-src 'self' https://cdn.jsdelivr.net; img-src 'self' data: https:; "
    "connect-src 'self'; frame-ancestors 'none'; base-uri 'none'; object-src 'none'"
)
API_CSP = "default-src 'none'; frame-ancestors 'none'"

COMMON = {
    "x-content-type-options": "nosniff",
    "referrer-policy": "no-referrer",
}


def headers_for(path: str, view_prefix: str = "/view") -> dict[str, str]:
    """The security headers of a response to ``path`` (lower-case names)."""
    if path == view_prefix or path.startswith(view_prefix + "/"):
        return {**COMMON, "content-security-policy": VIEW_CSP, "x-frame-options": "SAMEORIGIN"}
    if path == "/api/docs":
        return {**COMMON, "content-security-policy": DOCS_CSP, "x-frame-options": "DENY"}
    if path == "/api" or path.startswith("/api/"):
        return {**COMMON, "content-security-policy": API_CSP, "x-frame-options": "DENY"}
    return {**COMMON, "content-security-policy": PAGE_CSP, "x-frame-options": "DENY"}


class SecurityHeaders:
    """ASGI middleware adding :func:`headers_for` to each HTTP response start."""

    def __init__(self, app: ASGIApp, view_prefix: str = "/view") -> None:
        self.app = app
        self.view_prefix = "/" + view_prefix.strip("/")

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        extra = headers_for(scope.get("path", ""), self.view_prefix)

        async def send_with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                raw = list(message.get("headers", []))
                present = {k.decode("latin-1").lower() for k, _ in raw}
                raw += [
                    (k.encode("latin-1"), v.encode("latin-1"))
                    for k, v in extra.items()
                    if k not in present
                ]
                message = {**message, "headers": raw}
            await send(message)

        await self.app(scope, receive, send_with_headers)


__all__ = ["API_CSP", "PAGE_CSP", "VIEW_CSP", "SecurityHeaders", "headers_for"]
