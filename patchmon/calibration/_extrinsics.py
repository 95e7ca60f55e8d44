"""Arm base poses from a board on the gripper, seen by a calibrated camera of known pose.

Convention: the world is the frame the cell file gives ``cameras.top``'s pose in. The board is
rigidly mounted on a URDF frame of the arm (``tcp`` by default) with a known mount transform
``T_frame_board``; the arm is moved to N joint configurations ``q_i`` and the camera sees the
board in each. The model of one image::

    T_world_cam · T_cam_board_i = T_world_base · T_base_frame(q_i) · T_frame_board

with ``T_base_frame`` from forward kinematics (the cell's URDF). The unknown ``T_world_base``
(and, with ``refine_mount``, ``T_frame_board`` too) is fitted by least squares over every
corner of every image (pixel reprojection error), starting from the rotation-averaged
per-image estimate. Residuals are reported per image in pixels and as the board pose's
mismatch in mm / deg (measured by PnP vs predicted by FK).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import cv2
import numpy as np
import numpy.typing as npt
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from patchmon.calibration._boards import Board, Detection
from patchmon.calibration._errors import CalibrationError
from patchmon.camera import Camera
from patchmon.kinematics import TCP_FRAME, PiperKinematics

log = logging.getLogger(__name__)

MIN_POSES = 3
MIN_POSES_MOUNT = 5
MIN_ROTATION_SPREAD_DEG = 15.0
"""With ``refine_mount`` the board's orientations must differ by at least this much about two
different axes, or the mount and the base cannot be told apart."""


@dataclass
class ExtrinsicsResult:
    """The fitted arm base and how well it explains the images.

    ``base``: 4×4 pose of the arm's base_link in the world; ``mount``: ``T_frame_board`` used
    (fitted when ``mount_refined``). Per image: ``per_image_px`` RMS reprojection (px),
    ``per_image_mm`` / ``per_image_deg`` the board pose mismatch (PnP vs FK) at the board's
    centre. ``skipped``: image → why it was not used."""

    base: npt.NDArray[np.float64]
    mount: npt.NDArray[np.float64]
    mount_refined: bool
    rms_px: float
    per_image_px: dict[str, float]
    per_image_mm: dict[str, float]
    per_image_deg: dict[str, float]
    skipped: dict[str, str] = field(default_factory=dict)

    @property
    def rms_mm(self) -> float:
        return float(np.sqrt(np.mean(np.square(list(self.per_image_mm.values())))))

    @property
    def rms_deg(self) -> float:
        return float(np.sqrt(np.mean(np.square(list(self.per_image_deg.values())))))


def _T(rotvec: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = t
    return T


def _rot_angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.linalg.norm(Rotation.from_matrix(R).as_rotvec())))


def _mean_pose(Ts: list[np.ndarray]) -> np.ndarray:
    U, _, Vt = np.linalg.svd(sum(T[:3, :3] for T in Ts))
    R = U @ np.diag([1, 1, np.linalg.det(U @ Vt)]) @ Vt
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.mean([T_[:3, 3] for T_ in Ts], axis=0)
    return T


def board_pose_in_camera(camera: Camera, det: Detection) -> npt.NDArray[np.float64] | None:
    """``T_cam_board`` (4×4, m) of one detection by PnP (pinhole or fisheye camera), refined on
    the pixel error; ``None`` when PnP fails."""
    norm = camera.rays(det.image_points).reshape(-1, 1, 2)
    obj = det.object_points.reshape(-1, 1, 3)
    ok, r, t = cv2.solvePnP(obj, norm, np.eye(3), None, flags=cv2.SOLVEPNP_IPPE)
    if not ok or t[2, 0] <= 0:
        return None
    T0 = _T(r.ravel(), t.ravel())

    def resid(x: np.ndarray) -> np.ndarray:
        T = T0 @ _T(x[:3], x[3:])
        cam = camera.at(np.linalg.inv(T))  # camera posed in the board frame
        uv, _ = cam.project(det.object_points)
        return (uv - det.image_points).ravel()

    sol = least_squares(resid, np.zeros(6), method="lm")
    return T0 @ _T(sol.x[:3], sol.x[3:])


def _rotation_spread_ok(Rs: list[np.ndarray]) -> bool:
    axes = []
    for R in Rs[1:]:
        rv = Rotation.from_matrix(Rs[0].T @ R).as_rotvec()
        if np.degrees(np.linalg.norm(rv)) >= MIN_ROTATION_SPREAD_DEG:
            axes.append(rv / np.linalg.norm(rv))
    if len(axes) < 2:
        return False
    s = np.linalg.svd(np.array(axes), compute_uv=False)
    return bool(s[1] > 0.25 * s[0])


def calibrate_arm_base(
    observations: dict[str, tuple[Detection, npt.ArrayLike]],
    camera: Camera,
    board: Board,
    mount: npt.ArrayLike,
    *,
    kinematics: PiperKinematics | None = None,
    frame: str = TCP_FRAME,
    refine_mount: bool = False,
    skipped: dict[str, str] | None = None,
) -> ExtrinsicsResult:
    """Fit ``T_world_base`` of one arm (see the module docstring).

    ``observations``: image name → (board detection, q (6,) or (7,) rad [+ gripper m]);
    ``camera``: the calibrated camera at its world pose; ``mount``: ``T_frame_board`` (4×4, m),
    exact or (with ``refine_mount``) a rough guess; ``kinematics``: the arm's model (its own
    base pose is ignored)."""
    if not board.pose_unambiguous:
        raise CalibrationError(
            f"a {board.cols}x{board.rows}-square chessboard looks the same turned by 180°, so "
            "its pose is ambiguous: use a ChArUco board or a chessboard with one odd and one "
            "even number of squares"
        )
    skipped = dict(skipped or {})
    kin = kinematics or PiperKinematics()
    T_base_kin = np.linalg.inv(kin.base)
    mount = np.asarray(mount, dtype=np.float64)
    if mount.shape != (4, 4):
        raise CalibrationError("the mount transform must be a 4x4 pose")
    names, dets, fks, pnp = [], [], [], []
    for name, (det, q) in observations.items():
        try:
            fk = T_base_kin @ kin.frame(np.asarray(q, dtype=np.float64), frame)
        except ValueError as exc:  # KinematicsError: a bad q or frame
            raise CalibrationError(f"{name}: {exc}") from exc
        T_cb = board_pose_in_camera(camera, det)
        if T_cb is None:
            skipped[name] = "PnP found no pose of the board in front of the camera"
            continue
        names.append(name)
        dets.append(det)
        fks.append(fk)
        pnp.append(T_cb)
    need = MIN_POSES_MOUNT if refine_mount else MIN_POSES
    if len(names) < need:
        raise CalibrationError(
            f"the board was usable in {len(names)} images; fitting the base"
            f"{' and the mount' if refine_mount else ''} needs at least {need} "
            "(8-15 recommended, with the gripper at varied positions and tilts)"
        )
    if refine_mount and not _rotation_spread_ok([f[:3, :3] for f in fks]):
        raise CalibrationError(
            "the recorded poses turn the gripper too little (or about one axis only) to fit "
            f"the mount: tilt it by more than {MIN_ROTATION_SPREAD_DEG:g}° about two different "
            "axes, or give the exact mount and leave --refine-mount off"
        )
    T_wc = camera.T_world_cam
    base0 = _mean_pose([T_wc @ p @ np.linalg.inv(f @ mount) for p, f in zip(pnp, fks, strict=True)])

    def unpack(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        base = base0 @ _T(x[:3], x[3:6])
        mnt = mount @ _T(x[6:9], x[9:12]) if refine_mount else mount
        return base, mnt

    def resid(x: np.ndarray) -> np.ndarray:
        base, mnt = unpack(x)
        out = []
        for det, fk in zip(dets, fks, strict=True):
            T_wb = base @ fk @ mnt
            pts = det.object_points @ T_wb[:3, :3].T + T_wb[:3, 3]
            uv, _ = camera.project(pts)
            out.append(np.nan_to_num(uv - det.image_points, nan=1e3).ravel())
        return np.concatenate(out)

    sol = least_squares(resid, np.zeros(12 if refine_mount else 6), method="lm")
    base, mnt = unpack(sol.x)
    per_px, per_mm, per_deg = {}, {}, {}
    centre = np.array([*(np.asarray(board.size) / 2), 0.0, 1.0])
    r = resid(sol.x)
    k = 0
    for name, det, fk, p in zip(names, dets, fks, pnp, strict=True):
        n = 2 * len(det.image_points)
        seg = r[k : k + n].reshape(-1, 2)
        per_px[name] = float(np.sqrt(np.mean(np.sum(seg**2, axis=1))))
        k += n
        T_obs, T_pred = T_wc @ p, base @ fk @ mnt
        per_mm[name] = float(np.linalg.norm((T_obs @ centre - T_pred @ centre)[:3]) * 1e3)
        per_deg[name] = _rot_angle_deg(T_obs[:3, :3].T @ T_pred[:3, :3])
    rms = float(np.sqrt(np.mean(np.sum(r.reshape(-1, 2) ** 2, axis=1))))
    res = ExtrinsicsResult(base, mnt, refine_mount, rms, per_px, per_mm, per_deg, skipped)
    log.info(
        "arm base from %d images: rms %.3f px, %.2f mm, %.3f deg",
        len(names),
        rms,
        res.rms_mm,
        res.rms_deg,
    )
    return res
