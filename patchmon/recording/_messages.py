"""The monitor's signals and the router's decisions as JSON: the ``/monitor/<arm>`` and
``/router/<arm>`` messages of a session recording (written by the executor, read by review)."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict
from typing import Any

import numpy as np

from patchmon.contracts import Decision, InterventionSignal, LatchStatus


def _q8(m: np.ndarray | None) -> list[int] | None:
    if m is None:
        return None
    return (
        np.clip(np.round(np.nan_to_num(np.asarray(m, np.float64)) * 255), 0, 255)
        .astype(np.uint8)
        .ravel()
        .tolist()
    )


def signal_json(s: InterventionSignal, *, maps: bool = True) -> dict[str, Any]:
    """An intervention signal as plain JSON (the ``/monitor/<arm>`` message)."""
    out: dict[str, Any] = {
        "arm": s.arm,
        "monitor": s.monitor,
        "seq": s.seq,
        "t": s.t,
        "y": bool(s.y),
        "rho": None if not math.isfinite(s.rho) else float(s.rho),
        "score": None if not math.isfinite(s.score) else float(s.score),
        "threshold": None if not math.isfinite(s.threshold) else float(s.threshold),
        "box": list(s.box) if s.box is not None else None,
        "failsafe": bool(s.failsafe),
        "reason": s.reason,
        "policy_id": s.policy_id,
        "tau_innov": None if not math.isfinite(s.tau_innov) else float(s.tau_innov),
        "overlap_fraction": float(s.overlap_fraction),
        "overlap_count": int(s.overlap_count),
        "corridor_count": int(s.corridor_count),
        "latch": asdict(s.latch) if s.latch is not None else None,
        "region": (np.flatnonzero(np.asarray(s.region)).tolist() if s.region is not None else None),
        "grid": list(np.asarray(s.region).shape) if s.region is not None else None,
    }
    if maps:
        for name in ("X", "P", "S", "R_bar"):
            out[name] = _q8(getattr(s, name))
    return out


def signal_from_json(d: Mapping[str, Any]) -> InterventionSignal:
    """The signal back from its ``/monitor/<arm>`` message (:func:`signal_json`): the maps come
    back on the 0–1 scale from their 8-bit form, the region as a boolean mask; the arm's q and
    tau are not recorded there (zeros)."""
    grid = d.get("grid")
    shape = tuple(int(x) for x in grid) if grid else None

    def grid_map(name: str) -> np.ndarray | None:
        v = d.get(name)
        if v is None or shape is None or len(v) != shape[0] * shape[1]:
            return None
        return np.asarray(v, np.float64).reshape(shape) / 255.0

    region = None
    if shape is not None and d.get("region") is not None:
        region = np.zeros(shape[0] * shape[1], bool)
        region[np.asarray(d["region"], np.int64)] = True
        region = region.reshape(shape)
    latch = d.get("latch")

    def num(key: str) -> float:
        v = d.get(key)
        return float("nan") if v is None else float(v)

    return InterventionSignal(
        arm=str(d["arm"]),
        y=bool(d["y"]),
        rho=num("rho"),
        policy_id=str(d.get("policy_id", "")),
        q=np.zeros(7),
        tau=np.zeros(7),
        region=region,
        box=tuple(float(x) for x in d["box"]) if d.get("box") is not None else None,
        failsafe=bool(d.get("failsafe", False)),
        reason=str(d.get("reason", "")),
        X=grid_map("X"),
        P=grid_map("P"),
        S=grid_map("S"),
        R_bar=grid_map("R_bar"),
        tau_innov=num("tau_innov"),
        overlap_fraction=float(d.get("overlap_fraction", 0.0)),
        overlap_count=int(d.get("overlap_count", 0)),
        corridor_count=int(d.get("corridor_count", 0)),
        score=num("score") if d.get("score") is not None else 0.0,
        seq=int(d.get("seq", -1)),
        t=num("t"),
        monitor=str(d.get("monitor", "")),
        latch=LatchStatus(**latch) if isinstance(latch, dict) else None,
        threshold=num("threshold"),
    )


def decision_json(d: Decision) -> dict[str, Any]:
    return {
        "arm": d.arm,
        "mode": d.mode,
        "skill": d.skill,
        "actor": d.actor,
        "target_box": list(d.target_box) if d.target_box is not None else None,
        "resume_policy_id": d.resume_policy_id,
        "resume_chunk_step": d.resume_chunk_step,
        "reason": d.reason,
        "extras": dict(d.extras),
    }


__all__ = ["decision_json", "signal_from_json", "signal_json"]
