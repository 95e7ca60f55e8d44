"""The monitoring proxy on real parts: real gRPC on loopback, the stand-in LeRobot client
(tests/policies/lerobot_client.py) driving the simulated cell as a bimanual LeRobot robot
(drivers/sim/lerobot_robot.py), the proxy with the shipped PATCH checkpoint in the executor,
and an upstream LeRobot-protocol server whose 14-value chunks are the episode's scripted
experts. A C4 box on the right arm's target: PATCH triggers, the router holds the right arm
only; every chunk the client gets carries the right arm's hold position and the left arm's
values unchanged. Plus the proxy's parts alone: the layout learnt from the instructions, the
rewrite of a held arm in the policy's units, and the fail-safe when the monitor is too slow
(on a simulated clock)."""

from __future__ import annotations

import os
import threading
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest
import torch

from backend.bench.proxy import upstream_server
from patchmon.cell import DEFAULT_CELL
from patchmon.clock import SimulatedClock
from patchmon.contracts import ARMS
from patchmon.errors import ConfigError
from patchmon.joint import JointLayout, bimanual_names
from policies.lerobot.proxy import (
    Exchange,
    ProxySettings,
    layout_from_instructions,
    wait_time_ms,
)
from policies.lerobot.proxy_source import ProxySource
from policies.lerobot.wire import (
    RemotePolicyConfig,
    TimedAction,
    TimedObservation,
)

ROOT = Path(__file__).resolve().parents[2]


def _features(layout: JointLayout, shape=(8, 8, 3)) -> dict:
    out = {
        "observation.state": {
            "dtype": "float32",
            "shape": (layout.dim,),
            "names": list(layout.names),
        }
    }
    for key in layout.cameras.values():
        out[f"observation.images.{key}"] = {
            "dtype": "image",
            "shape": shape,
            "names": ["h", "w", "c"],
        }
    return out


def _config(layout: JointLayout) -> RemotePolicyConfig:
    return RemotePolicyConfig("act", "/tmp/act", _features(layout), 20)


# ----------------------------------------------------------------------------- the parts


def test_the_layout_is_learnt_from_the_clients_instructions():
    bi = JointLayout.bimanual()
    lay = layout_from_instructions(_config(bi), None)
    assert lay.names == bi.names and lay.parts["right"].indices == tuple(range(7, 14))
    assert lay.cameras == {"top": "top", "wrist_left": "wrist_left", "wrist_right": "wrist_right"}
    one = JointLayout.single("left")
    with pytest.raises(ConfigError, match="drives both arms; .* name no arm by its prefix"):
        layout_from_instructions(_config(one), None)
    cfg = _config(bi)
    del cfg.lerobot_features["observation.images.wrist_right"]
    with pytest.raises(ConfigError, match=r"camera key\(s\) \['wrist_right'\]"):
        layout_from_instructions(cfg, None)
    with pytest.raises(ConfigError, match="no observation.state names"):
        layout_from_instructions(RemotePolicyConfig("act", "x", {}, 20), None)
    given = JointLayout.bimanual(
        cameras={"top": "top", "wrist_left": "wrist_left", "wrist_right": "wrist_right"}
    )
    assert layout_from_instructions(_config(bi), given) is given
    renamed = JointLayout.from_mapping({"state_names": list(bi.names[7:] + bi.names[:7])})
    with pytest.raises(ConfigError, match=r"cell file's \[policy.both\] layout names"):
        layout_from_instructions(_config(bi), renamed)


def test_the_cell_files_policy_both_table_is_the_proxys_layout(tmp_path):
    both = """
[policy.both]
server = "gpu-box:8080"
joint_unit = "deg"
cameras = { top = "front", wrist_left = "lw", wrist_right = "rw" }
"""
    cf = tmp_path / "cell.toml"
    cf.write_text(DEFAULT_CELL.read_text() + both)
    source = ProxySource(cell_file=cf)
    source.preflight()
    lay = source.settings.layout
    assert lay is not None and lay.joint_unit == "deg" and lay.names == bimanual_names()
    assert lay.cameras == {"top": "front", "wrist_left": "lw", "wrist_right": "rw"}
    assert layout_from_instructions(_config(lay), lay) is lay
    with pytest.raises(ConfigError, match=r"\['front', 'lw', 'rw'\].*\[policy.both\]"):
        layout_from_instructions(_config(JointLayout.bimanual()), lay)
    cf.write_text(DEFAULT_CELL.read_text() + '\n[policy.middle]\njoint_unit = "deg"\n')
    with pytest.raises(ConfigError, match=r"\[policy.middle\] names no arm of the cell"):
        ProxySource(cell_file=cf).preflight()


def _obs(layout: JointLayout, qs: dict, t: int) -> TimedObservation:
    raw = layout.raw_state(qs)
    for key in layout.cameras.values():
        raw[key] = np.zeros((8, 8, 3), np.uint8)
    return TimedObservation(1.0, t, raw)


def _chunk(t0: int, rows: np.ndarray) -> list[TimedAction]:
    return [
        TimedAction(1.0 + i / 30, t0 + i, torch.tensor(r, dtype=torch.float32))
        for i, r in enumerate(rows)
    ]


def test_a_held_arm_gets_its_hold_position_in_the_policys_units():
    """A policy in degrees and millimetres with the arms' values interleaved: the held arm's
    entries of every action become where it was when first held; the other arm's are the
    server's, bit for bit; the hold position stays while the arm holds."""
    bi = JointLayout.bimanual()
    names = [n for pair in zip(bi.names[:7], bi.names[7:], strict=True) for n in pair]
    lay = JointLayout.from_mapping(
        {"state_names": names, "joint_unit": "deg", "gripper_unit": "mm"}
    )
    ex = Exchange(ProxySettings(layout=lay))
    ex.instruct(RemotePolicyConfig("act", "x", _features(lay), 5))
    q = {"left": np.full(7, 0.1), "right": np.linspace(-0.5, 0.5, 7)}
    q["right"][6] = 0.03
    ex.observed(_obs(lay, q, 10))
    rows = np.random.default_rng(0).normal(size=(5, 14)) * 30
    pair = ex.pair(_chunk(10, rows))
    assert np.allclose(pair.states["right"], q["right"]) and pair.rows["left"].shape == (5, 7)
    ex.decide(pair, {"left": False, "right": True})
    out = ex.answer(pair)
    got = torch.stack([a.action for a in out]).numpy()
    right = list(lay.parts["right"].indices)
    left = list(lay.parts["left"].indices)
    want = np.concatenate([np.degrees(q["right"][:6]), [30.0]])
    assert np.allclose(got[:, right], want, atol=1e-4)
    assert np.array_equal(got[:, left], rows[:, left].astype(np.float32))
    assert [a.timestep for a in out] == list(range(10, 15))
    # the next chunk: the arm moved on in the observation, the hold position did not
    q2 = {"left": q["left"], "right": q["right"] + 0.2}
    ex.observed(_obs(lay, q2, 11))
    p2 = ex.pair(_chunk(11, rows))
    ex.decide(p2, {"left": False, "right": True})
    got2 = torch.stack([a.action for a in ex.answer(p2)]).numpy()
    assert np.allclose(got2[:, right], want, atol=1e-4)
    # running again: the server's values pass unchanged
    ex.observed(_obs(lay, q2, 12))
    p3 = ex.pair(_chunk(12, rows))
    ex.decide(p3, {"left": False, "right": False})
    assert ex.answer(p3) == p3.actions
    # the client connects again: its timesteps start at 0, the session's ticks go on
    ex.ready()
    ex.observed(_obs(lay, q2, 0))
    p4 = ex.pair(_chunk(0, rows))
    assert (p4.timestep, p4.seq) == (0, 13) and [p.seq for p in (pair, p2, p3)] == [10, 11, 12]


def test_a_chunk_without_its_observation_or_of_the_wrong_size_is_refused():
    bi = JointLayout.bimanual()
    ex = Exchange(ProxySettings())
    ex.instruct(_config(bi))
    from policies.lerobot.wire import RemotePolicyError

    with pytest.raises(
        RemotePolicyError, match="timestep 4, an observation the proxy has not seen"
    ):
        ex.pair(_chunk(4, np.zeros((3, 14))))
    ex.observed(_obs(bi, {a: np.zeros(7) for a in ARMS}, 4))
    with pytest.raises(RemotePolicyError, match="action 0 has 7 values"):
        ex.pair(_chunk(4, np.zeros((3, 7))))


def test_a_monitor_that_cannot_decide_in_time_holds_both_arms():
    """The decision's deadline is on the proxy's clock: past ``decide_timeout_s`` the chunk is
    answered with both arms at their hold positions, and the session skips it."""
    clock = SimulatedClock()
    bi = JointLayout.bimanual()
    ex = Exchange(ProxySettings(decide_timeout_s=0.5), clock=clock)
    ex.instruct(_config(bi))
    q = {"left": np.full(7, 0.2), "right": np.full(7, -0.2)}
    ex.observed(_obs(bi, q, 0))
    pair = ex.pair(_chunk(0, np.ones((4, 14))))
    out: list = []
    th = threading.Thread(target=lambda: out.append(ex.submit(pair)))
    th.start()
    clock.advance(0.4)
    th.join(0.2)
    assert th.is_alive()  # 0.4 s: still waiting
    clock.advance(0.2)
    th.join(5)
    assert out == [{"left": True, "right": True}] and ex.timeouts == 1
    got = torch.stack([a.action for a in ex.answer(pair)]).numpy()
    assert np.allclose(got, np.concatenate([q["left"], q["right"]]), atol=1e-6)
    assert ex.next_pair(0.0) is None  # answered already: never a tick
    assert wait_time_ms(ex.waits)["max_ms"] == pytest.approx(600, abs=1)


def test_a_closed_proxy_answers_every_waiting_and_later_chunk_with_both_arms_held():
    """Once the proxy closes no session decides a chunk: the one waiting in the queue and one
    that comes after are answered at once (the simulated clock never moves, so neither waited
    for ``decide_timeout_s``) with both arms at their hold positions, and no session gets them."""
    clock = SimulatedClock()
    bi = JointLayout.bimanual()
    ex = Exchange(ProxySettings(decide_timeout_s=60.0), clock=clock)
    ex.instruct(_config(bi))
    q = {"left": np.full(7, 0.3), "right": np.full(7, -0.1)}
    ex.observed(_obs(bi, q, 0))
    ex.observed(_obs(bi, q, 1))
    waiting = ex.pair(_chunk(0, np.ones((4, 14))))
    out: list = []
    th = threading.Thread(target=lambda: out.append(ex.submit(waiting)))
    th.start()
    for _ in range(500):  # bounded: until the chunk waits in the queue
        with ex._cv:
            if ex._queue:
                break
        threading.Event().wait(0.01)
    ex.close()
    th.join(5)
    assert not th.is_alive() and out == [{"left": True, "right": True}]
    later = ex.pair(_chunk(1, np.ones((4, 14))))
    assert ex.submit(later) == {"left": True, "right": True}
    assert (ex.held_at_close, ex.timeouts) == (2, 0) and clock.monotonic() == 0.0
    want = np.concatenate([q["left"], q["right"]])
    for p in (waiting, later):
        got = torch.stack([a.action for a in ex.answer(p)]).numpy()
        assert np.allclose(got, want, atol=1e-6)
    assert ex.next_pair(1.0) is None  # closed: the session gets neither


def test_a_tick_without_a_chunk_holds_and_the_session_time_never_goes_back():
    """No chunk within ``idle_s``: the cell's read fails (the executor holds both arms on
    that tick, at the next instant); a chunk of the same timestep after it is a later tick."""
    from drivers.base import Observation
    from patchmon.cell import load_cell
    from patchmon.errors import DriverError
    from policies.lerobot.proxy import ProxyCell, ProxyCellConfig

    bi = JointLayout.bimanual()
    ex = Exchange(ProxySettings(idle_s=0.05))
    ex.instruct(_config(bi))
    cell = ProxyCell(ProxyCellConfig(cell=load_cell()), ex)
    cell.connect()
    q = {a: np.zeros(7) for a in ARMS}

    def feed(t: int) -> threading.Thread:
        ex.observed(_obs(bi, q, t))
        th = threading.Thread(target=ex.submit, args=(ex.pair(_chunk(t, np.zeros((3, 14)))),))
        th.start()
        return th

    th = feed(5)
    first = cell.read()
    assert isinstance(first, Observation) and (first.seq, first.t) == (5, 5 / 30)
    cell.send(q)
    th.join(5)
    assert not th.is_alive()  # decided: the chunk went back to the client
    with pytest.raises(DriverError, match="no chunk from the LeRobot client"):
        cell.read()
    th = feed(5)  # the client is still at timestep 5
    again = cell.read()
    assert again.seq == 6 and again.t > first.t
    cell.send(q)
    th.join(5)
    cell.disconnect()


# ----------------------------------------------------------------------------- end to end


def c4_episode(seconds: float = 6.0):
    from drivers.sim.episode import EpisodeConfig

    return EpisodeConfig(
        task="both", scenario="C4", variant="box", target_arm="right", seed=4, seconds=seconds
    )


def c4_robot(episode):
    """The stand-in bimanual robot (it plans its C4 on the experts' paths at its first action)."""
    from drivers.sim.lerobot_robot import SimLeRobot

    robot = SimLeRobot(episode)
    robot.connect()
    return robot


@pytest.fixture
def proxied(tmp_path):
    """upstream (experts) ← proxy (ProxySource, a session under PATCH, recorded) ← client."""
    from backend.runtime.executor import ExecutorConfig
    from backend.runtime.session import run_session
    from monitor import make_monitor
    from policies.lerobot.proxy_source import ProxySource
    from tests.policies.lerobot_client import LeRobotClient

    ep = c4_episode()
    server, port, up = upstream_server(ep)
    src = ProxySource(
        ProxySettings(
            listen="127.0.0.1:0", upstream=f"127.0.0.1:{port}", decide_timeout_s=60.0, idle_s=60.0
        )
    )
    address = src.address
    robot = c4_robot(ep)
    client = LeRobotClient(
        robot, address, actions_per_chunk=100, chunk_size_threshold=1.0, aggregate="latest_only"
    )
    result: dict = {"checked": 0}
    stop = threading.Event()
    record = tmp_path / "proxy.mcap"

    def check(tick) -> str | None:
        result["checked"] += 1  # ticks whose stop check is done
        return "stopped" if stop.is_set() else None

    def run():
        with src.open() as session:
            result["session"] = session
            result["res"] = run_session(
                session,
                make_monitor("patch"),
                executor=ExecutorConfig(),
                record=record,
                stop=check,
            )

    th = threading.Thread(target=run, daemon=True)
    th.start()
    client.start()
    yield client, up, robot, src, result, stop, th, record
    stop.set()
    src.close()
    th.join(30)
    client.stop()
    server.stop(0)
    up.close()


@pytest.mark.slow
def test_a_bimanual_policy_through_the_proxy_holds_only_the_blocked_arm(proxied):
    from patchmon.recording import RecordingReader

    client, up, robot, src, result, stop, th, record = proxied
    lay = JointLayout.bimanual()
    right = list(lay.parts["right"].indices)
    left = list(lay.parts["left"].indices)
    held_at = None
    checked_held = checked_running = 0
    for step in range(150):
        client.step()
        t0 = max(client.latest_action, 0)
        raw = up.chunks.get(t0)
        if raw is None or not client.queue:
            continue
        got = torch.stack([a.action for a in client.queue]).numpy()
        want = raw[[a.timestep - t0 for a in client.queue]]
        assert np.array_equal(got[:, left], want[:, left]), step  # the left arm: unchanged
        if np.array_equal(got[:, right], want[:, right]):
            checked_running += 1
            continue
        # the right arm held: every row is one hold position, where the arm was
        assert np.allclose(got[:, right], got[0, right]), step
        if held_at is None:
            held_at = step
            hold = got[0, right].copy()
        assert np.allclose(got[0, right], hold)
        checked_held += 1
    assert held_at is not None, "PATCH never held the right arm"
    assert checked_held >= 10 and checked_running >= 60, (checked_held, checked_running)
    # the robot's right arm stays near its hold position once the queue ran out
    q = robot.cell.arm_states()["right"].q
    assert np.allclose(q[:6], hold[:6], atol=0.05), (q, hold)
    ex = src.exchange
    assert ex.timeouts == 0 and len(ex.waits) >= 140
    # the client has its answer before the session's loop checks the stop of that tick: wait
    # for the check, so the stop is seen at the next chunk's tick and not at this one
    for _ in range(3000):
        if result["checked"] == client.chunks_received:
            break
        threading.Event().wait(0.01)
    assert result["checked"] == client.chunks_received
    stop.set()
    client.step()  # one more chunk: its tick sees the stop
    th.join(60)
    assert not th.is_alive()
    res = result["res"]
    assert res.end == "stopped" and res.n_ticks == client.chunks_received
    tr = [(e.from_mode, e.to_mode) for e in res.events if e.arm == "right"]
    assert tr[:1] == [("run", "hold")], tr
    assert not [e for e in res.events if e.arm == "left"], "the left arm never held"
    rec = RecordingReader(record)
    assert rec.meta["source"] == "lerobot-proxy"
    frames = list(rec.frames(images=False))
    assert len(frames) == res.n_ticks >= 140
    modes = [rf.extras["/router/right"]["decision"]["mode"] for rf in frames]
    assert "hold" in modes or "human_int" in modes


def test_patchmon_proxy_refuses_bad_options_in_one_line(capsys, tmp_path):
    from tests.backend.cli.test_cli_errors import assert_one_error, cli

    code, _, err = cli(capsys, "proxy", "--upstream", "gpu-box")
    assert_one_error(code, err, "--upstream must be host:port", "gpu-box")
    code, _, err = cli(capsys, "proxy", "--listen", "127.0.0.1:99999")
    assert_one_error(code, err, "--listen must be host:port")
    code, _, err = cli(capsys, "proxy", "--cell", tmp_path / "none.toml")
    assert_one_error(code, err, "none.toml does not exist")
    (tmp_path / "x.mcap").write_bytes(b"")
    code, _, err = cli(capsys, "proxy", "--record", tmp_path / "x.mcap")
    assert_one_error(code, err, "x.mcap")
    code, _, err = cli(capsys, "proxy", "--port", "8000")
    assert_one_error(code, err, "--port is the dashboard's")


def test_the_proxy_command_runs_one_recorded_session_and_reports_the_added_latency(tmp_path):
    """``patchmon proxy``'s session (``run_proxy``) with a client that goes through it: every
    chunk reaches the client, the recording opens, the decision waits are counted."""
    from backend.cli.proxy import run_proxy
    from drivers.sim.episode import EpisodeConfig
    from patchmon.recording import RecordingReader
    from tests.policies.lerobot_client import LeRobotClient

    ep = EpisodeConfig(task="both", scenario="C1", seed=2, seconds=2.0)
    server, port, up = upstream_server(ep)
    settings = ProxySettings(
        listen="127.0.0.1:0", upstream=f"127.0.0.1:{port}", decide_timeout_s=60, idle_s=60
    )
    stop = threading.Event()
    out: dict = {}
    record = tmp_path / "run.mcap"
    listening: list[str] = []
    th = threading.Thread(
        target=lambda: out.update(
            run_proxy(
                settings, cell=None, monitor="none", checkpoint=None, record=record, stop=stop,
                on_listen=listening.append,
            )
        ),
        daemon=True,
    )  # fmt: skip
    th.start()
    try:
        for _ in range(400):
            if listening:
                break
            threading.Event().wait(0.05)
        from drivers.sim.lerobot_robot import SimLeRobot

        robot = SimLeRobot(ep)
        client = LeRobotClient(robot, listening[0], actions_per_chunk=30, chunk_size_threshold=1.0)
        client.start()
        assert client.run(12) >= 11
        stop.set()  # between chunks: the session ends without waiting for another
        th.join(60)
    finally:
        stop.set()
    assert not th.is_alive()
    assert client.chunks_received == out["chunks"] == 12 and out["wait"]["n"] == 12
    assert out["wait"]["median_ms"] > 0 and out["timeouts"] == out["held_at_close"] == 0
    # every chunk answered is one tick and one recorded frame; the session may also end with
    # one hold tick without a chunk (stop came while it waited for one), which has no frame
    assert out["idle_ticks"] <= 1
    frames = list(RecordingReader(record).frames(images=False))
    assert [f.frame.seq for f in frames] == list(range(12))
    assert len(frames) == out["chunks"] - out["timeouts"] - out["held_at_close"]
    assert len(frames) == out["ticks"] - out["idle_ticks"]
    client.stop()
    server.stop(0)
    up.close()


def test_the_proxy_bench_measures_both_ways():
    """``patchmon bench proxy``'s run, tiny: every step of both runs got its chunk, and the
    proxy's own time per chunk includes the wait for the decision."""
    from backend.bench.proxy import run, table

    res = run(steps=12, monitor="none")
    assert res["direct"]["actions"] == res["proxy"]["actions"] == 12
    assert res["proxy"]["n"] == res["direct"]["n"] == 11 and res["late"] == 0
    assert res["proxy_own"]["n"] >= 11
    assert res["proxy_own"]["median_ms"] >= res["decision_wait"]["median_ms"] > 0
    lines = table(res)
    assert lines[0].startswith("proxy bench: 12 chunks") and "added" in lines[3]
