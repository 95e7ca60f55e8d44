"""``patchmon bench closed-loop``: the paper's closed-loop study (Table 2) on the simulated cell.

Every monitor runs the same matched episodes (same seeds) through the same router, executor
and recovery skills; only the monitor differs. Episodes (``plan_episodes``):

- **disturbed** (``--episodes N``, the Table 2 denominator), cycling through a hand that
  stays on the towel arm's fold path (C4 hand), a box dropped on the towel's fold target (C4
  box) and the rack knocked down before the cup arm places (rack);
- **distractors** (``N // 4`` each): a transient C3 in the target arm's path and irrelevant
  C2 clutter — no intervention is wanted there (false holds are counted).

Metrics, per disturbed episode on its target arm (``docs/benchmark.md``, "Closed loop"):

- *Intervention Signal Acc*: the arm is taken out of ``run`` (hold or an intervention) while
  the disturbance is inside its corridor, and was not held before the disturbance appeared;
- *Resume Acc*: after an intervention the arm returns to ``run`` (the original policy,
  resumed) with the disturbance out of its corridor at that moment, before the episode ends;
- *Task Completion Acc*: the arm's task succeeded at the end of the episode;
- false holds: distractor episodes in which any arm left ``run``; mean time from the
  disturbance entering the corridor to the hold, and from its leaving to the resume.

Inference ms / Hz: the monitor's own wall time per monitor tick, measured in the same run
(batch pacing, one torch thread per worker process). Human interventions are approved
automatically ``approve_after_s`` after they are requested (the dashboard wires the button).
"""

from __future__ import annotations

import csv
import json
import logging
import math
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from backend.runtime.executor import ExecutorConfig
from backend.runtime.session import SessionResult, build_monitor, run_sim_session
from drivers.sim.dataset import policy_meta
from drivers.sim.episode import EpisodeConfig, PolicyFactory
from monitor import BASELINES, DEFAULT_CHECKPOINT
from monitor.base import Monitor
from monitor.features import spawn_context
from patchmon.dataset import Dataset
from patchmon.errors import ConfigError

log = logging.getLogger(__name__)

Progress = Callable[[str, int, int], None]
MONITORS: tuple[str, ...] = ("patch", "fiper", "rnd-a", "none")
TITLES = {"patch": "PATCH", "fiper": "FIPER-style", "rnd-a": "RND-A", "none": "no monitor"}


def title(name: str, belief_fill: str = "memory") -> str:
    """A monitor's row name in Table 2 (PATCH says which belief fill it ran with)."""
    if name == "patch":
        return f"PATCH (belief {belief_fill} fill)"
    return TITLES.get(name, name)


DISTURBED = (
    ("C4", "hand", "right", "both"),
    ("C4", "box", "right", "both"),
    ("rack", "knock", "left", "both"),
)
SEED_BASE = 500_000
"""Episode seeds of the study (disjoint from every dataset split)."""


@dataclass
class ClosedLoopConfig:
    episodes: int = 20
    monitors: tuple[str, ...] = MONITORS
    seconds: float = 30.0
    approve_after_s: float = 1.0
    workers: int = 2
    seed: int = 0
    data: Path | None = None
    """Dataset to fit the baselines on (D_train, D_clean) when OUT/models has none."""
    checkpoint: Path = DEFAULT_CHECKPOINT
    record: bool = True
    """Record one session per intervention mode (PATCH) for the dashboard's review."""
    belief_fill: str = "memory"
    """PATCH's eq. 6 fill for the study (``memory``: the previous belief, which lets the
    monitor see a cleared region return to it; ``prediction``: the paper's, whose belief
    drifts while an event lasts and then never clears — see docs/BENCHMARKS.md)."""
    policy: str = "scripted"
    """Who acts in every session: ``scripted`` or ``learned`` (then ``policies`` builds them)."""
    policies: PolicyFactory | None = None
    threads: int = 1
    """Torch threads of each session process (and of the fits before them)."""


@dataclass(frozen=True)
class Episode:
    kind: str
    """``disturbed`` or ``distractor``."""
    scenario: str
    variant: str | None
    target_arm: str | None
    task: str
    seed: int

    @property
    def label(self) -> str:
        v = f"-{self.variant}" if self.variant else ""
        return f"{self.scenario}{v}-{self.target_arm or 'any'}-s{self.seed}"

    def config(self, seconds: float, policy: str = "scripted") -> EpisodeConfig:
        """The simulated episode this study episode runs."""
        return EpisodeConfig(
            task=self.task,
            scenario=self.scenario,
            variant=self.variant,
            target_arm=self.target_arm,
            seed=self.seed,
            seconds=seconds,
            policy=policy,
        )


def plan_episodes(n: int, seed: int = 0) -> list[Episode]:
    """The matched episode list: ``n`` disturbed, ``n // 4`` C3 and ``n // 4`` C2."""
    if n < 1:
        raise ConfigError(f"--episodes must be ≥ 1, got {n}")
    base = SEED_BASE + 1000 * seed
    out = [
        Episode("disturbed", sc, var, arm, task, base + i)
        for i, (sc, var, arm, task) in ((i, DISTURBED[i % len(DISTURBED)]) for i in range(n))
    ]
    k = n // 4
    out += [
        Episode("distractor", "C3", None, ("right", "left")[i % 2], "both", base + 100 + i)
        for i in range(k)
    ]
    out += [Episode("distractor", "C2", None, None, "both", base + 200 + i) for i in range(k)]
    return out


# --------------------------------------------------------------------------- per episode


@dataclass
class EpisodeOutcome:
    monitor: str
    episode: dict[str, Any]
    signal_ok: bool | None
    resume_ok: bool | None
    completed: bool | None
    false_hold: bool | None
    t_hit: float | None
    t_hold: float | None
    t_clear: float | None
    t_resume: float | None
    modes: list[str]
    monitor_ms: float
    n_monitor_ticks: int
    success: dict[str, bool]
    why: str = ""
    wall_s: float = 0.0
    recording: str | None = None


def _first(ts: Sequence[float], cond: Sequence[bool]) -> float | None:
    for t, c in zip(ts, cond, strict=True):
        if c:
            return t
    return None


def score_session(ep: Episode, res: SessionResult) -> EpisodeOutcome:
    """The study's metrics for one session (see the module docstring)."""
    ticks = res.ticks
    ts = [k.t for k in ticks]
    arm = ep.target_arm or "right"
    modes_seq = [k.mode[arm] for k in ticks]
    seen_modes = []
    for m in modes_seq:
        if not seen_modes or seen_modes[-1] != m:
            seen_modes.append(m)
    base = dict(
        monitor=res.monitor,
        episode=asdict(ep),
        modes=seen_modes,
        monitor_ms=res.monitor_ms,
        n_monitor_ticks=sum(1 for k in ticks if k.y.get(arm) is not None),
        success=res.success,
        wall_s=res.wall_seconds,
    )
    if ep.kind == "distractor":
        held = any(k.mode[a] != "run" for k in ticks for a in k.mode)
        why = "held during an irrelevant/transient change" if held else ""
        return EpisodeOutcome(
            signal_ok=None,
            resume_ok=None,
            completed=None,
            false_hold=held,
            t_hit=None,
            t_hold=None,
            t_clear=None,
            t_resume=None,
            why=why,
            **base,
        )
    hit = [k.present[arm] and k.in_corridor[arm] for k in ticks]
    out_of_run = [m != "run" for m in modes_seq]
    t_hit = _first(ts, hit)
    t_hold = _first(ts, out_of_run)
    early = t_hold is not None and (t_hit is None or t_hold < t_hit)
    signal_ok = (
        t_hit is not None
        and not early
        and any(h and o for h, o in zip(hit, out_of_run, strict=True))
    )
    # resume: the last return to run after the first hold, with the disturbance out of the way
    t_resume, clear_at_resume = None, False
    if t_hold is not None:
        for i in range(1, len(ticks)):
            if modes_seq[i] == "run" and modes_seq[i - 1] != "run" and ts[i] >= t_hold:
                t_resume, clear_at_resume = ts[i], not hit[i]
    last_hit = max((t for t, h in zip(ts, hit, strict=True) if h), default=None)
    t_clear = None
    if last_hit is not None and last_hit < ts[-1]:
        t_clear = next(t for t in ts if t > last_hit)
    resume_ok = signal_ok and t_resume is not None and clear_at_resume
    completed = bool(res.success.get(arm, False))
    why = _why(signal_ok, early, t_hit, t_hold, t_resume, clear_at_resume, completed, seen_modes)
    return EpisodeOutcome(
        signal_ok=bool(signal_ok),
        resume_ok=bool(resume_ok),
        completed=completed,
        false_hold=None,
        t_hit=t_hit,
        t_hold=t_hold,
        t_clear=t_clear,
        t_resume=t_resume,
        why=why,
        **base,
    )


def _why(signal_ok, early, t_hit, t_hold, t_resume, clear_at_resume, completed, modes) -> str:
    if t_hit is None:
        return "the disturbance never entered the arm's corridor (scenario)"
    if early:
        return f"held before the disturbance entered the corridor (t={t_hold:.2f} s)"
    if not signal_ok:
        return "never held while the disturbance was in the corridor (missed)"
    if t_resume is None:
        return f"held, modes {' → '.join(modes)}; the evidence never cleared: no resume"
    if not clear_at_resume:
        return "resumed while the disturbance was still in the corridor"
    if not completed:
        return f"resumed at t={t_resume:.2f} s but the task did not complete"
    return ""


# --------------------------------------------------------------------------- workers

_W: dict[str, Any] = {}


def _worker_init(
    models: dict[str, str],
    belief_fill: str = "memory",
    policies: PolicyFactory | None = None,
    threads: int = 1,
) -> None:
    torch.set_num_threads(max(1, int(threads)))
    logging.getLogger("monitor").setLevel(logging.ERROR)
    _W["paths"] = models
    _W["belief_fill"] = belief_fill
    _W["policies"] = policies


def _monitor(name: str) -> Monitor:
    paths = _W.get("paths", {})
    key = f"mon:{name}"
    if key not in _W:
        _W[key] = build_monitor(
            name, checkpoint=paths.get(name), belief_fill=_W.get("belief_fill", "memory")
        )
    return _W[key]


def _job(args: tuple) -> dict:
    name, ep_d, cfg_d, record = args
    ep = Episode(**ep_d)
    cfg = ep.config(cfg_d["seconds"], cfg_d.get("policy", "scripted"))
    mon = _monitor(name)
    mon.reset()
    res = run_sim_session(
        cfg,
        mon,
        executor=ExecutorConfig(approve_after_s=cfg_d["approve_after_s"]),
        record=Path(record) if record else None,
        policies=_W.get("policies"),
    )
    out = score_session(ep, res)
    out.recording = record
    return asdict(out)


# --------------------------------------------------------------------------- the study


def fit_baselines(
    names: Sequence[str], data: Path | None, models_dir: Path, progress: Progress | None
) -> dict[str, str]:
    """Fitted checkpoints of the baselines in ``names`` (fitted on ``data`` once, kept in
    ``models_dir``), and PATCH's checkpoint."""
    paths: dict[str, str] = {}
    models_dir.mkdir(parents=True, exist_ok=True)
    for name in names:
        if name not in BASELINES:
            continue
        p = models_dir / f"{name}.pt"
        if not p.exists():
            if data is None:
                raise ConfigError(
                    f"monitor {name!r} needs fitting: give --data DIR (a dataset from "
                    "`patchmon sim dataset`) or put a fitted checkpoint at " + str(p)
                )
            if progress:
                progress(f"fit {name}", 0, 1)
            mon = BASELINES[name]()
            mon.fit(Dataset.open(data), workers=2)
            mon.freeze()
            mon.save(p)
            if progress:
                progress(f"fit {name}", 1, 1)
        paths[name] = str(p)
    return paths


def run_closed_loop(out: Path, cfg: ClosedLoopConfig, *, progress: Progress | None = None) -> dict:
    unknown = set(cfg.monitors) - set(MONITORS)
    if unknown:
        raise ConfigError(f"unknown monitors {sorted(unknown)}; choose from {', '.join(MONITORS)}")
    if cfg.policy != "scripted" and (cfg.policies is None or cfg.policies.kind != cfg.policy):
        raise ConfigError(f"the closed-loop study of the {cfg.policy} policy needs its factory")
    t0 = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(max(1, int(cfg.threads)))
    models = fit_baselines(cfg.monitors, cfg.data, out / "models", progress)
    models["patch"] = str(cfg.checkpoint)
    episodes = plan_episodes(cfg.episodes, cfg.seed)
    rec_dir = out / "recordings"
    record_for = _record_targets(episodes) if cfg.record and "patch" in cfg.monitors else {}
    jobs = []
    for name in cfg.monitors:
        for ep in episodes:
            rec = None
            if name == "patch" and ep.label in record_for:
                rec_dir.mkdir(parents=True, exist_ok=True)
                rec = str(rec_dir / f"{record_for[ep.label]}_{ep.label}.mcap")
            cd = {
                "seconds": cfg.seconds,
                "approve_after_s": cfg.approve_after_s,
                "policy": cfg.policy,
            }
            jobs.append((name, asdict(ep), cd, rec))
    results: list[dict] = []
    if progress:
        progress("sessions", 0, len(jobs))
    if cfg.workers > 1:
        with ProcessPoolExecutor(
            max_workers=cfg.workers,
            mp_context=spawn_context(),
            initializer=_worker_init,
            initargs=(models, cfg.belief_fill, cfg.policies, cfg.threads),
        ) as pool:
            futs = [pool.submit(_job, j) for j in jobs]
            for k, f in enumerate(as_completed(futs), 1):
                results.append(f.result())
                if progress:
                    progress("sessions", k, len(jobs))
    else:
        _worker_init(models, cfg.belief_fill, cfg.policies, cfg.threads)
        for k, j in enumerate(jobs, 1):
            results.append(_job(j))
            if progress:
                progress("sessions", k, len(jobs))
    table = summarize(results, cfg)
    wall = time.perf_counter() - t0
    _write(out, results, table, cfg, wall)
    return {"table": table, "results": results, "wall_s": wall}


def _record_targets(episodes: Sequence[Episode]) -> dict[str, str]:
    """One disturbed episode of each kind is recorded (PATCH) for review."""
    out: dict[str, str] = {}
    seen = set()
    for ep in episodes:
        key = (ep.scenario, ep.variant)
        if ep.kind == "disturbed" and key not in seen:
            seen.add(key)
            out[ep.label] = "session"
    return out


def _pct(k: int, n: int) -> str:
    return f"{100.0 * k / n:.0f}% ({k}/{n})" if n else "–"


def _mean(v: Sequence[float]) -> float:
    v = [x for x in v if x is not None and math.isfinite(x)]
    return float(np.mean(v)) if v else math.nan


def summarize(results: Sequence[dict], cfg: ClosedLoopConfig) -> list[dict]:
    rows = []
    for name in cfg.monitors:
        rs = [r for r in results if r["monitor"] == name]
        dist = [r for r in rs if r["episode"]["kind"] == "disturbed"]
        distr = [r for r in rs if r["episode"]["kind"] == "distractor"]
        n = len(dist)
        ms = _mean([r["monitor_ms"] for r in rs if r["n_monitor_ticks"]])
        t_hold = [r["t_hold"] - r["t_hit"] for r in dist if r["signal_ok"]]
        t_res = [
            r["t_resume"] - r["t_clear"]
            for r in dist
            if r["resume_ok"] and r["t_clear"] is not None and r["t_resume"] >= r["t_clear"]
        ]
        rows.append(
            {
                "monitor": title(name, cfg.belief_fill),
                "key": name,
                "ms": ms,
                "hz": 1e3 / ms if ms and math.isfinite(ms) and ms > 0 else math.nan,
                "signal": sum(bool(r["signal_ok"]) for r in dist),
                "resume": sum(bool(r["resume_ok"]) for r in dist),
                "complete": sum(bool(r["completed"]) for r in dist),
                "n": n,
                "false_holds": sum(bool(r["false_hold"]) for r in distr),
                "n_distractors": len(distr),
                "t_obstruction_to_hold_s": _mean(t_hold),
                "t_clear_to_resume_s": _mean(t_res),
            }
        )
    return rows


def format_table(rows: Sequence[dict]) -> str:
    head = (
        "| Monitor | Inference ms / Hz | Intervention Signal Acc | Resume Acc | "
        "Task Completion Acc | False holds (C2/C3) | obstruction → hold (s) | "
        "clear → resume (s) |\n| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |\n"
    )
    lines = []
    for r in rows:
        inf = "–" if not math.isfinite(r["ms"]) else f"{r['ms']:.1f} / {r['hz']:.1f}"
        th = (
            "–"
            if not math.isfinite(r["t_obstruction_to_hold_s"])
            else (f"{r['t_obstruction_to_hold_s']:.2f}")
        )
        tr = (
            "–"
            if not math.isfinite(r["t_clear_to_resume_s"])
            else f"{r['t_clear_to_resume_s']:.2f}"
        )
        lines.append(
            f"| {r['monitor']} | {inf} | {_pct(r['signal'], r['n'])} | "
            f"{_pct(r['resume'], r['n'])} | {_pct(r['complete'], r['n'])} | "
            f"{r['false_holds']}/{r['n_distractors']} | {th} | {tr} |"
        )
    return head + "\n".join(lines) + "\n"


def _write(out: Path, results, table, cfg: ClosedLoopConfig, wall: float) -> None:
    md = format_table(table)
    fails = []
    for r in sorted(results, key=lambda r: (r["monitor"], r["episode"]["seed"])):
        if r["why"]:
            ep = r["episode"]
            label = f"{ep['scenario']}{'-' + ep['variant'] if ep['variant'] else ''}"
            fails.append(
                f"| {title(r['monitor'], cfg.belief_fill)} | {label} | {ep['target_arm']} | "
                f"{ep['seed']} | {r['why']} |"
            )
    if fails:
        md += (
            "\n**Why each failed episode failed**\n\n| Monitor | episode | arm | seed | why |\n"
            "| --- | --- | --- | ---: | --- |\n" + "\n".join(fails) + "\n"
        )
    (out / "table2.md").write_text(md)
    with (out / "table2.csv").open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(table[0]))
        w.writeheader()
        w.writerows(table)
    (out / "episodes.json").write_text(json.dumps(results, indent=1, default=str))
    (out / "run.json").write_text(
        json.dumps(
            {
                "config": {**asdict(cfg), "policies": policy_meta(cfg.policy, cfg.policies)},
                "wall_s": wall,
            },
            indent=1,
            default=str,
        )
    )


__all__ = [
    "ClosedLoopConfig",
    "Episode",
    "format_table",
    "plan_episodes",
    "run_closed_loop",
    "score_session",
    "summarize",
]
