"""JSON encoding of frames: non-finite floats, arrays, metadata."""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from patchmon.recording._schemas import _NONFINITE_IN, _NONFINITE_OUT

# --------------------------------------------------------------------------- JSON helpers


def _float_out(x: float) -> float | str:
    return x if math.isfinite(x) else _NONFINITE_OUT[repr(x)]


def _array_out(value: Any) -> list:
    """A float array as nested lists, non-finite entries as strings."""
    arr = np.asarray(value, dtype=np.float64)
    finite = np.isfinite(arr)
    if finite.all():
        return arr.tolist()
    out = arr.astype(object)
    out[~finite] = [_NONFINITE_OUT[repr(float(v))] for v in arr[~finite]]
    return out.tolist()


def _array_in(value: Any, shape: tuple[int | None, ...], what: str) -> np.ndarray:
    """Inverse of :func:`_array_out`; ``None`` in ``shape`` matches any length."""
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim != len(shape) or any(
        n is not None and n != m for n, m in zip(shape, arr.shape, strict=True)
    ):
        raise ValueError(f"{what} has shape {arr.shape}, expected {shape}")
    return arr


def _jsonable(obj: Any, where: str) -> Any:
    """``obj`` as plain JSON values: numpy arrays and scalars, tuples, dataclasses and paths
    converted; non-finite floats as strings."""
    if obj is None or isinstance(obj, (str, bool)):
        return obj
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        return _float_out(float(obj))
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind in "fc":
            return _array_out(obj.real if obj.dtype.kind == "c" else obj)
        if obj.dtype.kind in "biu":
            return obj.tolist()
        return [_jsonable(v, where) for v in obj.tolist()]
    if isinstance(obj, Mapping):
        out = {}
        for k, v in obj.items():
            if not isinstance(k, (str, int, np.integer)):
                raise TypeError(f"{where}: dict key {k!r} is not a string")
            out[str(k)] = _jsonable(v, where)
        return out
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v, where) for v in obj]
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: _jsonable(getattr(obj, f.name), where) for f in dataclasses.fields(obj)}
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(
        f"{where}: cannot store a {type(obj).__name__} as JSON; convert it to numbers, "
        "strings, lists, dicts or numpy arrays first"
    )


def _restore(obj: Any) -> Any:
    """Inverse of :func:`_jsonable`'s non-finite encoding."""
    if isinstance(obj, str):
        return _NONFINITE_IN.get(obj, obj)
    if isinstance(obj, list):
        return [_restore(v) for v in obj]
    if isinstance(obj, dict):
        return {k: _restore(v) for k, v in obj.items()}
    return obj


def _dumps(obj: Any) -> bytes:
    return json.dumps(obj, allow_nan=False, separators=(",", ":")).encode()


def _stamp(seq: int, t: float, log_time: int) -> dict[str, Any]:
    return {
        "seq": seq,
        "t": _float_out(t),
        "timestamp": {"sec": log_time // 1_000_000_000, "nsec": log_time % 1_000_000_000},
    }


def _same(a: np.ndarray | None, b: np.ndarray | None) -> bool:
    if a is None or b is None:
        return a is None and b is None
    return a.shape == b.shape and bool(np.array_equal(a, b, equal_nan=True))
