"""Robot-geometry maps on the latent patch grid: the corridor P_t (eq. 5), the self-motion
support S_t (eq. 4) and the workspace ROI V.

FK is :class:`patchmon.kinematics.PiperKinematics` and projection :class:`patchmon.camera.Camera`
(DESIGN.md: one implementation); nothing here re-implements them. Patch ``(i, j)`` of an
``h × w`` grid covers the image's rows ``i·H/h … (i+1)·H/h`` and columns ``j·W/w … (j+1)·W/w``
(the encoder sees the whole image resized). Shapes are drawn with OpenCV at 1/16 raster-pixel
precision on a raster of ``ky × kx`` pixels per patch (about ``raster_px`` on its shorter side)
and block-averaged into the patches: a soft coverage in [0, 1], right to a few per cent and
well inside the maps' time budgets (P < 2 ms, S < 3 ms). Pixel ``(u, v)`` has its origin at the
centre of the top-left pixel (the camera module's convention).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from patchmon.camera import Camera
from patchmon.cell import Workspace
from patchmon.contracts import ARM_JOINTS, ARMS, JOINT_DIM
from patchmon.kinematics import KinematicsError, PiperKinematics
from patchmon.settings import DEFAULTS

FloatArray = npt.NDArray[np.float64]
Map32 = npt.NDArray[np.float32]

_SHIFT = 4
_ONE = 1 << _SHIFT
_MAX_COORD = 1e5
"""Raster coordinates beyond this are not drawn (a point next to the camera plane)."""
_ERODE = 0.5
"""Raster pixels every filled shape is shrunk by: OpenCV fills boundary pixels inclusively."""
_DISC_SIDES = 16
_DISC = np.stack(
    [
        np.cos(np.arange(_DISC_SIDES) * 2 * np.pi / _DISC_SIDES),
        np.sin(np.arange(_DISC_SIDES) * 2 * np.pi / _DISC_SIDES),
    ],
    1,
) * math.sqrt(2 * math.pi / (_DISC_SIDES * math.sin(2 * math.pi / _DISC_SIDES)))
"""Unit disc as an equal-area regular polygon (vertices, (16, 2))."""

_STILL_RAD = 0.01
_STILL_OPENING = 0.002
"""A future configuration within this of the last one drawn (rad / m of opening) is skipped."""
_SWEEP_STEP_PX = 3.0
"""Image distance (px) the TCP moves between two drawn positions of the gripper sweep."""

HAND_LINKS = ("link6", "link7", "link8")
"""The gripper (housing and fingers): the part of the arm swept along the TCP path in S_t."""


# --------------------------------------------------------------------------- the patch grid


@dataclass(frozen=True)
class PatchGrid:
    """Image pixels of one camera → the ``h × w`` latent patch grid.

    ``width``/``height``: the camera image (px). ``raster_px``: raster pixels along the shorter
    side of a patch (drawing resolution; 6 gives a 1/5-scale raster for 640×480 on 16×16).
    """

    width: int
    height: int
    h: int = 16
    w: int = 16
    raster_px: int = 6

    def __post_init__(self) -> None:
        if min(self.width, self.height, self.h, self.w, self.raster_px) < 1:
            raise ValueError(f"PatchGrid sizes must be positive, got {self}")
        pw, ph = self.patch_size
        s = self.raster_px / min(pw, ph)
        object.__setattr__(self, "_kx", max(1, round(pw * s)))
        object.__setattr__(self, "_ky", max(1, round(ph * s)))

    @classmethod
    def for_camera(cls, camera: Camera, h: int = 16, w: int = 16, raster_px: int = 6) -> PatchGrid:
        return cls(camera.width, camera.height, h, w, raster_px)

    # ---------------------------------------------------------------- geometry
    @property
    def shape(self) -> tuple[int, int]:
        return (self.h, self.w)

    @property
    def patch_size(self) -> tuple[float, float]:
        """``(pw, ph)``: one patch's width and height in image pixels."""
        return self.width / self.w, self.height / self.h

    @property
    def raster_shape(self) -> tuple[int, int]:
        return (self.h * self._ky, self.w * self._kx)

    @property
    def raster_scale(self) -> tuple[float, float]:
        """``(sx, sy)``: raster pixels per image pixel along x and y."""
        pw, ph = self.patch_size
        return self._kx / pw, self._ky / ph

    def patch_of(self, uv: npt.ArrayLike) -> npt.NDArray[np.int64]:
        """Patch index ``(i, j)`` (row, column) of image points ``uv`` (N, 2); ``-1`` where
        the point is not finite or lies outside the image."""
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        pw, ph = self.patch_size
        out = np.full((len(uv), 2), -1, dtype=np.int64)
        ok = np.isfinite(uv).all(axis=1)
        i = np.floor((uv[ok, 1] + 0.5) / ph)
        j = np.floor((uv[ok, 0] + 0.5) / pw)
        inside = (i >= 0) & (i < self.h) & (j >= 0) & (j < self.w)
        idx = np.flatnonzero(ok)[inside]
        out[idx, 0], out[idx, 1] = i[inside], j[inside]
        return out

    def box(self, region: npt.ArrayLike) -> tuple[float, float, float, float] | None:
        """Image box ``(x0, y0, x1, y1)`` (pixel-centre coordinates, the outer edges of the
        patches) of a boolean patch mask, or None if the mask is empty."""
        region = np.asarray(region, dtype=bool)
        if region.shape != self.shape:
            raise ValueError(f"region must be {self.shape}, got {region.shape}")
        rows, cols = np.nonzero(region)
        if len(rows) == 0:
            return None
        pw, ph = self.patch_size
        return (
            cols.min() * pw - 0.5,
            rows.min() * ph - 0.5,
            (cols.max() + 1) * pw - 0.5,
            (rows.max() + 1) * ph - 0.5,
        )

    # ---------------------------------------------------------------- rasters
    def new_raster(self) -> npt.NDArray[np.uint8]:
        return np.zeros(self.raster_shape, dtype=np.uint8)

    def to_raster(self, uv: npt.ArrayLike) -> FloatArray:
        """Image pixel coordinates (N, 2) → raster pixel coordinates (pixel-centre origin)."""
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        sx, sy = self.raster_scale
        return np.column_stack([(uv[:, 0] + 0.5) * sx - 0.5, (uv[:, 1] + 0.5) * sy - 0.5])

    def pool(self, raster: np.ndarray) -> FloatArray:
        """Area-average a raster (values in [0, 1]) into the patches: ``(h, w)`` coverage."""
        if raster.shape != self.raster_shape:
            raise ValueError(f"raster must be {self.raster_shape}, got {raster.shape}")
        return raster.reshape(self.h, self._ky, self.w, self._kx).mean(axis=(1, 3))

    def pool_any(self, raster: np.ndarray) -> npt.NDArray[np.bool_]:
        """Patches that contain any drawn raster pixel."""
        if raster.shape != self.raster_shape:
            raise ValueError(f"raster must be {self.raster_shape}, got {raster.shape}")
        return raster.reshape(self.h, self._ky, self.w, self._kx).max(axis=(1, 3)) > 0

    def _fixed(self, uv: npt.ArrayLike) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.bool_]]:
        """Raster coordinates of image points in OpenCV fixed point, and which are drawable."""
        xy = self.to_raster(uv)
        ok = np.isfinite(xy).all(axis=1) & (np.abs(xy) < _MAX_COORD).all(axis=1)
        fixed = np.zeros(xy.shape, dtype=np.int64)
        fixed[ok] = np.round(xy[ok] * _ONE).astype(np.int64)
        return fixed, ok

    def draw_discs(
        self, raster: np.ndarray, uv: npt.ArrayLike, radius_px: npt.ArrayLike, *, join: bool
    ) -> None:
        """Draw discs of ``radius_px`` (image px, scalar or (N,)) at image points ``uv`` (N, 2)
        into ``raster`` (value 1); with ``join`` consecutive points are also joined by a
        tapered band between their discs (a continuous sweep). Non-finite points (and
        non-finite radii) break the chain and are skipped.

        Discs are equal-area 16-gons and bands are quadrilaterals, filled with
        ``cv2.fillConvexPoly`` at 1/16 raster pixel precision; every shape is eroded by half a
        raster pixel first because OpenCV fills boundary pixels inclusively. The drawn area
        then matches the exact area to a few per cent for radii of 3+ raster pixels (OpenCV's
        own circles and thick lines quantise the radius to whole pixels and overshoot)."""
        xy = self.to_raster(uv)
        n = len(xy)
        sx, sy = self.raster_scale
        r = np.broadcast_to(np.asarray(radius_px, dtype=np.float64), (n,)) * math.sqrt(sx * sy)
        ok = np.isfinite(xy).all(axis=1) & (np.abs(xy) < _MAX_COORD).all(axis=1)
        ok &= np.isfinite(r) & (r >= 0)
        r = np.where(ok, np.maximum(r - _ERODE, 0.0), 0.0)
        # only discs that touch the raster
        rh, rw = self.raster_shape
        seen = ok & (xy[:, 0] > -r - 1) & (xy[:, 0] < rw + r) & (xy[:, 1] > -r - 1)
        seen &= xy[:, 1] < rh + r
        polys = np.round((xy[seen, None, :] + r[seen, None, None] * _DISC) * _ONE)
        for poly in polys.astype(np.int32):
            cv2.fillConvexPoly(raster, poly, 1, cv2.LINE_8, _SHIFT)
        if not join or n < 2:
            return
        pair = np.flatnonzero(ok[:-1] & ok[1:])
        a, b = xy[pair], xy[pair + 1]
        d = b - a
        length = np.linalg.norm(d, axis=1)
        keep = length > 1e-9
        a, b, d, length, pair = a[keep], b[keep], d[keep], length[keep], pair[keep]
        normal = np.column_stack([-d[:, 1], d[:, 0]]) / length[:, None]
        ra, rb = r[pair, None], r[pair + 1, None]
        quads = np.stack([a + normal * ra, b + normal * rb, b - normal * rb, a - normal * ra], 1)
        for quad in np.round(quads * _ONE).astype(np.int32):
            cv2.fillConvexPoly(raster, quad, 1, cv2.LINE_8, _SHIFT)

    def draw_polyline(self, raster: np.ndarray, uv: npt.ArrayLike) -> None:
        """A one-raster-pixel polyline through image points ``uv`` (N, 2) (non-finite points
        break it)."""
        fixed, ok = self._fixed(uv)
        runs, run = [], []
        for k, good in enumerate(ok.tolist()):
            if good:
                run.append(k)
            elif run:
                runs.append(run)
                run = []
        if run:
            runs.append(run)
        if runs:
            pts = [fixed[r].astype(np.int32).reshape(-1, 1, 2) for r in runs]
            cv2.polylines(raster, pts, False, 1, 1, cv2.LINE_8, _SHIFT)

    def rasterize_points(
        self, uv: npt.ArrayLike, radius_px: npt.ArrayLike, *, join: bool = False
    ) -> FloatArray:
        """Soft patch coverage ``(h, w)`` in [0, 1] of discs (``radius_px`` image px) at image
        points ``uv`` (N, 2), optionally joined into a swept band (see :meth:`draw_discs`)."""
        raster = self.new_raster()
        self.draw_discs(raster, uv, radius_px, join=join)
        return self.pool(raster)

    def rasterize_polygon(self, uv: npt.ArrayLike) -> FloatArray:
        """Soft patch coverage ``(h, w)`` of a filled polygon with image vertices ``uv``.

        Drawn at full image resolution (OpenCV fills boundary pixels inclusively, which at a
        coarse raster would add a visible band); meant for one-off maps such as the ROI."""
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        if not np.isfinite(uv).all() or (np.abs(uv) >= _MAX_COORD).any():
            raise ValueError("polygon vertices must be finite image points")
        image = np.zeros((self.height, self.width), dtype=np.uint8)
        pts = np.round(uv * _ONE).astype(np.int32).reshape(-1, 1, 2)
        cv2.fillPoly(image, [pts], 1, cv2.LINE_8, _SHIFT)
        return self.to_patches(image)

    def to_patches(self, mask: npt.ArrayLike) -> FloatArray:
        """Area-average a full-resolution image mask ``(height, width)`` (bool or [0, 1]) into
        the patches: ``(h, w)`` fraction of each patch's pixels."""
        mask = np.asarray(mask)
        if mask.shape != (self.height, self.width):
            raise ValueError(f"mask must be {(self.height, self.width)}, got {mask.shape}")
        out = cv2.resize(mask.astype(np.float32), (self.w, self.h), interpolation=cv2.INTER_AREA)
        return out.astype(np.float64)


# --------------------------------------------------------------------------- trajectories


def _check_q(q: npt.ArrayLike) -> FloatArray:
    q = np.asarray(q, dtype=np.float64)
    if q.shape != (JOINT_DIM,):
        raise KinematicsError(f"q must be a ({JOINT_DIM},) joint vector, got shape {q.shape}")
    if not np.all(np.isfinite(q)):
        raise KinematicsError(
            f"q contains NaN or inf ({q}); a broken joint reading cannot be projected"
        )
    return q


def _check_chunk(chunk: npt.ArrayLike) -> FloatArray:
    chunk = np.asarray(chunk, dtype=np.float64)
    if chunk.ndim != 2 or chunk.shape[1] != JOINT_DIM:
        raise KinematicsError(f"chunk must be (T, {JOINT_DIM}), got shape {chunk.shape}")
    if not np.all(np.isfinite(chunk)):
        raise KinematicsError("the action chunk contains NaN or inf")
    return chunk


def predicted_trajectory(
    q: npt.ArrayLike,
    chunk_remaining: npt.ArrayLike,
    *,
    stride: int = DEFAULTS.corridor_stride,
    blend_steps: int = DEFAULTS.blend_steps,
) -> FloatArray:
    """D_a(q_t, U_t) of eq. 5: the predicted joint trajectory ``(n, 7)``.

    Row 0 is the current configuration ``q``. Then chunk rows ``k = 0, stride, 2·stride, …``
    and always the last row. The servos lag their commanded targets, so the first
    ``blend_steps`` rows are blended from the current state:
    ``q̂_k = (1 − w_k)·q + w_k·u_k`` with ``w_k = min(1, (k + 1)/(blend_steps + 1))`` (a linear
    catch-up over ``blend_steps`` frames; ``blend_steps = 0`` uses the raw targets).
    """
    q = _check_q(q)
    chunk = _check_chunk(chunk_remaining)
    if stride < 1 or blend_steps < 0:
        raise ValueError(f"stride must be >= 1 and blend_steps >= 0, got {stride}, {blend_steps}")
    T = len(chunk)
    if T == 0:
        return q[None].copy()
    rows = np.arange(0, T, stride)
    if rows[-1] != T - 1:
        rows = np.append(rows, T - 1)
    w = np.minimum(1.0, (rows + 1.0) / (blend_steps + 1.0))[:, None]
    future = (1.0 - w) * q[None] + w * chunk[rows]
    return np.vstack([q[None], future])


# --------------------------------------------------------------------------- eq. 5: corridor


def _radius_px(camera: Camera, metres: float | FloatArray, depth: FloatArray) -> FloatArray:
    """Image radius (px) of ``metres`` at ``depth``; NaN at or behind the camera plane."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(depth > 1e-6, camera.intrinsics.fx * metres / depth, np.nan)


def corridor(
    kin: PiperKinematics,
    camera: Camera,
    q: npt.ArrayLike,
    chunk_remaining: npt.ArrayLike,
    *,
    tolerance_m: float,
    grid: PatchGrid,
    roi: npt.ArrayLike | None = None,
    stride: int = DEFAULTS.corridor_stride,
    blend_steps: int = DEFAULTS.blend_steps,
    held_drop: float = 0.06,
) -> Map32:
    """The projected execution corridor P_t (eq. 5, ``eq:corridor``):
    ``ξ_t = FK(D_a(q_t, U_t))``, ``P_t = 𝒫(Π_top(ξ_t)) ⊙ V``.

    D_a is :func:`predicted_trajectory` (q, every ``stride``-th chunk row, the servo-lag
    blend); FK the TCP path, with a second path ``held_drop`` m below it (fingers, a held
    object); 𝒫 draws every point as a disc of the tolerance at its depth, joined by tapered
    bands, as the band's area fraction per patch, raised to 1 where the path itself passes
    (the TCP will be there); V is ``roi`` (h, w) in [0, 1], multiplied in when given.
    ``q`` (7,), ``chunk_remaining`` (T, 7). Returns float32 ``(h, w)`` in [0, 1]; raises
    KinematicsError for a NaN/inf ``q`` or chunk.
    """
    if not tolerance_m > 0:
        raise ValueError(f"tolerance_m must be positive, got {tolerance_m}")
    traj = predicted_trajectory(q, chunk_remaining, stride=stride, blend_steps=blend_steps)
    tcp = kin.tcp_path(traj)
    paths = [tcp]
    if held_drop > 0:
        paths.append(tcp - np.array([0.0, 0.0, held_drop]))
    uv, depth = camera.project(np.vstack(paths))
    radius = _radius_px(camera, tolerance_m, depth)
    band, centre = grid.new_raster(), grid.new_raster()
    n = len(tcp)
    for k in range(len(paths)):
        sl = slice(k * n, (k + 1) * n)
        grid.draw_discs(band, uv[sl], radius[sl], join=True)
        grid.draw_polyline(centre, uv[sl])
    P = np.maximum(grid.pool(band), grid.pool_any(centre))
    if roi is not None:
        roi = np.asarray(roi, dtype=np.float64)
        if roi.shape != grid.shape:
            raise ValueError(f"roi must be {grid.shape}, got {roi.shape}")
        P = P * roi
    return P.astype(np.float32)


def roi_mask(camera: Camera, workspace: Workspace, grid: PatchGrid) -> Map32:
    """The workspace ROI V of eq. 5 on the patch grid: the table rectangle
    (``workspace.corners()`` at height ``workspace.z``) projected and filled; soft coverage
    ``(h, w)`` float32 in [0, 1]."""
    uv, depth = camera.project(workspace.corners())
    if not (np.all(depth > 1e-6) and np.isfinite(uv).all()):
        raise ValueError(
            "a corner of the workspace lies behind the camera; the ROI polygon is undefined "
            "(check the cell's workspace and camera pose)"
        )
    return grid.rasterize_polygon(uv).astype(np.float32)


# --------------------------------------------------------------------------- eq. 4: S_t


def self_motion_support(
    kin: PiperKinematics,
    camera: Camera,
    q: npt.ArrayLike,
    chunk_remaining: npt.ArrayLike,
    *,
    grid: PatchGrid,
    gripper_effort: float,
    holding_threshold: float,
    horizon_steps: int = DEFAULTS.self_motion_horizon,
    margin_px: float = 4.0,
    held_radius_m: float = 0.05,
    body_every: int = 5,
    blend_steps: int = DEFAULTS.blend_steps,
    saturation: float = 0.5,
) -> Map32:
    """Self-motion support S_t ∈ [0, 1]^{h×w} of one arm (eq. 4, ``eq:evidence``).

    The union of, as discs of ``fx·r/depth + margin_px`` px: the arm's body at ``q`` (every
    link, fingers included: the gripper state), its body along the blended trajectory of the
    next ``horizon_steps`` chunk rows (every ``body_every``-th and the last), the gripper's
    sweep along that TCP path and, while it holds an object (``gripper_effort >
    holding_threshold``), the object's sweep (``held_radius_m``). ``S = min(1, coverage /
    saturation)``: a patch token sees its whole patch, so a patch half covered by moving
    robot geometry is fully self-explained. ``q`` (7,), ``chunk_remaining`` (T, 7). Returns
    float32 ``(h, w)``; raises KinematicsError for a NaN/inf ``q`` or chunk, ValueError for a
    non-finite gripper effort.
    """
    q = _check_q(q)
    if not (math.isfinite(gripper_effort) and math.isfinite(holding_threshold)):
        raise ValueError(
            f"gripper_effort {gripper_effort} / holding_threshold {holding_threshold} must be "
            "finite to decide whether the gripper holds an object"
        )
    if horizon_steps < 0 or body_every < 1 or not 0 < saturation <= 1:
        raise ValueError("need horizon_steps >= 0, body_every >= 1 and 0 < saturation <= 1")
    horizon = _check_chunk(chunk_remaining)[:horizon_steps]
    future = predicted_trajectory(q, horizon, stride=1, blend_steps=blend_steps)
    # the body at q (row 0), every body_every-th future row and the horizon's end; a future
    # configuration that has not moved from the last one drawn adds nothing and is skipped
    picks = [0]
    for k in sorted({*range(body_every, len(future), body_every), len(future) - 1}):
        dq = np.abs(future[k] - future[picks[-1]])
        if dq[:ARM_JOINTS].max() > _STILL_RAD or dq[ARM_JOINTS] > _STILL_OPENING:
            picks.append(k)
    centres, radii = [], []
    for k in picks:
        c, r, _ = kin.body_spheres(future[k])
        centres.append(c)
        radii.append(r)

    # the gripper (housing + fingers, at the current opening) swept along the TCP path: its
    # spheres keep their offset from the TCP over the short horizon; drawn at the horizon
    # rows where the projected TCP has moved at least _SWEEP_STEP_PX since the last one
    tcp = kin.tcp_path(future)
    tcp_uv, tcp_depth = camera.project(tcp)
    rows, last = [], tcp_uv[0]
    for k in range(1, len(tcp)):
        step = np.linalg.norm(tcp_uv[k] - last)
        if not step < _SWEEP_STEP_PX or k == len(tcp) - 1:  # NaN (off-camera) is kept too
            rows.append(k)
            last = tcp_uv[k]
    hand_c, hand_r, _ = kin.body_spheres(q, links=HAND_LINKS)
    offsets = hand_c - tcp[0]
    centres.append((tcp[rows, None, :] + offsets[None]).reshape(-1, 3))
    radii.append(np.tile(hand_r, len(rows)))

    uv, depth = camera.project(np.vstack(centres))
    raster = grid.new_raster()
    disc_r = _radius_px(camera, np.concatenate(radii), depth) + margin_px
    grid.draw_discs(raster, uv, disc_r, join=False)
    if gripper_effort > holding_threshold:
        held = _radius_px(camera, held_radius_m, tcp_depth) + margin_px
        grid.draw_discs(raster, tcp_uv, held, join=True)
    return np.minimum(1.0, grid.pool(raster) / saturation).astype(np.float32)


def combined_self_motion(S_left: npt.ArrayLike, S_right: npt.ArrayLike) -> Map32:
    """Both arms' self-motion in the shared top view: ``S = max(S_left, S_right)``."""
    S_left, S_right = np.asarray(S_left), np.asarray(S_right)
    if S_left.shape != S_right.shape:
        raise ValueError(f"S maps differ in shape: {S_left.shape} vs {S_right.shape}")
    return np.maximum(S_left, S_right).astype(np.float32)


class CellGeometry:
    """One cell's top-view geometry: the camera, its patch grid, the workspace ROI and both
    arms' kinematics; and each arm's corridor P_t (eq. 5) and self-motion support S_t from its
    joint state and active chunk. Shared by the monitor and the feature extractor."""

    def __init__(self, cell) -> None:
        self.cell = cell
        self.top = cell.top_camera()
        self.grid = PatchGrid.for_camera(self.top)
        self.roi = roi_mask(self.top, cell.workspace, self.grid)
        self.kins = {arm: cell.arms[arm].kinematics() for arm in ARMS}

    def self_motion(
        self,
        arm: str,
        state,
        ctx,
        *,
        horizon_steps: int = DEFAULTS.self_motion_horizon,
        blend_steps: int = DEFAULTS.blend_steps,
    ) -> Map32:
        return self_motion_support(
            self.kins[arm],
            self.top,
            state.q,
            ctx.remaining,
            grid=self.grid,
            gripper_effort=state.gripper_effort,
            holding_threshold=self.cell.arms[arm].holding_effort,
            horizon_steps=horizon_steps,
            blend_steps=blend_steps,
        )

    def corridor(
        self,
        arm: str,
        state,
        ctx,
        *,
        stride: int = DEFAULTS.corridor_stride,
        blend_steps: int = DEFAULTS.blend_steps,
    ) -> Map32:
        return corridor(
            self.kins[arm],
            self.top,
            state.q,
            ctx.remaining,
            tolerance_m=self.cell.corridor_tolerance,
            grid=self.grid,
            roi=self.roi,
            stride=stride,
            blend_steps=blend_steps,
        )


__all__ = [
    "CellGeometry",
    "PatchGrid",
    "combined_self_motion",
    "corridor",
    "predicted_trajectory",
    "roi_mask",
    "self_motion_support",
]
