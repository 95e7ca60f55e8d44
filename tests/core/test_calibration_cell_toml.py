"""The cell TOML writer: a written cell loads back with the same numbers; calibration updates
replace only what they name, keep a backup when done in place, and never touch the original
on error."""

from __future__ import annotations

import numpy as np
import pytest

from patchmon.camera import Intrinsics
from patchmon.cell import (
    DEFAULT_CELL,
    CellConfigError,
    intrinsics_toml,
    load_cell,
    pose_toml,
    rpy_deg_from_matrix,
    update_cell_toml,
    write_cell_toml,
)
from patchmon.errors import OutputExistsError
from patchmon.kinematics import pose_xyz_rpy


def assert_same_cell(a, b):
    assert a.name == b.name and a.rate_hz == b.rate_hz
    assert a.corridor_tolerance == b.corridor_tolerance and a.workspace == b.workspace
    for n in a.arms:
        np.testing.assert_allclose(a.arms[n].base, b.arms[n].base, atol=1e-12)
        np.testing.assert_array_equal(a.arms[n].home_q, b.arms[n].home_q)
        assert a.arms[n].urdf.resolve() == b.arms[n].urdf.resolve()
        assert (a.arms[n].can_channel, a.arms[n].holding_effort) == (
            b.arms[n].can_channel,
            b.arms[n].holding_effort,
        )
    assert set(a.cameras) == set(b.cameras)
    for n in a.cameras:
        ca, cb = a.cameras[n], b.cameras[n]
        assert ca.intrinsics == cb.intrinsics and ca.parent == cb.parent
        np.testing.assert_allclose(ca.T_parent_cam, cb.T_parent_cam, atol=1e-12)


def test_write_then_load_gives_the_same_cell(cell, tmp_path):
    out = write_cell_toml(cell, tmp_path / "cell.toml")
    assert_same_cell(cell, load_cell(out))
    with pytest.raises(OutputExistsError):
        write_cell_toml(cell, out)
    write_cell_toml(load_cell(out), out, overwrite=True)
    assert_same_cell(cell, load_cell(out))


@pytest.mark.parametrize("rpy", [(0, 0, 90), (12.5, -33.0, 170.0), (-179, 89.9, -45), (0, 90, 30)])
def test_rpy_inverse(rpy):
    R = pose_xyz_rpy([0, 0, 0], rpy)[:3, :3]
    np.testing.assert_allclose(
        pose_xyz_rpy([0, 0, 0], rpy_deg_from_matrix(R))[:3, :3], R, atol=1e-9
    )


def test_update_in_place_keeps_a_backup_and_changes_only_what_it_names(tmp_path):
    src = tmp_path / "rig.toml"
    src.write_text(DEFAULT_CELL.read_text())
    before = load_cell(src)
    intr = Intrinsics("pinhole", 640, 480, 601.5, 600.25, 322.0, 241.0, (0.1, -0.2, 0, 0, 0))
    base = pose_xyz_rpy([-0.251, 0.004, 0.002], [0.3, -0.2, 90.5])
    backup = update_cell_toml(
        src,
        cameras={"top": intrinsics_toml(intr)},
        arms={"left": pose_toml(base, "base_")},
        note="intrinsics of top",
    )
    assert backup == tmp_path / "rig.toml.bak"
    assert backup.read_text() == DEFAULT_CELL.read_text()
    after = load_cell(src)
    assert after.top.intrinsics == intr  # fovy_deg gave way to the explicit numbers
    np.testing.assert_allclose(after.top.T_parent_cam, before.top.T_parent_cam, atol=1e-12)
    np.testing.assert_allclose(after.arms["left"].base, base, atol=1e-12)
    np.testing.assert_allclose(after.arms["right"].base, before.arms["right"].base)
    assert after.wrist("left").intrinsics == before.wrist("left").intrinsics
    assert src.read_text().startswith("# intrinsics of top\n# Written by patchmon")
    # a second in-place update keeps the first backup and makes a dated one
    second = update_cell_toml(src, arms={"right": pose_toml(base, "base_")})
    assert second != backup and second.name.endswith(".bak") and backup.exists()


def test_update_to_a_new_file_and_refusals(tmp_path):
    out = tmp_path / "out.toml"
    assert update_cell_toml(DEFAULT_CELL, out, arms={"left": {"base_xyz": [0, 0, 0]}}) is None
    assert load_cell(out).arms["left"].base[:3, 3].tolist() == [0, 0, 0]
    with pytest.raises(OutputExistsError):
        update_cell_toml(DEFAULT_CELL, out, arms={"left": {"base_xyz": [0, 0, 0]}})
    with pytest.raises(CellConfigError, match="no arm 'middle'"):
        update_cell_toml(DEFAULT_CELL, tmp_path / "x.toml", arms={"middle": {"base_xyz": [0] * 3}})
    assert not (tmp_path / "x.toml").exists()


def test_a_bad_update_leaves_the_original_untouched(tmp_path):
    src = tmp_path / "rig.toml"
    src.write_text(DEFAULT_CELL.read_text())
    text = src.read_text()
    bad = {"model": "pinhole", "width": 640, "height": 480, "fx": -1.0, "fy": 500.0}
    with pytest.raises(CellConfigError, match="would not load"):
        update_cell_toml(src, cameras={"top": bad})
    assert src.read_text() == text
    assert [p.name for p in tmp_path.iterdir()] == ["rig.toml"]  # no temp file left over


def test_relative_urdf_still_found_from_another_folder(tmp_path):
    rig = tmp_path / "rig"
    rig.mkdir()
    (rig / "my_piper.urdf").write_text(
        (DEFAULT_CELL.parent.parent / "assets" / "piper.urdf").read_text()
    )
    (rig / "cell.toml").write_text(DEFAULT_CELL.read_text().replace("piper.urdf", "my_piper.urdf"))
    out = tmp_path / "elsewhere" / "cell.toml"
    update_cell_toml(rig / "cell.toml", out, arms={"left": {"base_xyz": [-0.2, 0, 0]}})
    assert load_cell(out).arms["left"].urdf == (rig / "my_piper.urdf").resolve()
