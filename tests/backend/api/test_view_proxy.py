"""The /view/ proxy in front of viser: a real viser server, a real uvicorn app with just the
proxy router, real HTTP and websocket clients.

The ``authorize`` callback here is a stand-in cookie check; the app's real one (the login
cookie of backend/api/auth.py) is tested by the API tests.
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

from backend.api.view_proxy import make_view_router

COOKIE = {"patchmon_session": "good"}
SUBPROTOCOL = f"viser-v{viser.__version__}"


async def _authorize(conn: HTTPConnection) -> bool:
    return conn.cookies.get("patchmon_session") == "good"


@pytest.fixture(scope="module")
def viser_server() -> Iterator[viser.ViserServer]:
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    server.gui.add_markdown("hello from viser")
    yield server
    server.stop()


@pytest.fixture(scope="module")
def app_url(viser_server: viser.ViserServer) -> Iterator[str]:
    app = FastAPI()
    app.include_router(make_view_router(viser_server.get_port(), _authorize))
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
