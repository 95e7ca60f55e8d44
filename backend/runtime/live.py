"""The live service: the dashboard's executor loop, in its own thread.

One :class:`LiveService` per served cell. ``start()`` runs episodes of the simulated two-Piper
cell back to back (both tasks; clean by default) through the real executor in real-time pacing
(the monitor in its own worker, the router on the newest signal); every episode is one session:
a row in the database (``backend.data.store``), an MCAP recording under ``data_dir/sessions/``, and
its transitions (triggers, decisions, releases, faults, approvals) as events. Nothing is
written to the database at frame rate: frames and per-tick signals go to the recording.

An operator acts through it: :meth:`inject` ends the running episode and starts the next with a
disturbance (C2/C3/C4/rack, which arm, which obstacle); when the router selects ``human_int``
a pending intervention is opened, and :meth:`approve` / :meth:`deny` (the dashboard's buttons
and the REST API) decide it — approving starts the simulated human; the arm resumes only when
the monitor reports the region clear. Every operator action records who and when.

The live view reads :meth:`latest` (the newest :class:`LiveSnapshot`) or subscribes with
:meth:`subscribe` (called from the loop thread: keep it cheap).
"""

from __future__ import annotations

import logging
import math
import os
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from backend.runtime.executor import Executor, ExecutorConfig, TickResult
from patchmon.contracts import ARMS, LiveSnapshot, SceneObject
from patchmon.errors import ConfigError, PatchmonError
from patchmon.skills import SkillLibrary

log = logging.getLogger(__name__)

LIVE_SCENARIOS = ("C1", "C2", "C3", "C4", "rack")
LIVE_DRIVERS = ("sim", "replay", "piper")


@dataclass
class LiveConfig:
    """How the served cell runs. ``belief_fill``: PATCH's belief fill during a hold (eq. 6;
    ``memory`` is the closed-loop study's choice, see docs/BENCHMARKS.md "Closed loop")."""

    monitor: str = "patch"
    checkpoint: Path | None = None
    driver: str = "sim"
    """``sim`` (the simulated cell, steered by the router), ``replay`` (recordings played back
    through the live monitor, router and view; a recording cannot be steered) or ``piper`` (a
    real rig: two Pipers over CAN, its cameras and remote policies, all from ``cell``)."""
    cell: Path | None = None
    """``piper``: the rig's cell TOML (arms and CAN channels, cameras and their sources, the
    ``[piper]`` driver settings, one ``[policy.<arm>]`` table per arm with a policy server;
    docs/hardware.md). Default: the shipped cell file."""
    recordings: tuple[Path, ...] = ()
    """``replay``: the recordings, played in turn."""
    belief_fill: str | None = "memory"
    seed: int = 7
    """The first episode's seed; every later episode takes the next one."""
    seconds: float = 30.0
    """Longest episode in sim seconds (an episode ends once both tasks are done and both arms
    run: 30 s leaves an operator time to approve a human intervention and the arm to finish)."""
    task: str = "both"
    scenario: str = "C1"
    """The scenario of episodes nobody injected into."""
    realtime: bool = True
    """Wall-clock pacing. With ``lockstep`` (the default) the monitor runs in the loop on every
    ``monitor_stride``-th frame and the simulated world waits for it when the CPU is short;
    without, the executor's real-time mode (the monitor in its own thread on the newest frame;
    what a real rig needs)."""
    lockstep: bool = True
    record: bool = True
    monitor_stride: int | None = None
    approve_after_s: float | None = None
    """Approve pending human interventions automatically after this long (None: the operator)."""
    modes: tuple[str, ...] | None = None
    """Which recovery sources the cell offers (``self_recovery``, ``peer_robot_int``,
    ``human_int``); None: all the simulator's skills."""
    render: bool = True
    """Render the cameras (False: proprioception only — for monitors that need no images)."""
    policy: str = "scripted"
    """``sim``: who acts — the scripted experts or the learned ACT-style policies (then
    ``policies`` is their factory, :func:`backend.runtime.policy_kinds.policy_factory`)."""
    policies: Any = None
    pause_s: float = 1.0
    """Wall seconds between episodes."""
    max_episodes: int | None = None
    """Stop after this many episodes (None: until stopped)."""

    def __post_init__(self) -> None:
        if self.driver not in LIVE_DRIVERS:
            raise ConfigError(
                f"driver must be one of {', '.join(LIVE_DRIVERS)}, got {self.driver!r}"
            )
        if self.cell is not None and self.driver != "piper":
            raise ConfigError("a cell file is for the piper driver (a real rig)")
        if self.driver == "piper":
            from patchmon.cell import DEFAULT_CELL

            self.cell = Path(self.cell or DEFAULT_CELL)
            if not self.cell.is_file():
                raise ConfigError(f"the rig's cell file {self.cell} does not exist")
        if self.driver == "replay":
            if not self.recordings:
                raise ConfigError("the replay driver needs recordings (--recording FILE|FOLDER)")
            self.recordings = tuple(Path(p) for p in self.recordings)
            missing = [str(p) for p in self.recordings if not p.is_file()]
            if missing:
                raise ConfigError(f"recordings not found: {', '.join(missing)}")
        if self.scenario not in LIVE_SCENARIOS:
            raise ConfigError(f"scenario must be one of {LIVE_SCENARIOS}, got {self.scenario!r}")
        if not (math.isfinite(self.seconds) and self.seconds > 0):
            raise ConfigError(f"seconds must be > 0, got {self.seconds!r}")


def _box(b) -> list[float] | None:
    return None if b is None else [float(x) for x in b]


def _num(x: float) -> float | None:
    return float(x) if x is not None and math.isfinite(float(x)) else None


class LiveService:
    """The served cell's executor loop (see the module docstring).

    ``store``: a :class:`backend.data.store.Store` (or None: nothing is persisted — for the
    headless tools); ``data_dir``: where ``sessions/<id>.mcap`` go."""

    def __init__(
        self,
        store,
        data_dir: Path | str,
        config: LiveConfig | None = None,
        *,
        monitor_factory: Callable[[Any, Mapping[str, Any]], Any] | None = None,
    ) -> None:
        self.store = store
        self.monitor_factory = monitor_factory
        """Builds the monitor per episode from the connected cell and its policies (tests use
        a ground-truth stand-in); None: ``config.monitor`` by name, built once."""
        self.data_dir = Path(data_dir)
        self.config = config or LiveConfig()
        self._lock = threading.RLock()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._restart = threading.Event()
        self._next: dict[str, Any] | None = None
        self._seed = int(self.config.seed)
        self._episode: dict[str, Any] = {}
        self._session_id: int | None = None
        self._executor: Executor | None = None
        self._cell = None
        self._snapshot: LiveSnapshot | None = None
        self._subscribers: list[Callable[[LiveSnapshot], None]] = []
        self._open: dict[str, int] = {}  # arm → pending/approved intervention id
        self._status_of: dict[int, str] = {}
        self._info: dict[int, dict[str, Any]] = {}  # id → t, mode, box, skill of an intervention
        self._this_episode: set[int] = set()  # the interventions the running episode opened
        self._last_trigger: dict[str, Any] | None = None
        self._error = ""
        self._episodes = 0
        self._loop_rate = _Rate()
        self._loop_hz = 0.0
        self._mon_seq: int | None = None
        self._monitor_rate = _Rate()
        self._monitor_hz = 0.0
        self._monitor = None
        self._ongoing_faults: set[tuple[str | None, str]] = set()
        self._problems: dict[str, str] = {}

    # ------------------------------------------------------------------ control
    @property
    def running(self) -> bool:
        t = self._thread
        return t is not None and t.is_alive()

    def start(self) -> dict[str, Any]:
        """Start the episode loop (no-op when it runs)."""
        with self._lock:
            if not self.running:
                self._stop.clear()
                self._restart.clear()
                self._error = ""
                self._thread = threading.Thread(
                    target=self._loop, name="patchmon-live", daemon=True
                )
                self._thread.start()
        return self.status()

    def stop(self, timeout: float = 30.0) -> dict[str, Any]:
        """Stop after the current tick; the session ends as ``stopped``."""
        self._stop.set()
        t = self._thread
        if t is not None and t is not threading.current_thread():
            t.join(timeout)
        return self.status()

    def inject(
        self,
        scenario: str,
        arm: str | None = None,
        variant: str | None = None,
        *,
        user: Mapping[str, Any] | None = None,
        seed: int | None = None,
    ) -> dict[str, Any]:
        """End the running episode and run the next with ``scenario`` on ``arm`` (C3/C4:
        the blocked arm, default drawn by the seed; rack: the cup arm) and ``variant``;
        ``seed``: that episode's seed (default: the next one; later episodes go on from it)."""
        from drivers.sim.config_sim_cell import SimCellConfig

        if self.config.driver != "sim":
            raise ConfigError("disturbances can be injected into the simulated cell only")
        if scenario not in LIVE_SCENARIOS:
            raise ConfigError(f"scenario must be one of {LIVE_SCENARIOS}, got {scenario!r}")
        if arm is not None and arm not in ARMS:
            raise ConfigError(f"arm must be one of {ARMS}, got {arm!r}")
        if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int) or seed < 0):
            raise ConfigError(f"seed must be a whole number ≥ 0, got {seed!r}")
        plan = {"scenario": scenario, "target_arm": arm, "variant": variant, "seed": seed}
        # validate now (a bad variant is the caller's error, not the loop's)
        SimCellConfig(
            task=self.config.task,
            scenario=scenario,
            target_arm=arm if scenario in ("C3", "C4") else None,
            variant=variant if scenario in ("C3", "C4") else None,
            render=False,
        )
        with self._lock:
            self._next = plan
            self._restart.set()
            if self.store is not None:
                self.store.audit(
                    user_id=_uid(user), action="inject", target="live", detail=dict(plan)
                )
        if not self.running:
            self.start()
        return self.status()

    def approve(self, intervention_id: int, *, user: Mapping[str, Any] | None = None) -> dict:
        """Approve a pending human intervention: the simulated human starts next tick."""
        arm = self._pending_arm(intervention_id)
        ex = self._executor
        if ex is None:
            raise ValueError("no episode is running; the intervention can no longer be approved")
        ex.approve(arm)
        with self._lock:
            self._status_of[intervention_id] = "approved"
        out = self._close(intervention_id, "approved", user, "")
        self._event(
            arm, "approval", {"intervention": intervention_id, "approved": True, "by": _uname(user)}
        )
        return out

    def deny(
        self, intervention_id: int, *, user: Mapping[str, Any] | None = None, reason: str = ""
    ) -> dict:
        """Deny a pending human intervention: the arm stays held (the router decides next)."""
        arm = self._pending_arm(intervention_id)
        ex = self._executor
        why = reason or "denied by the operator"
        if ex is not None:
            ex.deny(arm, why)
        with self._lock:
            self._status_of[intervention_id] = "denied"
            self._open.pop(arm, None)
        out = self._close(intervention_id, "denied", user, why)
        self._event(
            arm,
            "approval",
            {"intervention": intervention_id, "approved": False, "by": _uname(user), "reason": why},
        )
        return out

    # ------------------------------------------------------------------ reading
    def latest(self) -> LiveSnapshot | None:
        return self._snapshot

    def subscribe(self, fn: Callable[[LiveSnapshot], None]) -> None:
        with self._lock:
            self._subscribers.append(fn)

    def unsubscribe(self, fn: Callable[[LiveSnapshot], None]) -> None:
        with self._lock:
            if fn in self._subscribers:
                self._subscribers.remove(fn)

    def status(self) -> dict[str, Any]:
        """``GET /api/live`` (docs/dashboard.md)."""
        snap = self._snapshot
        arms: dict[str, Any] = {}
        ex = self._executor
        for arm in ARMS:
            s = snap.signals.get(arm) if snap else None
            d = snap.decisions.get(arm) if snap else None
            latch = s.latch if s is not None else None
            arms[arm] = {
                "mode": d.mode if d else "run",
                "skill": d.skill if d else None,
                "actor": d.actor if d else None,
                "reason": (s.reason if s is not None and s.failsafe else (d.reason if d else "")),
                "rho": _num(s.rho) if s is not None else None,
                "threshold": _num(s.threshold) if s is not None else None,
                "y": bool(s.y) if s is not None else False,
                "failsafe": bool(s.failsafe) if s is not None else False,
                "box": _box(s.box) if s is not None else None,
                "latch": None
                if latch is None
                else {
                    "count_on": int(latch.count_on),
                    "count_off": int(latch.count_off),
                    "n_on": int(latch.n_on),
                    "n_off": int(latch.n_off),
                },
                "approval": d.extras.get("approval") if d else None,
                "pending_intervention": self._open.get(arm)
                if self._status_of.get(self._open.get(arm, -1)) == "pending"
                else None,
                "policy_step": int(snap.frame.policy[arm].chunk_step)
                if snap and arm in snap.frame.policy
                else None,
            }
        pending = [
            {"id": i, "arm": a, "session_id": self._session_id, **self._info.get(i, {})}
            for a, i in self._open.items()
            if self._status_of.get(i) == "pending"
        ]
        return {
            "running": self.running,
            "session_id": self._session_id,
            "t": snap.t if snap else None,
            "seq": snap.seq if snap else None,
            "episode": dict(self._episode),
            "episodes": self._episodes,
            "arms": arms,
            "pending": pending,
            "last_trigger": self._last_trigger,
            "monitor": self._monitor.name if self._monitor is not None else self.config.monitor,
            "loop_hz": round(self._loop_hz, 2),
            "monitor_hz": round(self._monitor_hz, 2),
            "error": self._error,
            "ticks": ex.n_ticks if ex is not None else 0,
            "driver": self.config.driver,
            "arm_faults": self._arm_faults(),
            "sensor_problems": dict(self._problems) if self.running else {},
        }

    def _arm_faults(self) -> dict[str, str | None]:
        """A rig's latched arm faults (watchdog, e-stop, bus errors), reconnect clears them."""
        cell = self._cell
        if cell is None or not hasattr(cell, "faults"):
            return {}
        try:
            return dict(cell.faults())
        except Exception:  # status must answer even when the driver is in trouble
            log.debug("could not read the rig's faults", exc_info=True)
            return {}

    # ------------------------------------------------------------------ the loop
    def _build_monitor(self, cell, policies):
        if self.monitor_factory is not None:
            self._monitor = self.monitor_factory(cell, policies)
            return self._monitor
        if self._monitor is not None:
            return self._monitor
        from monitor import make_monitor

        mon = make_monitor(self.config.monitor, checkpoint=self.config.checkpoint, cell=cell.cell)
        if self.config.belief_fill and hasattr(mon, "with_config"):
            mon = mon.with_config(belief_fill=self.config.belief_fill)
        self._monitor = mon
        return mon

    def _loop(self) -> None:
        try:
            while not self._stop.is_set():
                cap = self.config.max_episodes
                if cap is not None and self._episodes >= cap:
                    break
                self._run_episode()
                self._episodes += 1
                if self._stop.wait(self.config.pause_s if not self._restart.is_set() else 0.0):
                    break
        except Exception as exc:  # the loop cannot go on: say so in the status
            log.exception("the live loop stopped")
            self._error = f"the live loop stopped: {exc}"
        finally:
            self._executor = None

    def _episode_config(self):
        from drivers.sim.episode import EpisodeConfig

        with self._lock:
            plan, self._next = self._next, None
            self._restart.clear()
        plan = plan or {"scenario": self.config.scenario, "target_arm": None, "variant": None}
        if plan.get("seed") is not None:
            self._seed = int(plan["seed"])
        sc = plan["scenario"]
        targeted = sc in ("C3", "C4")
        cfg = EpisodeConfig(
            task=self.config.task,
            scenario=sc,
            seed=self._seed,
            seconds=self.config.seconds,
            target_arm=plan["target_arm"] if targeted else None,
            variant=plan["variant"] if targeted else None,
            render=self.config.render,
            policy=self.config.policy,
        )
        self._seed += 1
        return cfg

    def _open_cell(self) -> dict[str, Any]:
        """The next episode's connected cell and what the executor needs around it."""
        if self.config.driver == "piper":
            return self._open_rig()
        if self.config.driver == "replay":
            from drivers.replay import RecordedPolicy, ReplayCell, ReplayConfig

            paths = self.config.recordings
            path = Path(paths[self._episodes % len(paths)])
            cell = ReplayCell(ReplayConfig(path=path))
            cell.connect()
            policies = {a: RecordedPolicy(cell, a) for a in ARMS}
            return {
                "cell": cell,
                "policies": policies,
                "episode": {"recording": str(path), "scenario": None, "source": cell.meta},
                "meta": {"source": "replay", "recording": str(path)},
                "truth": lambda ctx: cell.truth(),
                "holding": None,
                "before_frame": None,
                "library": SkillLibrary(),
                "n_ticks": cell.n_frames,
                "name": f"replay-{path.stem}",
            }
        from drivers.sim.dataset import policy_meta
        from drivers.sim.episode import episode_policies, policy_phases, tasks_done
        from drivers.sim.sim_cell import SimCell

        cfg = self._episode_config()
        cell = SimCell(cfg)
        cell.connect()
        try:
            policies = episode_policies(cell, cfg, self.config.policies)
        except BaseException:
            cell.disconnect()
            raise
        return {
            "cell": cell,
            "policies": policies,
            "episode": {
                "scenario": cfg.scenario,
                "target_arm": cfg.target_arm,
                "variant": cfg.variant,
                "seed": cfg.seed,
                "task": cfg.task,
                "seconds": cfg.seconds,
            },
            "meta": {
                "source": "sim",
                "episode": cfg.__dict__,
                "policy": policy_meta(cfg.policy, self.config.policies),
            },
            "truth": lambda ctx: cell.truth(ctx, policy_phases(policies)),
            "holding": cell.holding_object,
            "before_frame": lambda ctx: cell.prepare_scenario(policies),
            # a learned policy never says it is done: the world's task success does
            "done": lambda res: tasks_done(policies, res.truth),
            "library": self._library(cell),
            "n_ticks": int(round(cfg.seconds * cell.cell.rate_hz)),
            "name": f"s{cfg.seed}-{cfg.scenario}",
        }

    def _open_rig(self) -> dict[str, Any]:
        """A real rig (``driver="piper"``): the Pipers and cameras of the cell file, each arm's
        remote policy (``[policy.<arm>]``; an arm without one is held where it stands). One
        session runs until the operator stops it; nothing is simulated (no truth, no scripted
        skills: the router's only recovery is an approved human)."""
        from drivers.piper import PiperCell, PiperConfig
        from patchmon.policy import HoldPolicy
        from policies.lerobot import RemotePolicy
        from policies.lerobot.config import remote_policies_from_cell_toml

        path = Path(self.config.cell)
        specs = remote_policies_from_cell_toml(path)
        cell = PiperCell(PiperConfig.from_cell_toml(path))
        cell.connect()
        policies: dict[str, Any] = {}
        try:
            obs = cell.read()
            for arm in ARMS:
                st = obs.arms[arm]
                if not st.finite():
                    raise ConfigError(
                        f"the {arm} arm reports a non-finite joint state at start "
                        f"({st.q.tolist()}); check its feedback before serving"
                    )
                spec = specs.get(arm)
                if spec is None:
                    log.warning("%s arm: no [policy.%s] in %s; held still", arm, arm, path)
                    pol: Any = HoldPolicy(arm, st.q, policy_id="hold")
                else:
                    pol = RemotePolicy(arm, spec.server, spec.options)
                pol.reset(st)
                policies[arm] = pol
        except BaseException:
            _close_policies(policies)
            cell.disconnect()
            raise
        return {
            "cell": cell,
            "policies": policies,
            "episode": {
                "rig": str(path),
                "scenario": None,
                "channels": dict(cell.channels),
                "policies": {a: getattr(p, "address", None) for a, p in policies.items()},
            },
            "meta": {"source": "piper", "cell_file": str(path)},
            "truth": None,
            "holding": None,
            "before_frame": None,
            "library": SkillLibrary(),
            "n_ticks": 10**12,
            "ends_when_done": False,
            "name": f"rig-{cell.cell.name}",
        }

    def reconnect(
        self, arm: str | None = None, *, user: Mapping[str, Any] | None = None
    ) -> dict[str, Any]:
        """Reconnect a faulted rig arm (``None``: every faulted arm). An explicit operator action:
        the driver never reconnects by itself after its watchdog fired."""
        if arm is not None and arm not in ARMS:
            raise ConfigError(f"arm must be one of {ARMS}, got {arm!r}")
        cell = self._cell
        if self.config.driver != "piper":
            raise ConfigError("only a rig's arms (--driver piper) can be reconnected")
        if cell is None or not self.running or not hasattr(cell, "reconnect"):
            raise ValueError("no rig session is running; start the live cell first")
        before = cell.faults()
        cell.reconnect(arm)
        after = cell.faults()
        detail = {"arm": arm, "faults_before": before, "faults_after": after}
        if self.store is not None:
            self.store.audit(user_id=_uid(user), action="reconnect", target="live", detail=detail)
        self._event(arm, "reconnect", {**detail, "by": _uname(user)})
        return self.status()

    def _run_episode(self) -> None:
        from patchmon.recording import RecordingWriter
        from router import Router, RouterConfig

        opened = self._open_cell()
        cell, policies = opened["cell"], opened["policies"]
        writer = None
        sid = None
        outcome: dict[str, Any] = {}
        status = "ended"
        try:
            monitor = self._build_monitor(cell, policies)
            cc = cell.cell
            episode = opened["episode"]
            rec_path = None
            if self.config.record:
                folder = self.data_dir / "sessions"
                folder.mkdir(parents=True, exist_ok=True)
                stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime())
                rec_path = folder / f"{stamp}-{opened['name']}-{os.getpid()}.mcap"
            if self.store is not None:
                sid = self.store.begin_session(
                    cell=cc.name,
                    driver=self.config.driver,
                    monitor=monitor.name,
                    checkpoint=str(self.config.checkpoint or _default_ckpt(monitor.name)),
                    recording=str(rec_path) if rec_path is not None else None,
                    episode=episode,
                    pid=os.getpid(),
                )
            if rec_path is not None:
                meta = {**opened["meta"], "monitor": monitor.name, "session_id": sid}
                writer = RecordingWriter(rec_path, cc, meta)
            # a real rig cannot wait for the monitor: the executor's threaded real-time mode
            lock = self.config.realtime and self.config.lockstep and self.config.driver != "piper"
            ex_cfg = ExecutorConfig(
                realtime=self.config.realtime and not lock,
                paced=lock,
                approve_after_s=self.config.approve_after_s,
                **(
                    {"monitor_stride": self.config.monitor_stride}
                    if self.config.monitor_stride
                    else {}
                ),
            )
            ex = Executor(
                cell,
                policies,
                monitor,
                router=Router(
                    RouterConfig(gripper_thresholds={a: cc.arms[a].holding_effort for a in ARMS})
                ),
                library=opened["library"],
                config=ex_cfg,
                recorder=writer,
                truth=opened["truth"],
                holding=opened["holding"],
                before_frame=opened["before_frame"],
                on_tick=self._on_tick,
            )
            with self._lock:
                self._this_episode = set()
                self._cell = cell
                self._executor = ex
                self._episode = episode
                self._session_id = sid
                self._open.clear()
            done_for = [0]
            why = ["timeout"]

            def stop(res: TickResult) -> bool:
                if self._stop.is_set():
                    why[0] = "stopped"
                    return True
                if self._restart.is_set():
                    why[0] = "injected"
                    return True
                calm = all(d.mode == "run" for d in res.decisions.values())
                ends = opened.get("ends_when_done", True)
                done = opened.get("done") or (lambda r: all(p.done for p in policies.values()))
                if ends and calm and done(res):
                    done_for[0] += 1
                    if done_for[0] >= 15:
                        why[0] = "completed"
                        return True
                else:
                    done_for[0] = 0
                return False

            ex.run(opened["n_ticks"], stop=stop)
            outcome = {
                "success": cell.success() if hasattr(cell, "success") else None,
                "end": why[0],
                "ticks": ex.n_ticks,
                "cell_seconds": float(self._snapshot.t) if self._snapshot else 0.0,
                "faults": len(ex.faults),
                "interventions": sum(1 for i in self._info if i in self._this_episode),
            }
        except Exception as exc:
            status = "ended_abnormally"
            outcome = {"end": "error", "error": str(exc)}
            self._error = f"episode failed: {exc}"
            log.exception("live episode failed")
            if not isinstance(exc, PatchmonError | OSError):
                raise
        finally:
            with self._lock:
                ex = self._executor
                self._executor = None
                for iid in list(self._open.values()):
                    if self._status_of.get(iid) == "pending":
                        self._status_of[iid] = "cancelled"
                        self._close(iid, "cancelled", None, "the episode ended")
                self._open.clear()
            if ex is not None:
                ex.close()
            if writer is not None:
                writer.close()
            _close_policies(policies)
            cell.disconnect()
            if self.store is not None and sid is not None:
                self.store.end_session(sid, status=status, outcome=outcome)

    def _library(self, cell):
        from drivers.sim.skills import sim_skill_library

        lib = sim_skill_library(cell)
        if self.config.modes is not None:
            lib = SkillLibrary([sk for sk in lib if sk.mode in set(self.config.modes)])
        return lib

    # ------------------------------------------------------------------ per tick
    def _on_tick(self, res: TickResult) -> None:
        now = time.time()
        self._loop_rate.add(now)
        self._loop_hz = self._loop_rate.hz(now)
        ex = self._executor
        sigs = dict(ex.signals) if ex is not None else {}
        if sigs:
            seq = next(iter(sigs.values())).seq
            if seq != self._mon_seq:
                self._mon_seq = seq
                self._monitor_rate.add(now)
        self._monitor_hz = self._monitor_rate.hz(now)
        objects: tuple[SceneObject, ...] = ()
        cell = self._cell
        if cell is not None and hasattr(cell, "scene_objects"):
            try:
                objects = tuple(cell.scene_objects())
            except Exception:  # the view is best-effort; the loop is not
                objects = ()
        self._problems = dict(res.problems)
        frame = res.frame
        prev = self._snapshot
        if not frame.arms and prev is not None:  # the driver could not read: show the last view
            frame = prev.frame
        snap = LiveSnapshot(
            seq=res.frame.seq,
            t=res.frame.t,
            wall=now,
            session_id=self._session_id,
            frame=frame,
            signals=sigs,
            decisions=dict(res.decisions),
            objects=objects,
            episode=dict(self._episode),
        )
        self._snapshot = snap
        self._persist(res)  # after the snapshot: a pending intervention's arm shows its mode
        for fn in list(self._subscribers):
            try:
                fn(snap)
            except Exception:
                log.exception("a live-view subscriber failed")

    def _persist(self, res: TickResult) -> None:
        """Transitions, faults and interventions to the database (never per frame)."""
        sid = self._session_id
        evs: list[dict[str, Any]] = []
        for e in res.events:
            if e.to_mode != "run" and e.from_mode == "run":
                kind = "trigger"
                self._last_trigger = {"arm": e.arm, "t": e.t, "session_id": sid}
            elif e.to_mode == "run":
                kind = "resume"
            else:
                kind = "decision"
            evs.append(
                {
                    "t": float(e.t),
                    "arm": e.arm,
                    "kind": kind,
                    "data": {
                        "from": e.from_mode,
                        "to": e.to_mode,
                        "reason": e.reason,
                        "seq": int(e.seq),
                        "rho": _num(e.rho),
                        "box": _box(e.box),
                        "failsafe": bool(e.failsafe),
                        "monitor": e.monitor,
                        "skill": e.skill,
                        "actor": e.actor,
                    },
                }
            )
        ongoing = set()
        for f in res.faults:  # a fault that lasts (a silent arm) is stored once, when it starts
            key = (f.arm, f.kind)
            ongoing.add(key)
            if key in self._ongoing_faults:
                continue
            evs.append(
                {
                    "t": float(f.t),
                    "arm": f.arm,
                    "kind": "fault",
                    "data": {"kind": f.kind, "message": f.message},
                }
            )
        self._ongoing_faults = ongoing
        for arm in ARMS:  # human interventions waiting for an operator
            d = res.decisions[arm]
            iid = self._open.get(arm)
            if d.mode == "human_int" and d.extras.get("approval") == "pending" and iid is None:
                box = d.target_box
                if self.store is not None and sid is not None:
                    iid = self.store.open_intervention(
                        session_id=sid,
                        arm=arm,
                        t=float(res.frame.t),
                        mode=d.mode,
                        box=_box(box),
                        data={"skill": d.skill, "reason": d.reason},
                    )
                else:
                    iid = -(len(self._status_of) + 1)
                with self._lock:
                    self._open[arm] = iid
                    self._status_of[iid] = "pending"
                    self._this_episode.add(iid)
                    self._info[iid] = {
                        "t": float(res.frame.t),
                        "mode": d.mode,
                        "box": _box(box),
                        "skill": d.skill,
                        "status": "pending",
                    }
            elif d.mode != "human_int" and iid is not None:
                with self._lock:
                    self._open.pop(arm, None)
                    st = self._status_of.get(iid)
                if st == "pending":
                    self._status_of[iid] = "cancelled"
                    self._close(iid, "cancelled", None, f"the router left human_int ({d.mode})")
                elif st == "approved":
                    self._status_of[iid] = "done"
                    try:
                        self._close(iid, "done", None, f"evidence cleared; arm back to {d.mode}")
                    except (PatchmonError, ValueError, LookupError) as exc:
                        log.warning("intervention %s could not be marked done: %s", iid, exc)
        if evs and self.store is not None and sid is not None:
            self.store.add_events(sid, evs)

    # ------------------------------------------------------------------ helpers
    def _pending_arm(self, intervention_id: int) -> str:
        with self._lock:
            st = self._status_of.get(intervention_id)
            arm = next((a for a, i in self._open.items() if i == intervention_id), None)
        if st is None:
            if self.store is not None and self.store.get_intervention(intervention_id) is not None:
                raise ValueError(
                    f"intervention {intervention_id} is not pending in the running episode"
                )
            raise LookupError(f"no intervention {intervention_id}")
        if st != "pending" or arm is None:
            raise ValueError(f"intervention {intervention_id} is {st}, not pending")
        return arm

    def _close(self, iid: int, status: str, user, reason: str) -> dict:
        if self.store is None or iid < 0:
            return {"id": iid, "status": status, "reason": reason}
        return self.store.close_intervention(iid, status=status, user_id=_uid(user), reason=reason)

    def _event(self, arm: str | None, kind: str, data: dict) -> None:
        sid = self._session_id
        snap = self._snapshot
        if self.store is not None and sid is not None:
            t = float(snap.t) if snap is not None else 0.0
            self.store.add_events(sid, [{"t": t, "arm": arm, "kind": kind, "data": data}])


def _close_policies(policies: Mapping[str, Any]) -> None:
    for p in policies.values():
        close = getattr(p, "close", None)
        if close is not None:
            try:
                close()
            except Exception:
                log.warning("closing the %s policy failed", getattr(p, "arm", "?"), exc_info=True)


class _Rate:
    """Events per second over the last ``window_s`` of wall time (the status's loop and
    monitor rates: a count over a window, not a smoothed inverse interval, which reads low)."""

    def __init__(self, window_s: float = 3.0) -> None:
        self.window_s = window_s
        self._times: deque[float] = deque()

    def add(self, t: float) -> None:
        self._times.append(t)

    def hz(self, now: float) -> float:
        while self._times and now - self._times[0] > self.window_s:
            self._times.popleft()
        if len(self._times) < 2:
            return 0.0
        return (len(self._times) - 1) / max(self._times[-1] - self._times[0], 1e-9)


def _default_ckpt(monitor: str) -> str:
    if monitor.startswith("patch"):
        from monitor import DEFAULT_CHECKPOINT

        return str(DEFAULT_CHECKPOINT)
    return ""


def _uid(user: Mapping[str, Any] | None) -> int | None:
    return None if user is None else user.get("id")


def _uname(user: Mapping[str, Any] | None) -> str | None:
    return None if user is None else user.get("username")


__all__ = ["LIVE_SCENARIOS", "LiveConfig", "LiveService", "LiveSnapshot", "SceneObject"]
