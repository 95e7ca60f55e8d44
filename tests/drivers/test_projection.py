"""End to end: a world point the MuJoCo cell renders lands where patchmon's camera models
project it (top pinhole and the arm-borne fisheye wrist cameras), within 1 px.

A small red mocap sphere is moved around the scene; its pixels are found by differencing
against a render with the sphere parked behind the camera (robust to lighting and to what
lies behind it), and the centroid of that mask is compared with ``Camera.project``.
"""

from __future__ import annotations

import numpy as np
import pytest

from drivers.sim.scene import Body, SceneSpec
from drivers.sim.world import SimWorld
from patchmon.camera import Camera
from patchmon.contracts import ARMS

TOL_PX = 1.0
BIAS_PX = 0.35
"""Mean offset over all markers of one camera: catches a systematic half-pixel convention
error (principal point, pixel-centre origin) that a 1 px per-point bound would let through."""

MARKERS = {"marker_top": 0.010, "marker_far": 0.0065, "marker_near": 0.004}
"""Sphere radii (m): ~5 px in the top view at 1 m, ~4 px in the wrist views at 0.25/0.15 m."""

TOP_POINTS = [
    (-0.55, 0.65, 0.01),
    (0.55, 0.68, 0.05),
    (0.00, 0.30, 0.30),
    (0.45, 0.05, 0.12),
    (-0.60, -0.10, 0.02),
    (0.15, 0.55, 0.20),
    (-0.15, 0.62, 0.08),
    (0.50, 0.30, 0.25),
    (0.00, -0.10, 0.15),
]

# wrist: (x/z, y/z, depth) in the camera frame, spread over the fisheye's field of view
WRIST_POINTS = [
    (0.0, 0.0, 0.25),
    (0.35, 0.15, 0.25),
    (-0.5, -0.35, 0.25),
    (-1.0, 0.5, 0.25),
    (0.9, -0.5, 0.25),
    (0.0, -0.6, 0.25),
    (1.1, 0.3, 0.25),
    (0.3, -0.2, 0.15),
    (-0.4, 0.3, 0.15),
]


@pytest.fixture(scope="module")
def world(cell):
    spec = SceneSpec(cell, with_towel=False)
    for name, r in MARKERS.items():
        spec.bodies.append(
            Body(
                name=name,
                xml=f'<geom type="sphere" size="{r}" rgba="1 0 0 1" contype="0" conaffinity="0"/>',
                pos=(0.0, 0.3, 5.0),
                mocap=True,
            )
        )
    w = SimWorld(spec)
    for arm in ARMS:
        w.set_arm_q(arm, cell.arms[arm].home_q)
    yield w
    w.close()


def _park_behind(world: SimWorld, cam: Camera) -> None:
    """Every marker 1 m behind the camera: out of its view."""
    behind = cam.T_world_cam[:3, :3] @ [0.0, 0.0, -1.0] + cam.T_world_cam[:3, 3]
    for name in MARKERS:
        world.set_mocap(name, behind)
    world.forward()


def _marker_pixels(img: np.ndarray, background: np.ndarray) -> tuple[np.ndarray, int]:
    """Centroid (u, v) of the pixels the marker changed, and how many there are."""
    diff = np.abs(img.astype(np.int32) - background.astype(np.int32)).sum(axis=2)
    mask = diff > 40
    # only reddish changes count: the marker is pure red
    mask &= img[..., 0].astype(np.int32) > img[..., 1].astype(np.int32) + 30
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return np.full(2, np.nan), 0
    return np.array([xs.mean(), ys.mean()]), len(xs)


def _check(errors: list[tuple[tuple, np.ndarray]], what: str) -> None:
    report = "; ".join(f"{p}: du={e[0]:+.2f} dv={e[1]:+.2f}" for p, e in errors)
    worst = max(np.linalg.norm(e) for _, e in errors)
    assert worst <= TOL_PX, (
        f"{what}: rendered marker vs project() off by up to {worst:.2f} px ({report})"
    )
    bias = np.mean([e for _, e in errors], axis=0)
    assert np.linalg.norm(bias) <= BIAS_PX, f"{what}: systematic offset {bias} px ({report})"


def test_top_camera_projection_matches_render(cell, world):
    cam = cell.top_camera()
    _park_behind(world, cam)
    background = world.render_top()
    assert background.shape == (cam.height, cam.width, 3)
    r = MARKERS["marker_top"]
    errors = []
    for p in TOP_POINTS:
        world.set_mocap("marker_top", p)
        world.forward()
        centroid, n = _marker_pixels(world.render_top(), background)
        uv, depth = cam.project(p)
        assert cam.in_image(uv, margin=-10).all(), f"test point {p} is not well inside the image"
        expected_area = np.pi * (cam.intrinsics.fx * r / depth[0]) ** 2
        assert 0.7 * expected_area < n < 1.4 * expected_area, (
            f"marker at {p}: {n} pixels, expected ~{expected_area:.0f} (occluded or missing?)"
        )
        errors.append((p, centroid - uv[0]))
    _park_behind(world, cam)
    _check(errors, "top camera")


@pytest.mark.parametrize("arm", ARMS)
def test_wrist_camera_projection_matches_render(cell, world, arm):
    q = cell.arms[arm].home_q
    np.testing.assert_allclose(world.arm_q(arm), q, atol=1e-9)
    cam = cell.wrist_camera(arm, q)

    # the MuJoCo camera sits exactly where the cell's kinematics put it
    # (MuJoCo cameras look along -z with +y up: R_mj = R_cv @ diag(1, -1, -1))
    mj = world.data.cam(f"{arm}/wrist")
    np.testing.assert_allclose(mj.xpos, cam.T_world_cam[:3, 3], atol=1e-6)
    np.testing.assert_allclose(
        mj.xmat.reshape(3, 3) @ np.diag([1.0, -1.0, -1.0]), cam.T_world_cam[:3, :3], atol=1e-6
    )

    _park_behind(world, cam)
    background = world.render_wrist(arm)
    assert background.shape == (cam.height, cam.width, 3)
    errors = []
    for a, b, depth in WRIST_POINTS:
        name = "marker_near" if depth < 0.2 else "marker_far"
        p = cam.T_world_cam[:3, :3] @ (depth * np.array([a, b, 1.0])) + cam.T_world_cam[:3, 3]
        assert p[2] > 2 * MARKERS[name], f"test point {p} is not above the table"
        world.set_mocap(name, p)
        world.forward()
        centroid, n = _marker_pixels(world.render_wrist(arm), background)
        world.set_mocap(name, cam.T_world_cam[:3, :3] @ [0, 0, -1.0] + cam.T_world_cam[:3, 3])
        uv, _ = cam.project(p)
        assert cam.in_image(uv, margin=-8).all(), f"test point {(a, b, depth)} is not in the image"
        assert 20 <= n <= 120, f"{arm} wrist marker at {(a, b, depth)}: {n} pixels (occluded?)"
        errors.append(((a, b, depth), centroid - uv[0]))
    _park_behind(world, cam)
    _check(errors, f"{arm} wrist camera")
