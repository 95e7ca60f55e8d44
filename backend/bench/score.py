"""A monitor scored on the operator's labels (``patchmon score``): Table 1's metrics over the
windows of the labelled sessions of a store, and the difference between two monitors' scores.

Windows come from :mod:`backend.data.labelled`: the benchmark's candidate windows over the
label truth (:func:`label_windows`, the rules of :mod:`backend.bench.windows`), the approved
human interventions (C4) and the false-alarm labels (C1–C3). Each labelled session's recording
is replayed once with the monitor (:func:`monitor.replay.replay` at the monitor's stride); a
window triggers when the latched ``y`` is on at any of its ticks; the table is
:func:`~backend.bench.metrics.class_rates` over every window (no resampling: the labelled
windows are what there is). :func:`labels_from_truth` writes a simulated recording's truth as
labels, which give back the same windows and table as the truth.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from backend.bench.metrics import METRICS, class_rates
from backend.bench.windows import (
    MONITOR_STRIDE,
    TASK_OF_ARM,
    arm_class,
    candidate_windows,
    decisions,
)
from backend.data.labelled import (
    CORRIDOR_CLASSES,
    SOURCES,
    LabelError,
    LabelledSet,
    LabelWindow,
    WindowRules,
    labelled_sessions,
    window_counts,
)
from monitor.base import Monitor
from monitor.features import TickTruth
from monitor.replay import replay
from patchmon.contracts import ARMS
from patchmon.recording import RecordingReader

HEADERS = {
    "FPR_C1": "FPR_C1 ↓",
    "FPR_C2": "FPR_C2 ↓",
    "FPR_C3": "FPR_C3 ↓",
    "TNR": "TNR ↑",
    "TPR_C4": "TPR_C4 ↑",
    "BalAcc": "BalAcc ↑",
}
CONTACT_MIN_N = 0.1
"""Contact force (N) the simulator counts as a touch (its scenarios' ``CONTACT_MIN_N``)."""
WINDOW_FIELDS = (
    "session_id",
    "arm",
    "task",
    "cls",
    "source",
    "start_tick",
    "n_ticks",
    "t0",
    "t1",
    "ref_id",
    "triggered",
    "max_rho",
)
"""The columns of ``windows.csv``, one row per scored window."""


# --------------------------------------------------------------------------- simulated truth


@dataclass
class _Truth:
    """A simulated recording at the monitor's ticks: times, per-arm truth, its scenario."""

    times: np.ndarray
    ticks: dict[str, list[TickTruth]]
    meta: dict[str, Any]


def _read_truth(recording: Path | str, stride: int) -> _Truth:
    reader = RecordingReader(recording)
    times: list[float] = []
    ticks: dict[str, list[TickTruth]] = {arm: [] for arm in ARMS}
    peak = dict.fromkeys(ARMS, 0.0)
    scenario = target = result_peak = None
    for k, rf in enumerate(reader.frames(strict=True, images=False)):
        res = rf.extras.get("/episode/result")
        if res and isinstance(res.get("scenario"), Mapping):
            result_peak = res["scenario"].get("contact_peak_n")
        if rf.truth is None:
            raise LabelError(f"{recording}: frame {k} has no ground truth")
        scenario, target = rf.truth.scenario, rf.truth.target_arm
        for arm in ARMS:
            force = float(rf.truth.arms[arm].contact_force)
            if force > CONTACT_MIN_N:
                peak[arm] = max(peak[arm], force)
        if k % stride:
            continue
        times.append(float(rf.frame.t))
        for arm in ARMS:
            ticks[arm].append(TickTruth.of(rf.truth.arms[arm]))
    meta = {
        "scenario": scenario,
        "target_arm": target,
        "contact_peak_n": result_peak if isinstance(result_peak, Mapping) else peak,
    }
    return _Truth(np.asarray(times, dtype=np.float64), ticks, meta)


def _runs(flags: np.ndarray) -> list[tuple[int, int]]:
    """Maximal runs of True as ``(first, last)`` tick indices (inclusive)."""
    padded = np.concatenate([[0], flags.astype(np.int8), [0]])
    d = np.flatnonzero(np.diff(padded))
    return [(int(a), int(b) - 1) for a, b in zip(d[::2], d[1::2], strict=True)]


def _span(times: np.ndarray, first: int, last: int) -> tuple[float, float]:
    """A label span that covers ticks ``first..last`` and no other: from half-way to the tick
    before to half-way to the tick after (the recording's ends at its first and last tick)."""
    t0 = times[first] if first == 0 else 0.5 * (times[first - 1] + times[first])
    t1 = times[last] if last == len(times) - 1 else 0.5 * (times[last] + times[last + 1])
    return float(t0), float(t1)


def labels_from_truth(recording: Path | str, stride: int = MONITOR_STRIDE) -> list[dict]:
    """The labels an operator would write from a simulated recording's truth: ``[{arm, t0,
    t1, cls}]``, the inverse of :func:`backend.data.labelled.labels_to_ticks` at the monitor's
    ticks.

    Per arm its benchmark class (:func:`~backend.bench.windows.arm_class` with the recording's
    scenario): a C1 arm gets one C1 label over the whole recording; a C3 or C4 arm one label
    of its class per maximal run of ticks with the disturbance in its corridor; every
    disturbed arm one C2 label per maximal run of present, out-of-corridor ticks; an
    unclassified arm gets none. Spans end half-way between ticks, so no rounding moves a
    boundary. A C2 arm's in-corridor ticks have no label that keeps the arm C2: they are left
    unlabelled (read back as absent: the same C2 windows are excluded, but where such ticks
    come first the C2 warm-up counts from the first out-of-corridor tick)."""
    truth = _read_truth(recording, stride)
    times = truth.times
    out: list[dict] = []
    if times.size == 0:
        return out
    for arm in ARMS:
        ticks = truth.ticks[arm]
        cls = arm_class(truth.meta, arm, ticks)
        if cls is None:
            continue
        if cls == "C1":
            out.append({"arm": arm, "t0": float(times[0]), "t1": float(times[-1]), "cls": "C1"})
            continue
        present = np.array([t.event_present for t in ticks], dtype=bool)
        hit = np.array([t.hit for t in ticks], dtype=bool)
        spans = [(a, b, "C2") for a, b in _runs(present & ~hit)]
        if cls in CORRIDOR_CLASSES:
            spans += [(a, b, cls) for a, b in _runs(hit)]
        for a, b, c in sorted(spans):
            t0, t1 = _span(times, a, b)
            out.append({"arm": arm, "t0": t0, "t1": t1, "cls": c})
    return out


# --------------------------------------------------------------------------- windows


def label_windows(lset: LabelledSet, rules: WindowRules | None = None) -> list[LabelWindow]:
    """Every window of a labelled set: the candidate windows of
    :func:`~backend.bench.windows.candidate_windows` over each session's label truth (source
    ``label``), then its intervention and false-alarm windows; sorted."""
    rules = rules or WindowRules()
    by_eid = {s.episode_id: s for s in lset.sessions}
    cands = candidate_windows(
        {eid: s.ticks for eid, s in by_eid.items()},
        None,
        window_ticks=rules.window_ticks,
        warmup_ticks=rules.warmup_ticks,
        settle_ticks=rules.settle_ticks,
        aftermath_ticks=rules.aftermath_ticks,
    )
    out = lset.event_windows(rules)
    for ws in cands.values():
        for w in ws:
            s = by_eid[w.episode_id]
            t0, t1 = float(s.tick_times[w.start_tick]), float(s.tick_times[w.stop_tick - 1])
            out.append(
                LabelWindow(s.session_id, w.arm, w.start_tick, w.n_ticks, "label", w.cls, t0, t1)
            )
    return sorted(out)


# --------------------------------------------------------------------------- scoring


def _finite(x: float) -> float | None:
    return float(x) if x is not None and math.isfinite(float(x)) else None


@dataclass
class ScoreReport:
    """One monitor scored on labelled windows: the rates, and per window its decision."""

    monitor: str
    stride: int
    rates: dict[str, float]
    windows: list[LabelWindow]
    triggered: np.ndarray
    """(n_windows,) bool: the latched y was on at a tick of the window."""
    max_rho: np.ndarray
    """(n_windows,) the largest ρ_t in the window (NaN: none finite)."""
    sessions: list[int]
    skipped: list[dict]
    checkpoint: str | None = None
    warnings: list[str] = field(default_factory=list)

    @property
    def counts(self) -> dict[str, Any]:
        return window_counts(self.windows)

    def rows(self) -> list[dict[str, Any]]:
        """One dict per window, the columns of :data:`WINDOW_FIELDS`."""
        return [
            {
                **w.to_dict(),
                "task": TASK_OF_ARM[w.arm],
                "triggered": bool(p),
                "max_rho": _finite(r),
            }
            for w, p, r in zip(self.windows, self.triggered, self.max_rho, strict=True)
        ]

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready (a rate over no window is None)."""
        return {
            "monitor": self.monitor,
            "checkpoint": self.checkpoint,
            "stride": self.stride,
            "rates": {k: _finite(v) for k, v in self.rates.items()},
            "counts": self.counts,
            "sessions": list(self.sessions),
            "skipped": list(self.skipped),
            "warnings": list(self.warnings),
            "windows": self.rows(),
        }

    def table(self, name: str | None = None) -> str:
        """Markdown: Table 1's row (each rate with its number of windows) and where the
        windows came from."""
        return format_score_table([(name or self.monitor, self)])

    def write(self, out_dir: Path | str) -> dict[str, Path]:
        """``score.json`` and ``windows.csv`` into ``out_dir`` (made if missing)."""
        import json

        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        paths = {"score": out_dir / "score.json", "windows": out_dir / "windows.csv"}
        paths["score"].write_text(json.dumps(self.to_dict(), indent=1))
        write_windows_csv(self.rows(), paths["windows"])
        return paths


def write_windows_csv(rows: Sequence[Mapping[str, Any]], path: Path | str) -> None:
    with Path(path).open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(WINDOW_FIELDS))
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if r[k] is None else r[k]) for k in WINDOW_FIELDS})


def _denominators(cls: Sequence[str]) -> dict[str, int]:
    c = list(cls)
    n = {f"FPR_{k}": c.count(k) for k in ("C1", "C2", "C3")}
    n["TNR"] = sum(n.values())
    n["TPR_C4"] = c.count("C4")
    n["BalAcc"] = n["TNR"] + n["TPR_C4"]
    return n


def format_score_table(rows: Sequence[tuple[str, ScoreReport]], digits: int = 2) -> str:
    """Markdown in Table 1's layout, one row per (name, report); a cell reads ``0.05 (40)``:
    the rate and the windows it is over (``n/a (0)``: none). Below it, per report, how many
    windows came from labels, interventions and false-alarm labels."""
    head = ["Method", "windows", *(HEADERS[m] for m in METRICS)]
    lines = [
        "| " + " | ".join(head) + " |",
        "|" + "|".join([" --- ", " ---: "] + [" :---: "] * len(METRICS)) + "|",
    ]
    notes = []
    for name, rep in rows:
        n = _denominators([w.cls for w in rep.windows])
        cells = [name, str(len(rep.windows))]
        for m in METRICS:
            v = rep.rates[m]
            cells.append(("n/a" if math.isnan(v) else f"{v:.{digits}f}") + f" ({n[m]})")
        lines.append("| " + " | ".join(cells) + " |")
        src = rep.counts["by_source"]
        notes.append(
            f"{name}: {len(rep.windows)} windows from {len(rep.sessions)} sessions — "
            f"{src['label']} from labels, {src['intervention']} from approved interventions, "
            f"{src['false_alarm']} from false-alarm labels"
        )
    return "\n".join(lines) + "\n\n" + "\n".join(notes) + "\n"


def _scores(rows: list[dict], arm: str) -> tuple[np.ndarray, np.ndarray]:
    mine = [r for r in rows if r["arm"] == arm]
    y = np.array([bool(r["y"]) for r in mine], dtype=bool)
    rho = np.array(
        [math.nan if r.get("rho") is None else float(r["rho"]) for r in mine], dtype=float
    )
    return y, rho


def require_sessions(lset: LabelledSet) -> LabelledSet:
    """``lset`` if it has a session to score, else a :class:`LabelError` saying why each
    session was skipped."""
    if not lset.sessions:
        why = "; ".join(f"session {s['session_id']}: {s['reason']}" for s in lset.skipped)
        raise LabelError(
            "no labelled session to score: label sessions in Review (or approve an "
            "intervention) first" + (f" ({why})" if why else "")
        )
    return lset


def score_sessions(
    store_or_labelled: Any,
    monitor: Monitor,
    *,
    session_ids: Sequence[int] | None = None,
    stride: int = MONITOR_STRIDE,
    progress: Callable[[int, int], None] | None = None,
    rules: WindowRules | None = None,
    checkpoint: str | None = None,
) -> ScoreReport:
    """Score ``monitor`` (frozen first) on the windows of the labelled sessions of a store
    (or of a :class:`~backend.data.labelled.LabelledSet` read at the same ``stride``).
    ``progress(k, n)`` counts recorded frames over all sessions. No labelled session is a
    :class:`~backend.data.labelled.LabelError` that says why each one was skipped."""
    if isinstance(store_or_labelled, LabelledSet):
        lset = store_or_labelled
        if lset.stride != stride:
            raise LabelError(f"the labelled set was read at stride {lset.stride}, not {stride}")
        if session_ids is not None:
            keep = {int(i) for i in session_ids}
            kept = [s for s in lset.sessions if s.session_id in keep]
            lset = LabelledSet(kept, lset.skipped, lset.stride)
    else:
        lset = labelled_sessions(store_or_labelled, session_ids, stride=stride)
    require_sessions(lset)
    windows = label_windows(lset, rules)
    monitor.freeze()
    totals = [RecordingReader(s.recording).n_frames for s in lset.sessions]
    grand, done = sum(totals), 0
    ys: dict[tuple[str, str], np.ndarray] = {}
    rhos: dict[tuple[str, str], np.ndarray] = {}
    warnings: list[str] = []
    for s, n_frames in zip(lset.sessions, totals, strict=True):

        def tick(k: int, _n: int, base: int = done) -> None:
            if progress is not None:
                progress(base + k, grand)

        res = replay(s.recording, monitor, stride=stride, progress=tick)
        done += n_frames
        if res.error:
            warnings.append(f"session {s.session_id}: {res.error}")
        for arm in ARMS:
            y, rho = _scores(res.rows, arm)
            if y.shape[0] != s.n_ticks:
                raise LabelError(
                    f"session {s.session_id}: the monitor scored {y.shape[0]} ticks of {arm} but "
                    f"the recording has {s.n_ticks} (is {s.recording} damaged?)"
                )
            ys[(s.episode_id, arm)], rhos[(s.episode_id, arm)] = y, rho
    pred = decisions(windows, ys)
    max_rho = np.full(len(windows), math.nan)
    for i, w in enumerate(windows):
        r = rhos[(w.episode_id, w.arm)][w.start_tick : w.stop_tick]
        if np.isfinite(r).any():
            max_rho[i] = float(np.nanmax(r))
    rates = class_rates(pred, np.array([w.cls for w in windows], dtype=str))
    return ScoreReport(
        monitor=str(getattr(monitor, "name", type(monitor).__name__)),
        stride=stride,
        rates=rates,
        windows=windows,
        triggered=pred,
        max_rho=max_rho,
        sessions=[s.session_id for s in lset.sessions],
        skipped=list(lset.skipped),
        checkpoint=checkpoint,
        warnings=warnings,
    )


# --------------------------------------------------------------------------- comparing


CHANGES = {
    (False, True, False): "false_alarm_removed",
    (False, False, True): "false_alarm_added",
    (True, True, False): "detection_lost",
    (True, False, True): "detection_gained",
}
"""(C4?, current triggered, candidate triggered) → what changed."""


def compare_reports(current: ScoreReport, candidate: ScoreReport) -> dict[str, Any]:
    """How ``candidate`` scores against ``current`` on the same labelled windows, matched by
    (session_id, arm, start_tick, n_ticks, source): both tables and their difference, per
    change (``false_alarm_removed``, ``false_alarm_added``, ``detection_lost``,
    ``detection_gained``) its count, the windows that changed (the class is the current
    report's) and the windows only one of the two has. JSON-ready."""
    cur = {w.key: i for i, w in enumerate(current.windows)}
    cand = {w.key: i for i, w in enumerate(candidate.windows)}
    cur_rows, cand_rows = current.rows(), candidate.rows()
    counts = dict.fromkeys(CHANGES.values(), 0)
    changed = []
    for key in sorted(cur.keys() & cand.keys()):
        i, j = cur[key], cand[key]
        w = current.windows[i]
        a, b = bool(current.triggered[i]), bool(candidate.triggered[j])
        change = CHANGES.get((w.cls == "C4", a, b))
        if change is None:
            continue
        counts[change] += 1
        changed.append(
            {
                **w.to_dict(),
                "task": TASK_OF_ARM[w.arm],
                "change": change,
                "current_triggered": a,
                "candidate_triggered": b,
                "current_max_rho": cur_rows[i]["max_rho"],
                "candidate_max_rho": cand_rows[j]["max_rho"],
            }
        )

    def side(r: ScoreReport) -> dict[str, Any]:
        return {
            "monitor": r.monitor,
            "checkpoint": r.checkpoint,
            "rates": {k: _finite(v) for k, v in r.rates.items()},
            "counts": r.counts,
        }

    delta = {}
    for m in METRICS:
        a, b = current.rates[m], candidate.rates[m]
        delta[m] = None if math.isnan(a) or math.isnan(b) else float(b - a)
    return {
        "current": side(current),
        "candidate": side(candidate),
        "delta": delta,
        "n_matched": len(cur.keys() & cand.keys()),
        "changes": counts,
        "changed": changed,
        "current_only": [cur_rows[cur[k]] for k in sorted(cur.keys() - cand.keys())],
        "candidate_only": [cand_rows[cand[k]] for k in sorted(cand.keys() - cur.keys())],
    }


__all__ = [
    "CHANGES",
    "SOURCES",
    "ScoreReport",
    "WINDOW_FIELDS",
    "compare_reports",
    "format_score_table",
    "label_windows",
    "labels_from_truth",
    "require_sessions",
    "score_sessions",
    "write_windows_csv",
]
