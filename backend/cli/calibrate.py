"""``patchmon calibrate ...``: camera intrinsics and arm base poses into the cell TOML.

    patchmon calibrate board --board charuco --cols 7 --rows 5 --square-mm 30 --marker-mm 22 \\
        --out board.png                                   a printable board image
    patchmon calibrate intrinsics --images DIR --board chessboard --cols 9 --rows 6 \\
        --square-mm 25 --model pinhole --camera top --cell IN.toml --out OUT.toml
    patchmon calibrate extrinsics --images DIR --poses poses.json --arm left \\
        --board charuco --cols 5 --rows 4 --square-mm 35 --marker-mm 26 \\
        --mount-xyz 0,-0.07,0 --mount-rpy-deg 0,0,0 --cell IN.toml --out OUT.toml

``--cols`` / ``--rows`` count the board's *squares* (a 9×6-square chessboard has 8×5 inner
corners). ``--out`` equal to ``--cell`` (or ``--in-place``) updates the file in place after
copying it to ``<name>.bak``; another existing ``--out`` is replaced only with ``--force``. The
new file is checked by ``load_cell`` before anything is replaced. Errors are
:class:`~patchmon.errors.PatchmonError`\\ s that ``backend.cli.main`` prints as one line.
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import cv2
import numpy as np
import typer
from rich.table import Table

from backend.cli._common import ForceOpt, console, option_groups, progress
from patchmon.calibration import (
    BOARD_KINDS,
    CHARUCO,
    MODELS,
    Board,
    CalibrationError,
    board_from_mm,
    calibrate_arm_base,
    calibrate_intrinsics,
    detect_all,
    list_images,
    load_poses,
    read_gray,
)
from patchmon.camera import Camera
from patchmon.cell import intrinsics_toml, load_cell, pose_toml, update_cell_toml
from patchmon.errors import OutputExistsError
from patchmon.kinematics import TCP_FRAME, PiperKinematics, pose_xyz_rpy

log = logging.getLogger(__name__)

calibrate_app = typer.Typer(
    no_args_is_help=True,
    help="Calibrate cameras (intrinsics) and arm base poses (extrinsics) into the cell TOML.",
)

BoardOpt = Annotated[str, typer.Option("--board", help=f"Board kind: {' | '.join(BOARD_KINDS)}.")]
ColsOpt = Annotated[
    int, typer.Option("--cols", min=3, max=100, help="Squares across (not inner corners).")
]
RowsOpt = Annotated[
    int, typer.Option("--rows", min=3, max=100, help="Squares down (not inner corners).")
]
SquareOpt = Annotated[
    float, typer.Option("--square-mm", min=0.1, max=1000.0, help="Square size (mm).")
]
MarkerOpt = Annotated[
    float | None,
    typer.Option("--marker-mm", min=0.1, max=1000.0, help="ChArUco marker size (mm)."),
]
DictOpt = Annotated[
    str, typer.Option("--dict", help="ChArUco ArUco dictionary, e.g. 4X4_50, 5X5_100.")
]
ImagesOpt = Annotated[Path, typer.Option("--images", help="Folder of board images.")]
CellOpt = Annotated[Path, typer.Option("--cell", help="The cell TOML to start from.")]
OutOpt = Annotated[Path | None, typer.Option("--out", help="Where to write the updated cell TOML.")]
InPlaceOpt = Annotated[
    bool, typer.Option("--in-place", help="Update --cell itself (a .bak copy is kept).")
]
CameraOpt = Annotated[str, typer.Option("--camera", help="The cell's camera the images are from.")]
ReportOpt = Annotated[
    Path | None, typer.Option("--report", help="Also write the full result as JSON here.")
]


def _refuse_existing(path: Path, force: bool) -> None:
    if path.exists() and not force:
        raise OutputExistsError(f"{path} exists; add --force to replace it")


@dataclass(frozen=True)
class BoardOptions:
    """The calibration board's options (each command gives its own default board)."""

    board: BoardOpt = "charuco"
    cols: ColsOpt = 7
    rows: RowsOpt = 5
    square_mm: SquareOpt = 30.0
    marker_mm: MarkerOpt = None
    dictionary: DictOpt = "4X4_50"

    def make(self) -> Board:
        if self.board not in BOARD_KINDS:
            raise CalibrationError(f"--board must be one of {BOARD_KINDS}, got {self.board!r}")
        marker_mm = self.marker_mm if self.board == CHARUCO else None
        return board_from_mm(
            self.board, self.cols, self.rows, self.square_mm, marker_mm, self.dictionary
        )


@dataclass(frozen=True)
class CellOutput:
    """Where the updated cell TOML goes (and the JSON report, where asked for)."""

    out: OutOpt = None
    in_place: InPlaceOpt = False
    force: ForceOpt = False
    report: ReportOpt = None

    def path(self, cell: Path) -> Path:
        """The output path, checked before any work starts (the report's too)."""
        if self.report is not None:
            _refuse_existing(self.report, self.force)
        if not cell.is_file():
            raise CalibrationError(f"cell file {cell} does not exist (give --cell IN.toml)")
        if self.in_place:
            if self.out is not None and self.out.resolve() != cell.resolve():
                raise CalibrationError("give either --out or --in-place, not both")
            return cell
        if self.out is None:
            raise CalibrationError("give --out OUT.toml (or --in-place to update --cell itself)")
        if self.out.resolve() != cell.resolve():
            _refuse_existing(self.out, self.force)
        return self.out

    def write(self, cell: Path, dst: Path, report: dict, *, note: str, **entries: dict) -> None:
        """Write ``dst`` (``cell`` with ``entries``: ``cameras=`` / ``arms=``), then the
        report, and say where they went."""
        backup = update_cell_toml(cell, dst, overwrite=self.force, note=note, **entries)
        if self.report is not None:
            _refuse_existing(self.report, self.force)
            self.report.write_text(json.dumps(report, indent=2) + "\n")
        console.print(f"wrote {dst}" + (f" (the original is in {backup})" if backup else ""))


def _detect(folder: Path, board: Board, names: list[str] | None = None):
    files = list_images(folder)
    if names is not None:
        by_name = {p.name: p for p in files}
        files = [by_name[n] for n in names if n in by_name]
    with progress(transient=True) as bar:
        task = bar.add_task("finding the board", total=len(files))

        def images():
            for p in files:
                yield p.name, read_gray(p)
                bar.update(task, advance=1, description=f"finding the board: {p.name}")

        return detect_all(images(), board)


def _table(title: str, rows: list[tuple], columns: tuple[str, ...]) -> None:
    t = Table(title=title)
    for c in columns:
        t.add_column(c)
    for r in rows:
        t.add_row(*[f"{v:.3f}" if isinstance(v, float) else str(v) for v in r])
    console.print(t)


def _floats(text: str, n: int, opt: str) -> list[float]:
    try:
        vals = [float(v) for v in text.replace(" ", "").split(",")]
    except ValueError:
        vals = []
    if len(vals) != n or not all(math.isfinite(v) for v in vals):
        raise CalibrationError(f"{opt} takes {n} comma-separated numbers, got {text!r}")
    return vals


@calibrate_app.command("board")
@option_groups
def board_cmd(
    out: Annotated[Path, typer.Option("--out", help="PNG file to write.")],
    spec: BoardOptions = BoardOptions(),
    px_per_square: Annotated[int, typer.Option(min=8, max=1000, help="Pixels per square.")] = 120,
    force: ForceOpt = False,
) -> None:
    """Write a printable board image (print it at PX-PER-SQUARE pixels per SQUARE-MM)."""
    b = spec.make()
    _refuse_existing(out, force)
    img = b.image(px_per_square, px_per_square // 2)
    if not cv2.imwrite(str(out), img):
        raise CalibrationError(f"could not write {out} (use a .png name in a writable folder)")
    dpi = px_per_square / (spec.square_mm / 25.4)
    console.print(
        f"wrote {out}: {img.shape[1]}x{img.shape[0]} px; print at {dpi:.0f} dpi "
        f"for {spec.square_mm:g} mm squares, then measure a square and use that size"
    )


@calibrate_app.command("intrinsics")
@option_groups
def intrinsics_cmd(
    images: ImagesOpt,
    cell: CellOpt,
    spec: BoardOptions = BoardOptions(board="chessboard", cols=9, rows=6, square_mm=25.0),
    model: Annotated[str, typer.Option(help=f"Camera model: {' | '.join(MODELS)}.")] = "pinhole",
    k3: Annotated[bool, typer.Option("--k3", help="Fit the pinhole's k3 (wide lenses).")] = False,
    camera: CameraOpt = "top",
    dest: CellOutput = CellOutput(),
) -> None:
    """Fit a camera's intrinsics to board images; write them into the cell's cameras.CAMERA."""
    if model not in MODELS:
        raise CalibrationError(f"--model must be one of {MODELS}, got {model!r}")
    b = spec.make()
    dst = dest.path(cell)
    cfg = load_cell(cell)
    if camera not in cfg.cameras:
        raise CalibrationError(f"{cell} has no camera {camera!r} (it has {', '.join(cfg.cameras)})")
    found, skipped, size = _detect(images, b)
    if size is None:
        raise CalibrationError(f"none of the images in {images} could be read")
    res = calibrate_intrinsics(found, size, model, skipped=skipped, k3=k3)
    rows_ = [(n, e) for n, e in res.per_image_px.items()] + [
        (n, f"skipped: {why}") for n, why in res.skipped.items()
    ]
    _table(f"reprojection error per image (px), camera {camera}", rows_, ("image", "rms px"))
    i = res.intrinsics
    console.print(
        f"{model} {i.width}x{i.height}: fx {i.fx:.2f} fy {i.fy:.2f} cx {i.cx:.2f} cy {i.cy:.2f} "
        f"dist {[round(d, 5) for d in i.dist]}; rms {res.rms_px:.3f} px over {len(found)} "
        f"images ({len(skipped)} skipped)"
    )
    current = cfg.cameras[camera].intrinsics
    if (current.width, current.height) != (i.width, i.height):
        log.warning(
            "camera %s was %dx%d in the cell; the images are %dx%d",
            camera,
            current.width,
            current.height,
            i.width,
            i.height,
        )
    report = {
        "camera": camera,
        "intrinsics": intrinsics_toml(i),
        "rms_px": res.rms_px,
        "per_image_px": res.per_image_px,
        "skipped": res.skipped,
    }
    dest.write(
        cell,
        dst,
        report,
        cameras={camera: intrinsics_toml(i)},
        note=f"cameras.{camera}: {model} intrinsics from {len(found)} images of {images} "
        f"(rms {res.rms_px:.3f} px)",
    )


@calibrate_app.command("extrinsics")
@option_groups
def extrinsics_cmd(
    images: ImagesOpt,
    poses: Annotated[Path, typer.Option("--poses", help="JSON: image name -> q (rad).")],
    arm: Annotated[str, typer.Option("--arm", help="The arm the board is mounted on.")],
    cell: CellOpt,
    spec: BoardOptions = BoardOptions(board="charuco", cols=5, rows=4, square_mm=35.0),
    mount_xyz: Annotated[
        str, typer.Option(help="Board origin in the mount frame, x,y,z (m).")
    ] = "0,0,0",
    mount_rpy_deg: Annotated[
        str, typer.Option(help="Board orientation in the mount frame, roll,pitch,yaw (deg).")
    ] = "0,0,0",
    frame: Annotated[str, typer.Option(help="URDF frame the board is mounted on.")] = TCP_FRAME,
    refine_mount: Annotated[
        bool, typer.Option(help="Also fit the mount (given only roughly); needs varied tilts.")
    ] = False,
    camera: CameraOpt = "top",
    dest: CellOutput = CellOutput(),
) -> None:
    """Fit an arm's base pose (world frame of the cell's CAMERA pose) from images of a board on
    its gripper and the joints recorded with them; write arms.ARM base_xyz / base_rpy_deg."""
    b = spec.make()
    dst = dest.path(cell)
    cfg = load_cell(cell)
    if arm not in cfg.arms:
        raise CalibrationError(f"{cell} has no arm {arm!r} (it has {', '.join(cfg.arms)})")
    if camera not in cfg.cameras or cfg.cameras[camera].parent != "world":
        raise CalibrationError(f"--camera {camera!r} must be a world-mounted camera of {cell}")
    mount = pose_xyz_rpy(
        _floats(mount_xyz, 3, "--mount-xyz"), _floats(mount_rpy_deg, 3, "--mount-rpy-deg")
    )
    qs = load_poses(poses)
    found, skipped, _ = _detect(images, b, names=list(qs))
    on_disk = {p.name for p in list_images(images)}
    for name in qs:
        if name not in on_disk:
            skipped[name] = f"listed in {poses.name} but not in {images}"
    cam = cfg.cameras[camera]
    res = calibrate_arm_base(
        {n: (d, qs[n]) for n, d in found.items()},
        Camera(cam.intrinsics, cam.T_parent_cam),
        b,
        mount,
        kinematics=PiperKinematics(np.eye(4), cfg.arms[arm].urdf),
        frame=frame,
        refine_mount=refine_mount,
        skipped=skipped,
    )
    rows_ = [
        (n, res.per_image_px[n], res.per_image_mm[n], res.per_image_deg[n])
        for n in res.per_image_px
    ]
    rows_ += [(n, f"skipped: {why}", "", "") for n, why in res.skipped.items()]
    _table(
        f"arm {arm}: residual per image (board pose, PnP vs FK)",
        rows_,
        ("image", "rms px", "mm", "deg"),
    )
    entry = pose_toml(res.base, "base_")
    console.print(
        f"arm {arm} base: xyz {[round(v, 4) for v in entry['base_xyz']]} m, rpy "
        f"{[round(v, 3) for v in entry['base_rpy_deg']]} deg; rms {res.rms_px:.3f} px, "
        f"{res.rms_mm:.2f} mm, {res.rms_deg:.3f} deg over {len(res.per_image_px)} images"
    )
    if refine_mount:
        m = pose_toml(res.mount)
        console.print(
            f"fitted mount: xyz {[round(v, 4) for v in m['xyz']]} m, "
            f"rpy {[round(v, 3) for v in m['rpy_deg']]} deg"
        )
    report = {
        "arm": arm,
        **entry,
        "mount": pose_toml(res.mount),
        "mount_refined": refine_mount,
        "rms_px": res.rms_px,
        "rms_mm": res.rms_mm,
        "rms_deg": res.rms_deg,
        "per_image_px": res.per_image_px,
        "per_image_mm": res.per_image_mm,
        "per_image_deg": res.per_image_deg,
        "skipped": res.skipped,
    }
    dest.write(
        cell,
        dst,
        report,
        arms={arm: entry},
        note=f"arms.{arm}: base from {len(res.per_image_px)} images of {images} seen by "
        f"cameras.{camera} (rms {res.rms_px:.3f} px, {res.rms_mm:.2f} mm)",
    )
