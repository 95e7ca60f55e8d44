"""PiperKinematics against AgileX's own FK (piper_sdk), and its IK, paths and sphere cover."""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest
from piper_sdk.kinematics.piper_fk import C_PiperForwardKinematics

from patchmon.kinematics import (
    GRIPPER_MAX_OPENING,
    KinematicsError,
    PiperKinematics,
    load_urdf,
    pose_xyz_rpy,
    transform_points,
)

ARM_JOINT_NAMES = tuple(f"joint{k}" for k in range(1, 7))
TCP_OFFSET = 0.1358


@pytest.fixture(scope="module")
def kin() -> PiperKinematics:
    return PiperKinematics()


def urdf_limits() -> tuple[np.ndarray, np.ndarray]:
    """Joint limits read from the URDF text (not from the Pinocchio model under test)."""
    desc = load_urdf()
    joints = [desc.joint(n) for n in ARM_JOINT_NAMES]
    return np.array([j.lower for j in joints]), np.array([j.upper for j in joints])


def random_q(rng: np.random.Generator, n: int) -> np.ndarray:
    lo, hi = urdf_limits()
    return rng.uniform(lo, hi, size=(n, 6))


def rot_angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    c = (np.trace(Ra.T @ Rb) - 1.0) / 2.0
    return math.degrees(math.acos(float(np.clip(c, -1.0, 1.0))))


# --------------------------------------------------------------------------- piper_sdk FK


def sdk_rpy_matrix(roll_deg: float, pitch_deg: float, yaw_deg: float) -> np.ndarray:
    """piper_sdk's Euler angles → rotation. Reading ``__MatrixToeula``: pitch =
    atan2(-R20, hypot(R00, R10)), yaw = atan2(R10, R00), roll = atan2(R21, R22): the
    fixed-axis X-Y-Z convention, R = Rz(yaw) @ Ry(pitch) @ Rx(roll)."""
    r, p, y = (math.radians(a) for a in (roll_deg, pitch_deg, yaw_deg))
    rx = np.array([[1, 0, 0], [0, math.cos(r), -math.sin(r)], [0, math.sin(r), math.cos(r)]])
    ry = np.array([[math.cos(p), 0, math.sin(p)], [0, 1, 0], [-math.sin(p), 0, math.cos(p)]])
    rz = np.array([[math.cos(y), -math.sin(y), 0], [math.sin(y), math.cos(y), 0], [0, 0, 1]])
    return rz @ ry @ rx


def test_sdk_euler_convention_is_rz_ry_rx():
    """The conversion used below inverts the SDK's own matrix → Euler code."""
    fk = C_PiperForwardKinematics(0x01)
    to_euler = fk._C_PiperForwardKinematics__MatrixToeula  # the SDK's private converter
    rng = np.random.default_rng(7)
    for _ in range(200):
        rpy = rng.uniform([-179, -89, -179], [179, 89, 179])
        T = np.eye(4)
        T[:3, :3] = sdk_rpy_matrix(*rpy)
        T[:3, 3] = rng.uniform(-100, 100, 3)
        out = to_euler(list(T.ravel()))  # the SDK's T is a row-major flat list
        np.testing.assert_allclose(out[:3], T[:3, 3], atol=1e-9)
        np.testing.assert_allclose(out[3:], rpy, atol=1e-6)


def test_flange_matches_piper_sdk_fk(kin):
    fk = C_PiperForwardKinematics(0x01)
    qs = random_q(np.random.default_rng(2024), 1000)
    pos_err, rot_err = [], []
    for q in qs:
        T = kin.flange(q)
        sdk = fk.CalFK(list(map(float, q)))[5]  # link6 = flange: [x, y, z mm, r, p, y deg]
        pos_err.append(np.linalg.norm(T[:3, 3] - np.asarray(sdk[:3]) / 1000.0))
        rot_err.append(rot_angle_deg(T[:3, :3], sdk_rpy_matrix(*sdk[3:])))
    assert max(pos_err) < 1e-3, (
        f"flange position differs from piper_sdk by {max(pos_err) * 1e3:.3f} mm"
    )
    assert max(rot_err) < 0.5, (
        f"flange orientation differs from piper_sdk by {max(rot_err):.3f} deg"
    )


def test_zero_pose_is_sdk_init_pose(kin):
    """piper_sdk documents the zero-configuration flange pose (dh_is_offset=1)."""
    x, y, z, r, p, yw = C_PiperForwardKinematics(0x01).init_pos
    T = kin.flange(np.zeros(6))
    np.testing.assert_allclose(T[:3, 3], np.array([x, y, z]) / 1000, atol=1e-3)
    assert rot_angle_deg(T[:3, :3], sdk_rpy_matrix(r, p, yw)) < 0.5


# --------------------------------------------------------------------------- configuration


def test_q_full_maps_opening_to_fingers(kin):
    q = np.array([0.1, 0.5, -0.9, 0.2, 0.3, -0.4, 0.04])
    full = kin.q_full(q)
    assert full.shape == (kin.model.nq,)
    np.testing.assert_allclose(full[:6], q[:6])
    ids = [kin.model.getJointId(n) for n in ("joint7", "joint8")]
    idx = [kin.model.idx_qs[i] for i in ids]
    assert full[idx[0]] == pytest.approx(0.02)
    assert full[idx[1]] == pytest.approx(-0.02)
    # a 6-vector means a closed gripper; an opening beyond the hardware range is clamped
    np.testing.assert_allclose(kin.q_full(q[:6])[idx], [0.0, 0.0])
    wide = kin.q_full(np.r_[q[:6], 0.5])
    np.testing.assert_allclose(wide[idx], [GRIPPER_MAX_OPENING / 2, -GRIPPER_MAX_OPENING / 2])


def test_fingers_move_apart_by_the_opening(kin):
    """The URDF fingers' world positions are separated by exactly the commanded opening."""
    q = np.array([0.3, 1.0, -1.2, 0.1, 0.4, 0.2, 0.0])
    closed = kin.link_poses(q)
    q[6] = 0.05
    opened = kin.link_poses(q)
    d_closed = np.linalg.norm(closed["link7"][:3, 3] - closed["link8"][:3, 3])
    d_open = np.linalg.norm(opened["link7"][:3, 3] - opened["link8"][:3, 3])
    assert d_closed == pytest.approx(0.0, abs=1e-9)
    assert d_open == pytest.approx(0.05, abs=1e-9)


@pytest.mark.parametrize("joint", range(6))
def test_nan_q_raises(kin, joint):
    q = np.zeros(7)
    q[joint] = np.nan
    with pytest.raises(KinematicsError, match="NaN"):
        kin.flange(q)


@pytest.mark.parametrize("shape", [(5,), (8,), (2, 7), ()])
def test_wrong_shape_raises(kin, shape):
    with pytest.raises(KinematicsError, match="shape"):
        kin.q_full(np.zeros(shape))


# --------------------------------------------------------------------------- frames


def test_tcp_is_along_flange_z(kin):
    for q in random_q(np.random.default_rng(11), 50):
        F, T = kin.flange(q), kin.tcp(q)
        np.testing.assert_allclose(T[:3, 3], F[:3, 3] + TCP_OFFSET * F[:3, 2], atol=1e-9)
        np.testing.assert_allclose(T[:3, :3], F[:3, :3], atol=1e-9)
        assert np.linalg.norm(T[:3, 3] - F[:3, 3]) == pytest.approx(TCP_OFFSET, abs=1e-9)


def test_tcp_path_equals_per_step_tcp(kin):
    rng = np.random.default_rng(5)
    a, b = random_q(rng, 2)
    s = np.linspace(0, 1, 25)[:, None]
    traj = np.hstack([a + s * (b - a), np.full((25, 1), 0.03)])  # (T, 7)
    path = kin.tcp_path(traj)
    assert path.shape == (25, 3)
    np.testing.assert_allclose(path, [kin.tcp(q)[:3, 3] for q in traj], atol=1e-12)
    np.testing.assert_allclose(kin.tcp_path(traj[:, :6]), path, atol=1e-12)
    with pytest.raises(KinematicsError):
        kin.tcp_path(traj[0])


def test_base_pose_is_applied(kin):
    base = pose_xyz_rpy([-0.25, 0.1, 0.02], [3.0, -5.0, 90.0])
    mounted = PiperKinematics(base)
    rng = np.random.default_rng(9)
    qs = random_q(rng, 10)
    for q in qs:
        np.testing.assert_allclose(mounted.tcp(q), base @ kin.tcp(q), atol=1e-12)
        np.testing.assert_allclose(mounted.flange(q), base @ kin.flange(q), atol=1e-12)
        local, world = kin.link_poses(q), mounted.link_poses(q)
        assert local.keys() == world.keys()
        for name in local:
            np.testing.assert_allclose(world[name], base @ local[name], atol=1e-12)
    np.testing.assert_allclose(
        mounted.tcp_path(qs), transform_points(base, kin.tcp_path(qs)), atol=1e-12
    )
    with pytest.raises(KinematicsError):
        PiperKinematics(np.eye(3))


# --------------------------------------------------------------------------- inverse kinematics


def _min_singular_value(kin: PiperKinematics, q: np.ndarray) -> float:
    fid = kin.model.getFrameId("tcp")
    J = pin.computeFrameJacobian(
        kin.model, kin.data, kin.q_full(q), fid, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
    )[:, :6]
    return float(np.linalg.svd(J * np.array([1, 1, 1, 0.3, 0.3, 0.3])[:, None])[1][-1])


def test_ik_round_trip(kin):
    """FK → pose → IK from a perturbed seed → FK gives the pose back. Every sample must land
    within 1 mm / 1 deg; the well-conditioned ones must also report convergence."""
    rng = np.random.default_rng(42)
    lo, hi = urdf_limits()
    well_conditioned = 0
    for q in random_q(rng, 30):
        target = kin.tcp(q)
        q0 = np.clip(q + rng.uniform(-0.15, 0.15, 6), lo, hi)
        q_ik, converged, err = kin.ik(target[:3, 3], target[:3, :3], q0=q0)
        got = kin.tcp(q_ik)
        assert kin.within_limits(q_ik)
        assert np.linalg.norm(got[:3, 3] - target[:3, 3]) < 1e-3
        assert rot_angle_deg(got[:3, :3], target[:3, :3]) < 1.0
        assert err == pytest.approx(np.linalg.norm(got[:3, 3] - target[:3, 3]), abs=1e-3)
        if _min_singular_value(kin, q) > 0.01:
            well_conditioned += 1
            assert converged, f"IK did not converge from q0={q0} (target from q={q})"
    assert well_conditioned >= 15


def test_ik_position_only_and_with_base():
    base = pose_xyz_rpy([0.25, 0.0, 0.0], [0.0, 0.0, 90.0])
    kin = PiperKinematics(base)
    q = np.array([0.2, 1.1, -1.3, 0.3, 0.6, -0.2])
    target = kin.tcp(q)[:3, 3]
    q_ik, converged, _ = kin.ik(target, q0=q + 0.1)
    assert converged
    np.testing.assert_allclose(kin.tcp(q_ik)[:3, 3], target, atol=1e-3)


# --------------------------------------------------------------------------- sphere cover


def test_body_spheres_cover_collision_cylinders(kin):
    desc = kin.description
    cylinders = [g for g in desc.geoms if g.collision and g.kind == "cylinder"]
    assert len(cylinders) >= 10
    base = pose_xyz_rpy([0.25, 0.0, 0.0], [0.0, 0.0, 90.0])
    mounted = PiperKinematics(base)
    for q in [
        np.array([0.0, 0.5, -0.9, 0.0, 1.2, 0.0, 0.07]),
        *random_q(np.random.default_rng(3), 5),
    ]:
        centers, radii, index = mounted.body_spheres(q)
        assert centers.shape == (len(radii), 3) and index.shape == radii.shape
        assert np.all(np.isfinite(centers)) and np.all(radii > 0)
        poses = mounted.link_poses(q)
        for g in cylinders:
            half = g.size[1] / 2
            ends_local = transform_points(g.origin, [[0, 0, -half], [0, 0, half]])
            ends = transform_points(poses[g.link], ends_local)
            d = np.linalg.norm(ends[:, None, :] - centers[None, :, :], axis=2) - radii[None, :]
            worst = d.min(axis=1).max()
            assert worst <= 1e-3, f"{g.link}/{g.name} axis end sticks out {worst * 1e3:.1f} mm"
            # the covering spheres of this geom belong to its own link
            link_k = mounted.cover_links.index(g.link)
            own = index == link_k
            d_own = np.linalg.norm(ends[:, None] - centers[own][None], axis=2) - radii[own]
            assert d_own.min(axis=1).max() <= 1e-3


def test_body_spheres_link_filter(kin):
    q = np.zeros(6)
    _, radii_all, _ = kin.body_spheres(q)
    _, radii, index = kin.body_spheres(q, links=("link6",))
    assert 0 < len(radii) < len(radii_all)
    assert set(index.tolist()) == {kin.cover_links.index("link6")}


# --------------------------------------------------------------------------- URDF parsing


def test_load_urdf_malformed_names_file(tmp_path):
    bad = tmp_path / "broken_piper.urdf"
    bad.write_text('<robot name="x"><link name="a">')
    with pytest.raises(KinematicsError, match="broken_piper.urdf"):
        load_urdf(bad)


def test_load_urdf_unsupported_geometry_names_file(tmp_path):
    bad = tmp_path / "mesh_piper.urdf"
    bad.write_text(
        '<robot name="x"><link name="a"><visual><geometry><mesh filename="a.stl"/>'
        "</geometry></visual></link></robot>"
    )
    with pytest.raises(KinematicsError, match=r"mesh_piper\.urdf.*mesh"):
        load_urdf(bad)


def test_load_urdf_missing_file(tmp_path):
    with pytest.raises(KinematicsError, match="nowhere.urdf"):
        load_urdf(tmp_path / "nowhere.urdf")
