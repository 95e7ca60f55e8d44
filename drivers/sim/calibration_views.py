"""Calibration board images rendered by the simulated cell (MuJoCo, offscreen), with the
ground truth they were rendered from, for the calibration tests and ``patchmon bench
calibration``.

- :func:`top_camera_views`: a world-mounted board in front of the top camera at known poses
  (truth: the top camera's intrinsics, each ``T_cam_board``);
- :func:`fisheye_views`: the same board seen through a fisheye: MuJoCo renders pinhole only,
  so a wide pinhole render is remapped through the fisheye model (as the sim's wrist cameras
  are), which makes it a true fisheye image (truth: the fisheye's intrinsics);
- :func:`gripper_views`: a board on an arm's gripper at N joint configurations, seen by the
  top camera (truth: the arm's base pose and the board's mount).

Each returns its images (RGB ``(h, w, 3)`` uint8) with names, so they can be fed to
:mod:`patchmon.calibration` as they are or written to files for ``patchmon calibrate``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt
from scipy.spatial.transform import Rotation

from drivers.sim.scene import BoardBody, SceneSpec, _quat, wrist_render_intrinsics
from drivers.sim.world import SimWorld
from patchmon.calibration import Board
from patchmon.camera import Intrinsics, fisheye_for_fov, fisheye_remap_tables
from patchmon.cell import CellConfig
from patchmon.kinematics import TCP_FRAME, make_transform

Progress = Callable[[int, int], None]
"""``progress(k, n)``: k of n views rendered."""

SIM_CHESSBOARD = Board("chessboard", 9, 6, 0.035)
"""The intrinsics chessboard: 9×6 squares of 35 mm (odd × even, so its pose is unambiguous)."""
SIM_CHARUCO = Board("charuco", 7, 5, 0.045, 0.033)
"""The intrinsics ChArUco board: 7×5 squares of 45 mm, 33 mm markers."""
SIM_GRIPPER_BOARD = Board("charuco", 5, 4, 0.035, 0.026)
"""The board on the gripper for the arm base poses: 5×4 squares of 35 mm, 26 mm markers."""
SIM_FISHEYE = fisheye_for_fov(640, 480, 120.0, (0.02, -0.005, 0.0, 0.0))
"""A wrist-like fisheye at the rig's wrist camera size (640×480, 120° diagonal) with the sim
cell's wrist distortion."""
OUT_OF_VIEW = (5.0, 5.0, -3.0)
"""Where the board is put for the image without a board (world, m)."""


@dataclass
class BoardViews:
    """Images of a board by one camera at known poses; the last image shows no board.

    ``intrinsics``: the true camera model of the images; ``T_cam_board``: the board's pose in
    the camera per image (4×4, m; ``None`` for the image without a board)."""

    board: Board
    intrinsics: Intrinsics
    names: list[str]
    images: list[npt.NDArray[np.uint8]]
    T_cam_board: list[npt.NDArray[np.float64] | None]

    def gray(self) -> list[tuple[str, npt.NDArray[np.uint8]]]:
        """``(name, grey (h, w) uint8)`` pairs, as :mod:`patchmon.calibration` takes them."""
        return [(n, to_gray(im)) for n, im in zip(self.names, self.images, strict=True)]


@dataclass
class GripperViews:
    """Top-camera images of a board on one arm's gripper at recorded joint configurations.

    ``base``: the arm's true ``T_world_base``; ``mount``: the true ``T_frame_board`` on the
    URDF frame ``frame``; ``qs``: image name → q (7,) (6 joints rad + gripper m)."""

    arm: str
    board: Board
    frame: str
    base: npt.NDArray[np.float64]
    mount: npt.NDArray[np.float64]
    names: list[str]
    images: list[npt.NDArray[np.uint8]]
    qs: dict[str, npt.NDArray[np.float64]]

    def gray(self) -> list[tuple[str, npt.NDArray[np.uint8]]]:
        return [(n, to_gray(im)) for n, im in zip(self.names, self.images, strict=True)]


def to_gray(img: npt.NDArray[np.uint8]) -> npt.NDArray[np.uint8]:
    """An RGB render (h, w, 3) as grey (h, w)."""
    return cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)


def pose_error(T_true: npt.ArrayLike, T: npt.ArrayLike) -> tuple[float, float]:
    """How far the pose ``T`` is from ``T_true``: (position mm, rotation angle deg)."""
    d = np.linalg.inv(np.asarray(T_true, dtype=np.float64)) @ np.asarray(T, dtype=np.float64)
    mm = float(np.linalg.norm(d[:3, 3]) * 1e3)
    deg = float(np.degrees(np.linalg.norm(Rotation.from_matrix(d[:3, :3]).as_rotvec())))
    return mm, deg


# --------------------------------------------------------------------------- the top camera


def board_poses_in_camera(
    board: Board, n: int = 12, scale: float = 1.0
) -> list[npt.NDArray[np.float64]]:
    """``T_cam_board`` for n views: the board's centre over a 3×3 grid of the image at 0.4-0.6 m,
    tilted up to 40° about alternating axes and turned in-plane (``scale`` spreads the grid for
    a wider camera). The 12-view pattern repeats beyond 12 with other depths and turns."""
    W, H = board.size
    grid = [(-1, -1), (1, -1), (-1, 1), (1, 1), (0, 0), (0, -1)]
    grid += [(0, 1), (-1, 0), (1, 0), (0, 0), (-1, -1), (1, 1)]
    out = []
    for k in range(n):
        gx, gy = grid[k % len(grid)]
        z = 0.5 + 0.1 * ((k % 3) - 1)
        ax = 40 * gy if k % 2 == 0 else -25 * gy
        ay = -40 * gx if k % 2 == 1 else 25 * gx
        if gx == 0 and gy == 0:
            ax, ay = (35, 0) if k < 6 else (0, 35)
        R = Rotation.from_euler("xyz", [ax, ay, 15 * ((k % 5) - 2)], degrees=True).as_matrix()
        c = np.array([gx * 0.13 * z / 0.5 * scale, gy * 0.09 * z / 0.5 * scale, z])
        out.append(make_transform(c - R @ [W / 2, H / 2, 0], R))
    return out


def render_board_views(
    cell: CellConfig,
    board: Board,
    poses: list[npt.NDArray[np.float64]],
    *,
    progress: Progress | None = None,
) -> list[npt.NDArray[np.uint8]]:
    """The top camera's RGB images of a world-mounted board at each ``T_cam_board`` of
    ``poses``, then one image with the board out of view (len(poses) + 1 images)."""
    world = SimWorld(SceneSpec(cell, with_towel=False, board=BoardBody.from_board(board)))
    T_wc = cell.top.T_parent_cam
    images = []
    n = len(poses) + 1
    try:
        for T_cb in poses:
            T = T_wc @ T_cb
            world.set_mocap("board", T[:3, 3], _quat(T[:3, :3]))
            world.forward()
            images.append(world.render_top())
            if progress:
                progress(len(images), n)
        world.set_mocap("board", list(OUT_OF_VIEW))
        world.forward()
        images.append(world.render_top())
        if progress:
            progress(n, n)
    finally:
        world.close()
    return images


def top_camera_views(
    cell: CellConfig,
    board: Board = SIM_CHESSBOARD,
    n: int = 12,
    *,
    progress: Progress | None = None,
) -> BoardViews:
    """n views of ``board`` in front of the top camera (:func:`board_poses_in_camera`) and one
    without it, named ``view_00.png`` ...; the truth is the cell's top camera."""
    poses = board_poses_in_camera(board, n)
    images = render_board_views(cell, board, poses, progress=progress)
    names = [f"view_{k:02d}.png" for k in range(len(images))]
    return BoardViews(board, cell.top.intrinsics, names, images, [*poses, None])


def fisheye_views(
    cell: CellConfig,
    board: Board = SIM_CHESSBOARD,
    n: int = 12,
    *,
    fisheye: Intrinsics = SIM_FISHEYE,
    scale: float = 2.2,
    progress: Progress | None = None,
) -> BoardViews:
    """n views of ``board`` through the fisheye ``fisheye`` (placed where the top camera is)
    and one without it: each is rendered by a wide pinhole that sees every ray of the fisheye
    (:func:`~drivers.sim.scene.wrist_render_intrinsics`) and remapped through the fisheye model.
    ``scale`` spreads the board poses out to the wide field of view."""
    pin = wrist_render_intrinsics(fisheye)
    wide = dataclasses.replace(
        cell, cameras={**cell.cameras, "top": dataclasses.replace(cell.top, intrinsics=pin)}
    )
    poses = board_poses_in_camera(board, n, scale=scale)
    mx, my = fisheye_remap_tables(fisheye, pin)
    images = [
        cv2.remap(im, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        for im in render_board_views(wide, board, poses, progress=progress)
    ]
    names = [f"fisheye_{k:02d}.png" for k in range(len(images))]
    return BoardViews(board, fisheye, names, images, [*poses, None])


# --------------------------------------------------------------------------- on the gripper


MOUNT_SIDE = {"left": -1, "right": 1}
"""The side of the tcp's y axis the board is mounted on per arm of the sim cell: the side that
faces the middle of the cell at home (the other side leaves the top camera's image)."""


def gripper_mount(board: Board, side: int = -1) -> npt.NDArray[np.float64]:
    """``T_tcp_board``: the board beside the fingers on the tcp's ``side`` (-1: -y, +1: +y),
    facing up when the arm is at home."""
    if side not in (-1, 1):
        raise ValueError(f"side must be -1 or +1, got {side!r}")
    bx = np.array([0.0, float(side), 0.0])
    bz = np.array([0.757, 0.0, 0.654]) / np.linalg.norm([0.757, 0.0, 0.654])
    by = np.cross(bz, bx)
    R = np.column_stack([bx, by, bz])
    return make_transform(np.array([0.0, 0.07 * side, 0.0]) - by * board.size[1] / 2, R)


ROUGH_MOUNT_OFFSET = make_transform(
    [0.01, -0.008, 0.005], Rotation.from_euler("xyz", [2, -3, 4], degrees=True).as_matrix()
)
"""``T_true_rough``: how far a roughly known mount is off the true one (1.4 cm and 5.4°)."""


def rough_mount(mount: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """A guess of ``mount`` as a user measuring it by hand might give it
    (:data:`ROUGH_MOUNT_OFFSET` off), the start for ``refine_mount``."""
    return np.asarray(mount, dtype=np.float64) @ ROUGH_MOUNT_OFFSET


GRIPPER_SPAN = (0.35, 0.3, 0.3, 0.4, 0.3, 0.5)
"""How far (rad, ±) each joint is moved from home for the gripper views."""


def gripper_views(
    cell: CellConfig,
    arm: str = "left",
    n: int = 12,
    *,
    board: Board = SIM_GRIPPER_BOARD,
    seed: int = 2,
    progress: Progress | None = None,
) -> GripperViews:
    """The top camera's images of ``board`` on ``arm``'s gripper (:func:`gripper_mount` on the
    ``tcp`` frame, on the arm's :data:`MOUNT_SIDE`) at n joint configurations drawn uniformly
    within :data:`GRIPPER_SPAN` of home (``seed``), named ``pose_00.png`` ...; a view may hide
    the board (it is then skipped by the calibration)."""
    frame = TCP_FRAME
    mount = gripper_mount(board, MOUNT_SIDE.get(arm, -1))
    body = BoardBody.from_board(board, f"{arm}/{frame}", mount, margin=0.012)
    world = SimWorld(SceneSpec(cell, with_towel=False, board=body))
    kin = cell.arms[arm].kinematics()
    home = cell.arms[arm].home_q
    rng = np.random.default_rng(seed)
    span = np.asarray(GRIPPER_SPAN)
    names, images, qs = [], [], {}
    try:
        for k in range(n):
            q = np.r_[np.clip(home[:6] + rng.uniform(-1, 1, 6) * span, kin.lower, kin.upper), 0.04]
            world.set_arm_q(arm, q)
            name = f"pose_{k:02d}.png"
            names.append(name)
            images.append(world.render_top())
            qs[name] = q
            if progress:
                progress(k + 1, n)
    finally:
        world.close()
    return GripperViews(arm, board, frame, cell.arms[arm].base, mount, names, images, qs)


__all__ = [
    "GRIPPER_SPAN",
    "MOUNT_SIDE",
    "OUT_OF_VIEW",
    "ROUGH_MOUNT_OFFSET",
    "SIM_CHARUCO",
    "SIM_CHESSBOARD",
    "SIM_FISHEYE",
    "SIM_GRIPPER_BOARD",
    "BoardViews",
    "GripperViews",
    "board_poses_in_camera",
    "fisheye_views",
    "gripper_mount",
    "gripper_views",
    "pose_error",
    "render_board_views",
    "rough_mount",
    "to_gray",
    "top_camera_views",
]
