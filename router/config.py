"""The router's one configuration object (:class:`RouterConfig`)."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, fields

from patchmon.errors import ConfigError

from .availability import GRIPPER_THRESHOLD


@dataclass(frozen=True)
class RouterConfig:
    """Settings of PATCH-Router (one short line per field)."""

    gripper_threshold: float = GRIPPER_THRESHOLD
    """N: ``free(r)`` needs gripper effort at most this (paper: 0.4)."""
    gripper_thresholds: Mapping[str, float] = field(default_factory=dict)
    """Per-arm overrides of ``gripper_threshold`` (e.g. ``CellConfig``'s ``holding_effort``)."""
    release_ticks: int = 3
    """Clear fresh ticks (y = 0) that release an arm whose signal has no latch (with one: 1)."""
    escalate_after_s: float | None = None
    """s: a hold or self / peer recovery still flagged (y = 1) this long goes to ``human_int``."""
    max_signal_age_s: float | None = 0.5
    """A signal older than this (or without ``t``) is stale and holds the arm."""

    def __post_init__(self) -> None:
        thresholds = {
            "gripper_threshold": self.gripper_threshold,
            **{f"gripper_thresholds[{k!r}]": v for k, v in self.gripper_thresholds.items()},
        }
        for name, value in thresholds.items():
            if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
                raise ConfigError(f"router {name} must be a finite number ≥ 0 N, got {value!r}")
        if (
            isinstance(self.release_ticks, bool)
            or not isinstance(self.release_ticks, int)
            or (self.release_ticks < 1)
        ):
            raise ConfigError(
                f"router release_ticks must be an integer ≥ 1, got {self.release_ticks!r}"
            )
        for name in ("escalate_after_s", "max_signal_age_s"):
            value = getattr(self, name)
            if value is not None and not (
                isinstance(value, int | float) and math.isfinite(value) and value > 0
            ):
                raise ConfigError(
                    f"router {name} must be a positive number of seconds or None, got {value!r}"
                )
        object.__setattr__(self, "gripper_thresholds", dict(self.gripper_thresholds))

    def threshold(self, arm: str) -> float:
        """The gripper threshold of ``arm``."""
        return float(self.gripper_thresholds.get(arm, self.gripper_threshold))

    @classmethod
    def from_mapping(cls, values: Mapping[str, object]) -> RouterConfig:
        """A config from a TOML table (``[router]``); unknown keys are an error."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ConfigError(f"unknown router setting(s) {unknown}; known: {sorted(known)}")
        return cls(**values)  # type: ignore[arg-type]


__all__ = ["RouterConfig"]
