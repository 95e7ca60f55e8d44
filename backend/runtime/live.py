"""The live service: the dashboard's sessions, back to back, in their own thread.

One :class:`LiveService` per served cell. ``start()`` opens session after session from the
configured :class:`~drivers.session.SessionSource` (the simulated cell by default; a replay or
a rig) and runs each through :func:`backend.runtime.session.run_session` in real-time pacing.
Every session is a row in the database (``backend.data.store``), an MCAP recording under
``data_dir/sessions/`` and its transitions as events (:class:`~backend.runtime.desk.
InterventionDesk`); nothing is written to the database at frame rate. The newest tick is
published by a :class:`~backend.runtime.status.StatusBoard` to the live view and
``GET /api/live``.

Storage: with a :class:`~backend.data.retention.Retention`, old recordings are pruned after each
session, and the data dir's free space is checked before a session begins and every
``disk_check_s`` of session time while it records. When the disk is low and pruning does not
free enough — or a write fails with ENOSPC — the running session ends (outcome ``end:
disk_full``, its MCAP readable as far as written) and no new one begins: the cell holds, the
status says ``holding: disk full (...)`` under ``storage.hold``, and sessions resume once the
space is back.

Monitor versions: with a store and the PATCH monitor, the cell runs the store's *active*
version (``Store.active_version(cell)``, the newest promotion) and looks again at every episode
boundary, so a version an admin promotes runs from the next session on; every session row names
the version that ran it (``monitor_version_id``). On a store where nothing was promoted yet the
configured checkpoint (default: the shipped one) is registered and promoted; an explicit
``checkpoint`` (``patchmon serve --checkpoint``) is registered and promoted for this cell at
start. A promoted version that cannot be loaded leaves the cell on the version it ran (the
status's ``error`` says why), or holds the cell when it has none.

An operator acts through it: :meth:`inject` ends the running session and starts the next with a
disturbance (a source that takes disturbances: the sim); :meth:`approve` / :meth:`deny` decide a
pending human intervention; :meth:`reconnect` clears a rig arm's latched fault. Every operator
action records who and when.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from backend.data.recordings import RecordingUploader
from backend.data.retention import Retention, is_disk_full
from backend.runtime.desk import InterventionDesk, user_id, user_name
from backend.runtime.executor import Executor, ExecutorConfig, TickResult
from backend.runtime.session import MonitorFactory, build_monitor, run_session
from backend.runtime.status import StatusBoard, rate_notes
from drivers.session import Session, SessionSource, SourceClosed, TakesDisturbances
from patchmon.clock import SYSTEM_CLOCK, Clock
from patchmon.contracts import ARMS, LiveSnapshot, SceneObject
from patchmon.errors import ConfigError, PatchmonError

log = logging.getLogger(__name__)


def default_source() -> SessionSource:
    """The dashboard's default: the simulated cell, both tasks, clean episodes from seed 7, at
    most 30 s each (time for an operator to approve and the arm to finish)."""
    from drivers.sim.session import SimSource

    return SimSource.of(task="both", scenario="C1", seed=7, seconds=30.0)


@dataclass
class LiveConfig:
    """How the served cell runs (what runs is the ``source``'s)."""

    source: SessionSource = field(default_factory=default_source)
    monitor: str = "patch"
    checkpoint: Path | None = None
    belief_fill: str | None = "memory"
    """PATCH's belief fill during a hold (eq. 6; the closed-loop study's choice)."""
    realtime: bool = True
    """Wall-clock pacing (False: as fast as possible — tests)."""
    lockstep: bool = True
    """With real-time pacing on a cell that may wait for the monitor: the monitor runs in the
    loop on every ``monitor_stride``-th frame (it sees what the benchmarks see). Otherwise, or
    on a rig, the monitor runs in its own thread on the newest frame."""
    record: bool = True
    monitor_stride: int | None = None
    approve_after_s: float | None = None
    """Approve pending human interventions automatically after this long (None: the operator)."""
    pause_s: float = 1.0
    """Wall seconds between sessions."""
    max_episodes: int | None = None
    """Stop after this many sessions (None: until stopped)."""
    disk_check_s: float = 1.0
    """Session seconds between free-space checks while a session records."""
    disk_recheck_s: float = 10.0
    """Wall seconds between free-space checks while the cell holds for a full disk."""

    def __post_init__(self) -> None:
        if not isinstance(self.source, SessionSource):
            raise ConfigError(
                f"the live service needs a session source, got {type(self.source).__name__}"
            )

    @property
    def driver(self) -> str:
        return self.source.kind

    def executor_config(self) -> ExecutorConfig:
        lock = self.realtime and self.lockstep and self.source.waits_for_monitor
        extra = {"monitor_stride": self.monitor_stride} if self.monitor_stride else {}
        return ExecutorConfig(
            realtime=self.realtime and not lock,
            paced=lock,
            approve_after_s=self.approve_after_s,
            **extra,
        )


class LiveService:
    """The served cell's session loop (see the module docstring).

    ``store``: a :class:`backend.data.store.Store` (None: nothing is persisted — headless
    tools); ``data_dir``: where ``sessions/<name>.mcap`` go; ``monitor_factory``: builds each
    session's monitor from its cell and policies (tests use a ground-truth stand-in; None:
    ``config.monitor`` by name, built once); ``clock``: the wall time of snapshots and the
    pause between sessions; ``retention``: the data dir's storage limits (None: no pruning and
    no free-space checks); ``recordings``: uploads finished recordings (the setting
    ``recordings_url``; None: they stay under ``data_dir/sessions``)."""

    def __init__(
        self,
        store,
        data_dir: Path | str,
        config: LiveConfig | None = None,
        *,
        monitor_factory: MonitorFactory | None = None,
        clock: Clock = SYSTEM_CLOCK,
        retention: Retention | None = None,
        recordings: RecordingUploader | None = None,
    ) -> None:
        self.store = store
        self.recordings = recordings
        """Copies each ended session's recording to ``recordings_url`` (None: they stay)."""
        self.clock = clock
        self.data_dir = Path(data_dir)
        self.config = config or LiveConfig()
        self.monitor_factory = monitor_factory
        self.board = StatusBoard(clock.time)
        self.desk = InterventionDesk(store, now=lambda: self.board.t)
        self._lock = threading.RLock()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._restart = threading.Event()
        self._session: Session | None = None
        self._executor: Executor | None = None
        self._monitor = None
        self._version: dict[str, Any] | None = None
        """The monitor version the loaded monitor is (None: not a registered one)."""
        self._versions_ready = False
        self._error = ""
        self._episodes = 0
        self.retention = retention
        self._hold = ""
        self._disk_full_at: float | None = None
        self._unended: list[tuple[int, str, dict]] = []
        self._shown_episode: dict[str, Any] = {}
        """The episode of the session the status names (set with its id when it begins)."""
        self._shown = threading.RLock()
        """Held only for a moment: the status reads a session's id, episode and tick together
        (``_lock`` may be held while a source opens a session, seconds on a busy machine)."""
        self._spare: set[int] = set()
        """Sessions a full disk ended: retention keeps their recordings while the disk is low."""

    @property
    def source(self) -> SessionSource:
        return self.config.source

    # ------------------------------------------------------------------ control
    @property
    def running(self) -> bool:
        t = self._thread
        return t is not None and t.is_alive()

    def start(self) -> dict[str, Any]:
        """Start the session loop (no-op when it runs)."""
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
        self.join(timeout)
        return self.status()

    def join(self, timeout: float | None = None) -> bool:
        """Wait for the loop to end (it ends by itself after ``max_episodes``); True if it has."""
        t = self._thread
        if t is not None and t is not threading.current_thread():
            t.join(timeout)
        return not self.running

    def inject(
        self,
        scenario: str,
        arm: str | None = None,
        variant: str | None = None,
        *,
        user: Mapping[str, Any] | None = None,
        seed: int | None = None,
    ) -> dict[str, Any]:
        """End the running session and run the next with ``scenario`` on ``arm`` and
        ``variant`` (:meth:`drivers.sim.session.SimSource.plan_next`)."""
        source = self.source
        if not isinstance(source, TakesDisturbances):
            raise ConfigError("disturbances can be injected into the simulated cell only")
        with self._lock:
            plan = source.plan_next(scenario, arm, variant, seed)
            self._restart.set()
            if self.store is not None:
                self.store.audit(user_id=user_id(user), action="inject", target="live", detail=plan)
        if not self.running:
            self.start()
        return self.status()

    def approve(self, intervention_id: int, *, user: Mapping[str, Any] | None = None) -> dict:
        return self.desk.approve(intervention_id, user=user)

    def deny(
        self, intervention_id: int, *, user: Mapping[str, Any] | None = None, reason: str = ""
    ) -> dict:
        return self.desk.deny(intervention_id, user=user, reason=reason)

    def reconnect(
        self, arm: str | None = None, *, user: Mapping[str, Any] | None = None
    ) -> dict[str, Any]:
        """Reconnect a faulted rig arm (``None``: every faulted arm). An explicit operator action:
        the driver never reconnects by itself after its watchdog fired."""
        if arm is not None and arm not in ARMS:
            raise ConfigError(f"arm must be one of {ARMS}, got {arm!r}")
        if not self.source.arms_reconnect:
            raise ConfigError("only a rig's arms (--driver piper) can be reconnected")
        session = self._session
        cell = session.reconnects if session is not None and self.running else None
        faults = session.arm_faults if session is not None else None
        if cell is None or faults is None:
            raise ValueError("no rig session is running; start the live cell first")
        before = faults.faults()
        cell.reconnect(arm)
        after = faults.faults()
        detail = {"arm": arm, "faults_before": before, "faults_after": after}
        if self.store is not None:
            self.store.audit(
                user_id=user_id(user), action="reconnect", target="live", detail=detail
            )
        self.desk.event(arm, "reconnect", {**detail, "by": user_name(user)})
        return self.status()

    # ------------------------------------------------------------------ reading
    def latest(self) -> LiveSnapshot | None:
        return self.board.latest

    def subscribe(self, fn: Callable[[LiveSnapshot], None]) -> None:
        self.board.subscribe(fn)

    def unsubscribe(self, fn: Callable[[LiveSnapshot], None]) -> None:
        self.board.unsubscribe(fn)

    def status(self) -> dict[str, Any]:
        """``GET /api/live`` (docs/dashboard.md). The session id, its episode, its tick and
        its arms are read together: a session that has begun shows none of the previous
        one's."""
        with self._shown:
            sid = self.desk.session_id
            episode = dict(self._shown_episode)
            snap = self.board.current
            arms = self.board.arms(self.desk.pending_of, self.desk.triggered_at)
            ratio, age = self.board.realtime_ratio, self.board.monitor_age_s
        ex = self._executor
        return {
            "running": self.running,
            "session_id": sid,
            "t": snap.t if snap else None,
            "seq": snap.seq if snap else None,
            "episode": episode,
            "episodes": self._episodes,
            "arms": arms,
            "pending": self.desk.pending(),
            "resolved": self.desk.resolved(),
            "last_trigger": self.desk.last_trigger,
            "monitor": self._monitor.name if self._monitor is not None else self.config.monitor,
            "monitor_version_id": self._version["id"] if self._version is not None else None,
            "loop_hz": round(self.board.loop_hz, 2),
            "monitor_hz": round(self.board.monitor_hz, 2),
            "realtime_ratio": round(ratio, 3) if ratio is not None else None,
            "monitor_age_s": round(age, 3) if age is not None else None,
            "rate_notes": rate_notes(ratio, age) if self.running else [],
            "error": self._error,
            "ticks": ex.n_ticks if ex is not None else 0,
            "driver": self.config.driver,
            "arm_faults": self._arm_faults(),
            "sensor_problems": dict(self.board.problems) if self.running else {},
            "storage": self._storage(),
        }

    def _storage(self) -> dict[str, Any] | None:
        if self.retention is None:
            return None
        return {**self.retention.status(), "hold": self._hold if self.running else ""}

    def _arm_faults(self) -> dict[str, str | None]:
        """A rig's latched arm faults (watchdog, e-stop, bus errors); reconnect clears them."""
        session = self._session
        faults = session.arm_faults if session is not None else None
        if faults is None:
            return {}
        try:
            return dict(faults.faults())
        except Exception:  # status must answer even when the driver is in trouble
            log.debug("could not read the rig's faults", exc_info=True)
            return {}

    # ------------------------------------------------------------------ the loop
    def _loop(self) -> None:
        try:
            cap = self.config.max_episodes
            while not self._stop.is_set() and (cap is None or self._episodes < cap):
                if not self._wait_for_space():
                    break
                with self._lock:  # an injected plan and its restart are taken together
                    self._restart.clear()
                    session = self.source.open()
                self._run_one(session)
                self._episodes += 1
                if cap is not None and self._episodes >= cap:
                    break  # no pause after the last session
                pause = self.config.pause_s if not self._restart.is_set() else 0.0
                if self.clock.wait(self._stop, pause):
                    break
        except SourceClosed as exc:  # closed while it waited for a session: a normal end
            log.info("the live loop ended: %s", exc)
        except Exception as exc:  # the loop cannot go on: say so in the status
            log.exception("the live loop stopped")
            self._error = f"the live loop stopped: {exc}"
        finally:
            self._executor = None
            self._hold = ""

    # ------------------------------------------------------------------ storage
    def _disk_low(self) -> str | None:
        """None when the data dir has the free space it needs (pruning first if it has not),
        else what is wrong."""
        ret = self.retention
        if ret is None:
            return None
        if ret.low_space() is None:
            return None
        ret.run(why="disk low", spare=self._spare)
        return ret.low_space()

    def _wait_for_space(self) -> bool:
        """Hold until the data dir has room for a session; False when stopped meanwhile."""
        self._end_unended()
        if self.retention is None:
            return True
        while True:
            self._end_unended()
            recent = self._disk_full_at is not None and (
                self.clock.monotonic() - self._disk_full_at < self.config.disk_recheck_s
            )
            why = None if recent else self._disk_low()
            if not recent and why is None and not self._unended:
                if self._hold:
                    log.warning("disk space is back; the live cell resumes")
                self._hold = ""
                self._disk_full_at = None
                self._spare.clear()
                return True
            if why is not None:  # else: a write just failed, or a session waits to be ended
                hold = f"holding: disk full ({why})"
                if hold != self._hold:
                    log.warning("%s; no session starts until there is room", hold)
                self._hold = hold
            if self.clock.wait(self._stop, self.config.disk_recheck_s):
                return False

    def _end_unended(self) -> None:
        """End in the database the sessions a full disk kept it from ending."""
        while self._unended and self.store is not None:
            sid, status, outcome = self._unended[0]
            try:
                self.store.end_session(sid, status=status, outcome=outcome)
            except Exception as exc:
                if not is_disk_full(exc):
                    raise
                return
            self._unended.pop(0)

    def _disk_full(self, why: str | None = None) -> None:
        """The disk is full (``why``: the free-space check's words; None: a write failed):
        hold until the next check finds room."""
        ret = self.retention
        if ret is None:
            return
        if why is None:
            why = ret.low_space() or (
                f"a write failed with no space left; {ret.free() / 1e6:.1f} MB free under "
                f"{ret.data_dir}"
            )
        self._disk_full_at = self.clock.monotonic()
        self._hold = f"holding: disk full ({why})"
        log.warning("%s; the session ends and none starts until there is room", self._hold)

    def _build_monitor(self, session: Session):
        if self.monitor_factory is not None:
            self._monitor = self.monitor_factory(session.cell, session.policies)
        elif self.store is not None and self.config.monitor == "patch":
            self._follow_version(session)
        elif self._monitor is None:
            self._monitor = build_monitor(
                self.config.monitor,
                checkpoint=self.config.checkpoint,
                cell=session.cell.cell,
                belief_fill=self.config.belief_fill,
            )
        return self._monitor

    def _ensure_version(self, cell: str) -> None:
        """At the first session: register the configured checkpoint, and promote it when it was
        given explicitly (for this cell) or when nothing was ever promoted (for every cell)."""
        from backend.data.store_monitors import file_sha256
        from monitor import DEFAULT_CHECKPOINT

        path = Path(self.config.checkpoint or DEFAULT_CHECKPOINT)
        shipped = path.resolve() == DEFAULT_CHECKPOINT or (
            path.is_file() and file_sha256(path) == file_sha256(DEFAULT_CHECKPOINT)
        )
        version = self.store.register_version(
            path=path,
            kind="shipped" if shipped else "imported",
            note="the checkpoint shipped for the simulated cell" if shipped else "",
        )
        active = self.store.active_version(cell)
        if self.config.checkpoint is not None and (active is None or active["id"] != version["id"]):
            self.store.promote_version(
                version["id"], by=None, cell=cell, reason=f"patchmon serve --checkpoint {path}"
            )
        elif active is None:
            self.store.promote_version(version["id"], by=None, reason="first start")
        self._versions_ready = True

    def _follow_version(self, session: Session) -> None:
        """Load the cell's active monitor version if it is not the one loaded (an episode
        boundary: the only place the monitor changes)."""
        cell = session.cell.cell.name
        if not self._versions_ready:
            self._ensure_version(cell)
        active = self.store.active_version(cell)
        if active is None or (self._version is not None and active["id"] == self._version["id"]):
            return
        try:
            monitor = build_monitor(
                active["monitor"],
                checkpoint=active["path"],
                cell=session.cell.cell,
                belief_fill=self.config.belief_fill,
            )
        except (PatchmonError, OSError) as exc:
            kept = self._version["id"] if self._version is not None else None
            self._error = f"monitor version {active['id']} cannot be loaded ({exc}); " + (
                f"the cell runs version {kept}" if kept is not None else "the cell holds"
            )
            log.error("%s", self._error)
            if self._monitor is None:
                raise
            return
        before = self._version["id"] if self._version is not None else None
        self._monitor, self._version = monitor, active
        if self._error.startswith("monitor version"):
            self._error = ""
        if before is not None:
            log.info("monitor version %s -> %s from this episode on", before, active["id"])

    def _checkpoint_of(self, monitor) -> str:
        if self.monitor_factory is None and self._version is not None:
            return str(self._version["path"])
        return str(self.config.checkpoint or _default_ckpt(monitor.name))

    def _recording_path(self, session: Session) -> Path | None:
        if not self.config.record:
            return None
        folder = self.data_dir / "sessions"
        folder.mkdir(parents=True, exist_ok=True)
        stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime())
        return folder / f"{stamp}-{session.name}-{os.getpid()}.mcap"

    def _run_one(self, session: Session) -> None:
        sid = None
        status, outcome = "ended", {}
        try:
            with self._lock:
                self._session = session
            monitor = self._build_monitor(session)
            rec = self._recording_path(session)
            if self.store is not None:
                sid = self.store.begin_session(
                    cell=session.cell.cell.name,
                    driver=self.config.driver,
                    monitor=monitor.name,
                    checkpoint=self._checkpoint_of(monitor),
                    recording=str(rec) if rec is not None else None,
                    episode=session.episode,
                    pid=os.getpid(),
                    monitor_version_id=self._version["id"] if self._version else None,
                )

            def on_start(ex: Executor) -> None:
                with self._lock, self._shown:
                    self._executor = ex
                    self.board.begin_session()
                    self._shown_episode = dict(session.episode)
                    self.desk.begin(sid, ex)

            next_check = [0.0]

            def stop(res: TickResult) -> str | None:
                if self._stop.is_set():
                    return "stopped"
                if self._restart.is_set():
                    return "injected"
                if rec is not None and self.retention is not None and res.frame.t >= next_check[0]:
                    next_check[0] = res.frame.t + self.config.disk_check_s
                    why = self._disk_low()
                    if why is not None:
                        self._disk_full(why)
                        return "disk_full"
                return None

            res = run_session(
                session,
                monitor,
                executor=self.config.executor_config(),
                record=rec,
                record_meta={"session_id": sid},
                stop=stop,
                on_tick=self._on_tick,
                on_start=on_start,
                keep_ticks=False,
            )
            outcome = {
                "success": res.success,
                "end": res.end,
                "ticks": res.n_ticks,
                "cell_seconds": self.board.t,
                "faults": len(res.faults),
            }
            if res.end == "disk_full":
                outcome["disk"] = self._hold.removeprefix("holding: ")
                if sid is not None:
                    self._spare.add(sid)
        except Exception as exc:
            status = "ended_abnormally"
            if is_disk_full(exc):  # a write found the disk full: end, keep what was written
                self._disk_full()
                outcome = {"end": "disk_full", "error": str(exc)}
                if sid is not None:
                    self._spare.add(sid)
                log.warning("live episode ended: the disk is full (%s)", exc)
            else:
                outcome = {"end": "error", "error": str(exc)}
                self._error = f"episode failed: {exc}"
                log.exception("live episode failed")
            if not isinstance(exc, PatchmonError | OSError) and not is_disk_full(exc):
                raise
        finally:
            with self._lock:
                self._executor = None
            n = self.desk.end()
            if status == "ended":
                outcome["interventions"] = n
            session.close()
            if self.store is not None and sid is not None:
                try:
                    self.store.end_session(sid, status=status, outcome=outcome)
                except Exception as exc:  # the database's disk is full too: end it later
                    if not is_disk_full(exc):
                        raise
                    self._disk_full()
                    self._unended.append((sid, status, outcome))
            if self.recordings is not None:
                self.recordings.run()  # logs and keeps the local file when a copy fails
            if self.retention is not None:
                try:
                    self.retention.run(why="session ended", spare=self._spare)
                except Exception:  # pruning is housekeeping; the cell goes on
                    log.exception("retention after session %s failed", sid)

    # ------------------------------------------------------------------ per tick
    def _on_tick(self, res: TickResult) -> None:
        ex = self._executor
        session = self._session
        objects: tuple[SceneObject, ...] = ()
        scene = session.scene if session is not None else None
        if scene is not None:
            try:
                objects = tuple(scene.scene_objects())
            except Exception:  # the view is best-effort; the loop is not
                objects = ()
        with self._shown:  # a status read sees the tick and its session's id together
            snap = self.board.publish(
                res,
                dict(ex.signals) if ex is not None else {},
                session_id=self.desk.session_id,
                episode=session.episode if session is not None else {},
                objects=objects,
            )
        self.desk.record(res)  # after the snapshot: a pending intervention's arm shows its mode
        self.board.notify(snap)


def _default_ckpt(monitor: str) -> str:
    if monitor.startswith("patch"):
        from monitor import DEFAULT_CHECKPOINT

        return str(DEFAULT_CHECKPOINT)
    return ""


__all__ = ["LiveConfig", "LiveService", "default_source"]
