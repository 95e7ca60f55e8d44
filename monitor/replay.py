"""Replay a recording through a monitor: per-frame scores CSV and the evidence-trace figure.

``replay(path, monitor, out_csv)`` runs the monitor causally from the recording's first frame
and writes one row per frame and arm (columns ``seq, t, arm, y, rho, …`` plus the ground
truth when the recording has it). ``evidence_trace`` draws the paper's "evidence trace":
rollout frames, patch-level external innovation, the projected corridor with the action path
and the localized trigger evidence, and ρ_t / y_t over time.
"""

from __future__ import annotations

import csv
import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from monitor.base import Monitor, signal_row
from monitor.geometry import CellGeometry
from patchmon.contracts import ARMS
from patchmon.outputs import atomic_output
from patchmon.recording import RecordingError, RecordingReader

log = logging.getLogger(__name__)


@dataclass
class ReplayResult:
    rows: list[dict]
    n_frames: int
    error: str | None = None
    snapshots: list[dict] = field(default_factory=list)


def replay(
    path: Path,
    monitor: Monitor,
    out_csv: Path | None = None,
    *,
    snapshot_every: int = 0,
    snapshot_arm: str = "right",
    progress: Callable[[int, int], None] | None = None,
    stride: int = 1,
) -> ReplayResult:
    """Run any :class:`~monitor.base.Monitor` over a recording, every ``stride``-th frame.
    ``snapshot_every`` > 0 keeps every n-th frame's image and maps (for the evidence trace).
    A recording with no intact frame is a :class:`~patchmon.recording.RecordingError`."""
    reader = RecordingReader(path)
    n_total = reader.n_frames
    geometry = getattr(monitor, "geometry", None)
    if snapshot_every and geometry is None:
        geometry = CellGeometry(reader.cell)
    monitor.reset()
    rows, snaps = [], []
    k = 0
    for k, rf in enumerate(reader.frames()):
        if k % stride:
            continue
        f = rf.frame
        sigs = monitor.step(f)
        for arm in ARMS:
            row = signal_row(f.seq, f.t, sigs[arm])
            if rf.truth is not None:
                at = rf.truth.arms[arm]
                row.update(
                    gt_class=at.event_class or "",
                    gt_present=int(at.event_present),
                    gt_in_corridor=int(at.in_corridor),
                    gt_phase=at.phase,
                )
            rows.append(row)
        if snapshot_every and k % snapshot_every == 0:
            s = sigs[snapshot_arm]
            snaps.append(
                {
                    "seq": f.seq,
                    "t": f.t,
                    "top": f.top,
                    "e": s.e,
                    "X": s.X,
                    "P": s.P,
                    "R_bar": s.R_bar,
                    "region": s.region,
                    "y": s.y,
                    "rho": s.rho,
                    "path": _tcp_uv(geometry, snapshot_arm, f),
                }
            )
        if progress:
            progress(k + 1, n_total)
    err = str(reader.error) if reader.error is not None else None
    if not rows:
        raise RecordingError(f"{path} has no intact frame to replay" + (f" ({err})" if err else ""))
    if out_csv is not None:
        write_csv(rows, out_csv)
    return ReplayResult(rows, k + 1 if n_total else 0, err, snaps)


def _tcp_uv(geometry: CellGeometry, arm: str, frame) -> np.ndarray | None:
    try:
        pol, st = frame.policy[arm], frame.arms[arm]
        if not st.finite():
            return None
        path = geometry.kins[arm].tcp_path(pol.remaining[::3])
        uv, _ = geometry.top.project(path)
        return uv
    except Exception:  # a drawing aid only
        return None


def write_csv(rows: list[dict], out: Path) -> None:
    """The rows as a CSV (columns in first-seen order), written atomically."""
    keys: list[str] = []
    for r in rows:
        for k in r:
            if k not in keys:
                keys.append(k)
    with atomic_output(Path(out)) as tmp, tmp.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)


def _overlay(ax, patch_map, extent, cmap: str, alpha: float) -> None:
    """A patch map (h, w) in [0, 1] over the image, one flat cell per patch."""
    if patch_map is not None:
        ax.imshow(
            patch_map,
            extent=extent,
            cmap=cmap,
            vmin=0,
            vmax=1,
            alpha=alpha,
            interpolation="nearest",
        )


def evidence_trace(
    result: ReplayResult, out_png: Path, *, arm: str = "right", n_cols: int = 6, title: str = ""
) -> Path:
    """The evidence-trace figure: frames; external innovation X; corridor + path + K; ρ/y."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    snaps = result.snapshots
    if not snaps:
        raise ValueError("no snapshots to draw: replay with snapshot_every > 0")
    pick = np.linspace(0, len(snaps) - 1, min(n_cols, len(snaps))).round().astype(int)
    cols = len(pick)
    fig = plt.figure(figsize=(2.6 * cols, 8.4))
    gs = fig.add_gridspec(4, cols, height_ratios=[1, 1, 1, 1.1])
    for c, i in enumerate(pick):
        s = snaps[i]
        img = s["top"]
        h, w = img.shape[:2]
        ext = (0, w, h, 0)
        ax = fig.add_subplot(gs[0, c])
        ax.imshow(img)
        ax.set_title(
            f"t={s['t']:.1f}s" + ("  TRIGGER" if s["y"] else ""),
            fontsize=8,
            color="red" if s["y"] else "black",
        )
        ax.axis("off")
        ax = fig.add_subplot(gs[1, c])
        ax.imshow(img, alpha=0.45)
        _overlay(ax, s["X"], ext, "magma", 0.75)
        ax.axis("off")
        ax = fig.add_subplot(gs[2, c])
        ax.imshow(img, alpha=0.45)
        _overlay(ax, s["P"], ext, "Blues", 0.45)
        if s["region"] is not None and np.any(s["region"]):
            _overlay(ax, np.ma.masked_where(~s["region"], s["R_bar"]), ext, "autumn", 0.8)
        if s["path"] is not None:
            uv = s["path"]
            ok = np.isfinite(uv).all(axis=1)
            ax.plot(uv[ok, 0], uv[ok, 1], "-", color="cyan", lw=1.2)
        ax.set_xlim(0, w)
        ax.set_ylim(h, 0)
        ax.axis("off")
    fig.text(0.005, 0.80, "frames", rotation=90, fontsize=9)
    fig.text(0.005, 0.58, "external innovation X", rotation=90, fontsize=9)
    fig.text(0.005, 0.36, "corridor P, path, K", rotation=90, fontsize=9)
    ax = fig.add_subplot(gs[3, :])
    rows = [r for r in result.rows if r["arm"] == arm]
    t = np.array([r["t"] for r in rows])
    rho = np.array([r["rho"] for r in rows], dtype=float)
    y = np.array([r["y"] for r in rows])
    ax.plot(t, rho, label="ρ_t (corridor evidence)", color="tab:blue")
    ax.fill_between(
        t,
        0,
        y * max(1e-3, np.nanmax(rho) if np.isfinite(rho).any() else 1),
        color="red",
        alpha=0.15,
        step="mid",
        label="y_t (latched trigger)",
    )
    if rows and "gt_in_corridor" in rows[0]:
        g = np.array([r["gt_in_corridor"] for r in rows])
        p = np.array([r["gt_present"] for r in rows])
        ax.plot(t, p * -0.05, "|", color="gray", label="obstacle present (truth)")
        ax.plot(t, g * -0.1, "|", color="black", label="in corridor (truth)")
    ax.set_xlabel("t (s)")
    ax.set_title(f"arm {arm}", fontsize=9)
    ax.legend(fontsize=7, loc="upper left")
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout(rect=(0.015, 0, 1, 0.97))
    out_png = Path(out_png)
    try:
        with atomic_output(out_png) as tmp:
            fig.savefig(tmp, dpi=90, format="png")
    finally:
        plt.close(fig)
    return out_png
