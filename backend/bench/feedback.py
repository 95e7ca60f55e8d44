"""The feedback loop on the simulated cell, measured: from an operator's labels to a better monitor.

:func:`run_feedback` goes the way a deployment does, on a fresh database and data folder:

1. **record** — the shipped PATCH checkpoint is registered and promoted as the cell's first
   monitor version; ``sessions`` episodes of the simulated cell under the *unseen* appearance (a
   look the checkpoint was never fitted on) run through the live service
   (:class:`~backend.runtime.live.LiveService`, as fast as the machine allows, human
   interventions approved after ``approve_after_s``), each a session row with its MCAP
   recording and the monitor version that ran it. The mix (:data:`CYCLE`): clean C1, C2
   clutter beside the paths (near misses, and the unseen look's clutter) and the foam C4 on
   each arm (the other arm of a C4 episode is a C2 arm beside the obstacle).
2. **label** — the sessions are split in two halves, each kind of episode run twice in a row: the
   *calibration* half (what recalibration and retraining may see) and the *held-out* half (what
   the table is scored on). Every session is labelled as an operator would in Review, written
   from the simulator's truth (:func:`backend.bench.score.labels_from_truth`); on the
   calibration half, every run of triggers of a C1 or C2 arm gets a *false alarm* label.
3. **calibrate, train, compare** — the dashboard's job functions
   (:mod:`backend.runtime.monitor_jobs`): recalibrate the active version on the calibration
   half's clean and false-alarm spans; retrain F_θ on ``base_data``'s D_train plus the
   calibration half's clean sessions; compare each candidate with the active version on the
   held-out half. Each job is timed.
4. **promote** — the candidate that loses no C4 detection and raises the fewest false alarms
   (fewer than the active version's) is promoted; one more session shows the cell running it.

Seeds: :data:`SEED_BASE` + 1000 × ``seed`` + i for the i-th session (above every split of the
datasets of seeds 0–19). The mix and the choice rule were fixed on an exploration of seeds from
:data:`DEV_SEED_BASE` on, which no run draws; nothing is tuned on a run's seeds.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import shutil
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from drivers.sim.episode import EpisodeConfig
from drivers.sim.session import SimSource
from patchmon.contracts import ARMS
from patchmon.errors import ConfigError
from patchmon.recording import RecordingReader
from patchmon.settings import DEFAULTS

log = logging.getLogger(__name__)

SEED_BASE = 800_000
"""The benchmark's episode seeds: ``SEED_BASE + 1000 * seed + i``."""
DEV_SEED_BASE = 900_000
"""Seeds the exploration of where the shipped checkpoint false-alarms looked at (never drawn)."""
CYCLE: tuple[tuple[str, str | None, str | None], ...] = (
    ("C1", None, None),
    ("C2", None, "near"),
    ("C4", "left", None),
    ("C1", None, None),
    ("C2", None, None),
    ("C4", "right", None),
)
"""The kinds of episode, (scenario, C4 target arm, variant), in the order the sessions run
them: clean; clutter a patch beside an arm's path (``near``) and the unseen look's clutter; the
unseen look's C4 obstacle (the foam sheet) on each arm."""
APPEARANCE = "unseen"
HALVES = ("calibration", "heldout")
FALSE_ALARM_CLASSES = ("C1", "C2")
"""Arm classes whose triggers an operator marks as false alarms (C3 would be one too; the mix
has none)."""
MONITOR_STRIDE = DEFAULTS.monitor_stride

Progress = Callable[[str, int, int], None]


@dataclass
class FeedbackConfig:
    """One run of the loop. ``sessions``: recorded episodes (both halves together);
    ``seconds``: each episode's longest sim time; ``base_data``: the dataset whose ``train``
    split retraining starts from; ``alpha``: the recalibration's false-alarm level; ``epochs``,
    ``mode``: the retraining's; ``seed``: the episode split (0: the reported run)."""

    sessions: int = 12
    seconds: float = 13.0
    base_data: Path | None = None
    alpha: float = 0.05
    epochs: int | None = None
    mode: str = "finetune"
    seed: int = 0
    approve_after_s: float = 1.0
    checkpoint: Path | None = None
    """The shipped checkpoint (None: the package's)."""
    threads: int | None = None
    """Torch threads of the retraining (None: the job's default, 1)."""

    def __post_init__(self) -> None:
        if isinstance(self.sessions, bool) or not isinstance(self.sessions, int):
            raise ConfigError(f"sessions must be a whole number ≥ 2, got {self.sessions!r}")
        if self.sessions < 2:
            raise ConfigError(
                f"sessions must be ≥ 2 (a calibration and a held-out half), got {self.sessions}"
            )
        if not self.seconds > 0:
            raise ConfigError(f"seconds must be > 0, got {self.seconds!r}")
        if not 0.0 < self.alpha < 1.0:
            raise ConfigError(f"alpha must be in (0, 1), got {self.alpha!r}")
        if self.mode not in ("finetune", "scratch"):
            raise ConfigError(f"mode must be finetune or scratch, got {self.mode!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ConfigError(f"seed must be a whole number ≥ 0, got {self.seed!r}")


# --------------------------------------------------------------------------- the plan


@dataclass(frozen=True)
class PlannedSession:
    """One episode of the plan and the half it belongs to."""

    index: int
    scenario: str
    target_arm: str | None
    variant: str | None
    seed: int
    half: str

    @property
    def kind(self) -> str:
        return "-".join(x for x in (self.scenario, self.target_arm, self.variant) if x)


def plan_sessions(n: int, seed: int = 0) -> list[PlannedSession]:
    """The ``n`` episodes of a run: each kind of :data:`CYCLE` twice in a row, the first to the
    calibration half and the second to the held-out half, the cycle repeated."""
    out = []
    for i in range(n):
        scen, arm, var = CYCLE[(i // 2) % len(CYCLE)]
        out.append(PlannedSession(i, scen, arm, var, SEED_BASE + 1000 * seed + i, HALVES[i % 2]))
    return out


def episode_of(p: PlannedSession, seconds: float) -> EpisodeConfig:
    return EpisodeConfig(
        task="both",
        scenario=p.scenario,
        target_arm=p.target_arm,
        variant=p.variant,
        appearance=APPEARANCE,
        seed=p.seed,
        seconds=seconds,
    )


@dataclass
class PlannedSimSource(SimSource):
    """The simulated cell running a fixed list of episodes, one per session, in order (the
    live service opens them one after another)."""

    plan: list[EpisodeConfig] = field(default_factory=list)

    def __post_init__(self) -> None:
        super().__post_init__()
        self._queue = list(self.plan)
        self._qlock = threading.Lock()

    def next_config(self) -> EpisodeConfig:
        with self._qlock:
            if not self._queue:
                raise ConfigError("the planned source has run every planned episode")
            return self._queue.pop(0)


# --------------------------------------------------------------------------- record


def record_sessions(
    store,
    data_dir: Path,
    episodes: Sequence[EpisodeConfig],
    *,
    approve_after_s: float = 1.0,
    progress: Progress | None = None,
    stage: str = "record sessions",
) -> list[dict]:
    """Run ``episodes`` through a live service on ``store`` (recordings under
    ``data_dir/sessions``), as fast as the machine allows, under the store's active monitor
    version; the stored session rows, in order."""
    from backend.runtime.live import LiveConfig, LiveService

    before = {s["id"] for s in store.list_sessions(limit=1_000_000)}
    src = PlannedSimSource(EpisodeConfig(appearance=APPEARANCE), plan=list(episodes))
    cfg = LiveConfig(
        source=src,
        monitor="patch",
        realtime=False,
        record=True,
        approve_after_s=approve_after_s,
        pause_s=0.0,
        max_episodes=len(episodes),
    )
    live = LiveService(store, data_dir, cfg)
    live.start()
    n = len(episodes)
    while not live.join(timeout=1.0):
        if progress is not None:
            done = len({s["id"] for s in store.list_sessions(limit=n + 10)} - before)
            progress(stage, max(done - 1, 0), n)
    err = live.status().get("error")
    rows = sorted(
        (s for s in store.list_sessions(limit=1_000_000) if s["id"] not in before),
        key=lambda s: s["id"],
    )
    if err or len(rows) != n:
        raise RuntimeError(f"the live service ran {len(rows)} of {n} sessions: {err or 'stopped'}")
    bad = [s["id"] for s in rows if s["status"] != "ended"]
    if bad:
        raise RuntimeError(
            f"sessions {bad} ended abnormally: {[store.get_session(i) for i in bad]}"
        )
    if progress is not None:
        progress(stage, n, n)
    return rows


# --------------------------------------------------------------------------- label


def trigger_runs(recording: Path | str, arm: str) -> list[tuple[float, float]]:
    """``[(t_first, t_last)]`` of every run of consecutive monitor ticks on which the recorded
    monitor triggered (``y``) for ``arm`` (what an operator sees as an alarm in Review)."""
    topic = f"/monitor/{arm}"
    runs: list[tuple[float, float]] = []
    start = last = None
    for rf in RecordingReader(recording).frames(images=False):
        sig = rf.extras.get(topic)
        if sig is None:
            continue
        t = float(rf.frame.t)
        if sig.get("y"):
            start = t if start is None else start
            last = t
        elif start is not None:
            runs.append((start, last))
            start = last = None
    if start is not None:
        runs.append((start, last))
    return runs


def label_sessions(
    store,
    sessions: Sequence[dict],
    halves: Sequence[str],
    *,
    by: int | None,
    stride: int = MONITOR_STRIDE,
    progress: Progress | None = None,
) -> dict[str, Any]:
    """Label every session from its recording's truth (:func:`labels_from_truth`), and each
    calibration-half trigger run of a C1/C2 arm as a false alarm of that class; counts."""
    from backend.bench.score import labels_from_truth
    from backend.data.labelled import most_severe

    counts = {"labels": 0, "false_alarms": 0, "false_alarm_seconds": 0.0}
    for i, (s, half) in enumerate(zip(sessions, halves, strict=True)):
        labs = labels_from_truth(s["recording"], stride=stride)
        for lab in labs:
            store.create_label(by=by, session_id=s["id"], note="from the truth", **lab)
        counts["labels"] += len(labs)
        if half == "calibration":
            for arm in ARMS:
                cls = most_severe(lab["cls"] for lab in labs if lab["arm"] == arm)
                if cls not in FALSE_ALARM_CLASSES:
                    continue
                for t0, t1 in trigger_runs(s["recording"], arm):
                    store.create_label(
                        by=by,
                        session_id=s["id"],
                        arm=arm,
                        t0=t0,
                        t1=t1,
                        cls=cls,
                        false_alarm=True,
                        note="the monitor triggered; nothing needed a person",
                    )
                    counts["false_alarms"] += 1
                    counts["false_alarm_seconds"] += t1 - t0
        if progress is not None:
            progress("label sessions", i + 1, len(sessions))
    return counts


def session_truth(recording: Path | str, stride: int = MONITOR_STRIDE) -> dict[str, dict]:
    """Per arm: monitor ticks, ticks with the disturbance present, in the corridor, and the
    recorded monitor's triggers (all, and on ticks of no disturbance in the corridor)."""
    out = {a: {"ticks": 0, "present": 0, "in_corridor": 0, "y": 0, "y_off": 0} for a in ARMS}
    for rf in RecordingReader(recording).frames(every=stride, images=False):
        for a in ARMS:
            sig = rf.extras.get(f"/monitor/{a}")
            tr = rf.truth.arms[a] if rf.truth is not None else None
            o = out[a]
            o["ticks"] += 1
            o["present"] += int(bool(tr and tr.event_present))
            o["in_corridor"] += int(bool(tr and tr.in_corridor))
            y = bool(sig and sig.get("y"))
            o["y"] += int(y)
            o["y_off"] += int(y and not (tr and tr.in_corridor))
    return out


def write_json(path: Path, obj: Any) -> None:
    path.write_text(json.dumps(obj, indent=2, default=str) + "\n")


# --------------------------------------------------------------------------- the loop


def _fresh_folder(out: Path, force: bool) -> Path:
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"{out} is a file; give a folder for the feedback run")
    if out.is_dir() and any(out.iterdir()):
        if not force:
            raise ConfigError(
                f"{out} is not empty; the feedback loop starts from a fresh database "
                "(another folder, or --force to replace it)"
            )
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    return out


def _timed(fn: Callable[[], Any]) -> tuple[Any, float]:
    t0 = time.perf_counter()
    res = fn()
    return res, time.perf_counter() - t0


def _stage_progress(progress: Progress | None, stage: str) -> Callable[..., None]:
    """A job's ``progress`` callback drawn as the bar ``stage`` (jobs report ``(done, total,
    ...)`` or ``(stage, done, total, ...)``)."""

    def tick(*args: Any, **_: Any) -> None:
        if progress is None:
            return
        nums = [a for a in args if isinstance(a, int | float) and not isinstance(a, bool)]
        if len(nums) >= 2:
            progress(stage, int(nums[0]), int(nums[1]))

    return tick


def choose(compares: dict[str, dict]) -> str | None:
    """The candidate to promote: no C4 detection lost, fewer false alarms than the current
    version (false alarms removed > added), then the fewest false alarms left; None: none."""
    ok = []
    for name, c in compares.items():
        ch = c["changes"]
        if ch.get("detection_lost", 0) == 0 and (
            ch.get("false_alarm_removed", 0) > ch.get("false_alarm_added", 0)
        ):
            ok.append((ch.get("false_alarm_added", 0) - ch.get("false_alarm_removed", 0), name))
    return min(ok)[1] if ok else None


def table_rows(res: dict[str, Any]) -> list[dict[str, Any]]:
    """One row per scored version: FPR per class (C1, C2) and TPR on C4, each with its
    windows, on the held-out half."""
    rows = []
    for name, side in res["scores"].items():
        by = side["counts"]["by_class"]
        rates = side["rates"]
        rows.append(
            {
                "version": name,
                "version_id": res["versions"][name]["id"],
                "FPR_C1": rates.get("FPR_C1"),
                "n_C1": by.get("C1", 0),
                "FPR_C2": rates.get("FPR_C2"),
                "n_C2": by.get("C2", 0),
                "TPR_C4": rates.get("TPR_C4"),
                "n_C4": by.get("C4", 0),
                "false_alarms": side.get("false_alarms"),
                "detections": side.get("detections"),
            }
        )
    return rows


def _rate(v: float | None, n: int) -> str:
    return ("n/a" if v is None else f"{v:.2f}") + f" ({n})"


def format_table(res: dict[str, Any]) -> str:
    """The before/after table in Markdown, then the jobs' wall times."""
    lines = [
        "| version | FPR C1 ↓ (windows) | FPR C2 ↓ (windows) | TPR C4 ↑ (windows) "
        "| false-alarm windows | C4 windows detected |",
        "| --- | :---: | :---: | :---: | ---: | ---: |",
    ]
    for r in table_rows(res):
        lines.append(
            f"| {r['version']} (v{r['version_id']}) | {_rate(r['FPR_C1'], r['n_C1'])} "
            f"| {_rate(r['FPR_C2'], r['n_C2'])} | {_rate(r['TPR_C4'], r['n_C4'])} "
            f"| {r['false_alarms']} | {r['detections']} |"
        )
    lines.append("")
    jobs = ", ".join(f"{k} {v:.0f} s" for k, v in res["wall"].items())
    lines.append(f"Wall time: {jobs}.")
    lines.append(
        f"Promoted: {res['promoted'] or 'none'}; the next session ran version "
        f"{res['next_session']['monitor_version_id']}."
    )
    return "\n".join(lines) + "\n"


def _side(side: dict[str, Any]) -> dict[str, Any]:
    """One version's side of a comparison: its rates and window counts, and how many of its
    C1-C3 windows triggered (false alarms) and of its C4 windows (detections)."""
    rates, by = side["rates"], side["counts"]["by_class"]

    def hits(metric: str, cls: str) -> int:
        v = rates.get(metric)
        return 0 if v is None else round(v * by.get(cls, 0))

    fa = sum(hits(f"FPR_{c}", c) for c in ("C1", "C2", "C3"))
    return {
        "rates": rates,
        "counts": side["counts"],
        "false_alarms": fa,
        "detections": hits("TPR_C4", "C4"),
    }


def run_feedback(
    out: Path,
    cfg: FeedbackConfig,
    force: bool = False,
    *,
    progress: Progress | None = None,
) -> dict[str, Any]:
    """The whole loop (module docstring) into ``out``: ``patchmon.db``, ``data/`` (sessions,
    versions, jobs), ``feedback.json`` and ``feedback.md``. Returns what feedback.json holds."""
    import secrets

    from backend.data.migrate import upgrade
    from backend.data.store import Store
    from backend.runtime import monitor_jobs
    from monitor import DEFAULT_CHECKPOINT

    t_start = time.perf_counter()
    out = _fresh_folder(out, force)
    url = f"sqlite:///{out / 'patchmon.db'}"
    upgrade(url)
    store = Store(url)
    data_dir = out / "data"
    data_dir.mkdir()
    wall: dict[str, float] = {}
    try:
        admin = store.create_user(
            username="admin", password=secrets.token_urlsafe(16), role="admin"
        )["id"]
        operator = store.create_user(
            username="operator", password=secrets.token_urlsafe(16), role="operator"
        )["id"]
        shipped = store.register_version(
            path=Path(cfg.checkpoint or DEFAULT_CHECKPOINT),
            kind="shipped",
            note="the checkpoint shipped for the simulated cell",
            by=admin,
        )
        store.promote_version(shipped["id"], by=admin, reason="the cell's first version")

        plan = plan_sessions(cfg.sessions, cfg.seed)
        rows, wall["record"] = _timed(
            lambda: record_sessions(
                store,
                data_dir,
                [episode_of(p, cfg.seconds) for p in plan],
                approve_after_s=cfg.approve_after_s,
                progress=progress,
            )
        )
        sessions = []
        for p, r in zip(plan, rows, strict=True):
            sessions.append(
                {
                    **dataclasses.asdict(p),
                    "kind": p.kind,
                    "session_id": r["id"],
                    "monitor_version_id": r["monitor_version_id"],
                    "outcome": r["outcome"],
                    "recording": r["recording"],
                    "truth": session_truth(r["recording"]),
                }
            )
        cal_ids = [s["session_id"] for s in sessions if s["half"] == "calibration"]
        held_ids = [s["session_id"] for s in sessions if s["half"] == "heldout"]
        labelled, wall["label"] = _timed(
            lambda: label_sessions(
                store, rows, [p.half for p in plan], by=operator, progress=progress
            )
        )

        from backend.bench.score import compare_reports, score_sessions

        def job(kind: str, label: str, params: dict[str, Any], **kw: Any) -> dict[str, Any]:
            fn = getattr(monitor_jobs, f"run_{kind}")
            res, wall[label] = _timed(
                lambda: fn(
                    store,
                    params,
                    data_dir=data_dir,
                    progress=_stage_progress(progress, label),
                    cancelled=lambda: False,
                    by=admin,
                    **kw,
                )
            )
            return res

        calibrated = job(
            "calibrate",
            "calibrate",
            {"version_id": shipped["id"], "session_ids": cal_ids, "alpha": cfg.alpha},
        )
        train_params = {
            "version_id": shipped["id"],
            "session_ids": cal_ids,
            "mode": cfg.mode,
            "epochs": cfg.epochs,
            "base_data": str(cfg.base_data) if cfg.base_data is not None else None,
            "threads": cfg.threads,
        }
        trained = job("train", "train", {k: v for k, v in train_params.items() if v is not None})
        versions = {"shipped": store.get_version(shipped["id"])}
        for name, res in (("recalibrated", calibrated), ("retrained", trained)):
            versions[name] = store.get_version(int(res["version_id"]))

        compares: dict[str, dict] = {}
        for name in ("recalibrated", "retrained"):
            compares[name] = job(
                "compare",
                f"compare {name}",
                {
                    "candidate_id": versions[name]["id"],
                    "current_id": shipped["id"],
                    "session_ids": held_ids,
                },
                score=score_sessions,
                compare=compare_reports,
            )
        scores = {
            "shipped": _side(compares["recalibrated"]["current"]),
            **{name: _side(c["candidate"]) for name, c in compares.items()},
        }

        promoted = choose(compares)
        if promoted is not None:
            store.promote_version(
                versions[promoted]["id"],
                by=admin,
                reason=f"feedback bench: fewer false alarms, no lost C4 detection ({promoted})",
            )
        nxt = PlannedSession(cfg.sessions, "C2", None, "near", plan[-1].seed + 1, "after")
        (after,), wall["next session"] = _timed(
            lambda: record_sessions(
                store,
                data_dir,
                [episode_of(nxt, cfg.seconds)],
                approve_after_s=cfg.approve_after_s,
                progress=progress,
                stage="next session",
            )
        )
        res = {
            "config": {**dataclasses.asdict(cfg), "base_data": str(cfg.base_data)},
            "appearance": APPEARANCE,
            "sessions": sessions,
            "halves": {"calibration": cal_ids, "heldout": held_ids},
            "labels": labelled,
            "versions": versions,
            "jobs": {"calibrate": calibrated, "train": trained},
            "compare": compares,
            "scores": scores,
            "promoted": promoted,
            "active": store.active_version(),
            "next_session": {
                "session_id": after["id"],
                "monitor_version_id": after["monitor_version_id"],
                "episode": after["episode"],
                "truth": session_truth(after["recording"]),
            },
            "wall": wall,
        }
        res["wall_s"] = time.perf_counter() - t_start
        res["table"] = table_rows(res)
        write_json(out / "feedback.json", res)
        (out / "feedback.md").write_text(format_table(res))
        return res
    finally:
        store.close()


__all__ = [
    "APPEARANCE",
    "CYCLE",
    "DEV_SEED_BASE",
    "SEED_BASE",
    "FeedbackConfig",
    "PlannedSession",
    "PlannedSimSource",
    "choose",
    "episode_of",
    "format_table",
    "label_sessions",
    "plan_sessions",
    "record_sessions",
    "run_feedback",
    "session_truth",
    "trigger_runs",
]
