"""Benchmark metrics (paper appendix "Metric Definitions"), seed summaries, the Table 1
layout, and a guard that operating points stay frozen while windows are scored."""

from __future__ import annotations

import csv
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from patchmon.errors import PatchmonError

METRICS: tuple[str, ...] = ("FPR_C1", "FPR_C2", "FPR_C3", "TNR", "TPR_C4", "BalAcc")
_HEADERS = {
    "FPR_C1": "FPR_C1 ↓",
    "FPR_C2": "FPR_C2 ↓",
    "FPR_C3": "FPR_C3 ↓",
    "TNR": "TNR ↑",
    "TPR_C4": "TPR_C4 ↑",
    "BalAcc": "BalAcc ↑",
}


def _rate(x: np.ndarray) -> float:
    return float(np.mean(x)) if x.size else math.nan


def class_rates(pred: Sequence[bool] | np.ndarray, cls: Sequence[str] | np.ndarray) -> dict:
    """FPR_Cm = P(trigger | Cm) for m = 1..3; TNR = P(continue | C1 ∪ C2 ∪ C3), pooled over
    all continue-class windows (not a mean of the three FPRs); TPR_C4 = P(trigger | C4);
    BalAcc = (TNR + TPR_C4) / 2. A rate over no windows is NaN (and so is BalAcc then)."""
    p = np.asarray(pred, dtype=bool)
    c = np.asarray(cls, dtype=str)
    if p.shape != c.shape or p.ndim != 1:
        raise ValueError(f"pred {p.shape} and cls {c.shape} must be equal-length 1-D arrays")
    unknown = set(c.tolist()) - {"C1", "C2", "C3", "C4"}
    if unknown:
        raise ValueError(f"unknown classes {sorted(unknown)}")
    neg = np.isin(c, ["C1", "C2", "C3"])
    out = {f"FPR_{k}": _rate(p[c == k]) for k in ("C1", "C2", "C3")}
    out["TNR"] = _rate(~p[neg])
    out["TPR_C4"] = _rate(p[c == "C4"])
    out["BalAcc"] = 0.5 * (out["TNR"] + out["TPR_C4"])
    return out


def summarize(per_seed: Sequence[Mapping[str, float]]) -> dict[str, tuple[float, float]]:
    """(mean, std) of each metric over the seeds. The std is the *population* std (ddof=0).
    NaN in any seed propagates (a class absent in one seed is not silently dropped)."""
    if not per_seed:
        raise ValueError("no seeds to summarize")
    out = {}
    for m in METRICS:
        v = np.array([float(r[m]) for r in per_seed], dtype=np.float64)
        out[m] = (float(np.mean(v)), float(np.std(v, ddof=0)))
    return out


def _cell(ms: tuple[float, float], digits: int) -> str:
    mean, std = ms
    if math.isnan(mean):
        return "n/a"
    return f"{mean:.{digits}f} ± {std:.{digits}f}"


def format_table(
    rows: Sequence[tuple[str, bool, Mapping[str, tuple[float, float]]]], digits: int = 2
) -> str:
    """Markdown table in the paper's Table 1 layout; cells read ``0.05 ± 0.03``."""
    head = ["Method", "Clean calib."] + [_HEADERS[m] for m in METRICS]
    lines = [
        "| " + " | ".join(head) + " |",
        "|" + "|".join([" --- "] + [" :---: "] * (len(head) - 1)) + "|",
    ]
    for method, clean, summary in rows:
        cells = [method, "Yes" if clean else "No"] + [_cell(summary[m], digits) for m in METRICS]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def variant_rates(
    pred: Sequence[bool] | np.ndarray, keys: Sequence[tuple[str, str, str]]
) -> dict[tuple[str, str, str], tuple[float, int]]:
    """Trigger rate and window count per ``(class, task, variant)`` key of one seed's windows
    (``pred[i]`` the decision on the window whose key is ``keys[i]``): TPR for C4 keys, FPR
    for the continue classes."""
    groups: dict[tuple[str, str, str], list[bool]] = {}
    for p, k in zip(pred, keys, strict=True):
        groups.setdefault(k, []).append(bool(p))
    return {k: (float(np.mean(v)), len(v)) for k, v in groups.items()}


def format_variant_table(
    per_seed: Mapping[str, Sequence[Mapping[tuple[str, str, str], tuple[float, int]]]],
    titles: Mapping[str, str],
    digits: int = 2,
) -> str:
    """Markdown: one row per (class, task, obstacle variant), one column per method (its
    trigger rate, mean ± std over seeds; a seed without such windows does not count), so a
    subset that fails cannot hide inside a class mean. ``per_seed[method]`` is that method's
    :func:`variant_rates` for every seed (the same windows for every method)."""
    keys = sorted({k for seeds in per_seed.values() for d in seeds for k in d})
    methods = [m for m in titles if m in per_seed]
    head = ["class", "task", "variant", "windows/seed", *(titles[m] for m in methods)]
    lines = [
        "| " + " | ".join(head) + " |",
        "|" + "|".join([" --- "] * 3 + [" ---: "] * (len(head) - 3)) + "|",
    ]
    for k in keys if methods else ():
        any_m = per_seed[methods[0]]
        n = np.mean([d[k][1] for d in any_m if k in d])
        cells = [*k, f"{n:.0f}"]
        for m in methods:
            r = [d[k][0] for d in per_seed[m] if k in d]
            cells.append(_cell((float(np.mean(r)), float(np.std(r))), digits))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def write_csv(
    rows: Sequence[tuple[str, bool, Mapping[str, tuple[float, float]]]], out: Path | str
) -> None:
    """One row per method: method, clean_calib, then <metric>_mean and <metric>_std."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fields = ["method", "clean_calib"] + [f"{m}_{s}" for m in METRICS for s in ("mean", "std")]
    with out.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=fields)
        w.writeheader()
        for method, clean, summary in rows:
            row: dict[str, Any] = {"method": method, "clean_calib": int(bool(clean))}
            for m in METRICS:
                row[f"{m}_mean"], row[f"{m}_std"] = summary[m]
            w.writerow(row)


class ThresholdsChanged(PatchmonError, RuntimeError):
    """An operating point changed after it was frozen."""


def _snapshot(source: Any, names: Sequence[str] | None) -> dict[str, Any]:
    if isinstance(source, Mapping):
        d = dict(source)
        keys = list(d) if names is None else list(names)
        missing = [k for k in keys if k not in d]
        if missing:
            raise KeyError(f"thresholds {missing} not found")
        vals = {k: d[k] for k in keys}
    else:
        if names is None:
            raise ValueError("name the attributes to freeze when the source is not a mapping")
        vals = {k: getattr(source, k) for k in names}
    return {k: np.array(v, copy=True) if isinstance(v, np.ndarray) else v for k, v in vals.items()}


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return np.array_equal(np.asarray(a), np.asarray(b), equal_nan=True)
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return bool(a == b)


class FrozenThresholds:
    """Records named thresholds at freeze time; :meth:`check` raises if any changed.

    ``guard = FrozenThresholds.capture(monitor, ["tau", "percentile"])`` (attributes) or
    ``FrozenThresholds.capture({"tau": 0.3})`` (a dict; all keys unless named). Call
    ``guard.check(current)`` after scoring: values are compared exactly (arrays elementwise).
    """

    def __init__(self, values: Mapping[str, Any]) -> None:
        self.values = dict(values)

    @classmethod
    def capture(cls, source: Any, names: Sequence[str] | None = None) -> FrozenThresholds:
        return cls(_snapshot(source, names))

    def check(self, current: Any) -> None:
        try:
            now = _snapshot(current, list(self.values))
        except (KeyError, AttributeError) as e:
            raise ThresholdsChanged(f"a frozen threshold is gone: {e}") from e
        changed = [k for k in self.values if not _same(self.values[k], now[k])]
        if changed:
            detail = ", ".join(f"{k}: {self.values[k]!r} -> {now[k]!r}" for k in changed)
            raise ThresholdsChanged(f"thresholds changed after freezing: {detail}")
