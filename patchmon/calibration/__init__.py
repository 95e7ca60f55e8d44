"""Camera and cell calibration: intrinsics from board images, arm base poses from a board on
the gripper seen by the top camera. Results go into the cell TOML through
:func:`patchmon.cell.update_cell_toml`.

Core layer: imports only patchmon and third-party libraries (OpenCV, NumPy, SciPy).
"""

from patchmon.calibration._boards import (
    ARUCO_DICTS,
    BOARD_KINDS,
    CHARUCO,
    CHESSBOARD,
    MIN_CORNERS,
    Board,
    Detection,
    board_from_mm,
)
from patchmon.calibration._errors import CalibrationError
from patchmon.calibration._extrinsics import (
    MIN_POSES,
    MIN_POSES_MOUNT,
    ExtrinsicsResult,
    board_pose_in_camera,
    calibrate_arm_base,
)
from patchmon.calibration._intrinsics import (
    IMAGE_SUFFIXES,
    MIN_IMAGES,
    MODELS,
    IntrinsicsResult,
    calibrate_intrinsics,
    calibrate_intrinsics_from_images,
    detect_all,
    list_images,
    read_gray,
)
from patchmon.calibration._poses import load_poses

__all__ = [
    "ARUCO_DICTS",
    "BOARD_KINDS",
    "CHARUCO",
    "CHESSBOARD",
    "IMAGE_SUFFIXES",
    "MIN_CORNERS",
    "MIN_IMAGES",
    "MIN_POSES",
    "MIN_POSES_MOUNT",
    "MODELS",
    "Board",
    "CalibrationError",
    "Detection",
    "ExtrinsicsResult",
    "IntrinsicsResult",
    "board_from_mm",
    "board_pose_in_camera",
    "calibrate_arm_base",
    "calibrate_intrinsics",
    "calibrate_intrinsics_from_images",
    "detect_all",
    "list_images",
    "load_poses",
    "read_gray",
]
