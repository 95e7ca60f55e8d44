"""Review of a recorded session: its timeline and its frames with the monitor's overlays.

Both read the session's MCAP recording (never the database): ``/monitor/<arm>`` gives ρ, y,
the threshold and the maps of every monitor tick, ``/router/<arm>`` the mode and the events of
every control tick, and the simulator's ground truth rides beside each frame.

A recording is read once per call, streaming, with no image decoded for the timeline; a frame
request decodes two images (the first frame and the one asked for). Both stop cleanly at
damage: what was intact before it is served, and ``damaged`` says so.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from patchmon.contracts import ARMS, InterventionSignal
from patchmon.overlay import compose_top, encode_jpeg
from patchmon.recording import RecordingError, RecordingReader, location, signal_from_json

LAYERS = ("P", "X", "K")
"""The overlay layers a review frame may ask for, in the order errors list them."""


def _num(x) -> float | None:
    return float(x) if x is not None and math.isfinite(float(x)) else None


def _ref(path: Path | str) -> Path | str:
    """A local recording as a :class:`Path`; a URL as it is (read through fsspec)."""
    return location.locate(path).ref_value()


def _key(path: Path | str) -> tuple[Path | str, int, int | str]:
    if isinstance(path, str):
        meta = location.info(path)
        return (path, int(meta["size"]), str(meta.get("ETag") or meta.get("mtime") or ""))
    st = path.stat()
    return (path, st.st_size, st.st_mtime_ns)


def timeline(path: Path | str) -> dict[str, Any]:
    """The session's timeline (docs/dashboard.md ``GET /api/sessions/{id}/timeline``); a URL is
    read through fsspec (a caller that reads one often passes its local copy)."""
    path = _ref(path)
    try:
        return _timeline(_key(path))
    except FileNotFoundError:
        raise RecordingError(path, "the recording is missing") from None


@lru_cache(maxsize=8)
def _timeline(key: tuple[Path | str, int, int | str]) -> dict[str, Any]:
    reader = RecordingReader(key[0])
    rho: dict[str, list] = {a: [] for a in ARMS}
    ys: dict[str, list] = {a: [] for a in ARMS}
    modes: dict[str, list] = {a: [] for a in ARMS}
    truth: dict[str, list] = {a: [] for a in ARMS}
    threshold: dict[str, float | None] = dict.fromkeys(ARMS)
    events: list[dict[str, Any]] = []
    t0 = t1 = None
    last_mode: dict[str, str | None] = dict.fromkeys(ARMS)
    last_truth: dict[str, tuple | None] = dict.fromkeys(ARMS)
    n = 0
    for rf in reader.frames(images=False):
        t = float(rf.frame.t)
        n += 1
        t0 = t if t0 is None else t0
        t1 = t
        for arm in ARMS:
            sig = rf.extras.get(f"/monitor/{arm}")
            if sig is not None:
                rho[arm].append([t, _num(sig.get("rho"))])
                ys[arm].append([t, bool(sig.get("y"))])
                if sig.get("threshold") is not None:
                    threshold[arm] = _num(sig["threshold"])
            rout = rf.extras.get(f"/router/{arm}")
            if rout is not None:
                mode = rout.get("decision", {}).get("mode")
                if mode != last_mode[arm]:
                    modes[arm].append([t, mode])
                    last_mode[arm] = mode
                for e in rout.get("events", []):
                    events.append({"t": e.get("t", t), "arm": arm, "kind": _kind(e), **e})
                for f in rout.get("faults", []):
                    if f.get("arm") in (arm, None) and not (
                        f.get("arm") is None and arm != ARMS[0]
                    ):
                        events.append({"t": t, "arm": f.get("arm"), "kind": "fault", **f})
            if rf.truth is not None and arm in rf.truth.arms:
                a = rf.truth.arms[arm]
                cur = (bool(a.event_present), bool(a.in_corridor))
                if cur != last_truth[arm]:
                    truth[arm].append([t, *cur])
                    last_truth[arm] = cur
    meta = reader.meta
    return {
        "t0": t0 or 0.0,
        "t1": t1 or 0.0,
        "n_frames": n,
        "rate_hz": float(reader.cell.rate_hz),
        "threshold": threshold,
        "rho": rho,
        "y": ys,
        "modes": modes,
        "truth": truth if any(truth.values()) else {},
        "events": sorted(events, key=lambda e: e["t"]),
        "episode": meta.get("episode", {}),
        "monitor": meta.get("monitor"),
        "damaged": str(reader.error) if reader.error is not None else None,
    }


def _kind(e: dict[str, Any]) -> str:
    if e.get("from_mode") == "run" and e.get("to_mode") != "run":
        return "failsafe" if e.get("failsafe") else "trigger"
    if e.get("to_mode") == "run":
        return "resume"
    return "decision"


def frame_at(path: Path | str, t: float) -> tuple[np.ndarray, dict[str, InterventionSignal], float]:
    """The recorded top image nearest ``t`` (s), each arm's newest monitor signal at or before
    it, and the frame's own time."""
    image, signals, t_frame, _ = _frame(_ref(path), t)
    return image, signals, t_frame


def _frame(
    path: Path | str, t: float
) -> tuple[np.ndarray, dict[str, InterventionSignal], float, RecordingReader]:
    if not math.isfinite(t):
        raise ValueError(f"t must be a finite time in seconds, got {t}")
    reader = RecordingReader(path)
    rate = float(reader.cell.rate_hz)
    n = reader.n_frames
    if n == 0:
        raise RecordingError(path, "the recording holds no frame")
    k = int(min(max(round(t * rate), 0), n - 1))
    signals: dict[str, InterventionSignal] = {}
    image = None
    t_frame = 0.0
    for i, rf in enumerate(reader.frames(every=max(k, 1))):
        # every=k yields frame 0, then frame k (the signals come from the light pass below)
        if (k == 0 and i == 0) or (k > 0 and i == 1):
            image = rf.frame.top
            t_frame = float(rf.frame.t)
            break
    if image is None:
        raise RecordingError(path, f"frame {k} could not be read ({reader.error})")
    for j, rf in enumerate(reader.frames(images=False)):
        for arm in ARMS:
            sig = rf.extras.get(f"/monitor/{arm}")
            if sig is not None:
                signals[arm] = signal_from_json(sig)
        if j >= k:
            break
    return image, signals, t_frame, reader


def frame_jpeg(
    path: Path | str, t: float, layers: Iterable[str] = LAYERS, *, quality: int = 80
) -> bytes:
    """The top view at ``t`` with the chosen overlays (``P`` corridor, ``X`` external
    innovation, ``K`` evidence region), as JPEG bytes."""
    chosen = _chosen(layers)
    image, signals, _ = frame_at(path, t)
    return encode_jpeg(compose_top(image, signals, chosen), quality)


def frame_view(
    path: Path | str, t: float, layers: Iterable[str] = LAYERS, *, quality: int = 80
) -> tuple[bytes, dict[str, Any]]:
    """:func:`frame_jpeg` and what the page shows beside it: ``t`` (the frame's own session
    time, s), ``wall`` (its wall-clock time, s since 1970, from the recording's start), the
    image's ``width`` / ``height`` (px) and ``evidence``: per arm with an evidence box at that
    time, ``{"box": [x0, y0, x1, y1] (px), "y": triggered}``."""
    chosen = _chosen(layers)
    image, signals, t_frame, reader = _frame(_ref(path), t)
    evidence = {
        arm: {"box": [float(v) for v in s.box], "y": bool(s.y)}
        for arm, s in signals.items()
        if s.box is not None and all(math.isfinite(float(v)) for v in s.box)
    }
    meta = {
        "t": t_frame,
        "wall": reader.start_time_ns / 1e9 + t_frame,
        "width": int(image.shape[1]),
        "height": int(image.shape[0]),
        "evidence": evidence,
    }
    return encode_jpeg(compose_top(image, signals, chosen), quality), meta


def _chosen(layers: Iterable[str]) -> set[str]:
    chosen = {x.strip() for x in layers if x and x.strip()}
    unknown = chosen - set(LAYERS)
    if unknown:
        raise ValueError(f"unknown layers {sorted(unknown)}; choose from {', '.join(LAYERS)}")
    return chosen


__all__ = ["LAYERS", "frame_at", "frame_jpeg", "frame_view", "timeline"]
