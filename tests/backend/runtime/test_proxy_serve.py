"""The monitoring proxy as a served session (``patchmon serve``'s ``lerobot-proxy`` driver): the
stand-in LeRobot client drives the simulated cell through the proxy to an upstream of scripted
experts (tests/policies/test_proxy.py); PATCH holds the right arm at the C4 box and asks for a
human; the dashboard's API shows the live session and the pending intervention; an operator
approves (the intervention is done: the operator's word that the region is being cleared) and
the arm keeps holding while the box is there; a person (the test) takes the box away; PATCH
reports the region clear, the arm resumes with the upstream's own values, and the session is in
the store with its recording."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest
import torch
from fastapi.testclient import TestClient

from backend.api.auth import COOKIE, CSRF_HEADER, new_csrf_token, new_token, token_digest
from patchmon.joint import JointLayout
from patchmon.recording import RecordingReader
from policies.lerobot.proxy import ProxySettings
from tests.policies.lerobot_client import LeRobotClient
from tests.policies.test_proxy import c4_episode, c4_robot, upstream_server


def _login(store, app, name: str) -> TestClient:
    uid = next(u["id"] for u in store.list_users() if u["username"] == name)
    token, csrf = new_token(), new_csrf_token()
    store.create_login(
        user_id=uid, token_sha256=token_digest(token), csrf_token=csrf, client="test", ttl_s=600
    )
    c = TestClient(app)
    c.cookies.set(COOKIE, token)
    c.headers[CSRF_HEADER] = csrf
    return c


def _right_rows(client: LeRobotClient, up) -> tuple[np.ndarray, np.ndarray] | None:
    """The right arm's values of the client's queue and of the upstream's chunk for them."""
    t0 = max(client.latest_action, 0)
    raw = up.chunks.get(t0)
    if raw is None or not client.queue:
        return None
    got = torch.stack([a.action for a in client.queue]).numpy()
    right = list(JointLayout.bimanual().parts["right"].indices)
    return got[:, right], raw[[a.timestep - t0 for a in client.queue]][:, right]


@pytest.fixture
def served(settings):
    from backend.serve import build_server

    ep = c4_episode()
    server, port, up = upstream_server(ep)
    proxy = ProxySettings(
        listen="127.0.0.1:0", upstream=f"127.0.0.1:{port}", decide_timeout_s=60.0, idle_s=60.0
    )
    srv = build_server(settings, driver="lerobot-proxy", proxy=proxy, view=False)
    robot = c4_robot(ep)
    client = LeRobotClient(
        robot,
        srv.live.source.address,
        actions_per_chunk=100,
        chunk_size_threshold=1.0,
        aggregate="latest_only",
    )
    srv.live.start()
    client.start()
    yield srv, client, up, robot
    srv.close()
    client.stop()
    server.stop(0)
    up.close()


@pytest.mark.slow
def test_a_proxied_session_is_live_in_the_dashboard_with_approval_and_resume(served):
    srv, client, up, robot = served
    olga = _login(srv.store, srv.app, "olga")
    pending = []
    for _ in range(200):
        client.step()
        st = olga.get("/api/live").json()
        if st["pending"]:
            pending = st["pending"]
            break
    assert pending, "no human intervention was asked for"
    assert st["running"] and st["driver"] == "lerobot-proxy"
    assert st["episode"]["upstream"] == srv.live.source.settings.upstream
    assert st["arms"]["right"]["mode"] == "human_int"
    assert st["arms"]["left"]["mode"] == "run"
    (iv,) = pending
    assert iv["arm"] == "right"
    for _ in range(10):  # pending: the right arm keeps its hold position
        client.step()
        got, raw = _right_rows(client, up)
        assert np.allclose(got, got[0]) and not np.allclose(got, raw)
    r = olga.post(f"/api/interventions/{iv['id']}/approve")
    assert r.status_code == 200 and r.json()["status"] == "approved", r.text
    for _ in range(10):  # approved, the box still there: still holding
        client.step()
        got, raw = _right_rows(client, up)
        assert np.allclose(got, got[0]) and not np.allclose(got, raw)
    st = olga.get("/api/live").json()
    assert st["arms"]["right"]["mode"] == "hold" and not st["pending"]
    assert "until the monitor reports the region cleared" in st["arms"]["right"]["reason"]
    robot.cell.world.set_free_body("obstacle", (1.5, 1.5, 0.05))  # a person takes it away
    resumed = False
    for _ in range(120):
        client.step()
        rows = _right_rows(client, up)
        if rows is not None and np.array_equal(*rows):
            resumed = True
            break
    assert resumed, "the right arm never resumed after the box was taken away"
    st = olga.get("/api/live").json()
    assert st["arms"]["right"]["mode"] == "run" and not st["pending"]
    ivs = olga.get("/api/interventions").json()
    assert [(i["arm"], i["status"]) for i in ivs] == [("right", "done")], ivs
    sid = st["session_id"]
    # as the server's close does: the loop ends after this tick, and closing the proxy wakes a
    # session waiting for its client (a client step here could come after the loop has seen
    # the stop at the tick before, and then no session would decide its chunk)
    srv.live.stop(timeout=0)
    srv.live.source.close()
    assert srv.live.join(30)
    session = srv.store.get_session(sid)
    assert session["driver"] == "lerobot-proxy" and session["status"] != "running", session
    rec = RecordingReader(session["recording"])
    assert rec.meta["source"] == "lerobot-proxy" and rec.meta["session_id"] == sid
    modes = [rf.extras["/router/right"]["decision"]["mode"] for rf in rec.frames(images=False)]
    assert "human_int" in modes and "hold" in modes and modes[-1] == "run"
