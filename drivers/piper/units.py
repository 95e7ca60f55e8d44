"""Piper SDK integers ↔ patchmon's SI units (pure functions, no bus).

The AgileX protocol (``piper_sdk`` 0.6, CAN IDs 0x2A5–0x2A8, 0x251–0x256, 0x155–0x159) carries:

- joint angles as int32 in **0.001°** (feedback 0x2A5–0x2A7 and targets 0x155–0x157);
- the gripper stroke as int32 in **0.001 mm** (feedback 0x2A8, target 0x159). The stroke is the
  distance between the two fingers, 0–70 mm on the stock gripper; patchmon's gripper value is
  the same quantity in metres (the opening, 0 closed … 0.07 open; the simulator's finger gap,
  each URDF finger joint taking half). So ``opening_m = stroke_raw * 1e-6``;
- joint efforts as **0.001 N·m**: the SDK computes them from the motor current of the
  high-speed frames 0x251–0x256 (0.001 A) with fixed per-joint coefficients (1.18125 for
  joints 1–3, 0.95844 for joints 4–6). How well that matches the real torque depends on the
  firmware and the motors, so patchmon multiplies by a configured ``effort_factor``;
- the gripper effort as int16 in **0.001 N·m** (the SDK's unit; the gripper is a linear
  actuator, so what it reports is a firmware-scaled force). patchmon reports newtons as
  ``raw * 1e-3 * gripper_effort_factor``; calibrate the factor (and the cell's
  ``holding_effort``) on the real gripper.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

MILLIDEG_PER_RAD = 180_000.0 / math.pi
"""0.001° per radian."""
MICROMETRES_PER_M = 1_000_000.0
"""The SDK's gripper unit (0.001 mm) per metre."""
MILLI = 1e-3
"""The SDK's effort unit (0.001 N·m) in N·m."""


def rad_to_raw(q: npt.ArrayLike) -> list[int]:
    """Joint angles (rad) → SDK integers (0.001°), rounded to the nearest count."""
    return [int(round(float(v) * MILLIDEG_PER_RAD)) for v in np.ravel(q)]


def raw_to_rad(raw: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """SDK joint integers (0.001°) → radians."""
    return np.asarray(raw, dtype=np.float64) / MILLIDEG_PER_RAD


def opening_to_raw(opening_m: float) -> int:
    """Gripper opening (m, between the fingers) → SDK stroke (0.001 mm)."""
    return int(round(float(opening_m) * MICROMETRES_PER_M))


def raw_to_opening(raw: int) -> float:
    """SDK gripper stroke (0.001 mm) → opening between the fingers (m)."""
    return float(raw) / MICROMETRES_PER_M


def raw_to_effort(raw: npt.ArrayLike, factor: float = 1.0) -> npt.NDArray[np.float64]:
    """SDK joint efforts (0.001 N·m, the SDK's current × coefficient) → N·m × ``factor``."""
    return np.asarray(raw, dtype=np.float64) * MILLI * float(factor)


def raw_to_gripper_force(raw: float, factor: float = 1.0) -> float:
    """SDK gripper effort (0.001 units) → newtons, scaled by ``factor`` (calibrated)."""
    return float(raw) * MILLI * float(factor)


def force_to_gripper_raw(nm: float) -> int:
    """The gripper's commanded effort (the SDK's 0–5 N·m) → 0.001 units, clamped to 0–5000."""
    return int(min(5000, max(0, round(float(nm) * 1000.0))))


__all__ = [
    "MICROMETRES_PER_M",
    "MILLI",
    "MILLIDEG_PER_RAD",
    "force_to_gripper_raw",
    "opening_to_raw",
    "rad_to_raw",
    "raw_to_effort",
    "raw_to_gripper_force",
    "raw_to_opening",
]
