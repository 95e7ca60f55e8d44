"""``patchmon bench calibration``: how accurately :mod:`patchmon.calibration` recovers a camera
and the arms' base poses from images whose truth is known.

The images are rendered by the simulated cell (:mod:`drivers.sim.calibration_views`):

- pinhole intrinsics of the top camera, from a 9×6 chessboard and from a 7×5 ChArUco board at
  ``views`` known poses (plus one image without a board, which must be skipped);
- fisheye intrinsics (640×480, 120°, the sim wrist distortion) from the chessboard, each image
  a wide pinhole render remapped through the fisheye model;
- each arm's base pose from a 5×4 ChArUco board on its gripper at ``views`` joint
  configurations seen by the (true) top camera, once with the exact mount and once from a
  rough mount (1.4 cm, 5.4° off) with ``refine_mount``.

Figures, per intrinsics fit: the signed relative error of fx, fy, cx, cy (%), the RMS and the
worst per-image reprojection error (px), the worst angle between the rays the true and the
fitted model give a seen corner (deg), and the images used / skipped. Per base fit: the base's
position (mm) and rotation (deg) error, the RMS reprojection (px), the RMS board-pose mismatch
(mm, deg; PnP vs forward kinematics), the mount's error after the fit, and the images used /
skipped. :func:`run` returns them as one JSON-able dict; :func:`tables` draws them.
"""

from __future__ import annotations

import datetime as dt
import time
from collections.abc import Callable
from typing import Any

import numpy as np
from rich import box
from rich.table import Table

from backend.bench.sim import machine
from drivers.sim.calibration_views import (
    ROUGH_MOUNT_OFFSET,
    SIM_CHARUCO,
    SIM_CHESSBOARD,
    SIM_GRIPPER_BOARD,
    BoardViews,
    GripperViews,
    fisheye_views,
    gripper_views,
    pose_error,
    rough_mount,
    top_camera_views,
)
from patchmon.calibration import Board, calibrate_arm_base, calibrate_intrinsics, detect_all
from patchmon.camera import FISHEYE, PINHOLE, Camera, Intrinsics
from patchmon.cell import CellConfig, load_cell
from patchmon.contracts import ARMS
from patchmon.kinematics import PiperKinematics

DEFAULT_VIEWS = 16
"""Board views per fit (the tests use 12)."""
INTRINSIC_KEYS = ("fx", "fy", "cx", "cy")

Progress = Callable[[str, int, int], None]
"""``progress(stage, k, n)``: k of the stage's n views rendered."""


def _board_name(board: Board) -> str:
    mm = f"{board.square * 1e3:g} mm"
    if board.kind == "charuco":
        mm += f", {board.marker * 1e3:g} mm markers"
    return f"{board.kind} {board.cols}x{board.rows}, {mm}"


def _ray_err_deg(true: Intrinsics, got: Intrinsics, pixels: np.ndarray) -> float:
    """The worst angle (deg) between the rays ``true`` and ``got`` give the same pixels (N, 2)."""
    a, b = (np.c_[Camera(i, np.eye(4)).rays(pixels), np.ones(len(pixels))] for i in (true, got))
    cos = np.sum(a * b, axis=1) / np.linalg.norm(a, axis=1) / np.linalg.norm(b, axis=1)
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))).max())


def intrinsics_figures(views: BoardViews, model: str) -> dict[str, Any]:
    """Calibrate ``model`` on ``views`` and compare with the true intrinsics."""
    t0 = time.perf_counter()
    found, skipped, size = detect_all(views.gray(), views.board)
    res = calibrate_intrinsics(found, size, model, skipped=skipped)
    true, got = views.intrinsics, res.intrinsics
    seen = np.concatenate([found[n].image_points for n in res.per_image_px])
    return {
        "board": _board_name(views.board),
        "model": model,
        "image_size": [true.width, true.height],
        "images": len(views.names),
        "used": len(res.per_image_px),
        "skipped": res.skipped,
        "true": {k: getattr(true, k) for k in INTRINSIC_KEYS} | {"dist": list(true.dist)},
        "fitted": {k: getattr(got, k) for k in INTRINSIC_KEYS} | {"dist": list(got.dist)},
        "rel_err_pct": {
            k: 100.0 * (getattr(got, k) / getattr(true, k) - 1.0) for k in INTRINSIC_KEYS
        },
        "rms_px": res.rms_px,
        "max_image_px": max(res.per_image_px.values()),
        "ray_err_deg_max": _ray_err_deg(true, got, seen),
        "fit_s": time.perf_counter() - t0,
    }


def extrinsics_figures(
    cell: CellConfig, views: GripperViews, *, refine_mount: bool
) -> dict[str, Any]:
    """Fit ``views.arm``'s base from ``views`` (exact mount, or a rough one + ``refine_mount``)
    with the cell's true top camera, and compare with the true base and mount."""
    t0 = time.perf_counter()
    found, skipped, _ = detect_all(views.gray(), views.board)
    start = rough_mount(views.mount) if refine_mount else views.mount
    res = calibrate_arm_base(
        {n: (d, views.qs[n]) for n, d in found.items()},
        cell.top_camera(),
        views.board,
        start,
        kinematics=PiperKinematics(np.eye(4), cell.arms[views.arm].urdf),
        frame=views.frame,
        refine_mount=refine_mount,
        skipped=skipped,
    )
    base_mm, base_deg = pose_error(views.base, res.base)
    start_mm, start_deg = pose_error(views.mount, start)
    mount_mm, mount_deg = pose_error(views.mount, res.mount)
    return {
        "arm": views.arm,
        "board": _board_name(views.board),
        "mount": "rough + refine_mount" if refine_mount else "exact",
        "images": len(views.names),
        "used": len(res.per_image_px),
        "skipped": res.skipped,
        "base_err_mm": base_mm,
        "base_err_deg": base_deg,
        "rms_px": res.rms_px,
        "max_image_px": max(res.per_image_px.values()),
        "rms_mm": res.rms_mm,
        "rms_deg": res.rms_deg,
        "mount_start_err_mm": start_mm,
        "mount_start_err_deg": start_deg,
        "mount_err_mm": mount_mm,
        "mount_err_deg": mount_deg,
        "fit_s": time.perf_counter() - t0,
    }


def run(
    views: int = DEFAULT_VIEWS,
    *,
    cell: CellConfig | None = None,
    progress: Progress | None = None,
) -> dict[str, Any]:
    """Render every view set (``views`` board poses each), run every fit, return the figures
    (see the module docstring)."""
    if views < 6:
        raise ValueError(f"views must be at least 6 (a fisheye fit needs 6 images), got {views}")
    cell = cell or load_cell()
    t0 = time.perf_counter()

    def stage(name: str) -> Callable[[int, int], None] | None:
        return (lambda k, n: progress(name, k, n)) if progress else None

    intr: dict[str, Any] = {}
    for key, board in (("chessboard", SIM_CHESSBOARD), ("charuco", SIM_CHARUCO)):
        v = top_camera_views(cell, board, views, progress=stage(f"top camera, {key}"))
        intr[key] = intrinsics_figures(v, PINHOLE)
    v = fisheye_views(cell, SIM_CHESSBOARD, views, progress=stage("fisheye, chessboard"))
    intr["fisheye"] = intrinsics_figures(v, FISHEYE)
    extr: dict[str, Any] = {}
    for arm in ARMS:
        g = gripper_views(cell, arm, views, board=SIM_GRIPPER_BOARD, progress=stage(f"{arm} arm"))
        extr[arm] = {
            "exact_mount": extrinsics_figures(cell, g, refine_mount=False),
            "refined_mount": extrinsics_figures(cell, g, refine_mount=True),
        }
    rough_mm, rough_deg = pose_error(np.eye(4), ROUGH_MOUNT_OFFSET)
    return {
        "command": f"patchmon bench calibration --views {views}",
        "date": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        "machine": machine(),
        "views": views,
        "rough_mount_offset": {"mm": rough_mm, "deg": rough_deg},
        "intrinsics": intr,
        "extrinsics": extr,
        "wall_s": time.perf_counter() - t0,
    }


def _used(r: dict[str, Any]) -> str:
    return f"{r['used']}/{r['images']}"


FIT_NAMES = {"chessboard": "pinhole, chess", "charuco": "pinhole, ChArUco", "fisheye": "fisheye"}


def tables(res: dict[str, Any]) -> list[Table]:
    """The figures of :func:`run` as two rich tables (intrinsics, arm bases)."""
    intr = res["intrinsics"]
    ti = Table(
        box=box.SIMPLE_HEAD,
        title=f"intrinsics, {res['views']} board views + 1 without",
        caption="; ".join(f"{FIT_NAMES[k]}: {r['board']}" for k, r in intr.items())
        + ". %: fitted / true - 1; ray °: the worst angle between the true and the fitted "
        "model's rays of a seen corner",
    )
    ti.add_column("fit", no_wrap=True)
    for col in ("used", *(f"{k} %" for k in INTRINSIC_KEYS), "rms px", "ray °"):
        ti.add_column(col, justify="right", min_width=5)
    for key, r in intr.items():
        ti.add_row(
            FIT_NAMES[key],
            _used(r),
            *(f"{r['rel_err_pct'][k]:+.3f}" for k in INTRINSIC_KEYS),
            f"{r['rms_px']:.3f}",
            f"{r['ray_err_deg_max']:.3f}",
        )
    rough = res["rough_mount_offset"]
    te = Table(
        box=box.SIMPLE_HEAD,
        title=f"arm bases, {res['views']} gripper poses each, true top camera",
        caption=f"board: {SIM_GRIPPER_BOARD.cols}x{SIM_GRIPPER_BOARD.rows} charuco on the tcp; "
        f"rough: the mount given {rough['mm']:.1f} mm, {rough['deg']:.1f}° off, refined; "
        "rms mm: board pose, PnP vs FK; mnt: the mount's error after the fit",
    )
    te.add_column("arm", no_wrap=True)
    te.add_column("mount", no_wrap=True)
    for col in ("used", "base mm", "base °", "rms px", "rms mm"):
        te.add_column(col, justify="right", min_width=5)
    te.add_column("mnt mm", justify="right", min_width=5)
    te.add_column("mnt °", justify="right", min_width=5)
    for arm, fits in res["extrinsics"].items():
        for r in fits.values():
            exact = r["mount"] == "exact"
            te.add_row(
                arm,
                "exact" if exact else "rough",
                _used(r),
                f"{r['base_err_mm']:.2f}",
                f"{r['base_err_deg']:.3f}",
                f"{r['rms_px']:.3f}",
                f"{r['rms_mm']:.2f}",
                "–" if exact else f"{r['mount_err_mm']:.2f}",
                "–" if exact else f"{r['mount_err_deg']:.3f}",
            )
    return [ti, te]


__all__ = ["DEFAULT_VIEWS", "extrinsics_figures", "intrinsics_figures", "run", "tables"]
