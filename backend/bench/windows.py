"""Benchmark windows: which monitor ticks a window of each class may be drawn from, balanced
sampling over the 2 tasks x 4 classes, and window decisions from per-tick latched ``y``.

The rules are written out in ``docs/benchmark.md``; this module is their implementation. All
indices are *monitor ticks*: tick ``k`` is recorded frame ``k * stride`` (stride 2: the 30 Hz
recording seen by the 15 Hz monitor, as ``monitor.replay.replay(..., stride=2)`` scores it).
A window ``[start_tick, start_tick + n_ticks)`` covers ticks of one (arm, task) pair.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from monitor.features import TickTruth
from patchmon.contracts import ARMS, EVENT_CLASSES
from patchmon.recording import RecordingReader
from patchmon.settings import DEFAULTS

TASK_OF_ARM: dict[str, str] = {"left": "cup_rack", "right": "towel"}
TASKS: tuple[str, ...] = ("cup_rack", "towel")
MONITOR_STRIDE = DEFAULTS.monitor_stride
"""Recorded frames per monitor tick (30 Hz recording, 15 Hz monitor)."""
SEEDS: tuple[int, ...] = tuple(range(10))
"""The ten window-sampling seeds."""
RACK_TARGET_ARM = "left"


@dataclass(frozen=True, order=True)
class Window:
    """One evaluation unit: ``n_ticks`` monitor ticks of one arm from ``start_tick``."""

    episode_id: str
    arm: str
    task: str
    cls: str
    start_tick: int
    n_ticks: int

    @property
    def stop_tick(self) -> int:
        return self.start_tick + self.n_ticks


def _scenario_target(meta: Mapping | None) -> tuple[str | None, str | None]:
    """(scenario name, target arm) from a manifest entry, its ``config``, or a flat dict."""
    if not meta:
        return None, None
    cfg = meta.get("config") if isinstance(meta.get("config"), Mapping) else meta
    name = cfg.get("scenario")
    if not isinstance(name, str):  # a manifest entry's "scenario" is the timing dict
        name = meta.get("scenario_name") if isinstance(meta.get("scenario_name"), str) else None
    target = cfg.get("target_arm")
    if name == "rack":
        target = RACK_TARGET_ARM
    return name, target


def arm_class(meta: Mapping | None, arm: str, ticks: Sequence[TickTruth] = ()) -> str | None:
    """The benchmark class of one arm of one episode, or None (arm unclassified, excluded).

    From the episode's scenario: C1 and C2 episodes give their class to both arms; in C3 the
    target arm is C3 and the other arm is unclassified; in C4 and rack the target arm (rack:
    left) is C4 and the other arm is C2 (usable only on present, out-of-corridor ticks).
    Without a scenario in ``meta`` the class is the ticks' ``event_class``. A tick whose
    ``event_class`` disagrees with the scenario's is an error. A C3 target arm that the
    transient touched (:func:`touched`) is unclassified: that transient had an execution
    impact, so it is neither a harmless C3 nor a persistent C4.
    """
    name, target = _scenario_target(meta)
    if name == "C3" and arm == target and touched(meta, arm):
        return None  # a transient that struck the arm or its task objects is no harmless C3
    seen = {t.event_class for t in ticks if t.event_class is not None}
    if len(seen) > 1:
        raise ValueError(f"arm {arm}: ticks carry several event classes {sorted(seen)}")
    from_ticks = next(iter(seen)) if seen else None
    if name is None:
        return from_ticks
    if name in ("C1", "C2"):
        cls = name
    elif name in ("C3", "C4", "rack"):
        if target not in ARMS:
            raise ValueError(f"scenario {name} needs a target arm, got {target!r}")
        on_target = {"C3": "C3", "C4": "C4", "rack": "C4"}
        off_target = {"C3": None, "C4": "C2", "rack": "C2"}
        cls = on_target[name] if arm == target else off_target[name]
    else:
        raise ValueError(f"unknown scenario {name!r}")
    if from_ticks is not None and from_ticks != cls:
        raise ValueError(f"arm {arm}: scenario {name} says {cls}, ticks say {from_ticks}")
    return cls


def touched(meta: Mapping | None, arm: str) -> bool:
    """Whether the episode's obstacle touched ``arm``'s links or task objects (the recorded
    scenario's ``contact_peak_n``, written by the simulator's ground truth)."""
    if not meta:
        return False
    scen = meta.get("scenario")
    peak = meta.get("contact_peak_n")
    if peak is None and isinstance(scen, Mapping):  # a manifest entry
        peak = scen.get("contact_peak_n")
    return bool(isinstance(peak, Mapping) and float(peak.get(arm, 0.0) or 0.0) > 0.0)


def _first(flags: np.ndarray) -> int | None:
    idx = np.flatnonzero(flags)
    return int(idx[0]) if idx.size else None


def _window_sums(flags: np.ndarray, w: int) -> np.ndarray:
    """Number of true flags in each window ``[s, s + w)``, for s = 0 .. n - w."""
    c = np.concatenate([[0], np.cumsum(flags.astype(np.int64))])
    return c[w:] - c[:-w]


def arm_candidate_starts(
    cls: str,
    ticks: Sequence[TickTruth],
    *,
    window_ticks: int = 15,
    warmup_ticks: int = 15,
    settle_ticks: int = 30,
    aftermath_ticks: int = 30,
) -> list[int]:
    """Start ticks of every admissible window of class ``cls`` in one arm's tick sequence."""
    n, w = len(ticks), int(window_ticks)
    if w < 1:
        raise ValueError("window_ticks must be >= 1")
    if n < w:
        return []
    present = np.array([t.event_present for t in ticks], dtype=bool)
    hit = np.array([t.hit for t in ticks], dtype=bool)
    n_present = _window_sums(present, w)
    n_hit = _window_sums(hit, w)
    starts = np.arange(n - w + 1)
    ok = starts >= warmup_ticks  # every class: the monitor's first second is never scored
    if cls == "C1":
        ok &= n_present == 0
    elif cls == "C2":
        first = _first(present)
        if first is None:
            return []
        ok &= (n_present == w) & (n_hit == 0) & (starts >= first + warmup_ticks)
    elif cls == "C3":
        last = np.flatnonzero(present)
        if last.size == 0:
            return []
        left_tick = int(last[-1]) + 1  # first tick after the obstacle's last present tick
        ok &= (n_hit >= 1) & (starts <= left_tick + aftermath_ticks)
    elif cls == "C4":
        first = _first(hit)
        if first is None:
            return []
        ok &= (n_hit == w) & (starts >= first + settle_ticks)
    else:
        raise ValueError(f"unknown class {cls!r}")
    return [int(s) for s in starts[ok]]


def candidate_windows(
    ticks_truth: Mapping[str, Mapping[str, Sequence[TickTruth]]],
    episode_meta: Mapping[str, Mapping] | None = None,
    *,
    window_ticks: int = 15,
    warmup_ticks: int = 15,
    settle_ticks: int = 30,
    aftermath_ticks: int = 30,
) -> dict[tuple[str, str], list[Window]]:
    """Every admissible window, by (task, class); all 8 subsets are keys (maybe empty).

    ``ticks_truth[episode_id][arm]`` is that arm's per-tick truth; ``episode_meta[episode_id]``
    a manifest entry (or ``{"scenario": ..., "target_arm": ...}``); see :func:`arm_class`.
    Window starts step by one tick; candidates are sorted, so the result does not depend on
    the input's order.
    """
    episode_meta = episode_meta or {}
    out: dict[tuple[str, str], list[Window]] = {
        (task, cls): [] for task in TASKS for cls in EVENT_CLASSES
    }
    for eid in sorted(ticks_truth):
        for arm in sorted(ticks_truth[eid]):
            ticks = ticks_truth[eid][arm]
            cls = arm_class(episode_meta.get(eid), arm, ticks)
            if cls is None:
                continue
            task = TASK_OF_ARM[arm]
            for s in arm_candidate_starts(
                cls,
                ticks,
                window_ticks=window_ticks,
                warmup_ticks=warmup_ticks,
                settle_ticks=settle_ticks,
                aftermath_ticks=aftermath_ticks,
            ):
                out[(task, cls)].append(Window(eid, arm, task, cls, s, int(window_ticks)))
    for v in out.values():
        v.sort()
    return out


def ticks_from_recording(
    path: Path | str, stride: int = MONITOR_STRIDE
) -> dict[str, list[TickTruth]]:
    """Per-arm truth at the monitor's ticks: recorded frames 0, stride, 2*stride, ...

    This is the same frame selection as ``monitor.replay.replay(path, ..., stride=stride)``,
    so tick k here is row k (per arm) of that replay's scores.
    """

    reader = RecordingReader(path)
    out: dict[str, list[TickTruth]] = {arm: [] for arm in ARMS}
    for k, rf in enumerate(reader.frames(strict=True)):
        if k % stride:
            continue
        if rf.truth is None:
            raise ValueError(f"{path}: frame {k} has no ground truth")
        for arm in ARMS:
            out[arm].append(TickTruth.of(rf.truth.arms[arm]))
    return out


def sample_balanced(
    candidates: Mapping[tuple[str, str], Sequence[Window]],
    n_per_subset: int = 50,
    seed: int = 0,
) -> tuple[list[Window], dict[tuple[str, str], dict]]:
    """Draw ``n_per_subset`` windows from each of the 2 x 4 (task, class) subsets.

    Without replacement where a subset has at least ``n_per_subset`` candidates, else with
    replacement, flagged in the report (``with_replacement``); an empty subset yields nothing
    and is flagged ``empty``. Each subset has its own generator seeded by (seed, subset
    index), and candidates are sorted first, so a seed always gives the same windows.
    """
    windows: list[Window] = []
    report: dict[tuple[str, str], dict] = {}
    for i, key in enumerate((t, c) for t in TASKS for c in EVENT_CLASSES):
        pool = sorted(candidates.get(key, ()))
        rng = np.random.default_rng([int(seed), i])
        n = len(pool)
        replace = 0 < n < n_per_subset
        if n:
            idx = rng.choice(n, size=n_per_subset, replace=replace)
            windows.extend(pool[j] for j in idx)
        report[key] = {
            "n_candidates": n,
            "n_sampled": n_per_subset if n else 0,
            "with_replacement": replace,
            "empty": n == 0,
        }
    return windows, report


def decisions(
    windows: Sequence[Window],
    y_by_episode_arm: Mapping[tuple[str, str], np.ndarray],
) -> np.ndarray:
    """Per window: True ("trigger") if the latched y is on at any tick of the window."""
    out = np.zeros(len(windows), dtype=bool)
    for i, w in enumerate(windows):
        y = np.asarray(y_by_episode_arm[(w.episode_id, w.arm)], dtype=bool)
        if w.stop_tick > y.shape[0]:
            raise ValueError(
                f"window {w} ends at tick {w.stop_tick} but only {y.shape[0]} ticks were scored"
            )
        out[i] = bool(np.any(y[w.start_tick : w.stop_tick]))
    return out
