"""The router's one configuration object (:class:`RouterConfig`)."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, fields

from patchmon.errors import ConfigError

from .availability import GRIPPER_THRESHOLD


@dataclass(frozen=True)
class RouterConfig:
    """Settings of PATCH-Router.

    ``gripper_threshold`` (N): ``free(r)`` needs gripper effort ≤ this (paper: 0.4);
    ``gripper_thresholds`` overrides it per arm (e.g. from ``CellConfig``'s ``holding_effort``).

    ``release_ticks``: consecutive clear monitor ticks (y = 0, not fail-safe, fresh) needed to
    release a latched intervention when the signal carries no latch of its own. A signal whose
    ``latch.n_off > 1`` already encodes its release window in ``y`` (eq. 8), so one clear tick
    releases it.

    ``escalate_after_s``: optional; a ``hold`` after a finished skill, a ``self_recovery`` or a
    ``peer_robot_int`` that has stayed in that mode this long while the monitor still reports
    ``y = 1`` escalates to ``human_int``. A timeout only escalates; it never resumes.

    ``max_signal_age_s``: optional; a signal whose ``t`` is older than this relative to the
    tick's ``now`` (or has no ``t``) is stale and holds the arm as a fail-safe.
    """

    gripper_threshold: float = GRIPPER_THRESHOLD
    gripper_thresholds: Mapping[str, float] = field(default_factory=dict)
    release_ticks: int = 3
    escalate_after_s: float | None = None
    max_signal_age_s: float | None = 0.5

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
