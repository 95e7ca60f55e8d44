"""Camera models: pinhole (the top camera) and fisheye (the wrist cameras), through OpenCV.

Conventions (OpenCV's): the camera frame has +z forward, +x right, +y down; pixel (u, v) has
its origin at the *centre* of the top-left pixel. ``T_world_cam`` maps camera coordinates to
world coordinates. The same models serve the simulator (to render and to remap its wrist
images), the monitor (Π_top for the corridor and self-motion support) and the 3D view.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np
import numpy.typing as npt

from patchmon.errors import PatchmonError

PINHOLE = "pinhole"
FISHEYE = "fisheye"


class CameraError(PatchmonError, ValueError):
    pass


@dataclass(frozen=True)
class Intrinsics:
    """``K`` entries and distortion. Pinhole ``dist`` is OpenCV's (k1, k2, p1, p2[, k3]);
    fisheye ``dist`` is cv2.fisheye's (k1, k2, k3, k4) of the equidistant model."""

    model: str
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    dist: tuple[float, ...] = field(default_factory=tuple)

    def __post_init__(self) -> None:
        if self.model not in (PINHOLE, FISHEYE):
            raise CameraError(f"camera model must be 'pinhole' or 'fisheye', got {self.model!r}")
        if self.width <= 0 or self.height <= 0 or self.fx <= 0 or self.fy <= 0:
            raise CameraError("camera width, height, fx and fy must be positive")
        if self.model == FISHEYE and len(self.dist) not in (0, 4):
            raise CameraError("fisheye dist must be 4 coefficients (k1, k2, k3, k4)")

    @property
    def K(self) -> npt.NDArray[np.float64]:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])

    @property
    def D(self) -> npt.NDArray[np.float64]:
        n = 4 if self.model == FISHEYE else 5
        d = np.zeros(n)
        d[: len(self.dist)] = self.dist
        return d

    @staticmethod
    def pinhole_from_fovy(width: int, height: int, fovy_deg: float) -> Intrinsics:
        """Square-pixel pinhole with the principal point at the image centre (MuJoCo's camera)."""
        f = (height / 2) / math.tan(math.radians(fovy_deg) / 2)
        return Intrinsics(PINHOLE, width, height, f, f, (width - 1) / 2, (height - 1) / 2)

    @property
    def fovy_deg(self) -> float:
        return math.degrees(2 * math.atan((self.height / 2) / self.fy))

    def scaled(self, width: int, height: int) -> Intrinsics:
        """The same camera resampled to another resolution."""
        sx, sy = width / self.width, height / self.height
        return Intrinsics(
            self.model,
            width,
            height,
            self.fx * sx,
            self.fy * sy,
            (self.cx + 0.5) * sx - 0.5,
            (self.cy + 0.5) * sy - 0.5,
            self.dist,
        )


def look_rotation(forward: npt.ArrayLike, down: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """Rotation whose columns are the camera x (right), y (down), z (forward) axes.

    ``down`` is orthogonalised against ``forward``.
    """
    z = np.asarray(forward, dtype=np.float64)
    z = z / np.linalg.norm(z)
    y = np.asarray(down, dtype=np.float64)
    y = y - z * (y @ z)
    n = np.linalg.norm(y)
    if n < 1e-9:
        raise CameraError("camera 'down' must not be parallel to 'forward'")
    y = y / n
    x = np.cross(y, z)
    return np.column_stack([x, y, z])


class Camera:
    """A calibrated camera at a pose. ``project`` maps world points to pixels."""

    def __init__(self, intrinsics: Intrinsics, T_world_cam: npt.ArrayLike) -> None:
        self.intrinsics = intrinsics
        self.T_world_cam = np.asarray(T_world_cam, dtype=np.float64)
        if self.T_world_cam.shape != (4, 4):
            raise CameraError("T_world_cam must be a 4x4 pose")
        self.T_cam_world = np.linalg.inv(self.T_world_cam)

    def at(self, T_world_cam: npt.ArrayLike) -> Camera:
        """The same camera at another pose (a wrist camera moves with the arm)."""
        return Camera(self.intrinsics, T_world_cam)

    @property
    def width(self) -> int:
        return self.intrinsics.width

    @property
    def height(self) -> int:
        return self.intrinsics.height

    def to_camera(self, points_world: npt.ArrayLike) -> npt.NDArray[np.float64]:
        p = np.asarray(points_world, dtype=np.float64).reshape(-1, 3)
        return p @ self.T_cam_world[:3, :3].T + self.T_cam_world[:3, 3]

    def project(
        self, points_world: npt.ArrayLike
    ) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        """Project (N, 3) world points. Returns ``(uv (N, 2), depth (N,))``; points at or
        behind the camera plane get ``uv = nan``."""
        pc = self.to_camera(points_world)
        depth = pc[:, 2].copy()
        uv = np.full((len(pc), 2), np.nan)
        front = depth > 1e-6
        if np.any(front):
            pts = pc[front].reshape(-1, 1, 3)
            zero = np.zeros(3)
            intr = self.intrinsics
            if intr.model == PINHOLE:
                img, _ = cv2.projectPoints(pts, zero, zero, intr.K, intr.D)
            else:
                img, _ = cv2.fisheye.projectPoints(pts, zero, zero, intr.K, intr.D)
            uv[front] = img.reshape(-1, 2)
        return uv, depth

    def rays(self, uv: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """Normalised image coordinates (x/z, y/z) of pixels ``uv`` (N, 2): the inverse of
        :meth:`project` up to depth."""
        pts = np.asarray(uv, dtype=np.float64).reshape(-1, 1, 2)
        intr = self.intrinsics
        if intr.model == PINHOLE:
            out = cv2.undistortPoints(pts, intr.K, intr.D)
        else:
            out = cv2.fisheye.undistortPoints(pts, intr.K, intr.D)
        return out.reshape(-1, 2)

    def in_image(self, uv: npt.ArrayLike, margin: float = 0.0) -> npt.NDArray[np.bool_]:
        uv = np.asarray(uv)
        return (
            np.isfinite(uv).all(axis=1)
            & (uv[:, 0] >= -0.5 - margin)
            & (uv[:, 0] <= self.width - 0.5 + margin)
            & (uv[:, 1] >= -0.5 - margin)
            & (uv[:, 1] <= self.height - 0.5 + margin)
        )


def table_point(camera: Camera, box: tuple[float, float, float, float], z: float) -> tuple:
    """The world point on the table plane (height ``z``) under the centre of an image box."""
    uv = np.array([[(box[0] + box[2]) / 2.0, (box[1] + box[3]) / 2.0]])
    xn, yn = camera.rays(uv)[0]
    R, o = camera.T_world_cam[:3, :3], camera.T_world_cam[:3, 3]
    d = R @ np.array([xn, yn, 1.0])
    if abs(d[2]) < 1e-9:
        raise ValueError("the ray is parallel to the table")
    s = (z - o[2]) / d[2]
    p = o + s * d
    return (float(p[0]), float(p[1]), float(z))


def fisheye_remap_tables(
    fisheye: Intrinsics, pinhole: Intrinsics
) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
    """Lookup tables for ``cv2.remap`` that turn a pinhole render into a fisheye image.

    Both cameras share a centre and axes; each fisheye pixel looks up the pinhole pixel along
    the same ray. Fisheye pixels whose ray leaves the pinhole image map outside it (black).
    """
    if fisheye.model != FISHEYE or pinhole.model != PINHOLE:
        raise CameraError("fisheye_remap_tables needs a fisheye and a pinhole intrinsics")
    u, v = np.meshgrid(np.arange(fisheye.width), np.arange(fisheye.height))
    uv = np.stack([u.ravel(), v.ravel()], axis=1).astype(np.float64)
    xy = cv2.fisheye.undistortPoints(uv.reshape(-1, 1, 2), fisheye.K, fisheye.D).reshape(-1, 2)
    mx = pinhole.fx * xy[:, 0] + pinhole.cx
    my = pinhole.fy * xy[:, 1] + pinhole.cy
    shape = (fisheye.height, fisheye.width)
    return mx.reshape(shape).astype(np.float32), my.reshape(shape).astype(np.float32)


def fisheye_for_fov(
    width: int, height: int, diagonal_fov_deg: float, dist=(0.0, 0.0, 0.0, 0.0)
) -> Intrinsics:
    """A fisheye whose image corners see ``diagonal_fov_deg / 2`` off-axis."""
    theta = math.radians(diagonal_fov_deg) / 2
    k1, k2, k3, k4 = dist
    theta_d = theta * (1 + k1 * theta**2 + k2 * theta**4 + k3 * theta**6 + k4 * theta**8)
    r_corner = math.hypot(width / 2, height / 2)
    f = r_corner / theta_d
    return Intrinsics(FISHEYE, width, height, f, f, (width - 1) / 2, (height - 1) / 2, tuple(dist))
