"""Camera intrinsics from board images: OpenCV's pinhole (``cv2.calibrateCamera``) or
equidistant fisheye (``cv2.fisheye.calibrate``) model, with the reprojection error per image."""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import numpy.typing as npt

from patchmon.calibration._boards import Board, Detection
from patchmon.calibration._errors import CalibrationError
from patchmon.camera import FISHEYE, PINHOLE, Intrinsics

log = logging.getLogger(__name__)

MODELS = (PINHOLE, FISHEYE)
MIN_IMAGES = {PINHOLE: 4, FISHEYE: 6}
"""Fewest images with the board found that a calibration accepts (10-20 are recommended,
with the board tilted up to ~45° and filling every part of the image once)."""
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


@dataclass
class IntrinsicsResult:
    """A calibrated camera and how well it fits.

    ``rms_px``: RMS reprojection error over every corner of every used image (px);
    ``per_image_px``: image name → its RMS (px); ``skipped``: image name → why it was not used.
    ``poses``: image name → the board's pose in the camera (4×4, m)."""

    intrinsics: Intrinsics
    rms_px: float
    per_image_px: dict[str, float]
    skipped: dict[str, str] = field(default_factory=dict)
    poses: dict[str, npt.NDArray[np.float64]] = field(default_factory=dict)


def list_images(folder: Path | str) -> list[Path]:
    """The image files of a folder, sorted by name; a clear error when there are none."""
    folder = Path(folder)
    if not folder.is_dir():
        raise CalibrationError(f"image folder {folder} does not exist (give --images DIR)")
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        raise CalibrationError(
            f"{folder} holds no images ({', '.join(IMAGE_SUFFIXES)}); put the board photos there"
        )
    return files


def read_gray(path: Path) -> npt.NDArray[np.uint8] | None:
    """An image file as grey uint8 (H, W), or ``None`` when OpenCV cannot read it."""
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    return img if img is not None and img.size else None


def detect_all(
    images: Iterable[tuple[str, npt.NDArray[np.uint8] | None]],
    board: Board,
    *,
    on_image: Callable[[str], None] | None = None,
) -> tuple[dict[str, Detection], dict[str, str], tuple[int, int] | None]:
    """Find the board in each ``(name, grey image)``. Returns the detections, the skipped images
    (name → reason) and the common image size ``(width, height)``."""
    found: dict[str, Detection] = {}
    skipped: dict[str, str] = {}
    size: tuple[int, int] | None = None
    for name, gray in images:
        if on_image:
            on_image(name)
        if gray is None:
            skipped[name] = "not a readable image"
            continue
        wh = (gray.shape[1], gray.shape[0])
        if size is None:
            size = wh
        elif wh != size:
            skipped[name] = (
                f"size {wh[0]}x{wh[1]} differs from the first image's {size[0]}x{size[1]}"
            )
            continue
        det = board.detect(gray)
        if det is None:
            skipped[name] = "board not found"
            continue
        found[name] = det
    for name, why in skipped.items():
        log.warning("skipping %s: %s", name, why)
    return found, skipped, size


def _rms(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum((a - b) ** 2, axis=1))))


def calibrate_intrinsics(
    detections: dict[str, Detection],
    image_size: tuple[int, int],
    model: str = PINHOLE,
    *,
    skipped: dict[str, str] | None = None,
    k3: bool = False,
) -> IntrinsicsResult:
    """Fit a ``pinhole`` (k1, k2, p1, p2, k3) or ``fisheye`` (k1..k4) camera to board detections.

    ``image_size`` is ``(width, height)`` px. Raises :class:`CalibrationError` with fewer than
    :data:`MIN_IMAGES` detections or when OpenCV's solver fails. A pinhole's k3 stays 0
    unless ``k3`` (only wide lenses need it; with few images it soaks up noise)."""
    if model not in MODELS:
        raise CalibrationError(f"model must be one of {MODELS}, got {model!r}")
    skipped = dict(skipped or {})
    need = MIN_IMAGES[model]
    if len(detections) < need:
        total = len(detections) + len(skipped)
        raise CalibrationError(
            f"the board was found in {len(detections)} of {total} images; a {model} calibration "
            f"needs at least {need} (10-20 recommended: tilt the board and cover the whole image)"
        )
    names = list(detections)
    obj = [detections[n].object_points.astype(np.float64) for n in names]
    img = [detections[n].image_points.astype(np.float64) for n in names]
    w, h = image_size
    try:
        if model == PINHOLE:
            _, K, D, rvecs, tvecs = cv2.calibrateCamera(
                [o.astype(np.float32) for o in obj],
                [i.astype(np.float32) for i in img],
                (w, h),
                None,
                None,
                flags=0 if k3 else cv2.CALIB_FIX_K3,
            )
            D = D.ravel()[:5]
        else:
            K0 = np.array([[w / 2, 0, (w - 1) / 2], [0, w / 2, (h - 1) / 2], [0, 0, 1.0]])
            flags = (
                cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC
                | cv2.fisheye.CALIB_FIX_SKEW
                | cv2.fisheye.CALIB_USE_INTRINSIC_GUESS
            )
            crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-10)
            _, K, D, rvecs, tvecs = cv2.fisheye.calibrate(
                [o.reshape(-1, 1, 3) for o in obj],
                [i.reshape(-1, 1, 2) for i in img],
                (w, h),
                K0,
                np.zeros(4),
                flags=flags,
                criteria=crit,
            )
            D = D.ravel()[:4]
    except cv2.error as exc:
        raise CalibrationError(
            f"OpenCV could not fit a {model} camera to {len(names)} images ({exc.err}); "
            "add images with the board tilted and nearer the image corners"
        ) from exc
    intr = Intrinsics(
        model,
        w,
        h,
        float(K[0, 0]),
        float(K[1, 1]),
        float(K[0, 2]),
        float(K[1, 2]),
        tuple(float(d) for d in D),
    )
    per_image: dict[str, float] = {}
    poses: dict[str, np.ndarray] = {}
    sq, n_pts = 0.0, 0
    for n, o, i, r, t in zip(names, obj, img, rvecs, tvecs, strict=True):
        if model == PINHOLE:
            proj, _ = cv2.projectPoints(o, r, t, K, D)
        else:
            proj, _ = cv2.fisheye.projectPoints(o.reshape(-1, 1, 3), r, t, K, D)
        proj = proj.reshape(-1, 2)
        per_image[n] = _rms(proj, i)
        sq += float(np.sum((proj - i) ** 2))
        n_pts += len(i)
        T = np.eye(4)
        T[:3, :3] = cv2.Rodrigues(np.asarray(r, np.float64))[0]
        T[:3, 3] = np.asarray(t, np.float64).ravel()
        poses[n] = T
    rms = float(np.sqrt(sq / n_pts))
    log.info("calibrated %s camera from %d images: rms %.3f px", model, len(names), rms)
    return IntrinsicsResult(intr, rms, per_image, skipped, poses)


def calibrate_intrinsics_from_images(
    images: Sequence[tuple[str, npt.NDArray[np.uint8] | None]],
    board: Board,
    model: str = PINHOLE,
    *,
    on_image: Callable[[str], None] | None = None,
    k3: bool = False,
) -> IntrinsicsResult:
    """:func:`detect_all` then :func:`calibrate_intrinsics` on ``(name, grey image)`` pairs."""
    found, skipped, size = detect_all(images, board, on_image=on_image)
    if size is None:
        raise CalibrationError("no readable image to calibrate from")
    return calibrate_intrinsics(found, size, model, skipped=skipped, k3=k3)
