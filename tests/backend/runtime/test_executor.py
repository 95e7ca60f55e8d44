"""The executor loop on the real simulated cell: faults hold, hold preserves and resume
continues the same policy, the session recording, determinism, pacing (on a simulated clock,
so the timing rules hold on a busy machine), and each intervention mode end to end
(trigger → hold → recovery → clear → resume → task completes).

The end-to-end mode tests drive the router with ``TruthMonitor``: a monitor (it implements the
one monitor interface) that reads the simulator's ground truth — the obstacle present inside
the arm's corridor — instead of the cameras. It stands in for PATCH so that these tests check
the loop, the router and the recovery skills on their own; PATCH's own clearance is measured
by the closed-loop study (docs/BENCHMARKS.md), not assumed here.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import threading
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest

from backend.runtime.desk import InterventionDesk
from backend.runtime.executor import (
    HOLD_LAG_RAD,
    WAITING_FOR_MONITOR,
    Executor,
    ExecutorConfig,
    _hold_target,
)
from backend.runtime.session import run_sim_session
from drivers.sim.episode import EpisodeConfig, make_policies, policy_phases
from drivers.sim.sim_cell import SimCell
from monitor.base import NullMonitor
from patchmon.clock import SimulatedClock
from patchmon.contracts import ARMS, InterventionSignal
from patchmon.recording import RecordingReader, RecordingWriter
from patchmon.skills import SkillLibrary
from router import RouterConfig
from tests.stand_in import FrameOnlyMonitor

ROOT = Path(__file__).resolve().parents[3]


class _StandIn(FrameOnlyMonitor):
    """The parts of the monitor interface a frame-only test monitor does not use."""

    @staticmethod
    def _signal(frame, arm: str, y: bool, box) -> InterventionSignal:
        st = frame.arms[arm]
        return InterventionSignal(
            arm=arm,
            y=y,
            rho=float(y),
            policy_id=frame.policy[arm].policy_id,
            q=st.q,
            tau=st.tau,
            box=box if y else None,
            score=float(y),
        )


class TruthMonitor(_StandIn):
    """Ground truth as the monitor (test stand-in, see the module docstring): y while the
    obstacle is present inside the arm's TCP corridor (``in_corridor_tcp``: within the cell's
    corridor tolerance of the chunk's TCP sweep — a monitor sees the corridor, not the arm's
    physical sweep, so it triggers as early as a corridor monitor can), its image box as the
    region."""

    name = "truth"

    def __init__(self, cell: SimCell, policies) -> None:
        super().__init__()
        self.sim, self.policies = cell, policies

    def _step_frame(self, frame):
        truth = self.sim.truth(frame.policy, policy_phases(self.policies))
        return {
            arm: self._signal(
                frame,
                arm,
                bool(truth.arms[arm].event_present and truth.arms[arm].in_corridor_tcp),
                truth.arms[arm].obstacle_box,
            )
            for arm in ARMS
        }


class ScriptedMonitor(_StandIn):
    """Triggers ``arm`` between two times (a test stand-in for a monitor's decisions)."""

    name = "scripted"

    def __init__(self, arm: str, t_on: float, t_off: float, box=(300, 200, 340, 240)) -> None:
        super().__init__()
        self.arm, self.t_on, self.t_off, self.box = arm, t_on, t_off, box
        self.calls = 0

    def _step_frame(self, frame):
        self.calls += 1
        on = self.t_on <= frame.t < self.t_off
        return {arm: self._signal(frame, arm, on and arm == self.arm, self.box) for arm in ARMS}


def _setup(**kw):
    cfg = EpisodeConfig(**{"task": "both", "scenario": "C1", "seed": 2, "seconds": 3.0, **kw})
    cell = SimCell(cfg)
    cell.connect()
    pols = make_policies(cell)
    return cfg, cell, pols


def _executor(cell, pols, monitor, **kw):
    return Executor(
        cell,
        pols,
        monitor,
        library=kw.pop("library", SkillLibrary()),
        truth=lambda ctx: cell.truth(ctx, policy_phases(pols)),
        holding=cell.holding_object,
        before_frame=lambda ctx: cell.prepare_scenario(pols),
        **kw,
    )


# ----------------------------------------------------------------------------- faults


def test_policy_exception_holds_that_arm_and_the_other_keeps_working():
    cfg, cell, pols = _setup()
    try:
        ex = _executor(cell, pols, NullMonitor(cell.cell))
        ex.run(20)
        real = pols["left"].step
        calls = {"n": 0}

        def broken(state):
            calls["n"] += 1
            raise RuntimeError("policy exploded")

        pols["left"].step = broken
        res = ex.run(6)
        assert any(f.kind == "policy" and f.arm == "left" for f in ex.faults)
        assert all(r.decisions["left"].mode == "hold" for r in res[1:])
        assert "policy exploded" in res[-1].decisions["left"].reason
        held = np.stack([r.actions["left"] for r in res])
        assert np.allclose(held, held[0])  # the arm keeps its joint targets
        assert all(r.decisions["right"].mode == "run" for r in res)
        moved = np.linalg.norm(res[-1].actions["right"] - res[0].actions["right"])
        assert moved > 1e-4  # the towel arm went on with its task
        pols["left"].step = real
    finally:
        cell.disconnect()


def test_driver_read_error_holds_both_arms_and_the_loop_goes_on():
    cfg, cell, pols = _setup()
    try:
        ex = _executor(cell, pols, NullMonitor(cell.cell))
        ex.run(8)
        read = cell.read
        cell.read = lambda: (_ for _ in ()).throw(OSError("camera bus unplugged"))
        res = ex.run(2)
        assert all(r.decisions[a].mode == "hold" for r in res for a in ARMS)
        assert any(f.kind == "driver" and "unplugged" in f.message for f in ex.faults)
        cell.read = read
        more = ex.run(4)
        assert all(r.decisions[a].mode == "hold" for r in more for a in ARMS)
        assert "driver" in more[-1].decisions["left"].reason or more[-1].decisions["left"].reason
    finally:
        cell.disconnect()


def test_monitor_error_holds_and_nothing_moves_on_an_undecided_tick():
    class Broken(NullMonitor):
        def _step_frame(self, frame):
            raise RuntimeError("encoder on fire")

    cfg, cell, pols = _setup()
    try:
        ex = _executor(cell, pols, Broken(cell.cell))
        res = ex.run(6)
        for r in res:
            assert all(r.decisions[a].mode == "hold" for a in ARMS)
        assert "encoder on fire" in res[0].signals["left"].reason
        a = np.stack([r.actions["right"] for r in res])
        assert np.allclose(a, a[0])
    finally:
        cell.disconnect()


# ----------------------------------------------------------------------------- hold / resume


def test_hold_preserves_the_policy_and_resume_continues_it_without_reset():
    cfg, cell, pols = _setup(seconds=6.0)
    try:
        mon = ScriptedMonitor("right", 1.0, 2.0)
        ex = _executor(cell, pols, mon, router=None)
        pol = pols["right"]
        res = ex.run(int(4.0 * 30))
        modes = [r.decisions["right"].mode for r in res]
        first_hold = modes.index("hold")
        back = first_hold + modes[first_hold:].index("run")
        held = res[first_hold + 2 : back]
        steps = {r.frame.policy["right"].chunk_step for r in held}
        assert len(steps) == 1  # the preserved chunk step does not advance while held
        q = np.stack([r.frame.arms["right"].q[:6] for r in held])
        assert np.ptp(q, axis=0).max() < 0.02  # the arm stays where it was
        d = res[back].decisions["right"]
        assert d.extras.get("resume") is True and d.extras.get("reset") is False
        assert d.resume_policy_id == pol.policy_id
        assert pol.stats.pauses >= 1 and pol is pols["right"]
        assert all(r.decisions["left"].mode == "run" for r in res)  # the other arm works on
    finally:
        cell.disconnect()


def test_a_held_arm_that_lags_its_targets_stops_where_it_is():
    # the arm is sent a 1.2 rad jump of its base joint (a learned policy's jump) and held
    # two frames later, far short of it: it stops near where it was held (its momentum)
    # instead of going on to the jump's target (real MuJoCo)
    cfg, cell, pols = _setup(seconds=3.0)
    try:
        obs = cell.read()
        q0 = np.asarray(obs.arms["right"].q, np.float64)
        jump = q0.copy()
        jump[0] += 1.2
        keep = {"left": obs.arms["left"].q}
        for _ in range(2):
            cell.send({**keep, "right": jump})
            obs = cell.read()
        q_held = np.asarray(obs.arms["right"].q, np.float64)
        assert 0.1 < q_held[0] - q0[0] < 0.6  # on its way, well short of the target
        sent = _hold_target(jump, obs.arms["right"].q)  # fixed on the hold's first tick
        for _ in range(45):
            cell.send({**keep, "right": sent})
            obs = cell.read()
        q_end = np.asarray(obs.arms["right"].q, np.float64)
        assert q_end[0] - q_held[0] < 0.5 * (jump[0] - q_held[0])  # its momentum, not the jump
        assert abs(sent[0] - q_end[0]) < HOLD_LAG_RAD
        assert sent[6] == jump[6]  # the gripper's target as sent (a grasp is kept)
    finally:
        cell.disconnect()


def test_hold_target_keeps_close_targets_and_the_last_ones_when_joints_are_unreadable():
    last = np.array([0.1, 0.5, -0.5, 0.0, 0.3, 0.0, 0.02])
    q = last.copy()
    q[:6] += 0.01  # a held arm's droop under gravity: its targets stay as sent
    assert np.array_equal(_hold_target(last, q), last)
    q_nan = q.copy()
    q_nan[2] = np.nan
    assert np.array_equal(_hold_target(last, q_nan), last)  # nothing read: nothing changed
    assert np.array_equal(_hold_target(None, q), q)  # no target sent yet: where it is


# ----------------------------------------------------------------------------- recording


def test_session_recording_holds_monitor_and_router_messages(tmp_path):
    cfg, cell, pols = _setup(seconds=2.0)
    path = tmp_path / "session.mcap"
    try:
        with RecordingWriter(path, cell.cell, {"source": "sim"}) as rec:
            ex = _executor(cell, pols, ScriptedMonitor("left", 0.5, 1.0), recorder=rec)
            ex.run(45)
    finally:
        cell.disconnect()
    frames = list(RecordingReader(path).frames())
    assert len(frames) == 45
    mon = [f.extras["/monitor/left"] for f in frames if "/monitor/left" in f.extras]
    assert len(mon) == 23 and mon[0]["monitor"] == "scripted"
    assert any(m["y"] for m in mon) and mon[-1]["y"] is False
    router = [f.extras["/router/left"] for f in frames]
    modes = [r["decision"]["mode"] for r in router]
    assert "hold" in modes and modes[0] == "run"
    events = [e for r in router for e in r["events"]]
    assert any(e["from_mode"] == "run" and e["to_mode"] == "hold" for e in events)


def test_a_killed_session_leaves_a_readable_recording(tmp_path):
    path = tmp_path / "crash.mcap"
    code = textwrap.dedent(
        f"""
        import os, sys
        os.environ.setdefault("MUJOCO_GL", "egl")
        sys.path.insert(0, {str(ROOT)!r})
        from tests.backend.runtime.test_executor import _setup, _executor
        from monitor.base import NullMonitor
        from patchmon.recording import RecordingWriter
        cfg, cell, pols = _setup(seconds=60.0)
        rec = RecordingWriter({str(path)!r}, cell.cell, {{"source": "sim"}})
        ex = _executor(cell, pols, NullMonitor(cell.cell), recorder=rec)
        def tick(res):
            if res.frame.seq in (30, 40):
                print(res.frame.seq, flush=True)
        ex.on_tick = tick
        ex.run(100000)
        """
    )
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        assert p.stdout.readline().strip() == "30"
        assert p.stdout.readline().strip() == "40"  # killed while it runs on
        p.send_signal(signal.SIGKILL)
        p.wait(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
    reader = RecordingReader(path)
    frames = list(reader.frames())
    assert len(frames) >= 20  # every completely written frame reads back
    assert "/router/left" in frames[0].extras


# ----------------------------------------------------------------------------- pacing


def test_batch_mode_is_deterministic():
    def once():
        cfg, cell, pols = _setup(seconds=2.0, seed=5)
        try:
            ex = _executor(cell, pols, ScriptedMonitor("right", 0.4, 0.9))
            res = ex.run(40)
            return np.stack([np.concatenate([r.actions[a] for a in ARMS]) for r in res]), [
                r.decisions["right"].mode for r in res
            ]
        finally:
            cell.disconnect()

    a, ma = once()
    b, mb = once()
    assert ma == mb and np.array_equal(a, b)


def test_the_monitor_thread_runs_below_the_control_loop():
    """Real-time pacing lowers the monitor thread's CPU priority (Linux nice of that thread
    only), so a busy machine gives the control loop its ticks first."""
    from backend.runtime.executor import _MonitorWorker

    seen = {}
    probed = threading.Event()

    class Probe(ScriptedMonitor):
        def _step_frame(self, frame):
            tid = threading.get_native_id()
            seen["tid"], seen["nice"] = tid, os.getpriority(os.PRIO_PROCESS, tid)
            probed.set()
            return super()._step_frame(frame)

    def on_tick(res):
        if res.frame.seq == 0:
            assert probed.wait(60), "the monitor thread never stepped"

    cfg, cell, pols = _setup(seconds=1.0, render=False)
    try:
        ex = _executor(
            cell,
            pols,
            Probe("left", 9.0, 9.5),
            config=ExecutorConfig(realtime=True),
            clock=SimulatedClock(),
            on_tick=on_tick,
        )
        ex.run(10)
    finally:
        cell.disconnect()
    here = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
    assert seen["tid"] != threading.get_native_id()
    assert seen["nice"] == min(19, here + ExecutorConfig().monitor_nice)
    assert _MonitorWorker(Probe("left", 0, 1), nice=0).nice == 0


def test_paced_batch_mode_keeps_to_the_cell_rate_and_sees_every_strided_frame():
    """``paced``: the monitor in the loop on every second frame (as in the benchmarks), and one
    tick per period of the clock (the dashboard's simulated cell)."""
    cfg, cell, pols = _setup(seconds=2.0, render=False)
    clock = SimulatedClock()
    at: list[float] = []
    try:
        mon = ScriptedMonitor("left", 99.0, 100.0)
        ex = _executor(
            cell,
            pols,
            mon,
            config=ExecutorConfig(paced=True),
            clock=clock,
            on_tick=lambda res: at.append(clock.monotonic()),
        )
        ex.run(45)
    finally:
        cell.disconnect()
    assert np.allclose(np.diff(at), 1 / 30.0)  # one tick per period, never faster
    assert clock.monotonic() == pytest.approx(45 / 30.0)
    assert mon.calls == 23  # frames 0, 2, ..., 44: none dropped


def test_a_late_tick_does_not_make_the_next_ones_hurry():
    """A tick that overruns its period (0.2 s of clock time inside tick 10) starts the schedule
    afresh: the next tick starts at once and the ones after it keep one period apart — no burst
    of ticks catching up."""
    cfg, cell, pols = _setup(seconds=2.0, render=False)
    clock = SimulatedClock()
    at: list[float] = []

    def on_tick(res):
        at.append(clock.monotonic())
        if res.frame.seq == 10:
            clock.advance(0.2)

    try:
        mon = ScriptedMonitor("left", 99.0, 100.0)
        ex = _executor(
            cell, pols, mon, config=ExecutorConfig(paced=True), clock=clock, on_tick=on_tick
        )
        ex.run(20)
    finally:
        cell.disconnect()
    period = 1 / 30.0
    assert np.allclose(np.diff(at[:11]), period)
    assert at[11] - at[10] == pytest.approx(0.2)  # late: no sleep before tick 11
    assert np.allclose(np.diff(at[11:]), period)


class GatedMonitor(ScriptedMonitor):
    """A monitor far slower than the control loop: each of its first ``free`` frames waits
    until the test lets it answer (:meth:`let`), the next one until ``gate`` is set. ``seqs``:
    the frames it was given."""

    def __init__(self, free: int = 0) -> None:
        super().__init__("left", 99.0, 100.0)
        self.free = free
        self.gate = threading.Event()
        self._turn = threading.Semaphore(0)
        self._done = threading.Condition()
        self.seqs: list[int] = []
        self.answered: list[int] = []

    def let(self, seq: int) -> bool:
        """Let the monitor answer frame ``seq``; True once it has."""
        self._turn.release()
        with self._done:
            return self._done.wait_for(lambda: seq in self.answered, 60)

    def _step_frame(self, frame):
        self.seqs.append(frame.seq)
        if len(self.seqs) <= self.free:
            self._turn.acquire(timeout=60)
        else:
            self.gate.wait(60)
        out = super()._step_frame(frame)
        with self._done:
            self.answered.append(frame.seq)
            self._done.notify_all()
        return out


def test_realtime_control_never_waits_for_a_slow_monitor():
    """Real-time pacing on a simulated clock: the monitor answers frames 0–6 (stride 2), each
    after its tick, then is stuck on frame 8 for the rest of the run. The loop keeps its 30 Hz
    regardless; every arm holds until the monitor's first signals release it (three clear
    ones), runs on the newest signal, and holds again once that is older than
    ``max_signal_age_s``."""
    cfg, cell, pols = _setup(seconds=5.0, render=False)
    clock = SimulatedClock()
    mon = GatedMonitor(free=4)

    def on_tick(res):
        if res.frame.seq in (0, 2, 4, 6):
            assert mon.let(res.frame.seq), f"the monitor never answered frame {res.frame.seq}"
        if res.frame.seq == 59:
            mon.gate.set()

    try:
        ex = _executor(
            cell,
            pols,
            mon,
            config=ExecutorConfig(realtime=True),
            clock=clock,
            on_tick=on_tick,
        )
        res = ex.run(60)
    finally:
        mon.gate.set()
        cell.disconnect()
    assert len(res) == 60
    assert clock.monotonic() == pytest.approx(60 / 30.0)  # paced, not at the monitor's pace
    assert mon.seqs[:5] == [0, 2, 4, 6, 8] and set(mon.seqs[5:]) <= {58}  # the newest frames
    assert res[0].decisions["left"].extras.get("failsafe")
    assert WAITING_FOR_MONITOR in res[0].decisions["left"].reason
    run = [i for i, r in enumerate(res) if all(r.decisions[a].mode == "run" for a in ARMS)]
    assert run and run[0] >= 5  # released by the answers to frames 0, 2 and 4
    age = RouterConfig().max_signal_age_s
    newest = 6 / 30.0  # the newest answer's frame time
    assert run == list(range(run[0], run[-1] + 1)) and len(run) > 10
    assert res[run[-1]].frame.t - newest <= age < res[run[-1] + 1].frame.t - newest
    stale = res[run[-1] + 1 :]
    assert len(stale) > 10
    assert all(r.decisions[a].mode == "hold" for r in stale for a in ARMS)
    d = stale[-1].decisions["left"]
    assert "stale" in d.reason or d.extras.get("failsafe")


def test_realtime_arms_hold_until_the_monitor_first_answers(empty_store):
    """No signal yet is a fail-safe hold in real time: while the monitor is stuck on its first
    frame nothing moves and the decision says why, and the database stores the holds as kind
    failsafe (not a trigger, not the dashboard's last trigger); batch mode (the benchmarks')
    runs the monitor on its first tick and never waits."""
    cfg, cell, pols = _setup(seconds=5.0, render=False)
    clock = SimulatedClock()
    mon = GatedMonitor(free=0)
    try:
        ex = _executor(cell, pols, mon, config=ExecutorConfig(realtime=True), clock=clock)
        q0 = {a: cell.read().arms[a].q.copy() for a in ARMS}
        res = ex.run(30)
    finally:
        mon.gate.set()
        cell.disconnect()
    assert mon.seqs == [0]  # stuck on frame 0 the whole second
    for r in res:
        for a in ARMS:
            d = r.decisions[a]
            assert d.mode == "hold" and d.extras.get("failsafe"), (r.frame.seq, d)
            assert WAITING_FOR_MONITOR in d.reason
            np.testing.assert_allclose(r.actions[a], q0[a], atol=1e-9)
    assert [(e.arm, e.from_mode, e.to_mode, e.failsafe) for e in ex.events] == [
        (a, "run", "hold", True) for a in ARMS
    ]
    sid = empty_store.begin_session(
        cell="sim",
        driver="sim",
        monitor="gated",
        checkpoint=None,
        recording=None,
        episode={},
        pid=os.getpid(),
    )
    desk = InterventionDesk(empty_store, now=lambda: 0.0)
    desk.begin(sid, ex)
    for r in res:
        desk.record(r)
    assert [(e["arm"], e["kind"]) for e in empty_store.list_events(sid)] == [
        (a, "failsafe") for a in ARMS
    ]
    assert desk.last_trigger is None

    cfg, cell, pols = _setup(seconds=1.0, render=False)
    try:
        batch = _executor(cell, pols, ScriptedMonitor("left", 99.0, 100.0)).run(5)
    finally:
        cell.disconnect()
    assert all(r.decisions[a].mode == "run" for r in batch for a in ARMS)


# ----------------------------------------------------------------------------- the three modes


def _mode_session(cfg, **kw):
    holder = {}

    def make_monitor(cell, pols):
        holder["m"] = TruthMonitor(cell, pols)
        return holder["m"]

    return run_sim_session(
        cfg,
        None,
        monitor_factory=make_monitor,
        executor=ExecutorConfig(approve_after_s=0.5),
        router=RouterConfig(release_ticks=3),
        **kw,
    )


def _c4_box(task: str, arm: str, *, seed: int) -> EpisodeConfig:
    """A box dropped on ``arm``'s target: the episode each recovery mode is shown on."""
    return EpisodeConfig(
        task=task, scenario="C4", variant="box", target_arm=arm, seed=seed, seconds=35.0,
        render=False,
    )  # fmt: skip


def _transitions(res, arm):
    return [(e.from_mode, e.to_mode) for e in res.events if e.arm == arm]


@pytest.mark.slow
def test_human_mode_end_to_end():
    cfg = _c4_box("both", "right", seed=4)
    res = _mode_session(cfg, modes=("human_int",))  # a cell with no robot-side skill
    tr = _transitions(res, "right")
    assert ("run", "hold") in tr and ("hold", "human_int") in tr, tr
    assert tr[-1][1] == "run", tr
    assert res.success["right"] and res.success["left"], (res.success, tr)


@pytest.mark.slow
def test_self_recovery_mode_end_to_end():
    cfg = _c4_box("towel", "right", seed=4)
    res = _mode_session(cfg)
    tr = _transitions(res, "right")
    assert ("hold", "self_recovery") in tr, tr
    assert tr[-1][1] == "run", tr
    assert res.success["right"], (res.success, tr)


@pytest.mark.slow
def test_peer_mode_end_to_end():
    cfg = _c4_box("cup_rack", "left", seed=6)
    res = _mode_session(cfg, modes=("peer_robot_int", "human_int"))  # no self-recovery skill
    tr = _transitions(res, "left")
    assert ("hold", "peer_robot_int") in tr, tr
    assert tr[-1][1] == "run", tr
    peer = _transitions(res, "right")
    assert ("run", "peer_robot_int") in peer and peer[-1][1] == "run", peer
    assert res.success["left"], (res.success, tr)


@pytest.mark.slow
def test_patch_closes_the_loop_with_a_human_intervention():
    """The real monitor: PATCH (shipped checkpoint, memory belief fill) triggers on the box on
    the towel's fold target, the router asks for a human (both arms hold task objects), the
    simulated human takes the box away, PATCH sees the region clear, the towel policy resumes
    without reset and the fold completes."""
    from monitor import make_monitor

    mon = make_monitor("patch").with_config(belief_fill="memory")
    cfg = EpisodeConfig(task="both", scenario="C4", target_arm="right", seed=7, seconds=20.0)
    res = run_sim_session(cfg, mon, executor=ExecutorConfig(approve_after_s=1.0))
    tr = _transitions(res, "right")
    assert tr[:2] == [("run", "hold"), ("hold", "human_int")], tr
    assert tr[-1] == ("human_int", "run"), tr
    resume = [e for e in res.events if e.arm == "right" and e.to_mode == "run"][-1]
    assert "resuming" in resume.reason
    assert res.success == {"left": True, "right": True}
    assert not any(k.mode["left"] != "run" for k in res.ticks)  # the cup arm never held


def test_table_point_inverts_the_top_camera_projection():
    from patchmon.camera import table_point
    from patchmon.cell import load_cell

    cell = load_cell()
    cam = cell.top_camera()
    z = float(cell.workspace.z)
    for xy in ((0.1, 0.05), (-0.3, 0.2), (0.4, -0.25)):
        uv, _ = cam.project(np.array([[xy[0], xy[1], z]]))
        u, v = uv[0]
        p = table_point(cam, (u - 6, v - 4, u + 6, v + 4), z)
        assert np.allclose(p[:2], xy, atol=1e-3) and p[2] == z
