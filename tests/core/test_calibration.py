"""Calibration on images the simulated cell renders (MuJoCo, offscreen) of a board whose
geometry and poses are known: intrinsics of the top camera (pinhole, chessboard and ChArUco),
a fisheye (a wide pinhole render remapped through the fisheye model, as the sim's wrist
cameras are), and an arm's base pose from a board on its gripper. Plus the errors a user meets
and the sim board's default-off guarantee."""

from __future__ import annotations

import dataclasses
import json

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from drivers.sim.calibration_views import (
    SIM_CHARUCO,
    SIM_CHESSBOARD,
    SIM_FISHEYE,
    SIM_GRIPPER_BOARD,
    fisheye_views,
    gripper_mount,
    pose_error,
    render_board_views,
    rough_mount,
    to_gray,
    top_camera_views,
)
from drivers.sim.calibration_views import gripper_views as render_gripper_views
from drivers.sim.scene import (
    BOARD_ASSETS,
    BOARD_OFFSAMPLES,
    BoardBody,
    SceneSpec,
    board_geoms_xml,
    build_mjcf,
)
from patchmon.calibration import (
    Board,
    CalibrationError,
    board_from_mm,
    calibrate_arm_base,
    calibrate_intrinsics,
    calibrate_intrinsics_from_images,
    detect_all,
    load_poses,
)
from patchmon.camera import PINHOLE, Camera
from patchmon.cell import rpy_deg_from_matrix
from patchmon.errors import OutputExistsError, PatchmonError
from patchmon.kinematics import PiperKinematics, make_transform

CHESS, CHARUCO, GRIPPER_BOARD = SIM_CHESSBOARD, SIM_CHARUCO, SIM_GRIPPER_BOARD


def rel_err(a: float, b: float) -> float:
    return abs(a / b - 1)


@pytest.fixture(scope="session")
def chess_views(cell):
    v = top_camera_views(cell, CHESS)
    return v.T_cam_board[:-1], v.images


@pytest.fixture(scope="session")
def charuco_views(cell):
    v = top_camera_views(cell, CHARUCO)
    return v.T_cam_board[:-1], v.images


# --------------------------------------------------------------------------- the render


def test_rendered_corners_are_where_the_true_camera_projects_them(cell, chess_views):
    """The sim board is exact: detected corners lie on the true projection (no bias)."""
    poses, images = chess_views
    cam = cell.top_camera()
    checked = 0
    for T_cb, img in zip(poses, images, strict=False):
        det = CHESS.detect(to_gray(img))
        if det is None:
            continue
        T = cam.T_world_cam @ T_cb
        uv, _ = cam.project(det.object_points @ T[:3, :3].T + T[:3, 3])
        d = det.image_points - uv
        assert np.sqrt(np.mean(np.sum(d**2, axis=1))) < 0.3
        assert np.all(np.abs(d.mean(0)) < 0.15)
        checked += 1
    assert checked >= 10


def test_chessboard_turned_by_180_degrees_keeps_its_corner_ids(cell):
    """A 9×6 board (odd + even) seen upside down: corner ids still name the same corners."""
    W, H = CHESS.size
    R = Rotation.from_euler("xyz", [10, -8, 180], degrees=True).as_matrix()
    T_cb = make_transform(np.array([0.0, 0.0, 0.5]) - R @ [W / 2, H / 2, 0], R)
    (img, _) = render_board_views(cell, CHESS, [T_cb])
    det = CHESS.detect(to_gray(img))
    cam = cell.top_camera()
    T = cam.T_world_cam @ T_cb
    uv, _ = cam.project(det.object_points @ T[:3, :3].T + T[:3, 3])
    assert np.abs(det.image_points - uv).max() < 1.0


# --------------------------------------------------------------------------- intrinsics


@pytest.mark.parametrize("which", ["chessboard", "charuco"])
def test_pinhole_intrinsics_within_one_percent(cell, chess_views, charuco_views, which):
    board, (_, images) = (CHESS, chess_views) if which == "chessboard" else (CHARUCO, charuco_views)
    named = [(f"img_{k:02d}.png", to_gray(im)) for k, im in enumerate(images)]
    res = calibrate_intrinsics_from_images(named, board, PINHOLE)
    true, got = cell.top.intrinsics, res.intrinsics
    for key in ("fx", "fy", "cx", "cy"):
        assert rel_err(getattr(got, key), getattr(true, key)) < 0.01, (key, got, true)
    assert (got.width, got.height) == (640, 480) and got.model == PINHOLE
    assert res.rms_px < 0.5
    assert set(res.per_image_px) | set(res.skipped) == {n for n, _ in named}
    assert max(res.per_image_px.values()) < 1.0
    assert res.skipped[named[-1][0]] == "board not found"  # the empty view is listed, skipped
    assert len(res.per_image_px) >= 10


def test_fisheye_intrinsics_on_remapped_renders(cell):
    """MuJoCo renders pinhole only: a wide pinhole render remapped through a fisheye model
    (as the sim's wrist cameras are) is a true fisheye image of the board."""
    views = fisheye_views(cell, CHESS, 12)
    fish = views.intrinsics
    assert fish == SIM_FISHEYE
    named = views.gray()
    res = calibrate_intrinsics_from_images(named, CHESS, "fisheye")
    got = res.intrinsics
    assert got.model == "fisheye" and len(got.dist) == 4
    for key in ("fx", "fy", "cx", "cy"):
        assert rel_err(getattr(got, key), getattr(fish, key)) < 0.01, (key, got, fish)
    assert res.rms_px < 0.6
    # the fitted model maps pixels to rays like the true one wherever the board was seen
    seen = np.concatenate([CHESS.detect(g).image_points for n, g in named if n in res.per_image_px])
    off_axis = [
        np.degrees(np.arctan(np.linalg.norm(Camera(i, np.eye(4)).rays(seen), axis=1)))
        for i in (fish, got)
    ]
    assert off_axis[0].max() > 40  # the views reach far off the axis
    assert np.abs(off_axis[0] - off_axis[1]).max() < 0.4


def test_too_few_images_says_how_many_are_needed(chess_views):
    _, images = chess_views
    named = [(f"i{k}", to_gray(im)) for k, im in enumerate(images[1:4])] + [("blank", None)]
    with pytest.raises(CalibrationError, match=r"found in 3 of 4 images.*at least 4"):
        calibrate_intrinsics_from_images(named, CHESS, PINHOLE)
    found, skipped, size = detect_all(named, CHESS)
    assert skipped == {"blank": "not a readable image"} and size == (640, 480)
    with pytest.raises(CalibrationError, match="at least 6"):
        calibrate_intrinsics(found, size, "fisheye", skipped=skipped)


def test_board_errors_are_clear():
    with pytest.raises(CalibrationError, match="marker-mm"):
        board_from_mm("charuco", 7, 5, 30.0)
    with pytest.raises(CalibrationError, match="smaller than its square"):
        Board("charuco", 7, 5, 0.03, 0.04)
    with pytest.raises(CalibrationError, match="unknown ArUco dictionary"):
        Board("charuco", 7, 5, 0.03, 0.02, "9X9_1")
    with pytest.raises(CalibrationError, match="board must be one of"):
        Board("circles", 7, 5, 0.03)
    with pytest.raises(CalibrationError, match="at least 3 squares"):
        Board("chessboard", 2, 5, 0.03)


# --------------------------------------------------------------------------- extrinsics


@pytest.fixture(scope="session")
def gripper_views(cell):
    """The top camera's images of a board on the left gripper at 12 recorded configurations."""
    v = render_gripper_views(cell, "left", 12, board=GRIPPER_BOARD)
    assert np.array_equal(v.mount, gripper_mount(GRIPPER_BOARD))
    return v.arm, v.mount, list(zip(v.names, v.images, strict=True)), v.qs


@pytest.mark.parametrize("refine_mount", [False, True])
def test_arm_base_within_5mm_and_half_a_degree(cell, gripper_views, refine_mount):
    arm, mount, images, qs = gripper_views
    dets, skipped, _ = detect_all([(n, to_gray(im)) for n, im in images], GRIPPER_BOARD)
    assert len(dets) >= 10, skipped
    guess = mount
    if refine_mount:  # the mount known only roughly: 1.4 cm and 5.4° off
        guess = rough_mount(mount)
        assert 5.0 < pose_error(mount, guess)[1] < 6.0
    kin = PiperKinematics(np.eye(4), cell.arms[arm].urdf)
    res = calibrate_arm_base(
        {n: (d, qs[n]) for n, d in dets.items()},
        cell.top_camera(),
        GRIPPER_BOARD,
        guess,
        kinematics=kin,
        refine_mount=refine_mount,
    )
    mm, deg = pose_error(cell.arms[arm].base, res.base)
    assert mm < 5.0 and deg < 0.5, (mm, deg)
    assert res.rms_px < 0.6 and max(res.per_image_px.values()) < 1.5
    assert set(res.per_image_mm) == set(dets) and res.rms_mm < 5.0
    if refine_mount:
        assert pose_error(mount, res.mount)[0] < 5.0
    else:
        np.testing.assert_array_equal(res.mount, mount)


def test_arm_base_with_a_wrong_joint_record_shows_in_the_residuals(cell, gripper_views):
    arm, mount, images, qs = gripper_views
    dets, _, _ = detect_all([(n, to_gray(im)) for n, im in images], GRIPPER_BOARD)
    bad = dict(qs)
    first = sorted(dets)[0]
    bad[first] = bad[first] + np.r_[0.0, 0.0, 0.0, 0.0, 0.0, 0.3, 0.0]
    res = calibrate_arm_base(
        {n: (d, bad[n]) for n, d in dets.items()}, cell.top_camera(), GRIPPER_BOARD, mount
    )
    worst = max(res.per_image_px, key=res.per_image_px.get)
    assert worst == first and res.per_image_px[first] > 5 * np.median(
        list(res.per_image_px.values())
    )


def test_extrinsics_errors(cell, gripper_views):
    arm, mount, images, qs = gripper_views
    dets, _, _ = detect_all([(n, to_gray(im)) for n, im in images[:2]], GRIPPER_BOARD)
    obs = {n: (d, qs[n]) for n, d in dets.items()}
    with pytest.raises(CalibrationError, match="needs at least 3"):
        calibrate_arm_base(obs, cell.top_camera(), GRIPPER_BOARD, mount)
    with pytest.raises(CalibrationError, match="looks the same turned by 180"):
        calibrate_arm_base(obs, cell.top_camera(), Board("chessboard", 8, 6, 0.03), mount)
    # poses that all turn the gripper about one axis cannot tell the mount from the base
    dets, _, _ = detect_all([(n, to_gray(im)) for n, im in images], GRIPPER_BOARD)
    same = {n: (d, cell.arms[arm].home_q) for n, d in dets.items()}
    with pytest.raises(CalibrationError, match="too little"):
        calibrate_arm_base(same, cell.top_camera(), GRIPPER_BOARD, mount, refine_mount=True)


def test_pose_file_formats_and_errors(tmp_path):
    p = tmp_path / "poses.json"
    p.write_text('{"a.png": [0, 0.5, -0.9, 0, 1.2, 0, 0.05], "b.png": [0, 0, 0, 0, 0, 0]}')
    poses = load_poses(p)
    assert poses["a.png"].shape == (7,) and poses["b.png"].shape == (6,)
    p.write_text('{"poses": [{"image": "a.png", "q": [0, 0, 0, 0, 0, 0]}]}')
    assert list(load_poses(p)) == ["a.png"]
    for text, match in [
        ("{", "not valid JSON"),
        ('{"a.png": [0, 1]}', "must be 6 joint angles"),
        ('{"a.png": [0, 0, 0, 0, 0, "x"]}', "must be 6 joint angles"),
        ("[1, 2]", "expected"),
        ("{}", "lists no poses"),
    ]:
        p.write_text(text)
        with pytest.raises(CalibrationError, match=match):
            load_poses(p)
    with pytest.raises(CalibrationError, match="cannot read"):
        load_poses(tmp_path / "missing.json")


# --------------------------------------------------------------------------- sim board off


def test_sim_board_is_off_by_default_and_adds_only_itself(cell):
    """Without a board the MJCF is the task scene's (no board geoms, materials or
    multisampling); with one, removing the board's own text gives back that same MJCF."""
    for base in (SceneSpec(cell), SceneSpec(cell, with_towel=False)):
        off = build_mjcf(base)
        assert base.board is None and "board" not in off and 'offsamples="0"' in off
        for body, wrappers in (
            (BoardBody.from_board(CHESS), 1),  # a mocap body
            # a frame at the URDF frame and one for the mount pose
            (BoardBody.from_board(GRIPPER_BOARD, "left/tcp", gripper_mount(GRIPPER_BOARD)), 2),
        ):
            on = build_mjcf(dataclasses.replace(base, board=body))
            assert on != off
            stripped = on.replace(BOARD_ASSETS, "").replace(
                f'offsamples="{BOARD_OFFSAMPLES}"', 'offsamples="0"'
            )
            start = stripped.index(board_geoms_xml(body))
            end = start + len(board_geoms_xml(body))
            for _ in range(wrappers):
                start = stripped.rindex("<", 0, start)
                end = stripped.index(">", end) + 1
            assert stripped[:start] + stripped[end:] == off


def test_sim_board_parent_errors(cell):
    with pytest.raises(ValueError, match="not a fixed frame"):
        build_mjcf(SceneSpec(cell, board=BoardBody.from_board(CHESS, "left/link3")))
    with pytest.raises(ValueError, match="names no arm"):
        build_mjcf(SceneSpec(cell, board=BoardBody.from_board(CHESS, "middle/tcp")))


# --------------------------------------------------------------------------- the CLI


def _write_images(folder, images) -> None:
    folder.mkdir()
    for name, img in images:
        cv2.imwrite(str(folder / name), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))


def test_cli_intrinsics_then_extrinsics_into_the_cell(cell, tmp_path, charuco_views, gripper_views):
    """``patchmon calibrate intrinsics`` then ``extrinsics`` on PNG files, each updating the
    cell TOML the monitor loads (a wrong starting base is corrected)."""
    from typer.testing import CliRunner

    from backend.cli.calibrate import calibrate_app
    from patchmon.cell import DEFAULT_CELL, load_cell, pose_toml, update_cell_toml

    runner = CliRunner()
    _, views = charuco_views
    _write_images(tmp_path / "intr", [(f"v{k:02d}.png", im) for k, im in enumerate(views)])
    rig = tmp_path / "rig.toml"
    wrong = cell.arms["left"].base @ make_transform([0.03, -0.02, 0.01])
    update_cell_toml(DEFAULT_CELL, rig, arms={"left": pose_toml(wrong, "base_")})
    args = ["intrinsics", "--images", str(tmp_path / "intr"), "--board", "charuco"]
    args += ["--cols", "7", "--rows", "5", "--square-mm", "45", "--marker-mm", "33"]
    args += [
        "--cell",
        str(rig),
        "--out",
        str(tmp_path / "a.toml"),
        "--report",
        str(tmp_path / "r.json"),
    ]
    r = runner.invoke(calibrate_app, args)
    assert r.exit_code == 0, r.output
    assert "skipped: board not found" in r.output and "rms" in r.output
    got = load_cell(tmp_path / "a.toml").top.intrinsics
    assert rel_err(got.fx, cell.top.intrinsics.fx) < 0.01
    assert json.loads((tmp_path / "r.json").read_text())["skipped"] == {
        "v12.png": "board not found"
    }
    # the same output again: refused without --force, before any work
    r = runner.invoke(calibrate_app, args)
    assert isinstance(r.exception, OutputExistsError) and "--force" in str(r.exception)

    arm, mount, images, qs = gripper_views
    _write_images(tmp_path / "ext", images)
    poses = tmp_path / "poses.json"
    poses.write_text(json.dumps({n: q.tolist() for n, q in qs.items()}))
    xyz = ",".join(f"{v:.9f}" for v in mount[:3, 3])
    rpy = ",".join(f"{v:.9f}" for v in rpy_deg_from_matrix(mount[:3, :3]))
    args = ["extrinsics", "--images", str(tmp_path / "ext"), "--poses", str(poses)]
    args += ["--arm", arm, "--board", "charuco", "--cols", "5", "--rows", "4"]
    args += ["--square-mm", "35", "--marker-mm", "26", "--mount-xyz", xyz, "--mount-rpy-deg", rpy]
    args += ["--cell", str(rig), "--in-place"]
    r = runner.invoke(calibrate_app, args)
    assert r.exit_code == 0, r.output
    # the console wraps long paths at its width (a deeper tmp_path wraps elsewhere)
    assert (tmp_path / "rig.toml.bak").exists() and "rig.toml.bak" in "".join(r.output.split())
    mm, deg = pose_error(cell.arms[arm].base, load_cell(rig).arms[arm].base)
    assert mm < 5.0 and deg < 0.5


def test_cli_errors_are_clear(tmp_path):
    from typer.testing import CliRunner

    from backend.cli.calibrate import calibrate_app
    from patchmon.cell import DEFAULT_CELL

    runner = CliRunner()
    (tmp_path / "empty").mkdir()
    base = ["intrinsics", "--images", str(tmp_path / "empty"), "--cell", str(DEFAULT_CELL)]
    cases = [
        (base, "give --out"),
        (base + ["--out", str(tmp_path / "o.toml")], "holds no images"),
        (base + ["--out", str(tmp_path / "o.toml"), "--board", "charuco"], "--marker-mm"),
        (base + ["--out", str(tmp_path / "o.toml"), "--model", "kb8"], "--model must be"),
        (base + ["--out", str(tmp_path / "o.toml"), "--camera", "side"], "no camera 'side'"),
        (
            [
                "extrinsics",
                "--images",
                str(tmp_path),
                "--poses",
                str(tmp_path / "p.json"),
                "--arm",
                "left",
                "--marker-mm",
                "26",
                "--cell",
                str(DEFAULT_CELL),
                "--out",
                str(tmp_path / "o.toml"),
                "--mount-xyz",
                "1,2",
            ],
            "takes 3 comma-separated",
        ),
    ]
    for args, match in cases:
        r = runner.invoke(calibrate_app, args)
        assert r.exception is not None and match in str(r.exception), (args, r.output)
        assert isinstance(r.exception, PatchmonError)
    assert not (tmp_path / "o.toml").exists()
    r = runner.invoke(
        calibrate_app, ["board", "--out", str(tmp_path / "b.png"), "--marker-mm", "22"]
    )
    assert r.exit_code == 0, r.output
    img = cv2.imread(str(tmp_path / "b.png"), cv2.IMREAD_GRAYSCALE)
    det = Board("charuco", 7, 5, 0.03, 0.022).detect(img)  # the defaults: 7x5, 30 mm squares
    assert det is not None and len(det.ids) == 24
