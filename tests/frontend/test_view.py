"""The live view on a real viser server, fed with real frames of the simulated cell.

A few ticks of the closed loop (SimCell → scripted policies → the "none" monitor → router)
are turned into LiveSnapshots (with the cell's scene objects) once per module; each test then
feeds them to a LiveView on a free loopback port. The publisher keeps its rate on a simulated
clock: a test moves the clock, then waits until the publisher has done all it can
(``SimulatedClock.settle``), so the counts below are exact on a busy machine too.
"""

from __future__ import annotations

import socket
import time
from dataclasses import replace

import numpy as np
import pytest

from backend.runtime.executor import Executor, TickResult
from drivers.sim.episode import EpisodeConfig, make_policies, policy_phases
from drivers.sim.sim_cell import SimCell
from frontend.view import LiveView, LiveViewError
from monitor import make_monitor
from patchmon.clock import SimulatedClock
from patchmon.contracts import ARMS, LiveSnapshot, SceneObject
from patchmon.skills import SkillLibrary

N_TICKS = 12


@pytest.fixture(scope="module")
def snapshots() -> list[LiveSnapshot]:
    cfg = EpisodeConfig(task="both", scenario="C1", seed=2, seconds=2.0)
    cell = SimCell(cfg)
    cell.connect()
    try:
        pols = make_policies(cell)
        out: list[LiveSnapshot] = []
        last_signals: dict = {}

        def on_tick(res: TickResult) -> None:
            if res.signals:
                last_signals.update(res.signals)
            out.append(
                LiveSnapshot(
                    seq=res.frame.seq,
                    t=res.frame.t,
                    wall=time.time(),
                    session_id=1,
                    frame=res.frame,
                    signals=dict(last_signals),
                    decisions=dict(res.decisions),
                    objects=cell.scene_objects(),
                    episode={"scenario": "C1", "target_arm": None},
                )
            )

        ex = Executor(
            cell,
            pols,
            make_monitor("none"),
            library=SkillLibrary(),
            truth=lambda ctx: cell.truth(ctx, policy_phases(pols)),
            holding=cell.holding_object,
            before_frame=lambda ctx: cell.prepare_scenario(pols),
            on_tick=on_tick,
        )
        ex.run(N_TICKS)
    finally:
        cell.disconnect()
    assert len(out) == N_TICKS
    return out


def test_sim_cell_lists_its_scene_objects(snapshots: list[LiveSnapshot]) -> None:
    objs = {o.name: o for o in snapshots[0].objects}
    assert {"world/table", "cup/body", "rack/top", "towel"} <= set(objs)
    assert all(isinstance(o, SceneObject) for o in objs.values())
    assert objs["world/table"].shape == "box" and objs["cup/body"].shape == "cylinder"
    assert not any(n.startswith(("human_hand", "left/", "right/")) for n in objs)  # hidden/arms


def _view(cell, image_hz: float) -> tuple[LiveView, SimulatedClock]:
    clock = SimulatedClock()
    return LiveView(cell, port=0, image_hz=image_hz, clock=clock), clock


def test_view_publishes_and_moves_nodes_without_recreating(
    cell, snapshots: list[LiveSnapshot]
) -> None:
    view, clock = _view(cell, 50.0)
    with view:
        assert view.stats()["frames_published"] == 0
        view.update(snapshots[0])
        clock.settle(threads=1)
        assert view.stats()["frames_published"] == 1
        created = view.stats()["nodes_created"]
        links = {a: dict(view._scene._links[a]) for a in ARMS}  # the link nodes, by identity
        # arms (one node per link + primitives), workspace, paths, evidence, objects
        assert created > 2 * len(links["left"]) + len(snapshots[0].objects)
        for snap in snapshots[1:]:
            clock.advance(1 / 50.0)  # one publish period later
            view.update(snap)
            clock.settle()
            assert view.stats()["last_seq"] == snap.seq
        st = view.stats()
        assert st["frames_published"] == len(snapshots)
        assert st["nodes_created"] == created  # updates move nodes, never re-create them
        assert all(view._scene._links[a][k] is links[a][k] for a in ARMS for k in links[a])
        assert st["last_frame_wall"] == snapshots[-1].wall
        assert st["last_publish_wall"] == clock.time()
        assert view._gui["frame_wall"].value == f"{snapshots[-1].wall:.6f}"
        assert st["updates"] == len(snapshots) and st["publish_errors"] == 0
        # the link frames follow FK of the last frame's q
        q = snapshots[-1].frame.arms["left"].q
        T = cell.arms["left"].kinematics().link_poses(q)["link6"]
        assert np.allclose(view._scene._links["left"]["link6"].position, T[:3, 3], atol=1e-6)
        assert view._scene._paths["left"].visible  # the chunk's TCP path, from FK
    assert not view.running


def test_publish_rate_is_bounded(cell, snapshots: list[LiveSnapshot]) -> None:
    """A 64 Hz feed for one second of clock time into a view bounded to 4 Hz: one publish at
    the first snapshot and one every 0.25 s after it, the last at t = 1 s — five, not 64."""
    view, clock = _view(cell, 4.0)
    with view:
        view.update(snapshots[0])
        clock.settle(threads=1)
        for k in range(64):
            clock.advance(1 / 64)
            view.update(snapshots[(k + 1) % len(snapshots)])
            clock.settle()
        st = view.stats()
    assert clock.monotonic() == 1.0
    assert st["frames_published"] == 5
    assert st["last_publish_wall"] == clock.time()  # the fifth at t = 1 s
    assert st["updates"] == 65


def test_trigger_notifies_and_draws_the_evidence_box(cell, snapshots: list[LiveSnapshot]) -> None:
    base = snapshots[-1]
    sig = base.signals["right"]
    hot = replace(
        sig,
        y=True,
        rho=0.4,
        threshold=0.16,
        box=(300.0, 200.0, 340.0, 240.0),
        seq=sig.seq + 1000,
        t=sig.t + 1.0,
    )
    trig = replace(base, seq=base.seq + 1, signals={**base.signals, "right": hot})
    view, clock = _view(cell, 50.0)
    with view:
        view.update(base)
        clock.settle(threads=1)
        assert view.stats()["frames_published"] == 1
        assert not view._scene._evidence["right"].visible
        clock.advance(1.0)
        view.update(trig)
        clock.settle()
        assert view.stats()["notifications"] == 1
        assert view.stats()["last_seq"] == trig.seq
        assert view._scene._evidence["right"].visible
        assert "TRIGGER" in view._gui["arm_right"].content
        clock.advance(1.0)
        view.update(replace(trig, seq=trig.seq + 1))  # still y: no second notification
        clock.settle()
        assert view.stats()["last_seq"] == trig.seq + 1
        assert view.stats()["notifications"] == 1


def test_port_in_use_names_the_setting(cell) -> None:
    with (
        LiveView(cell, port=0) as first,
        pytest.raises(LiveViewError, match="PATCHMON_VISER_PORT"),
    ):
        LiveView(cell, port=first.port).start()


def test_loopback_only(cell) -> None:
    with pytest.raises(LiveViewError, match="loopback"):
        LiveView(cell, host="0.0.0.0")


def test_stop_closes_the_port(cell) -> None:
    view = LiveView(cell, port=0)
    view.start()
    port = view.port
    with socket.create_connection(("127.0.0.1", port), timeout=2):
        pass
    view.stop()
    view.stop()  # idempotent
    with pytest.raises(OSError):
        socket.create_connection(("127.0.0.1", port), timeout=2).close()
