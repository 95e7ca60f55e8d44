"""The /view/ proxy in front of viser: the real live view (a keyed viser server), a real
uvicorn app with just the proxy router, real HTTP and websocket clients.

Most tests use a stand-in cookie check as ``authorize``; the last ones run the real app (real
SQLite, the login cookie of backend/api/auth.py) with a viewer's login.
"""

from __future__ import annotations

import asyncio
import socket
import threading
import time
from collections.abc import Iterator

import httpx
import pytest
import uvicorn
import viser
import websockets
from fastapi import FastAPI
from starlette.requests import HTTPConnection
from websockets.asyncio.client import connect

from backend.api.auth import user_from_connection
from backend.api.view_proxy import make_view_router, origin_allowed
from frontend.view import KEY_HEADER, LiveView

COOKIE = {"patchmon_session": "good"}
SUBPROTOCOL = f"viser-v{viser.__version__}"


async def _authorize(conn: HTTPConnection) -> bool:
    return conn.cookies.get("patchmon_session") == "good"


@pytest.fixture(scope="module")
def view(cell) -> Iterator[LiveView]:
    with LiveView(cell, port=0) as lv:
        yield lv


def _uvicorn(app: FastAPI) -> Iterator[str]:
    """Serve ``app`` on a free loopback port in a thread; yields ``host:port``."""
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    server = uvicorn.Server(uvicorn.Config(app, log_level="warning", lifespan="off"))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    deadline = time.monotonic() + 10
    while not server.started:
        assert time.monotonic() < deadline, "uvicorn did not start"
        time.sleep(0.02)
    yield f"127.0.0.1:{port}"
    server.should_exit = True
    thread.join(timeout=5)
    sock.close()


@pytest.fixture(scope="module")
def app_url(view: LiveView) -> Iterator[str]:
    app = FastAPI()
    app.include_router(
        make_view_router(view.port, _authorize, upstream_headers=view.upstream_headers)
    )
    yield from _uvicorn(app)


def test_index_through_the_proxy_when_authorized(app_url: str) -> None:
    r = httpx.get(f"http://{app_url}/view/", cookies=COOKIE)
    assert r.status_code == 200
    assert r.headers["content-type"].startswith("text/html")
    assert "Viser" in r.text and '<div id="root">' in r.text  # viser's own client page


def test_gzip_passes_through(app_url: str) -> None:
    with httpx.Client(cookies=COOKIE) as c:
        r = c.get(f"http://{app_url}/view/", headers={"Accept-Encoding": "gzip"})
    assert r.status_code == 200 and r.headers.get("content-encoding") == "gzip"
    assert "<title>Viser</title>" in r.text  # httpx decoded what the proxy passed on


def test_http_refused_without_login(app_url: str) -> None:
    for path in ("/view/", "/view", "/view/index.html"):
        r = httpx.get(f"http://{app_url}{path}", follow_redirects=False)
        assert r.status_code == 401, path
        assert r.json() == {"detail": "not logged in"}


def test_view_without_slash_redirects(app_url: str) -> None:
    r = httpx.get(f"http://{app_url}/view?x=1", cookies=COOKIE, follow_redirects=False)
    assert r.status_code == 307 and r.headers["location"] == "/view/?x=1"


def test_missing_file_is_viser_404(app_url: str) -> None:
    r = httpx.get(f"http://{app_url}/view/no-such-file.js", cookies=COOKIE)
    assert r.status_code == 404


async def _first_message(url: str) -> tuple[str | None, bytes | str]:
    """Connect through the proxy; return the negotiated subprotocol and viser's first message
    (viser counts a client only after its first camera message, which a browser sends)."""
    async with connect(
        url,
        subprotocols=[SUBPROTOCOL],  # type: ignore[list-item]
        additional_headers={"Cookie": "patchmon_session=good"},
        max_size=None,
    ) as ws:
        first = await asyncio.wait_for(ws.recv(), timeout=10)
        return ws.subprotocol, first


def test_websocket_through_the_proxy(app_url: str) -> None:
    # the page at /view/ connects to ws://<host>/view (viser drops the trailing slash)
    proto, first = asyncio.run(_first_message(f"ws://{app_url}/view"))
    assert proto == SUBPROTOCOL  # viser accepted the version subprotocol the browser offered
    # viser's first frame: its binary framing (zstd-compressed msgpack; a version mismatch
    # would have been a close with 1002 instead)
    assert isinstance(first, bytes) and len(first) > 16 and b"\x28\xb5\x2f\xfd" in first[:32]


def test_websocket_below_the_prefix_also_works(app_url: str) -> None:
    proto, first = asyncio.run(_first_message(f"ws://{app_url}/view/"))
    assert proto == SUBPROTOCOL and isinstance(first, bytes)


def test_websocket_refused_without_login(app_url: str) -> None:
    async def attempt() -> None:
        async with connect(f"ws://{app_url}/view", subprotocols=[SUBPROTOCOL]):  # type: ignore[list-item]
            pass

    with pytest.raises(websockets.InvalidStatus) as err:
        asyncio.run(attempt())
    assert err.value.response.status_code == 401


def test_upstream_down_is_502() -> None:
    async def ok(conn: HTTPConnection) -> bool:
        return True

    from fastapi.testclient import TestClient

    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    dead = s.getsockname()[1]
    s.close()
    app = FastAPI()
    app.include_router(make_view_router(dead, ok))
    r = TestClient(app).get("/view/")
    assert r.status_code == 502 and "not running" in r.json()["detail"]


def test_viser_close_reaches_the_browser(app_url: str) -> None:
    """A client of another viser version is closed by viser (1002); the proxy passes it on."""

    async def attempt() -> int | None:
        async with connect(
            f"ws://{app_url}/view",
            subprotocols=["viser-v0.0.0"],  # type: ignore[list-item]
            additional_headers={"Cookie": "patchmon_session=good"},
        ) as ws:
            with pytest.raises(websockets.ConnectionClosed):
                await asyncio.wait_for(ws.recv(), timeout=10)
            return ws.close_code

    assert asyncio.run(attempt()) == 1002


# ---------------------------------------------------------------- viser itself: nothing unkeyed

ZSTD_MAGIC = b"\x28\xb5\x2f\xfd"


def _raw(port: int, request: bytes) -> bytes:
    """Send ``request`` to viser's port as a local process would; everything it answers."""
    with socket.create_connection(("127.0.0.1", port), timeout=10) as s:
        s.sendall(request)
        out = b""
        while chunk := s.recv(65536):
            out += chunk
    return out


def test_viser_refuses_a_direct_get_without_the_key(view: LiveView) -> None:
    for headers in ("", f"{KEY_HEADER}: wrong-key\r\n", f"{KEY_HEADER}: \r\n"):
        for path in ("/", "/index.html", "/assets/"):
            request = f"GET {path} HTTP/1.1\r\nHost: 127.0.0.1\r\n{headers}Connection: close"
            out = _raw(view.port, f"{request}\r\n\r\n".encode())
            assert out.startswith(b"HTTP/1.1 403"), (path, headers, out[:80])
            body = out.partition(b"\r\n\r\n")[2]
            assert b"Viser" not in body and b"<" not in body and len(body) < 200
    # the key is what opens it (so the refusals above are the key check, not a broken server)
    r = httpx.get(f"http://127.0.0.1:{view.port}/", headers=view.upstream_headers())
    assert r.status_code == 200 and "Viser" in r.text


def test_viser_refuses_a_direct_websocket_without_the_key(view: LiveView) -> None:
    async def attempt(headers: dict[str, str]) -> None:
        async with connect(
            f"ws://127.0.0.1:{view.port}/",
            subprotocols=[SUBPROTOCOL],  # type: ignore[list-item]
            additional_headers=headers,
            max_size=None,
        ):
            pass

    for headers in (
        {},
        {KEY_HEADER: "wrong-key"},
        {KEY_HEADER: view.upstream_headers()[KEY_HEADER][:-1]},
    ):
        with pytest.raises(websockets.InvalidStatus) as err:
            asyncio.run(attempt(headers))
        assert err.value.response.status_code == 403
        assert ZSTD_MAGIC not in (err.value.response.body or b"")
    # the same upgrade, raw: a 403 and nothing of viser's stream after it
    out = _raw(
        view.port,
        b"GET / HTTP/1.1\r\nHost: 127.0.0.1\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
        b"Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n"
        b"Sec-WebSocket-Protocol: " + SUBPROTOCOL.encode() + b"\r\n\r\n",
    )
    assert out.startswith(b"HTTP/1.1 403") and b"101" not in out.split(b"\r\n")[0]
    assert ZSTD_MAGIC not in out and len(out) < 600


def test_the_key_changes_with_each_start(cell) -> None:
    view = LiveView(cell, port=0)
    assert view.upstream_headers() == {}  # not started: nothing to send
    view.start()
    first = view.upstream_headers()[KEY_HEADER]
    view.stop()
    assert view.upstream_headers() == {}
    view.start()
    try:
        second = view.upstream_headers()[KEY_HEADER]
        assert second != first and len(second) >= 40
        r = httpx.get(f"http://127.0.0.1:{view.port}/", headers={KEY_HEADER: first})
        assert r.status_code == 403  # the last start's key no longer opens it
    finally:
        view.stop()


# ---------------------------------------------------------------- Origin of the websocket


async def _open(url: str, origin: str | None) -> bytes | str:
    async with connect(
        url,
        subprotocols=[SUBPROTOCOL],  # type: ignore[list-item]
        additional_headers={"Cookie": "patchmon_session=good"},
        origin=origin,  # type: ignore[arg-type]
        max_size=None,
    ) as ws:
        return await asyncio.wait_for(ws.recv(), timeout=10)


@pytest.mark.parametrize(
    "origin",
    [
        "http://evil.example",
        "http://127.0.0.1",  # another port (80)
        "https://{app}",  # another scheme
        "http://127.0.0.1.evil.example",
        "null",
    ],
)
def test_websocket_from_a_foreign_origin_is_refused(app_url: str, origin: str) -> None:
    with pytest.raises(websockets.InvalidStatus) as err:
        asyncio.run(_open(f"ws://{app_url}/view", origin.format(app=app_url)))
    assert err.value.response.status_code == 403
    assert b"another origin" in err.value.response.body


def test_websocket_from_the_apps_own_origin_or_none_works(app_url: str) -> None:
    for origin in (f"http://{app_url}", f"HTTP://{app_url.upper()}", None):
        first = asyncio.run(_open(f"ws://{app_url}/view", origin))
        assert isinstance(first, bytes) and ZSTD_MAGIC in first[:32], origin


def _conn(scheme: str, host: str, origin: str | None) -> HTTPConnection:
    headers = [(b"host", host.encode())]
    if origin is not None:
        headers.append((b"origin", origin.encode()))
    return HTTPConnection(
        {"type": "websocket", "scheme": scheme, "path": "/view", "headers": headers}
    )


def test_origin_rules() -> None:
    assert origin_allowed(_conn("ws", "a.example:8000", None))
    assert origin_allowed(_conn("ws", "a.example:8000", "http://a.example:8000"))
    assert origin_allowed(_conn("ws", "a.example", "http://a.example:80"))  # default port
    assert origin_allowed(_conn("wss", "a.example", "https://a.example"))
    assert not origin_allowed(_conn("wss", "a.example", "http://a.example"))
    assert not origin_allowed(_conn("ws", "a.example:8000", "http://b.example:8000"))
    assert not origin_allowed(_conn("ws", "a.example:8000", "garbage"))
    # a TLS proxy in front (the app sees ws, the browser's page is https): the allow-list
    allowed = ["https://dash.example"]
    assert origin_allowed(_conn("ws", "dash.example", "https://dash.example:443"), allowed)
    assert not origin_allowed(_conn("ws", "dash.example", "https://evil.example"), allowed)
    with pytest.raises(ValueError, match="allowed origin"):
        make_view_router(1, _authorize, allowed_origins=["dash.example"])


# ---------------------------------------------------------------- the real app, a real login


@pytest.fixture
def real_dash(dash_factory, view: LiveView):
    async def authorize(conn: HTTPConnection) -> bool:
        return await user_from_connection(conn) is not None

    proxy = make_view_router(view.port, authorize, upstream_headers=view.upstream_headers)
    return dash_factory(view_proxy=proxy)


def test_through_the_app_without_a_login_is_401(real_dash) -> None:
    from starlette.testclient import WebSocketDenialResponse

    for path in ("/view/", "/view/index.html"):
        r = real_dash.anonymous.get(path)
        assert r.status_code == 401 and "Viser" not in r.text
    anonymous = real_dash.anonymous
    with (
        pytest.raises(WebSocketDenialResponse) as err,
        anonymous.websocket_connect("/view", subprotocols=[SUBPROTOCOL]),
    ):
        pass
    assert err.value.status_code == 401


def test_through_the_app_a_viewer_sees_the_view(real_dash) -> None:
    from starlette.testclient import WebSocketDenialResponse

    viewer = real_dash.client("vera")
    r = viewer.get("/view/")
    assert r.status_code == 200 and "Viser" in r.text
    with viewer.websocket_connect("/view", subprotocols=[SUBPROTOCOL]) as ws:
        first = ws.receive_bytes()
    assert ZSTD_MAGIC in first[:32]
    # the same login, opened by another site's page: refused
    evil = {"Origin": "http://evil.example"}
    with (
        pytest.raises(WebSocketDenialResponse) as err,
        viewer.websocket_connect("/view", subprotocols=[SUBPROTOCOL], headers=evil),
    ):
        pass
    assert err.value.status_code == 403
