"""Camera models: pinhole and fisheye projection, their inverses, and the fisheye remap."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from patchmon.camera import (
    FISHEYE,
    PINHOLE,
    Camera,
    CameraError,
    Intrinsics,
    fisheye_remap_tables,
    look_rotation,
)
from patchmon.kinematics import make_transform


def posed_camera(intr: Intrinsics) -> Camera:
    """A camera 1 m above the table, looking down and slightly sideways."""
    R = look_rotation([0.2, 0.1, -1.0], [0.0, -1.0, 0.0])
    return Camera(intr, make_transform([0.1, -0.2, 1.0], R))


def world_grid(cam: Camera, depths=(0.3, 0.8, 2.0), n: int = 7) -> np.ndarray:
    """World points on a grid of camera-frame directions (|x/z|, |y/z| <= 0.35) at depths."""
    s = np.linspace(-0.35, 0.35, n)
    pts = [[x * d, y * d, d] for d in depths for x in s for y in s]
    return (np.asarray(pts) @ cam.T_world_cam[:3, :3].T) + cam.T_world_cam[:3, 3]


# --------------------------------------------------------------------------- pinhole


def test_pinhole_from_fovy():
    intr = Intrinsics.pinhole_from_fovy(640, 480, 50.0)
    assert intr.model == PINHOLE
    assert (intr.cx, intr.cy) == (319.5, 239.5)
    assert intr.fx == intr.fy == pytest.approx(240 / math.tan(math.radians(25)))
    assert intr.fovy_deg == pytest.approx(50.0)
    cam = Camera(intr, np.eye(4))
    # a ray fovy/2 above the axis meets the image's top edge: v = -0.5 (pixel-centre origin)
    t = math.tan(math.radians(25))
    uv, depth = cam.project([[0.0, -t, 1.0], [0.0, t, 1.0], [0.0, 0.0, 3.0]])
    np.testing.assert_allclose(uv, [[319.5, -0.5], [319.5, 479.5], [319.5, 239.5]], atol=1e-9)
    np.testing.assert_allclose(depth, [1.0, 1.0, 3.0])


def test_pinhole_project_known_values_and_rays_roundtrip():
    intr = Intrinsics(PINHOLE, 640, 480, 500.0, 510.0, 321.0, 238.0)
    cam = posed_camera(intr)
    pts = world_grid(cam)
    uv, depth = cam.project(pts)
    pc = (pts - cam.T_world_cam[:3, 3]) @ cam.T_world_cam[:3, :3]  # camera frame, by hand
    np.testing.assert_allclose(depth, pc[:, 2], atol=1e-12)
    np.testing.assert_allclose(uv[:, 0], 500.0 * pc[:, 0] / pc[:, 2] + 321.0, atol=1e-6)
    np.testing.assert_allclose(uv[:, 1], 510.0 * pc[:, 1] / pc[:, 2] + 238.0, atol=1e-6)
    # back: ray * depth is the camera-frame point, and the pose takes it to the world point
    xy = cam.rays(uv)
    back = np.column_stack([xy * depth[:, None], depth])
    np.testing.assert_allclose(
        back @ cam.T_world_cam[:3, :3].T + cam.T_world_cam[:3, 3], pts, atol=1e-7
    )


def test_pinhole_with_distortion_rays_invert_project():
    intr = Intrinsics(PINHOLE, 640, 480, 500.0, 500.0, 319.5, 239.5, (-0.12, 0.03, 0.001, -0.0005))
    cam = posed_camera(intr)
    pts = world_grid(cam)
    uv, depth = cam.project(pts)
    pc = cam.to_camera(pts)
    np.testing.assert_allclose(cam.rays(uv), pc[:, :2] / pc[:, 2:], atol=1e-6)


def test_points_behind_camera_are_nan():
    cam = posed_camera(Intrinsics.pinhole_from_fovy(640, 480, 50.0))
    front = cam.T_world_cam @ [0.05, 0.02, 1.0, 1.0]
    behind = cam.T_world_cam @ [0.05, 0.02, -1.0, 1.0]
    on_plane = cam.T_world_cam @ [0.05, 0.02, 0.0, 1.0]
    uv, depth = cam.project(np.array([front, behind, on_plane])[:, :3])
    assert np.all(np.isfinite(uv[0]))
    assert np.all(np.isnan(uv[1])) and np.all(np.isnan(uv[2]))
    np.testing.assert_allclose(depth, [1.0, -1.0, 0.0], atol=1e-12)
    assert cam.in_image(uv).tolist() == [True, False, False]


def test_in_image_borders():
    cam = Camera(Intrinsics.pinhole_from_fovy(640, 480, 50.0), np.eye(4))
    e = 1e-6
    uv = np.array(
        [
            [-0.5, -0.5],  # outer corner of the top-left pixel
            [639.5, 479.5],  # outer corner of the bottom-right pixel
            [-0.5 - e, 100],
            [639.5 + e, 100],
            [100, -0.5 - e],
            [100, 479.5 + e],
            [np.nan, 100],
            [319.5, 239.5],
        ]
    )
    assert cam.in_image(uv).tolist() == [True, True, False, False, False, False, False, True]
    assert cam.in_image(uv, margin=1.0).tolist() == [True] * 6 + [False, True]
    assert cam.in_image(np.array([[-2.0, 0.0]]), margin=1.0).tolist() == [False]


# --------------------------------------------------------------------------- fisheye


def test_fisheye_known_value(cell):
    """Equidistant model by hand: r = f * theta * (1 + k1 theta^2 + k2 theta^4 + ...)."""
    intr = cell.wrist("left").intrinsics
    assert intr.model == FISHEYE
    cam = Camera(intr, np.eye(4))
    k1, k2, k3, k4 = intr.D
    for deg in (0.0, 10.0, 35.0, 60.0):
        th = math.radians(deg)
        r = th * (1 + k1 * th**2 + k2 * th**4 + k3 * th**6 + k4 * th**8)
        uv, _ = cam.project([[math.sin(th), 0.0, math.cos(th)], [0.0, -math.sin(th), math.cos(th)]])
        np.testing.assert_allclose(uv[0], [intr.cx + intr.fx * r, intr.cy], atol=1e-6)
        np.testing.assert_allclose(uv[1], [intr.cx, intr.cy - intr.fy * r], atol=1e-6)


def test_fisheye_rays_invert_project_across_fov(cell):
    intr = cell.wrist("right").intrinsics
    cam = posed_camera(intr)
    # every 10th pixel of the image, corners included → rays → points → pixels again
    u, v = np.meshgrid(
        np.r_[np.arange(0, intr.width, 10), intr.width - 1],
        np.r_[np.arange(0, intr.height, 10), intr.height - 1],
    )
    uv = np.column_stack([u.ravel(), v.ravel()]).astype(float)
    xy = cam.rays(uv)
    off_axis = np.degrees(np.arctan(np.hypot(xy[:, 0], xy[:, 1])))
    assert off_axis.max() == pytest.approx(65.0, abs=0.5)  # the corners see diagonal_fov/2
    for depth in (0.1, 1.5):
        pc = np.column_stack([xy * depth, np.full(len(xy), depth)])
        pw = pc @ cam.T_world_cam[:3, :3].T + cam.T_world_cam[:3, 3]
        uv2, d2 = cam.project(pw)
        np.testing.assert_allclose(d2, depth, atol=1e-9)
        np.testing.assert_allclose(uv2, uv, atol=1e-3)
        assert cam.in_image(uv2).all()
    # and the other way round: directions up to 64 deg off-axis
    rng = np.random.default_rng(0)
    th = np.radians(rng.uniform(0, 64, 300))
    ph = rng.uniform(-math.pi, math.pi, 300)
    dirs = np.column_stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)])
    uv, _ = cam.project(dirs @ cam.T_world_cam[:3, :3].T + cam.T_world_cam[:3, 3])
    np.testing.assert_allclose(cam.rays(uv), dirs[:, :2] / dirs[:, 2:], atol=1e-5)


def _gaussian_dot(w: int, h: int, uv: np.ndarray, sigma: float) -> np.ndarray:
    x = np.arange(w, dtype=np.float64)[None, :]
    y = np.arange(h, dtype=np.float64)[:, None]
    return np.exp(-((x - uv[0]) ** 2 + (y - uv[1]) ** 2) / (2 * sigma**2)).astype(np.float32)


def _centroid(img: np.ndarray) -> np.ndarray:
    w = np.where(img > 0.02, img, 0.0).astype(np.float64)
    ys, xs = np.indices(img.shape)
    return np.array([(xs * w).sum() / w.sum(), (ys * w).sum() / w.sum()])


def test_fisheye_remap_tables_put_a_dot_where_the_fisheye_projects_it(cell):
    fish = cell.wrist("left").intrinsics
    f = 0.75 * fish.fx
    pinhole = Intrinsics(PINHOLE, 446, 336, f, f, 222.5, 167.5)  # wide enough for every ray
    mx, my = fisheye_remap_tables(fish, pinhole)
    assert mx.shape == my.shape == (fish.height, fish.width) and mx.dtype == np.float32
    cam_p, cam_f = Camera(pinhole, np.eye(4)), Camera(fish, np.eye(4))
    tested = 0
    for x, y in [(0.0, 0.0), (0.31, -0.17), (-0.62, 0.22), (0.9, 0.55), (-1.0, -0.6), (0.05, 0.7)]:
        p = np.array([[x, y, 1.0]])
        uv_p, _ = cam_p.project(p)
        uv_f, _ = cam_f.project(p)
        assert cam_p.in_image(uv_p, margin=-12).all() and cam_f.in_image(uv_f, margin=-6).all()
        dot = _gaussian_dot(pinhole.width, pinhole.height, uv_p[0], sigma=2.5)
        out = cv2.remap(dot, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        err = np.linalg.norm(_centroid(out) - uv_f[0])
        assert err < 0.5, f"dot at {uv_f[0]} landed {err:.2f} px away"
        tested += 1
    assert tested == 6


def test_fisheye_remap_tables_need_the_right_models(cell):
    fish = cell.wrist("left").intrinsics
    pinhole = Intrinsics.pinhole_from_fovy(320, 240, 90.0)
    with pytest.raises(CameraError):
        fisheye_remap_tables(pinhole, fish)


# --------------------------------------------------------------------------- helpers


def test_look_rotation_is_proper():
    rng = np.random.default_rng(1)
    for _ in range(50):
        fwd, down = rng.normal(size=3), rng.normal(size=3)
        R = look_rotation(fwd, down)
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
        np.testing.assert_allclose(R[:, 2], fwd / np.linalg.norm(fwd), atol=1e-12)
        assert R[:, 1] @ down > 0  # y points as much "down" as it can
        assert abs(R[:, 1] @ R[:, 2]) < 1e-12
    # the cell's top camera: image right = world +x, image down = world -y
    R = look_rotation([0, 0, -1], [0, -1, 0])
    np.testing.assert_allclose(R, [[1, 0, 0], [0, -1, 0], [0, 0, -1]], atol=1e-12)


@pytest.mark.parametrize("down", [[0, 0, 2.0], [0, 0, -1.0]])
def test_look_rotation_rejects_parallel(down):
    with pytest.raises(CameraError, match="parallel"):
        look_rotation([0, 0, 1.0], down)


@pytest.mark.parametrize("model", [PINHOLE, FISHEYE])
@pytest.mark.parametrize("size", [(320, 240), (1280, 720), (200, 480)])
def test_scaled_intrinsics_scale_pixel_coordinates(model, size):
    if model == PINHOLE:
        intr = Intrinsics(PINHOLE, 640, 480, 510.0, 505.0, 322.3, 236.8, (-0.05, 0.01, 0, 0))
    else:
        intr = Intrinsics(FISHEYE, 640, 480, 300.0, 301.0, 318.0, 241.0, (0.02, -0.005, 0, 0))
    w, h = size
    sx, sy = w / 640, h / 480
    cam = posed_camera(intr)
    small = Camera(intr.scaled(w, h), cam.T_world_cam)
    assert (small.width, small.height) == (w, h)
    pts = world_grid(cam)
    uv, _ = cam.project(pts)
    uv2, _ = small.project(pts)
    # pixel centres: an image edge (-0.5) stays an image edge
    expect = np.column_stack([(uv[:, 0] + 0.5) * sx - 0.5, (uv[:, 1] + 0.5) * sy - 0.5])
    np.testing.assert_allclose(uv2, expect, atol=1e-6)
    np.testing.assert_array_equal(small.in_image(uv2), cam.in_image(uv))


def test_invalid_intrinsics_and_pose():
    with pytest.raises(CameraError):
        Intrinsics("orthographic", 640, 480, 500, 500, 320, 240)
    with pytest.raises(CameraError):
        Intrinsics(PINHOLE, 0, 480, 500, 500, 320, 240)
    with pytest.raises(CameraError):
        Intrinsics(FISHEYE, 640, 480, 500, 500, 320, 240, (0.1, 0.2))
    with pytest.raises(CameraError):
        Camera(Intrinsics.pinhole_from_fovy(640, 480, 50.0), np.eye(3))
