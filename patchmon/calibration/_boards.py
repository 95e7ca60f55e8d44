"""Calibration boards: a chessboard or a ChArUco board, its geometry, detection and drawing.

Board frame (OpenCV's, the same for both kinds): origin at the top-left outer corner of the
square grid as printed, +x along the ``cols`` squares (right), +y along the ``rows`` squares
(down), +z into the board (away from the viewer). The printed face is the z = 0 plane. The
top-left square is black. ``cols`` and ``rows`` count *squares* (a 9×6-square chessboard has
8×5 inner corners); the points used for calibration are the inner corners, corner ``(i, j)``
(i along x, j along y, from 0) at ``((i + 1) s, (j + 1) s, 0)`` for square size ``s``.

A chessboard's detected corners come in an order that a 180° turn of the board leaves
ambiguous; the colour of the first detected square settles it when ``cols + rows`` is odd
(one even, one odd count). A board with ``cols + rows`` even looks the same turned around, so
it is refused wherever the board's pose matters (extrinsics); ChArUco corners carry ids and are
never ambiguous.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from patchmon.calibration._errors import CalibrationError

CHESSBOARD = "chessboard"
CHARUCO = "charuco"
BOARD_KINDS = (CHESSBOARD, CHARUCO)
ARUCO_DICTS = tuple(n[len("DICT_") :] for n in dir(cv2.aruco) if n.startswith("DICT_"))
"""Names ``--dict`` accepts, e.g. ``4X4_50``, ``5X5_100``, ``APRILTAG_36h11``."""
MIN_CORNERS = 6
"""Fewest board corners an image must show to be used (ChArUco views may be partial)."""


@dataclass(frozen=True)
class Detection:
    """The board as found in one image: ``image_points`` (N, 2) px in OpenCV's pixel convention
    (origin at the centre of the top-left pixel), ``object_points`` (N, 3) m in the board
    frame, ``ids`` (N,) the corner indices (row-major over the inner corners)."""

    image_points: npt.NDArray[np.float64]
    object_points: npt.NDArray[np.float64]
    ids: npt.NDArray[np.int64]


@dataclass(frozen=True)
class Board:
    """A calibration board (see the module docstring for its frame).

    ``square`` and ``marker`` are in metres; ``marker`` and ``dictionary`` matter for ChArUco
    only (``dictionary`` as OpenCV names it without ``DICT_``, e.g. ``"4X4_50"``)."""

    kind: str
    cols: int
    rows: int
    square: float
    marker: float = 0.0
    dictionary: str = "4X4_50"

    def __post_init__(self) -> None:
        if self.kind not in BOARD_KINDS:
            raise CalibrationError(f"board must be one of {BOARD_KINDS}, got {self.kind!r}")
        if self.cols < 3 or self.rows < 3:
            raise CalibrationError(
                f"a board needs at least 3 squares each way (cols and rows count squares), "
                f"got {self.cols}x{self.rows}"
            )
        if not self.square > 0:
            raise CalibrationError(f"the square size must be positive, got {self.square} m")
        if self.kind == CHARUCO:
            if not 0 < self.marker < self.square:
                raise CalibrationError(
                    "a ChArUco marker must be smaller than its square: marker "
                    f"{self.marker * 1e3:g} mm, square {self.square * 1e3:g} mm (give --marker-mm)"
                )
            if self.dictionary not in ARUCO_DICTS:
                raise CalibrationError(
                    f"unknown ArUco dictionary {self.dictionary!r}; use one of "
                    f"{', '.join(sorted(ARUCO_DICTS))}"
                )
            n_markers = (self.cols * self.rows) // 2
            if n_markers > self._aruco_dict().bytesList.shape[0]:
                raise CalibrationError(
                    f"a {self.cols}x{self.rows} ChArUco board needs {n_markers} markers; "
                    f"dictionary {self.dictionary} has fewer (choose a larger one)"
                )

    # ------------------------------------------------------------------ geometry
    @property
    def inner(self) -> tuple[int, int]:
        """Inner corners (along x, along y)."""
        return self.cols - 1, self.rows - 1

    @property
    def size(self) -> tuple[float, float]:
        """Width and height (m) of the square grid."""
        return self.cols * self.square, self.rows * self.square

    def corner_points(self) -> npt.NDArray[np.float64]:
        """Every inner corner (N, 3) m in the board frame, row-major (id = j * (cols-1) + i)."""
        nx, ny = self.inner
        j, i = np.mgrid[0:ny, 0:nx]
        pts = np.stack([(i.ravel() + 1) * self.square, (j.ravel() + 1) * self.square], 1)
        return np.column_stack([pts, np.zeros(len(pts))])

    @property
    def pose_unambiguous(self) -> bool:
        """Whether a detection fixes the board's pose (not just its plane): always for
        ChArUco; for a chessboard when ``cols + rows`` is odd."""
        return self.kind == CHARUCO or (self.cols + self.rows) % 2 == 1

    # ------------------------------------------------------------------ OpenCV objects
    def _aruco_dict(self) -> cv2.aruco.Dictionary:
        return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, f"DICT_{self.dictionary}"))

    def _charuco(self) -> cv2.aruco.CharucoBoard:
        return cv2.aruco.CharucoBoard(
            (self.cols, self.rows), self.square, self.marker, self._aruco_dict()
        )

    # ------------------------------------------------------------------ drawing
    def image(self, px_per_square: int, margin_px: int) -> npt.NDArray[np.uint8]:
        """The board as a grey image (black 0, white 255) with a white margin: print it at
        ``px_per_square`` pixels per ``square`` metres."""
        w = self.cols * px_per_square + 2 * margin_px
        h = self.rows * px_per_square + 2 * margin_px
        if self.kind == CHARUCO:
            return self._charuco().generateImage((w, h), marginSize=margin_px, borderBits=1)
        img = np.full((h, w), 255, np.uint8)
        for r in range(self.rows):
            for c in range(self.cols):
                if (r + c) % 2 == 0:
                    y0, x0 = margin_px + r * px_per_square, margin_px + c * px_per_square
                    img[y0 : y0 + px_per_square, x0 : x0 + px_per_square] = 0
        return img

    def black_rects(self, px_per_square: int = 60) -> list[tuple[float, float, float, float]]:
        """The board's black areas as axis-aligned rectangles ``(x0, y0, x1, y1)`` m in the
        board frame (the simulator builds a board from them). ChArUco markers are traced at
        ``px_per_square`` pixels per square."""
        img = self.image(px_per_square, 0)
        black = img < 128
        scale = self.square / px_per_square
        rects: list[tuple[int, int, int, int]] = []
        open_runs: dict[tuple[int, int], int] = {}
        for y in range(black.shape[0] + 1):
            row = black[y] if y < black.shape[0] else np.zeros(black.shape[1], bool)
            edges = np.flatnonzero(np.diff(np.concatenate([[0], row.astype(np.int8), [0]])))
            runs = set(zip(edges[::2].tolist(), edges[1::2].tolist(), strict=True))
            for run in list(open_runs):
                if run not in runs:
                    rects.append((run[0], open_runs.pop(run), run[1], y))
            for run in runs:
                open_runs.setdefault(run, y)
        return [(x0 * scale, y0 * scale, x1 * scale, y1 * scale) for x0, y0, x1, y1 in rects]

    # ------------------------------------------------------------------ detection
    def detect(self, gray: npt.NDArray[np.uint8]) -> Detection | None:
        """Find the board in a grey (H, W) uint8 image; ``None`` when it is not there (or shows
        fewer than :data:`MIN_CORNERS` corners)."""
        if gray.ndim == 3:
            gray = cv2.cvtColor(gray, cv2.COLOR_RGB2GRAY)
        if self.kind == CHARUCO:
            return self._detect_charuco(gray)
        return self._detect_chessboard(gray)

    def _detect_charuco(self, gray: npt.NDArray[np.uint8]) -> Detection | None:
        detector = cv2.aruco.CharucoDetector(self._charuco())
        corners, ids, _, _ = detector.detectBoard(gray)
        if ids is None or len(ids) < MIN_CORNERS:
            return None
        ids = ids.ravel().astype(np.int64)
        return Detection(corners.reshape(-1, 2).astype(np.float64), self.corner_points()[ids], ids)

    def _detect_chessboard(self, gray: npt.NDArray[np.uint8]) -> Detection | None:
        nx, ny = self.inner
        flags = cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_ACCURACY
        found, corners = cv2.findChessboardCornersSB(gray, (nx, ny), flags=flags)
        if not found:
            return None
        uv = corners.reshape(-1, 2).astype(np.float64)
        grid = uv.reshape(ny, nx, 2)
        if not self._first_square_black(gray, grid):
            grid = grid[::-1, ::-1]  # the board is seen turned by 180°
        uv = grid.reshape(-1, 2)
        return Detection(uv, self.corner_points(), np.arange(nx * ny, dtype=np.int64))

    def _first_square_black(self, gray: npt.NDArray[np.uint8], grid: np.ndarray) -> bool:
        """Whether the square between the first two rows and columns of detected corners is
        black (board square (1, 1), black like the top-left square (0, 0)): darker than the
        mean grey around the corners, where black and white meet in equal parts."""

        def mean_in(quad: np.ndarray) -> float:
            mask = np.zeros(gray.shape, np.uint8)
            cv2.fillConvexPoly(mask, np.round(quad).astype(np.int32), 1)
            vals = gray[mask > 0]
            return float(vals.mean()) if vals.size else float("nan")

        quad = np.array([grid[0, 0], grid[0, 1], grid[1, 1], grid[1, 0]])
        inside = mean_in(quad.mean(0) + 0.5 * (quad - quad.mean(0)))
        h, w = gray.shape
        pts = np.round(grid.reshape(-1, 2)).astype(int)
        pts = pts[(pts[:, 0] >= 2) & (pts[:, 0] < w - 2) & (pts[:, 1] >= 2) & (pts[:, 1] < h - 2)]
        around = [gray[y - 2 : y + 3, x - 2 : x + 3].mean() for x, y in pts]
        return not around or not np.isfinite(inside) or inside < float(np.mean(around))


def board_from_mm(
    kind: str,
    cols: int,
    rows: int,
    square_mm: float,
    marker_mm: float | None = None,
    dictionary: str = "4X4_50",
) -> Board:
    """A :class:`Board` from the CLI's millimetres."""
    if kind == CHARUCO and marker_mm is None:
        raise CalibrationError("a ChArUco board needs its marker size: give --marker-mm")
    return Board(kind, cols, rows, square_mm / 1e3, (marker_mm or 0.0) / 1e3, dictionary)
