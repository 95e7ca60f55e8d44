"""Offline action-corridor trigger benchmark: window sampling and metrics (docs/benchmark.md)."""

from backend.bench.metrics import (
    METRICS,
    FrozenThresholds,
    ThresholdsChanged,
    class_rates,
    format_table,
    summarize,
    write_csv,
)
from backend.bench.windows import (
    MONITOR_STRIDE,
    SEEDS,
    TASK_OF_ARM,
    TASKS,
    TickTruth,
    Window,
    arm_class,
    candidate_windows,
    decisions,
    sample_balanced,
    ticks_from_recording,
)

__all__ = [
    "METRICS",
    "MONITOR_STRIDE",
    "SEEDS",
    "TASKS",
    "TASK_OF_ARM",
    "FrozenThresholds",
    "ThresholdsChanged",
    "TickTruth",
    "Window",
    "arm_class",
    "candidate_windows",
    "class_rates",
    "decisions",
    "format_table",
    "sample_balanced",
    "summarize",
    "ticks_from_recording",
    "write_csv",
]
