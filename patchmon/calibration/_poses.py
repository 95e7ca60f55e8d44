"""The joint configurations recorded with extrinsics images (``poses.json``).

Either a mapping ``{"img_000.png": [q1..q6, gripper], ...}`` or
``{"poses": [{"image": "img_000.png", "q": [...]}, ...]}``; ``q`` holds 6 joint angles (rad)
and optionally the gripper opening (m, ignored by the fit)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import numpy.typing as npt

from patchmon.calibration._errors import CalibrationError
from patchmon.contracts import ARM_JOINTS, JOINT_DIM


def load_poses(path: Path | str) -> dict[str, npt.NDArray[np.float64]]:
    """Image name → q (6,) or (7,). Errors name the file and the entry."""
    path = Path(path)
    try:
        raw = json.loads(path.read_text())
    except OSError as exc:
        raise CalibrationError(f"cannot read the pose file {path}: {exc}") from exc
    except json.JSONDecodeError as exc:
        raise CalibrationError(f"{path} is not valid JSON: {exc}") from exc
    if isinstance(raw, dict) and isinstance(raw.get("poses"), list):
        items = []
        for k, e in enumerate(raw["poses"]):
            if not isinstance(e, dict) or "image" not in e or "q" not in e:
                raise CalibrationError(f'{path}: poses[{k}] must be {{"image": ..., "q": [...]}}')
            items.append((str(e["image"]), e["q"]))
    elif isinstance(raw, dict):
        items = [(str(k), v) for k, v in raw.items()]
    else:
        raise CalibrationError(f'{path}: expected {{image: q}} or {{"poses": [{{"image", "q"}}]}}')
    out: dict[str, np.ndarray] = {}
    for name, q in items:
        ok = (
            isinstance(q, list)
            and len(q) in (ARM_JOINTS, JOINT_DIM)
            and all(isinstance(v, int | float) and math.isfinite(v) for v in q)
        )
        if not ok:
            raise CalibrationError(
                f"{path}: the q of {name!r} must be {ARM_JOINTS} joint angles (rad) "
                f"[+ gripper opening (m)], got {q!r}"
            )
        if name in out:
            raise CalibrationError(f"{path}: image {name!r} is listed twice")
        out[name] = np.asarray(q, dtype=np.float64)
    if not out:
        raise CalibrationError(f"{path} lists no poses")
    return out
