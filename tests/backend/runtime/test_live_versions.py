"""The live cell runs the store's active monitor version and switches at an episode boundary:
the real PATCH monitor, the simulated cell and a real SQLite store (``empty_store``)."""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from backend.runtime.live import LiveConfig, LiveService
from drivers.sim.session import SimSource
from monitor import DEFAULT_CHECKPOINT, PatchMonitor
from patchmon.clock import SimulatedClock

pytestmark = pytest.mark.xdist_group("live_versions")


def _wait(pred, timeout=180.0):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if pred():
            return
        time.sleep(0.05)
    raise AssertionError("timed out")


def _resaved(tmp_path: Path, note: str) -> Path:
    """The shipped checkpoint written again with a note: the same monitor, another file hash."""
    out = tmp_path / f"{note}.pt"
    mon = PatchMonitor.from_checkpoint(DEFAULT_CHECKPOINT)
    mon.save(out, extra={**mon.extra, "note": note})
    return out


def _ended(store) -> list[dict]:
    return [s for s in store.list_sessions() if s["status"] != "running"]


def test_the_cell_follows_promotions_at_episode_boundaries(empty_store, tmp_path):
    store = empty_store
    clock = SimulatedClock(wall=1.9e9)
    cfg = LiveConfig(
        source=SimSource.of(seed=7, seconds=0.4),
        realtime=False,
        max_episodes=3,
        pause_s=60.0,
        record=False,
    )
    svc = LiveService(store, tmp_path, cfg, clock=clock)
    svc.start()
    _wait(lambda: len(_ended(store)) == 1)
    clock.settle(threads=1)
    (shipped,) = store.list_versions()
    assert shipped["kind"] == "shipped" and shipped["active"]
    assert store.list_promotions()[0]["reason"] == "first start"
    assert _ended(store)[0]["monitor_version_id"] == shipped["id"]
    assert svc.status()["monitor_version_id"] == shipped["id"]

    v2 = store.register_version(
        path=_resaved(tmp_path, "v2"), kind="calibrated", parent_id=shipped["id"]
    )
    store.promote_version(v2["id"], by=None, reason="test")
    clock.advance(60.0)  # the pause ends: the next episode loads v2
    _wait(lambda: len(_ended(store)) == 2)
    clock.settle(threads=1)
    assert sorted(s["monitor_version_id"] for s in _ended(store)) == [shipped["id"], v2["id"]]
    newest = max(_ended(store), key=lambda s: s["id"])
    assert newest["monitor_version_id"] == v2["id"] and newest["checkpoint"] == v2["path"]

    # a promoted version whose file is gone: the cell keeps v2 and says why
    v3_path = _resaved(tmp_path, "v3")
    v3 = store.register_version(path=v3_path, kind="trained", parent_id=v2["id"])
    store.promote_version(v3["id"], by=None)
    v3_path.unlink()
    clock.advance(60.0)
    assert svc.join(180)
    last = max(_ended(store), key=lambda s: s["id"])
    assert last["monitor_version_id"] == v2["id"]
    assert "monitor version" in svc.status()["error"] and "runs version" in svc.status()["error"]


def test_an_explicit_checkpoint_is_registered_and_promoted_for_the_cell(empty_store, tmp_path):
    store = empty_store
    ckpt = _resaved(tmp_path, "given")
    cfg = LiveConfig(
        source=SimSource.of(seed=7, seconds=0.3),
        realtime=False,
        max_episodes=1,
        record=False,
        checkpoint=ckpt,
    )
    svc = LiveService(store, tmp_path, cfg)
    svc.start()
    assert svc.join(180)
    (given,) = store.list_versions()
    assert given["kind"] == "imported"
    cell = store.list_sessions()[0]["cell"]
    assert store.active_version(cell)["id"] == given["id"]
    assert store.list_sessions()[0]["monitor_version_id"] == given["id"]
