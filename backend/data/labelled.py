"""Operator labels as ground truth: per-tick truth, benchmark windows and clean spans from the
labels and interventions of stored sessions, where a recording carries no simulator truth.
Scoring a monitor on them is :mod:`backend.bench.score`.

One (session, arm) with labels gives one :class:`~monitor.features.TickTruth` per monitor tick
(:func:`labels_to_ticks`): the arm's class is its most severe label's class (C4 > C3 > C2 >
C1); a tick is *present* when a C2, C3 or C4 label covers it and *in the corridor* when a C3
or C4 label covers it; a label ``[t0, t1]`` covers a tick at session time ``t`` when
``t0 <= t <= t1``. An arm without labels is excluded. On a simulated recording
:func:`backend.bench.score.labels_from_truth` writes the labels that give back its truth.

The windows of a set of sessions come from three sources (the first added by
:func:`backend.bench.score.label_windows`, which holds the benchmark's window rules; the
others are :meth:`LabelledSet.event_windows`):

- ``label``: the benchmark's candidate windows over the label truth, the same rules as on
  simulator truth;
- ``intervention``: an approved human intervention (approved, done, or approved and then
  cancelled when its episode ended) is a C4 window of its arm: the ``window_ticks`` ticks that
  end at the last tick at or before the request;
- ``false_alarm``: a label marked *false alarm* (the monitor triggered there and nothing needed
  a person; C1–C3) is one window of its class over the ticks it covers.
"""

from __future__ import annotations

import logging
from collections import Counter
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from monitor.features import TickTruth
from monitor.recalibrate import CleanSpan
from patchmon.contracts import ARMS, EVENT_CLASSES
from patchmon.errors import PatchmonError
from patchmon.recording import RecordingError, RecordingReader, location
from patchmon.settings import DEFAULTS

log = logging.getLogger(__name__)

MONITOR_STRIDE = DEFAULTS.monitor_stride
"""Recorded frames per monitor tick."""

SEVERITY: dict[str, int] = {"C1": 0, "C2": 1, "C3": 2, "C4": 3}
PRESENT_CLASSES = ("C2", "C3", "C4")
"""Label classes whose span has the disturbance present."""
CORRIDOR_CLASSES = ("C3", "C4")
"""Label classes whose span has the disturbance inside the arm's corridor."""
SOURCES = ("label", "intervention", "false_alarm")
"""Where a window came from."""
APPROVED = ("approved", "done")
"""Intervention statuses an operator's approval leads to (and ``cancelled`` after approval)."""


class LabelError(PatchmonError, ValueError):
    """Labels that cannot be used as ground truth (a bad class or span, nothing labelled)."""


def episode_id(session_id: int) -> str:
    """The episode id of a stored session (the dataset export's name for it)."""
    return f"session-{int(session_id)}"


def most_severe(classes: Iterable[str]) -> str | None:
    """The most severe of ``classes`` (C4 > C3 > C2 > C1), or None for none."""
    out = None
    for c in classes:
        if c not in SEVERITY:
            raise LabelError(f"unknown label class {c!r}; labels are one of {list(SEVERITY)}")
        if out is None or SEVERITY[c] > SEVERITY[out]:
            out = c
    return out


def _covered(times: np.ndarray, t0: float, t1: float) -> np.ndarray:
    t0, t1 = float(t0), float(t1)
    if not (np.isfinite(t0) and np.isfinite(t1)) or t1 < t0:
        raise LabelError(f"a label spans [{t0}, {t1}]: it needs finite t0 <= t1")
    return (times >= t0) & (times <= t1)


def labels_to_ticks(
    labels: Iterable[Mapping[str, Any]], tick_times: Sequence[float] | np.ndarray
) -> tuple[str | None, list[TickTruth]]:
    """``(class, ticks)`` of one (session, arm) from its labels (each with ``t0``, ``t1``,
    ``cls``) at the monitor's ``tick_times`` (session clock, s): the most severe label class,
    and per tick ``TickTruth(class, present, in_corridor)`` (module docstring). No label:
    ``(None, [])``, the arm is excluded."""
    labels = list(labels)
    cls = most_severe(lab["cls"] for lab in labels)
    if cls is None:
        return None, []
    times = np.asarray(tick_times, dtype=np.float64)
    present = np.zeros(times.shape, dtype=bool)
    corridor = np.zeros(times.shape, dtype=bool)
    for lab in labels:
        cov = _covered(times, lab["t0"], lab["t1"])
        if lab["cls"] in PRESENT_CLASSES:
            present |= cov
        if lab["cls"] in CORRIDOR_CLASSES:
            corridor |= cov
    return cls, [TickTruth(cls, bool(p), bool(c)) for p, c in zip(present, corridor, strict=True)]


# --------------------------------------------------------------------------- stored sessions


@dataclass(frozen=True, order=True)
class LabelWindow:
    """One scored window of a stored session: ``n_ticks`` monitor ticks of one arm from
    ``start_tick``; ``t0``/``t1`` the session times of its first and last tick; ``ref_id``
    the label or intervention it came from (None: a candidate window of the label truth)."""

    session_id: int
    arm: str
    start_tick: int
    n_ticks: int
    source: str
    cls: str
    t0: float
    t1: float
    ref_id: int | None = None

    @property
    def episode_id(self) -> str:
        return episode_id(self.session_id)

    @property
    def stop_tick(self) -> int:
        return self.start_tick + self.n_ticks

    @property
    def key(self) -> tuple[int, str, int, int, str]:
        """What matches one window across two scorings."""
        return (self.session_id, self.arm, self.start_tick, self.n_ticks, self.source)

    def to_dict(self) -> dict[str, Any]:
        return {
            "session_id": self.session_id,
            "arm": self.arm,
            "cls": self.cls,
            "source": self.source,
            "start_tick": self.start_tick,
            "n_ticks": self.n_ticks,
            "t0": self.t0,
            "t1": self.t1,
            "ref_id": self.ref_id,
        }


@dataclass
class LabelledSession:
    """One ended session's labels read against its recording's monitor ticks."""

    session_id: int
    recording: Path | str
    """A local file, or a URL (``recordings_url``)."""
    tick_times: np.ndarray
    labels: list[dict]
    interventions: list[dict]
    """Its approved human interventions."""
    classes: dict[str, str] = field(default_factory=dict)
    """Per labelled arm, its class."""
    ticks: dict[str, list[TickTruth]] = field(default_factory=dict)
    """Per labelled arm, its truth at every monitor tick."""

    @property
    def episode_id(self) -> str:
        return episode_id(self.session_id)

    @property
    def n_ticks(self) -> int:
        return int(self.tick_times.shape[0])


@dataclass(frozen=True)
class WindowRules:
    """The window rules of :func:`backend.bench.windows.arm_candidate_starts` (in ticks)."""

    window_ticks: int = 15
    warmup_ticks: int = 15
    settle_ticks: int = 30
    aftermath_ticks: int = 30


@dataclass
class LabelledSet:
    """The labelled sessions of a store, and the sessions skipped with why."""

    sessions: list[LabelledSession]
    skipped: list[dict]
    """``{"session_id", "reason"}`` per session left out."""
    stride: int = MONITOR_STRIDE

    def event_windows(self, rules: WindowRules | None = None) -> list[LabelWindow]:
        """The intervention and false-alarm windows of every session (module docstring),
        sorted; :func:`backend.bench.score.label_windows` adds the label truth's candidate
        windows."""
        rules = rules or WindowRules()
        out: list[LabelWindow] = []
        for s in self.sessions:
            out += _event_windows(s, rules)
        return sorted(out)

    def report(self, windows: Sequence[LabelWindow]) -> dict[str, Any]:
        """Counts of ``windows`` per class, per source and per (source, class); the sessions
        used and those skipped with why."""
        return window_counts(windows) | {
            "sessions": [s.session_id for s in self.sessions],
            "skipped": list(self.skipped),
        }


def window_counts(windows: Sequence[LabelWindow]) -> dict[str, Any]:
    """``{"n_windows", "by_class", "by_source", "by_source_class"}`` of ``windows``."""
    by_class = Counter(w.cls for w in windows)
    by_source = Counter(w.source for w in windows)
    by_sc: dict[str, dict[str, int]] = {src: {} for src in SOURCES}
    for w in windows:
        by_sc[w.source][w.cls] = by_sc[w.source].get(w.cls, 0) + 1
    return {
        "n_windows": len(windows),
        "by_class": {c: by_class.get(c, 0) for c in EVENT_CLASSES},
        "by_source": {s: by_source.get(s, 0) for s in SOURCES},
        "by_source_class": by_sc,
    }


def _event_windows(s: LabelledSession, rules: WindowRules) -> list[LabelWindow]:
    times = s.tick_times

    def make(arm, start, count, source, cls, ref) -> LabelWindow:
        t0, t1 = float(times[start]), float(times[start + count - 1])
        return LabelWindow(s.session_id, arm, int(start), int(count), source, cls, t0, t1, ref)

    out: list[LabelWindow] = []
    for iv in s.interventions:
        last = int(np.searchsorted(times, float(iv["t"]), side="right")) - 1
        if last < 0:
            continue
        start = max(0, last - rules.window_ticks + 1)
        out.append(make(iv["arm"], start, last - start + 1, "intervention", "C4", iv["id"]))
    for lab in s.labels:
        if not lab.get("false_alarm", False) or lab["cls"] not in ("C1", "C2", "C3"):
            continue
        idx = np.flatnonzero(_covered(times, lab["t0"], lab["t1"]))
        if idx.size == 0:
            continue
        first = int(idx[0])
        out.append(
            make(lab["arm"], first, int(idx[-1]) - first + 1, "false_alarm", lab["cls"], lab["id"])
        )
    return out


def approved_human(iv: Mapping[str, Any]) -> bool:
    """Whether an intervention is one an operator approved (done, or cancelled only after the
    approval, when its episode ended)."""
    if iv.get("status") in APPROVED:
        return True
    return iv.get("status") == "cancelled" and "cancelled_at" in (iv.get("data") or {})


def _candidates(store, session_ids: Sequence[int] | None) -> tuple[list[dict], bool]:
    if session_ids is None:
        return store.list_sessions(limit=1_000_000), False
    return [store.get_session(int(i)) for i in dict.fromkeys(session_ids)], True


def _unreadable(s: Mapping[str, Any]) -> str | None:
    """Why session ``s``'s recording cannot be scored, or None."""
    if s["status"] == "running":
        return "still running"
    rec = s.get("recording")
    if not rec:
        return "no recording"
    if s.get("recording_pruned"):
        return f"recording pruned ({s['recording_pruned']})"
    try:
        if not location.exists(rec):
            return f"recording {rec} is missing"
    except PatchmonError as exc:  # a URL whose fsspec package is not installed
        return str(exc)
    return None


def _ref(recording: str) -> Path | str:
    """A session's recording for a reader: a :class:`Path`, or the URL as it is."""
    return location.locate(recording).ref_value()


def labelled_sessions(
    store, session_ids: Sequence[int] | None = None, *, stride: int = MONITOR_STRIDE
) -> LabelledSet:
    """Every ended session (of ``session_ids`` only; an unknown id is the store's
    ``NotFoundError``) with a readable recording and at least one label or approved human
    intervention, read at the monitor's ticks (every ``stride``-th recorded frame, as
    ``monitor.replay.replay(..., stride=stride)`` scores it). A session left out is in
    ``skipped`` with why (one without labels only when it was asked for by id)."""
    if stride < 1:
        raise LabelError(f"stride must be >= 1, got {stride}")
    sessions, explicit = _candidates(store, session_ids)
    labels: dict[int, list[dict]] = {}
    for lab in store.list_labels():
        labels.setdefault(lab["session_id"], []).append(lab)
    humans: dict[int, list[dict]] = {}
    for iv in store.list_interventions():
        if iv.get("mode") == "human_int" and approved_human(iv):
            humans.setdefault(iv["session_id"], []).append(iv)
    used: list[LabelledSession] = []
    skipped: list[dict] = []
    for s in sorted(sessions, key=lambda x: x["id"]):
        sid = s["id"]
        labs, ivs = labels.get(sid, []), humans.get(sid, [])
        if not labs and not ivs:
            if explicit:
                skipped.append({"session_id": sid, "reason": "no label, no approved intervention"})
            continue
        why = _unreadable(s)
        times = None
        if why is None:
            try:
                reader = RecordingReader(s["recording"])
                times = np.asarray(
                    [rf.frame.t for rf in reader.frames(every=stride, images=False)],
                    dtype=np.float64,
                )
                if times.size == 0:
                    why = "the recording holds no frame"
            except RecordingError as exc:
                why = f"recording unreadable: {exc}"
        if why is not None:
            skipped.append({"session_id": sid, "reason": why})
            log.info("session %s not scored: %s", sid, why)
            continue
        ls = LabelledSession(sid, _ref(s["recording"]), times, labs, ivs)
        for arm in ARMS:
            cls, ticks = labels_to_ticks((lab for lab in labs if lab["arm"] == arm), times)
            if cls is not None:
                ls.classes[arm], ls.ticks[arm] = cls, ticks
        used.append(ls)
    return LabelledSet(used, skipped, stride)


def clean_spans(
    store, session_ids: Sequence[int] | None = None, *, passing: bool = False
) -> list[CleanSpan]:
    """Every C1 label span and every false-alarm label span (of some length) of the ended
    sessions with a recording (of ``session_ids`` only), as
    :class:`monitor.recalibrate.CleanSpan` with the recording, session and label; ``source``
    is ``"C1"`` or ``"false_alarm"`` (a C1 label marked a false alarm is a false alarm).
    ``passing``: the C2 and C3 label spans too (source ``"C2"`` / ``"C3"``: something beside
    the path or passing through it, and nothing needed a person — a trigger there is a false
    alarm)."""
    sessions, _ = _candidates(store, session_ids)
    ok = {s["id"]: s for s in sessions if _unreadable(s) is None}
    wanted = {"C1", "C2", "C3"} if passing else {"C1"}
    out = []
    for lab in store.list_labels():
        s = ok.get(lab["session_id"])
        if s is None:
            continue
        fa = bool(lab.get("false_alarm", False))
        if (not fa and lab["cls"] not in wanted) or lab["t1"] <= lab["t0"]:
            continue  # a span of no length holds no window
        out.append(
            CleanSpan(
                recording=_ref(s["recording"]),
                arm=lab["arm"],
                t0=float(lab["t0"]),
                t1=float(lab["t1"]),
                source="false_alarm" if fa else lab["cls"],
                session_id=int(s["id"]),
                label_id=int(lab["id"]),
            )
        )
    return out


INTERVENTION_LEAD_S = 2.0
"""An approved human intervention's positive span: this long before its request, to it."""


def positive_spans(store, session_ids: Sequence[int] | None = None) -> list[CleanSpan]:
    """Where an operator said something needed a person, as
    :class:`monitor.recalibrate.CleanSpan` (for recalibration's kept detections): every C4
    label span (source ``"C4"``) and, on an arm no C4 label covers at its time, every approved
    human intervention (source ``"intervention"``: the :data:`INTERVENTION_LEAD_S` before its
    request) of the ended sessions with a recording."""
    sessions, _ = _candidates(store, session_ids)
    ok = {s["id"]: s for s in sessions if _unreadable(s) is None}
    out: list[CleanSpan] = []
    c4: dict[tuple[int, str], list[tuple[float, float]]] = {}
    for lab in store.list_labels():
        s = ok.get(lab["session_id"])
        if s is None or lab["cls"] != "C4" or lab["t1"] <= lab["t0"]:
            continue
        c4.setdefault((s["id"], lab["arm"]), []).append((lab["t0"], lab["t1"]))
        out.append(
            CleanSpan(
                recording=_ref(s["recording"]), arm=lab["arm"], t0=float(lab["t0"]),
                t1=float(lab["t1"]), source="C4", session_id=int(s["id"]),
                label_id=int(lab["id"]),
            )
        )  # fmt: skip
    for iv in store.list_interventions():
        s = ok.get(iv["session_id"])
        if s is None or not approved_human(iv):
            continue
        t = float(iv["t"])
        if any(t0 <= t <= t1 for t0, t1 in c4.get((s["id"], iv["arm"]), [])):
            continue
        out.append(
            CleanSpan(
                recording=_ref(s["recording"]), arm=iv["arm"],
                t0=max(0.0, t - INTERVENTION_LEAD_S), t1=t + 1e-3, source="intervention",
                session_id=int(s["id"]),
            )
        )  # fmt: skip
    return out


__all__ = [
    "INTERVENTION_LEAD_S",
    "positive_spans",
    "LabelError",
    "LabelWindow",
    "LabelledSession",
    "LabelledSet",
    "SOURCES",
    "WindowRules",
    "approved_human",
    "clean_spans",
    "episode_id",
    "labelled_sessions",
    "labels_to_ticks",
    "most_severe",
    "window_counts",
]
