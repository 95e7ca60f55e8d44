"""The store's fleet rows on a real database (SQLite and PostgreSQL): cells and their hashed
tokens, the agents' uploads as idempotent upserts, the cursor computed from the database, acked
decisions, and what ``mark_abandoned`` leaves to the agents."""

from __future__ import annotations

import os
import socket
from typing import Any

import pytest

from backend.data.store import ConflictError, NotFoundError, Store
from backend.data.store_cells import token_sha256
from backend.runtime.fleet import add_cell, new_token, rotate_cell
from patchmon.errors import ConfigError
from tests.pg import race


def _session(origin: int, status: str = "running") -> dict[str, Any]:
    return {
        "origin_id": origin,
        "started_at": "2026-12-25T01:00:00+00:00",
        "ended_at": None,
        "status": status,
        "driver": "sim",
        "monitor": "patch",
        "checkpoint": None,
        "recording": f"/agent/session_{origin}.mcap",
        "outcome": None,
        "episode": {},
        "monitor_sha256": None,
    }


def _iv(origin: int, sess: int, status: str = "pending", by: str | None = None) -> dict:
    return {
        "origin_id": origin,
        "session_origin_id": sess,
        "arm": "left",
        "t": 1.0,
        "mode": "human_int",
        "box": None,
        "status": status,
        "requested_at": None,
        "decided_by": by,
        "decided_at": None,
        "reason": "",
        "data": {},
    }


def _ev(origin: int, sess: int) -> dict[str, Any]:
    return {
        "origin_id": origin,
        "session_origin_id": sess,
        "t": float(origin),
        "arm": None,
        "kind": "fault",
        "data": {},
        "created_at": None,
    }


AGENT = {"name": "cell1", "host": socket.gethostname(), "pid": os.getpid(), "driver": "sim"}


def test_a_token_is_stored_as_its_hash_and_rotate_and_revoke_end_it(store: Store, h) -> None:
    made = add_cell(store, "cell1", by=h.uid("ada"))
    token = made["token"]
    assert token.startswith("pmcell_") and len(token) > 40
    assert store.cell_by_token(token)["name"] == "cell1"
    assert store.cell_by_token(token + "x") is None
    with store.engine.connect() as conn:
        stored = conn.exec_driver_sql("SELECT token_sha256 FROM cells").scalar()
    assert stored == token_sha256(token) != token
    rotated = rotate_cell(store, "cell1", by=None)["token"]
    assert store.cell_by_token(token) is None and store.cell_by_token(rotated) is not None
    assert store.revoke_cell("cell1", by=None)["revoked"] is True
    assert store.cell_by_token(rotated) is None
    with pytest.raises(ConflictError, match="rotate"):
        add_cell(store, "cell1", by=None)
    with pytest.raises(ConfigError, match="not valid"):
        add_cell(store, "Cell One", by=None)
    with pytest.raises(NotFoundError):
        store.revoke_cell("nope", by=None)
    assert [c["name"] for c in store.list_cells()] == ["cell1"]
    assert store.create_cell(name="cell2", token=new_token())["revoked"] is False


def test_an_upload_is_an_idempotent_upsert_and_the_cursor_follows_the_database(
    store: Store, h
) -> None:
    add_cell(store, "cell1", by=None)
    add_cell(store, "cell2", by=None)
    rows = {
        "sessions": [_session(1, "ended"), _session(2)],
        "interventions": [_iv(1, 1, "done", "olga"), _iv(2, 2)],
        "events": [_ev(1, 1), _ev(2, 2), _ev(3, 2)],
    }
    first = store.upsert_agent_rows("cell1", agent=AGENT, **rows)
    assert (first["sessions"], first["interventions"], first["events"]) == (2, 2, 3)
    before = h.rows()
    again = store.upsert_agent_rows("cell1", agent=AGENT, **rows)
    assert again["events"] == 0 and h.rows() == before
    want = {
        "sessions": 2,
        "open_sessions": [2],
        "events": 3,
        "interventions": 2,
        "open_interventions": [2],
    }
    assert store.agent_cursor("cell1") == want
    # another cell with the same origin ids is its own
    store.upsert_agent_rows("cell2", sessions=[_session(1)], events=[_ev(1, 1)])
    assert store.agent_cursor("cell2")["events"] == 1
    assert store.agent_cursor("cell1") == want
    other = Store(store.url)
    try:
        assert other.agent_cursor("cell1") == want
    finally:
        other.close()
    done = next(i for i in store.list_interventions() if i["status"] == "done")
    assert done["decided_by"] == h.uid("olga") and done["data"]["decided_by_name"] == "olga"
    # rows of a session the dashboard lacks wait, and so does everything after them
    out = store.upsert_agent_rows("cell1", events=[_ev(4, 2), _ev(5, 7), _ev(6, 2)])
    assert (out["events"], out["skipped"]) == (1, 2)
    assert store.agent_cursor("cell1")["events"] == 4
    # never backwards: a stale pending copy leaves the done row as it is
    store.upsert_agent_rows("cell1", interventions=[_iv(1, 1, "pending")])
    assert store.get_intervention(done["id"])["status"] == "done"
    with pytest.raises(ConfigError, match="status"):
        store.upsert_agent_rows("cell1", sessions=[_session(3, "weird")])
    with pytest.raises(NotFoundError):
        store.upsert_agent_rows("nope", sessions=[_session(1)])


def test_an_acked_decision_closes_the_dashboards_row_as_the_operator(store: Store, h) -> None:
    add_cell(store, "cell1", by=None)
    store.upsert_agent_rows("cell1", sessions=[_session(1)], interventions=[_iv(5, 1)])
    (row,) = store.list_interventions(status="pending")
    assert store.remote_intervention(row["id"]) == ("cell1", 5)
    assert store.remote_intervention(2**40) is None
    olga = h.uid("olga")
    out = store.upsert_agent_rows(
        "cell1",
        decisions=[{"intervention_id": row["id"], "status": "denied", "user_id": olga}],
    )
    decided = out["decided"][row["id"]]
    assert (decided["status"], decided["decided_by"], decided["decided_by_name"]) == (
        "denied",
        olga,
        "olga",
    )
    audit = [a for a in store.list_audit() if a["target"] == f"intervention:{row['id']}"]
    assert [(a["action"], a["user_id"], a["detail"]["cell"]) for a in audit] == [
        ("intervention.denied", olga, "cell1")
    ]
    assert store.list_cells()[0]["pending"] == 0


def test_mark_abandoned_leaves_an_agents_running_session_to_its_agent(store: Store, h) -> None:
    add_cell(store, "cell1", by=None)
    dead = {**AGENT, "pid": 2**22 + 12345}  # no such process here
    store.upsert_agent_rows("cell1", agent=dead, sessions=[_session(1)])
    (mine,) = [s for s in store.list_sessions() if s["cell"] == "cell1"]
    assert (mine["host"], mine["pid"]) == (socket.gethostname(), 2**22 + 12345)
    assert store.mark_abandoned() == 0
    assert store.get_session(mine["id"])["status"] == "running"


@pytest.mark.postgresql_only
def test_one_batch_stored_twice_at_once_gives_one_copy(store: Store, db_url: str) -> None:
    """Two syncs of one cell side by side: the second waits on the cell's row, then finds
    every row stored (no duplicate, no unique-constraint error)."""
    add_cell(store, "cell1", by=None)
    rows = {
        "sessions": [_session(1), _session(2)],
        "interventions": [_iv(1, 1), _iv(2, 2)],
        "events": [_ev(i, 1) for i in range(1, 20)],
    }
    results = race(
        db_url,
        "SELECT id FROM cells WHERE name = 'cell1' FOR UPDATE",
        [lambda: store.upsert_agent_rows("cell1", **rows) for _ in range(2)],
    )
    assert not [r for r in results if isinstance(r, BaseException)], results
    assert sorted(r["events"] for r in results) == [0, 19]
    assert store.agent_cursor("cell1")["events"] == 19
    assert len([s for s in store.list_sessions() if s["cell"] == "cell1"]) == 2


@pytest.mark.postgresql_only
def test_two_cells_syncing_at_once_are_both_stored(store: Store, db_url: str) -> None:
    for name in ("cella", "cellb"):
        add_cell(store, name, by=None)
    calls = [
        lambda n=n: store.upsert_agent_rows(
            n, sessions=[_session(1)], interventions=[_iv(1, 1)], events=[_ev(1, 1)]
        )
        for n in ("cella", "cellb")
    ]
    results = race(db_url, "SELECT id FROM cells ORDER BY id FOR UPDATE", calls)
    assert not [r for r in results if isinstance(r, BaseException)], results
    for name in ("cella", "cellb"):
        assert store.agent_cursor(name)["events"] == 1
