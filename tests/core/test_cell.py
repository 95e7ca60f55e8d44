"""CellConfig: the default cell, its dict round trip, and errors that name the file."""

from __future__ import annotations

import json

import numpy as np
import pytest

from patchmon.camera import FISHEYE, PINHOLE
from patchmon.cell import DEFAULT_CELL, CellConfig, CellConfigError, load_cell
from patchmon.contracts import ARMS


def test_default_cell_layout(cell):
    assert set(cell.arms) == {"left", "right"}
    assert set(cell.cameras) == {"top", "wrist_left", "wrist_right"}
    top = cell.top
    assert top.parent == "world" and top.arm is None
    assert top.intrinsics.model == PINHOLE
    assert (top.intrinsics.width, top.intrinsics.height) == (640, 480)
    for arm in ARMS:
        wrist = cell.wrist(arm)
        assert wrist.arm == arm and wrist.parent_frame == "wrist_cam_mount"
        assert wrist.intrinsics.model == FISHEYE
        assert cell.arms[arm].home_q.shape == (7,)
        assert cell.arms[arm].kinematics().within_limits(cell.arms[arm].home_q)
    # the arms stand apart on the table's near edge
    x = {a: cell.arms[a].base[0, 3] for a in ARMS}
    assert x["left"] < 0 < x["right"]


def test_top_camera_sees_the_workspace(cell):
    cam = cell.top_camera()
    # the table's full depth (y) and all but its outermost 5 cm on either side (x)
    corners = cell.workspace.corners()
    corners[:, 0] = np.clip(corners[:, 0], -0.65, 0.65)
    uv, depth = cam.project(corners)
    assert np.all(depth > 0)
    assert cam.in_image(uv).all()
    bases = np.array([cell.arms[a].base[:3, 3] for a in ARMS])
    assert cam.in_image(cam.project(bases)[0]).all()
    # image right = world +x, image down = world -y
    (u0, v0), (u1, v1) = cam.project([[0.0, 0.3, 0.0], [0.1, 0.4, 0.0]])[0]
    assert u1 > u0 and v1 < v0


def test_wrist_camera_rides_on_the_arm(cell):
    arm = "left"
    kin = cell.arms[arm].kinematics()
    q = cell.arms[arm].home_q
    cam = cell.wrist_camera(arm, q)
    mount = kin.frame(q, "wrist_cam_mount")
    np.testing.assert_allclose(cam.T_world_cam, mount @ cell.wrist(arm).T_parent_cam, atol=1e-12)
    # the fingertips (beyond the tcp) are in front of the camera, in the bottom half
    tip = kin.tcp(q) @ [0, 0, 0.02, 1]
    uv, depth = cam.project(tip[:3])
    assert depth[0] > 0 and cam.in_image(uv).all() and uv[0, 1] > cam.height / 2
    moved = cell.wrist_camera(arm, q + np.r_[0.3, 0, 0, 0, 0, 0, 0])
    assert not np.allclose(moved.T_world_cam, cam.T_world_cam)


def test_unknown_wrist_arm_raises(cell):
    with pytest.raises(CellConfigError, match="middle"):
        cell.wrist("middle")


def _assert_same_cell(a: CellConfig, b: CellConfig) -> None:
    assert a.name == b.name and a.rate_hz == b.rate_hz
    assert a.corridor_tolerance == b.corridor_tolerance
    assert a.workspace == b.workspace
    assert set(a.arms) == set(b.arms) and set(a.cameras) == set(b.cameras)
    for name in a.arms:
        x, y = a.arms[name], b.arms[name]
        np.testing.assert_array_equal(x.base, y.base)
        np.testing.assert_array_equal(x.home_q, y.home_q)
        assert x.urdf == y.urdf and x.can_channel == y.can_channel
        assert x.holding_effort == y.holding_effort
    for name in a.cameras:
        x, y = a.cameras[name], b.cameras[name]
        assert x.intrinsics == y.intrinsics
        assert x.parent == y.parent and x.rate_hz == y.rate_hz
        np.testing.assert_array_equal(x.T_parent_cam, y.T_parent_cam)


def test_dict_round_trip(cell):
    again = CellConfig.from_dict(cell.to_dict())
    _assert_same_cell(cell, again)
    # through JSON, as stored in a recording's metadata
    via_json = CellConfig.from_dict(json.loads(json.dumps(cell.to_dict())))
    _assert_same_cell(cell, via_json)
    p = np.array([[0.1, 0.35, 0.05]])
    np.testing.assert_array_equal(
        via_json.top_camera().project(p)[0], cell.top_camera().project(p)[0]
    )
    q = cell.arms["right"].home_q
    np.testing.assert_allclose(
        via_json.wrist_camera("right", q).T_world_cam, cell.wrist_camera("right", q).T_world_cam
    )


def test_from_dict_malformed_raises(cell):
    d = cell.to_dict()
    del d["cameras"]["top"]["fx"]
    with pytest.raises(CellConfigError, match="fx"):
        CellConfig.from_dict(d)


# --------------------------------------------------------------------------- bad files


def _write(tmp_path, text: str, name: str = "cell.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_copy_of_default_loads(tmp_path):
    p = _write(tmp_path, DEFAULT_CELL.read_text(), "copy.toml")
    _assert_same_cell(load_cell(DEFAULT_CELL), load_cell(p))


def test_missing_field_names_file_and_field(tmp_path):
    text = DEFAULT_CELL.read_text()
    assert "base_xyz = [0.25, 0.0, 0.0]" in text
    p = _write(tmp_path, text.replace("base_xyz = [0.25, 0.0, 0.0]", ""), "no_base.toml")
    with pytest.raises(CellConfigError, match=r"no_base\.toml.*base_xyz"):
        load_cell(p)


def test_missing_camera_width_names_file(tmp_path):
    text = DEFAULT_CELL.read_text().replace("width = 640\n", "")
    p = _write(tmp_path, text, "no_width.toml")
    with pytest.raises(CellConfigError, match=r"no_width\.toml.*width"):
        load_cell(p)


def test_missing_workspace_names_file(tmp_path):
    text = DEFAULT_CELL.read_text().replace("[workspace]", "[table]")
    p = _write(tmp_path, text, "no_ws.toml")
    with pytest.raises(CellConfigError, match=r"no_ws\.toml.*workspace"):
        load_cell(p)


def test_invalid_toml_names_file(tmp_path):
    p = _write(tmp_path, 'name = "x"\n[arms.left\nbase_xyz = [0, 0', "broken.toml")
    with pytest.raises(CellConfigError, match=r"broken\.toml"):
        load_cell(p)


def test_missing_file_names_file(tmp_path):
    with pytest.raises(CellConfigError, match="absent.toml"):
        load_cell(tmp_path / "absent.toml")


def test_unknown_camera_parent_raises(tmp_path):
    text = DEFAULT_CELL.read_text()
    assert 'parent = "right/wrist_cam_mount"' in text
    bad = text.replace('parent = "right/wrist_cam_mount"', 'parent = "middle/wrist_cam_mount"')
    p = _write(tmp_path, bad, "bad_parent.toml")
    with pytest.raises(CellConfigError, match=r"bad_parent\.toml.*middle"):
        load_cell(p)


def test_camera_without_orientation_raises(tmp_path):
    text = DEFAULT_CELL.read_text()
    block = "forward = [0.0, 0.0, -1.0]\ndown = [0.0, -1.0, 0.0]\n"
    assert block in text
    p = _write(tmp_path, text.replace(block, ""), "no_orient.toml")
    with pytest.raises(CellConfigError, match=r"no_orient\.toml.*cameras\.top"):
        load_cell(p)


def test_missing_top_camera_raises(tmp_path):
    text = DEFAULT_CELL.read_text().replace("[cameras.top]", "[cameras.overhead]")
    p = _write(tmp_path, text, "no_top.toml")
    with pytest.raises(CellConfigError, match=r"no_top\.toml.*top"):
        load_cell(p)


def test_bad_home_q_raises(tmp_path):
    text = DEFAULT_CELL.read_text()
    old = "home_q = [0.0, 0.5, -0.9, 0.0, 1.2, 0.0, 0.07]"
    assert old in text
    p = _write(tmp_path, text.replace(old, "home_q = [0.0, 0.5]", 1), "short_home.toml")
    with pytest.raises(CellConfigError, match=r"short_home\.toml.*home_q"):
        load_cell(p)
