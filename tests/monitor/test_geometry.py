"""The robot-geometry maps on the patch grid against the MuJoCo cell.

- The corridor P_t (eq. 5) of a known joint trajectory lands on the patches where the
  simulator renders the TCP, and is exactly zero far from the path.
- The self-motion support S_t covers the pixels the simulator renders for the arms
  (segmentation render), without covering most of the image.
- The ROI V covers the table's projection.
- Broken joint readings raise.

Renders are few and small: a segmentation render per configuration, and marker-only
renders (only the marker's geom group is drawn, so the gripper cannot occlude it).
"""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from drivers.sim.scene import Body, SceneSpec
from drivers.sim.world import SimWorld
from monitor.geometry import (
    PatchGrid,
    combined_self_motion,
    corridor,
    predicted_trajectory,
    roi_mask,
    self_motion_support,
)
from patchmon.contracts import ARMS
from patchmon.kinematics import KinematicsError

MARKER_GROUP = 3
TOWEL_TARGET = (0.24, 0.33, 0.06)
"""Above the towel's centre (SceneSpec.towel_xy)."""
ROWS = (0, 33, 67, 99)
"""Chunk rows the arm is put at: both ends and two odd rows the stride-2 corridor skips."""


@pytest.fixture(scope="module")
def world(cell):
    spec = SceneSpec(cell, with_towel=False)
    spec.bodies.append(
        Body(
            name="marker",
            xml=(
                '<geom type="sphere" size="0.006" rgba="1 0 0 1" contype="0" conaffinity="0" '
                f'group="{MARKER_GROUP}"/>'
            ),
            pos=(0.0, 1.25, 0.05),
            mocap=True,
        )
    )
    w = SimWorld(spec, render=False)
    for arm in ARMS:
        w.set_arm_q(arm, cell.arms[arm].home_q)
    intr = cell.top.intrinsics
    renderer = mujoco.Renderer(w.model, height=intr.height, width=intr.width)
    renderer.enable_segmentation_rendering()
    yield w, renderer
    renderer.close()
    w.close()


@pytest.fixture(scope="module")
def camera(cell):
    return cell.top_camera()


@pytest.fixture(scope="module")
def grid(camera):
    return PatchGrid.for_camera(camera)


@pytest.fixture(scope="module")
def reach_chunk(cell):
    """A 100-row joint-space lerp from the right arm's home pose to an IK solution above the
    towel, gripper closing on the way."""
    kin = cell.arms["right"].kinematics()
    home = cell.arms["right"].home_q
    q6, ok, err = kin.ik(TOWEL_TARGET, q0=home)
    assert ok, f"IK to {TOWEL_TARGET} did not converge ({err:.4f} m)"
    goal = np.concatenate([q6, [0.01]])
    s = np.linspace(0.0, 1.0, 100)[:, None]
    return (1 - s) * home[None] + s * goal[None]


def _segmentation(world, renderer, *, only_group: int | None = None) -> np.ndarray:
    """Geom id per pixel of the top view (-1: nothing)."""
    opt = mujoco.MjvOption()
    if only_group is not None:
        opt.geomgroup[:] = 0
        opt.geomgroup[only_group] = 1
    renderer.update_scene(world.data, camera="top", scene_option=opt)
    return renderer.render()[..., 0].copy()


# --------------------------------------------------------------------------- the patch grid


def test_patch_grid_maps_pixels_to_patches(grid):
    assert grid.shape == (16, 16)
    assert grid.patch_size == (40.0, 30.0)
    uv = np.array(
        [[-0.5, -0.5], [39.4, 29.4], [39.6, 29.6], [639.4, 479.4], [700, 10], [np.nan, 1]]
    )
    np.testing.assert_array_equal(
        grid.patch_of(uv), [[0, 0], [0, 0], [1, 1], [15, 15], [-1, -1], [-1, -1]]
    )
    region = np.zeros((16, 16), dtype=bool)
    region[2, 3] = region[4, 5] = True
    assert grid.box(region) == (119.5, 59.5, 239.5, 149.5)
    assert grid.box(np.zeros((16, 16), dtype=bool)) is None


def test_rasterize_points_is_an_area_coverage(grid):
    # a disc of radius 14 px in the middle of patch (5, 7): pi*14^2 / (40*30) of that patch
    centre = np.array([[7 * 40 + 19.5, 5 * 30 + 14.5]])
    cov = grid.rasterize_points(centre, 14.0)
    assert cov[5, 7] == pytest.approx(math.pi * 14**2 / 1200, rel=0.1)
    assert cov.sum() == pytest.approx(cov[5, 7])
    # a large disc covers its patch completely and spills over evenly
    big = grid.rasterize_points(centre, 45.0)
    assert big[5, 7] == 1.0
    assert big[5, 6] == pytest.approx(big[5, 8], abs=0.05)
    # joined points make a continuous band
    line = grid.rasterize_points(np.array([[20.0, 15.0], [620.0, 15.0]]), 5.0, join=True)
    assert (line[0] > 0.2).all() and line[1:].sum() == 0
    # full-resolution masks average the same way
    mask = np.zeros((480, 640), dtype=bool)
    mask[:15, :20] = True
    assert grid.to_patches(mask)[0, 0] == pytest.approx(0.25)


def test_predicted_trajectory_blends_the_first_rows_from_q():
    q = np.zeros(7)
    chunk = np.ones((10, 7))
    traj = predicted_trajectory(q, chunk, stride=2, blend_steps=3)
    # row 0 is q; then chunk rows 0, 2, 4, 6, 8 and the last row 9
    assert traj.shape == (7, 7)
    np.testing.assert_allclose(traj[:, 0], [0.0, 0.25, 0.75, 1.0, 1.0, 1.0, 1.0])
    np.testing.assert_allclose(predicted_trajectory(q, np.zeros((0, 7))), q[None])
    np.testing.assert_allclose(predicted_trajectory(q, chunk, blend_steps=0)[1], 1.0)


# --------------------------------------------------------------------------- corridor


def test_corridor_lands_where_the_simulator_renders_the_tcp(cell, world, camera, grid, reach_chunk):
    w, renderer = world
    kin = cell.arms["right"].kinematics()
    tol = cell.corridor_tolerance
    roi = roi_mask(camera, cell.workspace, grid)
    home = reach_chunk[0]
    P = corridor(kin, camera, home, reach_chunk, tolerance_m=tol, grid=grid, roi=roi)
    assert P.dtype == np.float32 and P.shape == (16, 16)
    assert P.min() >= 0.0 and P.max() <= 1.0

    marker_id = w.model.geom(w.model.body("marker").geomadr[0]).id
    try:
        for row in ROWS:
            q = reach_chunk[row]
            w.set_arm_q("right", q)
            tcp = w.site_pose("right/tcp")[:3, 3]
            # MuJoCo's TCP is Pinocchio's TCP: one kinematic model for sim and monitor
            np.testing.assert_allclose(tcp, kin.tcp(q)[:3, 3], atol=1e-6)
            w.set_mocap("marker", tcp)
            w.forward()
            seg = _segmentation(w, renderer, only_group=MARKER_GROUP)
            ys, xs = np.nonzero(seg == marker_id)
            assert len(xs) >= 10, f"row {row}: marker not rendered ({len(xs)} px)"
            centroid = np.array([[xs.mean(), ys.mean()]])
            ((i, j),) = grid.patch_of(centroid)
            assert i >= 0, f"row {row}: TCP {tcp} renders outside the image"
            assert P[i, j] > 0.5, (
                f"row {row}: the TCP renders in patch {(i, j)} where P = {P[i, j]:.2f}\n"
                f"{np.round(P, 1)}"
            )
    finally:
        w.set_arm_q("right", cell.arms["right"].home_q)
        w.set_mocap("marker", (0.0, 1.25, 0.05))
        w.forward()

    # far from the path (more than the tolerance + 2 patches, Chebyshev in patches) P is 0
    path = kin.tcp_path(reach_chunk)
    pts = np.vstack([path, path - [0.0, 0.0, 0.06]])
    uv, depth = camera.project(pts)
    r_px = camera.intrinsics.fx * tol / depth.min()
    pw, ph = grid.patch_size
    near = np.zeros((16, 16), dtype=bool)
    di, dj = math.ceil(r_px / ph) + 2, math.ceil(r_px / pw) + 2
    for i, j in grid.patch_of(uv):
        if i >= 0:
            near[max(0, i - di) : i + di + 1, max(0, j - dj) : j + dj + 1] = True
    far = ~near
    assert far.sum() > 100, "the test path covers too much of the image to test 'far'"
    assert (P[far] == 0).all(), f"corridor mass far from the path:\n{np.round(P, 2)}"
    assert (P > 0.5).sum() >= 4


def test_corridor_starts_at_the_current_state_and_respects_the_roi(cell, camera, grid, reach_chunk):
    kin = cell.arms["right"].kinematics()
    tol = cell.corridor_tolerance
    # the arm is still at home while the chunk already starts near the goal: with the servo
    # blend and row 0 = q the corridor still covers the current TCP
    late = reach_chunk[60:]
    P = corridor(kin, camera, reach_chunk[0], late, tolerance_m=tol, grid=grid)
    uv, _ = camera.project(kin.tcp(reach_chunk[0])[:3, 3])
    ((i, j),) = grid.patch_of(uv)
    assert P[i, j] > 0.5
    # an all-zero ROI removes everything; a one-patch ROI keeps just that patch
    assert not corridor(
        kin, camera, reach_chunk[0], late, tolerance_m=tol, grid=grid, roi=np.zeros((16, 16))
    ).any()
    only = np.zeros((16, 16))
    only[i, j] = 1.0
    Pm = corridor(kin, camera, reach_chunk[0], late, tolerance_m=tol, grid=grid, roi=only)
    assert Pm[i, j] == P[i, j] and np.count_nonzero(Pm) == 1


# --------------------------------------------------------------------------- self-motion


def _arm_support(cell, camera, grid, qs, chunks=None, effort=0.0):
    S = {}
    for arm in ARMS:
        kin = cell.arms[arm].kinematics()
        chunk = chunks[arm] if chunks else np.tile(qs[arm], (30, 1))
        S[arm] = self_motion_support(
            kin,
            camera,
            qs[arm],
            chunk,
            grid=grid,
            gripper_effort=effort,
            holding_threshold=cell.arms[arm].holding_effort,
        )
    return combined_self_motion(S["left"], S["right"])


@pytest.mark.parametrize("pose", ["home", "reach"])
def test_self_motion_support_covers_the_rendered_arms(cell, world, camera, grid, reach_chunk, pose):
    w, renderer = world
    qs = {arm: cell.arms[arm].home_q for arm in ARMS}
    if pose == "reach":
        qs["right"] = reach_chunk[-1]
    try:
        for arm in ARMS:
            w.set_arm_q(arm, qs[arm])
        seg = _segmentation(w, renderer)
    finally:
        for arm in ARMS:
            w.set_arm_q(arm, cell.arms[arm].home_q)
    arm_geoms = np.concatenate([w.geoms_of(f"{arm}/") for arm in ARMS])
    ys, xs = np.nonzero(np.isin(seg, arm_geoms))
    assert len(xs) > 5000, f"only {len(xs)} arm pixels rendered"

    S = _arm_support(cell, camera, grid, qs)
    assert S.dtype == np.float32 and S.min() >= 0.0 and S.max() <= 1.0
    ij = grid.patch_of(np.column_stack([xs, ys]))
    covered = float(np.mean(S[ij[:, 0], ij[:, 1]] >= 0.5))
    assert covered >= 0.95, f"S >= 0.5 on only {covered:.1%} of the arms' pixels ({pose})"
    share = float(np.mean(S >= 0.5))
    assert share < 0.40, f"S >= 0.5 on {share:.0%} of all patches ({pose})"


def test_self_motion_support_adds_the_future_sweep_and_a_held_object(
    cell, camera, grid, reach_chunk
):
    home = {arm: cell.arms[arm].home_q for arm in ARMS}
    still = _arm_support(cell, camera, grid, home)
    # the chunk's last rows are the goal: put the horizon there so the sweep must show
    far_chunk = np.repeat(reach_chunk[-1:], 20, axis=0)
    chunks = {"left": np.tile(home["left"], (20, 1)), "right": far_chunk}
    moving = _arm_support(cell, camera, grid, home, chunks)
    assert (moving >= still - 1e-6).all()
    kin = cell.arms["right"].kinematics()
    uv, _ = camera.project(kin.tcp(reach_chunk[-1])[:3, 3])
    ((i, j),) = grid.patch_of(uv)
    assert still[i, j] < 0.5 <= moving[i, j]
    holding = _arm_support(cell, camera, grid, home, chunks, effort=5.0)
    assert holding.sum() > moving.sum()


# --------------------------------------------------------------------------- ROI


def test_roi_covers_the_tables_projection(cell, world, camera, grid):
    w, renderer = world
    seg = _segmentation(w, renderer)
    table, floor = w.model.geom("table").id, w.model.geom("floor").id
    # per patch: the table's share of the pixels that show the table, the floor or nothing
    # (arms and objects standing on the table hide what is under them)
    visible = (seg == table) | (seg == floor) | (seg < 0)
    seen = grid.to_patches(visible)
    expected = grid.to_patches(seg == table) / np.maximum(seen, 1e-9)
    roi = roi_mask(camera, cell.workspace, grid)
    assert roi.dtype == np.float32 and roi.shape == (16, 16)
    judged = seen > 0.5
    assert judged.sum() > 200
    err = np.abs(roi - expected)[judged]
    assert err.max() < 0.1, (
        f"ROI vs rendered table:\n{np.round(np.where(judged, roi - expected, 0), 2)}"
    )
    assert (roi == 0).any() and (roi == 1).any()


# --------------------------------------------------------------------------- bad input


def test_nan_joint_readings_raise(cell, camera, grid):
    kin = cell.arms["right"].kinematics()
    q = cell.arms["right"].home_q.copy()
    chunk = np.tile(q, (10, 1))
    bad = q.copy()
    bad[2] = np.nan
    with pytest.raises(KinematicsError, match="NaN"):
        corridor(kin, camera, bad, chunk, tolerance_m=0.05, grid=grid)
    with pytest.raises(KinematicsError, match="NaN"):
        self_motion_support(
            kin, camera, bad, chunk, grid=grid, gripper_effort=0.0, holding_threshold=0.8
        )
    bad_chunk = chunk.copy()
    bad_chunk[4, 0] = np.inf
    with pytest.raises(KinematicsError, match="chunk"):
        corridor(kin, camera, q, bad_chunk, tolerance_m=0.05, grid=grid)
    with pytest.raises(ValueError, match="finite"):
        self_motion_support(
            kin, camera, q, chunk, grid=grid, gripper_effort=np.nan, holding_threshold=0.8
        )
