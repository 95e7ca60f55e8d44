"""Piper kinematics: the project's URDF, parsed once, and a Pinocchio model built from it.

One implementation, used everywhere (DESIGN.md): the simulator builds its MuJoCo bodies from
:func:`load_urdf`, the monitor's corridor and self-motion support use :class:`PiperKinematics`
for FK, the scripted policies use its IK, and the 3D view draws the same primitive shapes.

A 7-vector ``q`` is 6 joint angles + the gripper opening (m); the URDF's two prismatic fingers
each take half of the opening (joint7 = +o/2, joint8 = -o/2).
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import numpy as np
import numpy.typing as npt
import pinocchio as pin

from patchmon.contracts import ARM_JOINTS, JOINT_DIM
from patchmon.errors import PatchmonError

PIPER_URDF = Path(__file__).parent / "assets" / "piper.urdf"
GRIPPER_MAX_OPENING = 0.07
TCP_FRAME = "tcp"
FLANGE_FRAME = "link6"
WRIST_CAM_FRAME = "wrist_cam_mount"

Mat4 = npt.NDArray[np.float64]


class KinematicsError(PatchmonError, ValueError):
    pass


# --------------------------------------------------------------------------- transforms


def rpy_matrix(roll: float, pitch: float, yaw: float) -> npt.NDArray[np.float64]:
    """URDF fixed-axis roll-pitch-yaw: R = Rz(yaw) @ Ry(pitch) @ Rx(roll)."""
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return rz @ ry @ rx


def make_transform(xyz=(0.0, 0.0, 0.0), rot: npt.ArrayLike | None = None) -> Mat4:
    T = np.eye(4)
    T[:3, 3] = np.asarray(xyz, dtype=np.float64)
    if rot is not None:
        T[:3, :3] = np.asarray(rot, dtype=np.float64)
    return T


def pose_xyz_rpy(xyz, rpy_deg) -> Mat4:
    """A 4×4 pose from a position (m) and URDF-style roll/pitch/yaw in degrees."""
    r, p, y = (math.radians(float(a)) for a in rpy_deg)
    return make_transform(xyz, rpy_matrix(r, p, y))


def transform_points(T: Mat4, points: npt.ArrayLike) -> npt.NDArray[np.float64]:
    pts = np.asarray(points, dtype=np.float64)
    return pts @ T[:3, :3].T + T[:3, 3]


# --------------------------------------------------------------------------- URDF description


@dataclass(frozen=True)
class UrdfGeom:
    """A primitive shape of a link. ``size``: box (sx, sy, sz) full extents; cylinder
    (radius, length) along the local z axis; sphere (radius,)."""

    link: str
    name: str
    kind: str
    size: tuple[float, ...]
    origin: Mat4
    rgba: tuple[float, float, float, float]
    collision: bool


@dataclass(frozen=True)
class UrdfJoint:
    name: str
    kind: str
    parent: str
    child: str
    origin: Mat4
    axis: tuple[float, float, float]
    lower: float
    upper: float
    effort: float
    velocity: float


@dataclass(frozen=True)
class UrdfInertial:
    link: str
    origin: Mat4
    mass: float
    inertia: tuple[float, float, float, float, float, float]
    """ixx, iyy, izz, ixy, ixz, iyz"""


@dataclass(frozen=True)
class RobotDescription:
    name: str
    root: str
    links: tuple[str, ...]
    joints: tuple[UrdfJoint, ...]
    geoms: tuple[UrdfGeom, ...]
    inertials: dict[str, UrdfInertial]

    def children(self, link: str) -> list[UrdfJoint]:
        return [j for j in self.joints if j.parent == link]

    def joint(self, name: str) -> UrdfJoint:
        for j in self.joints:
            if j.name == name:
                return j
        raise KinematicsError(f"no joint {name!r} in {self.name}")


def _origin(el: ET.Element | None) -> Mat4:
    if el is None:
        return np.eye(4)
    xyz = [float(v) for v in el.get("xyz", "0 0 0").split()]
    rpy = [float(v) for v in el.get("rpy", "0 0 0").split()]
    return make_transform(xyz, rpy_matrix(*rpy))


def _geometry(el: ET.Element, where: str) -> tuple[str, tuple[float, ...]]:
    g = el.find("geometry")
    if g is None or len(g) != 1:
        raise KinematicsError(f"{where}: expected exactly one <geometry> shape")
    shape = g[0]
    if shape.tag == "box":
        return "box", tuple(float(v) for v in shape.get("size", "").split())
    if shape.tag == "cylinder":
        return "cylinder", (float(shape.get("radius")), float(shape.get("length")))
    if shape.tag == "sphere":
        return "sphere", (float(shape.get("radius")),)
    raise KinematicsError(f"{where}: unsupported geometry <{shape.tag}> (primitives only)")


@cache
def load_urdf(path: Path = PIPER_URDF) -> RobotDescription:
    """Parse a primitive-shape URDF into a :class:`RobotDescription`."""
    try:
        root = ET.parse(path).getroot()
    except (OSError, ET.ParseError) as exc:
        raise KinematicsError(f"cannot read URDF {path}: {exc}") from exc
    links, geoms, inertials = [], [], {}
    for link in root.findall("link"):
        name = link.get("name")
        links.append(name)
        for tag in ("visual", "collision"):
            for k, el in enumerate(link.findall(tag)):
                kind, size = _geometry(el, f"{path}: link {name} {tag} {k}")
                color = el.find("material/color")
                rgba = (
                    tuple(float(v) for v in color.get("rgba").split())
                    if color is not None
                    else (0.7, 0.7, 0.7, 1.0)
                )
                geoms.append(
                    UrdfGeom(
                        link=name,
                        name=el.get("name", f"{tag}{k}"),
                        kind=kind,
                        size=size,
                        origin=_origin(el.find("origin")),
                        rgba=rgba,
                        collision=(tag == "collision"),
                    )
                )
        inert = link.find("inertial")
        if inert is not None:
            i = inert.find("inertia")
            inertials[name] = UrdfInertial(
                link=name,
                origin=_origin(inert.find("origin")),
                mass=float(inert.find("mass").get("value")),
                inertia=tuple(float(i.get(k)) for k in ("ixx", "iyy", "izz", "ixy", "ixz", "iyz")),
            )
    joints = []
    for j in root.findall("joint"):
        lim = j.find("limit")
        axis = j.find("axis")
        joints.append(
            UrdfJoint(
                name=j.get("name"),
                kind=j.get("type"),
                parent=j.find("parent").get("link"),
                child=j.find("child").get("link"),
                origin=_origin(j.find("origin")),
                axis=tuple(
                    float(v) for v in (axis.get("xyz") if axis is not None else "1 0 0").split()
                ),
                lower=float(lim.get("lower", 0)) if lim is not None else 0.0,
                upper=float(lim.get("upper", 0)) if lim is not None else 0.0,
                effort=float(lim.get("effort", 0)) if lim is not None else 0.0,
                velocity=float(lim.get("velocity", 0)) if lim is not None else 0.0,
            )
        )
    children = {j.child for j in joints}
    roots = [name for name in links if name not in children]
    if len(roots) != 1:
        raise KinematicsError(f"{path}: expected one root link, found {roots}")
    return RobotDescription(
        name=root.get("name", "robot"),
        root=roots[0],
        links=tuple(links),
        joints=tuple(joints),
        geoms=tuple(geoms),
        inertials=inertials,
    )


def geom_spheres(geom: UrdfGeom) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """Cover a primitive with spheres (conservatively), in the link frame: ``(centers, radii)``.

    Used wherever a cheap, conservative stand-in for the arm's volume is needed: the monitor's
    self-motion support, the simulator's obstacle-to-arm distances, the 3D view.
    """
    if geom.kind == "sphere":
        local = np.zeros((1, 3))
        radii = np.array([geom.size[0]])
    elif geom.kind == "cylinder":
        r, length = geom.size
        n = max(2, int(math.ceil(length / max(r, 1e-3))) + 1)
        local = np.zeros((n, 3))
        local[:, 2] = (
            np.linspace(-length / 2 + r * 0.5, length / 2 - r * 0.5, n) if length > r else 0
        )
        # reach the rim of the end caps and the gaps between sphere centres
        gap = (length - r) / (n - 1) / 2 if length > r else length / 2
        radii = np.full(n, math.hypot(r, max(gap, r * 0.5)))
    elif geom.kind == "box":
        half = np.asarray(geom.size) / 2
        order = np.argsort(half)[::-1]
        long_axis, r = order[0], float(max(half[order[1]], 1e-3))
        n = max(1, int(math.ceil(2 * half[long_axis] / r)))
        local = np.zeros((n, 3))
        if n > 1:
            local[:, long_axis] = np.linspace(-half[long_axis] + r / 2, half[long_axis] - r / 2, n)
        # half the spacing along the long axis (or the whole half-length for one sphere)
        along = half[long_axis] if n == 1 else max(r / 2, (2 * half[long_axis] - r) / (n - 1) / 2)
        radii = np.full(n, float(np.linalg.norm([half[order[1]], half[order[2]], along])))
    else:  # pragma: no cover - guarded by _geometry
        raise KinematicsError(f"unknown geom kind {geom.kind}")
    return transform_points(geom.origin, local), radii


# --------------------------------------------------------------------------- Pinocchio model


@cache
def _pin_model(path: Path) -> pin.Model:
    try:
        return pin.buildModelFromUrdf(str(path))
    except Exception as exc:  # pinocchio raises plain RuntimeError/ValueError
        raise KinematicsError(f"Pinocchio cannot build a model from {path}: {exc}") from exc


class PiperKinematics:
    """Forward/inverse kinematics of one Piper mounted at ``base`` (4×4 pose in the world).

    Not thread-safe (one Pinocchio data buffer per instance); make one per thread.
    """

    def __init__(self, base: Mat4 | None = None, urdf: Path = PIPER_URDF) -> None:
        self.urdf = Path(urdf)
        self.description = load_urdf(self.urdf)
        self.model = _pin_model(self.urdf)
        self.data = self.model.createData()
        self.base = np.eye(4) if base is None else np.asarray(base, dtype=np.float64)
        if self.base.shape != (4, 4):
            raise KinematicsError(f"base pose must be 4x4, got {self.base.shape}")
        self.lower = np.array(self.model.lowerPositionLimit[:ARM_JOINTS])
        self.upper = np.array(self.model.upperPositionLimit[:ARM_JOINTS])
        self._frame_ids = {f.name: i for i, f in enumerate(self.model.frames)}
        self._link_frames = [name for name in self.description.links if name in self._frame_ids]
        # sphere cover of every collision geom, grouped per link (link-frame coordinates)
        cover: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        for g in self.description.geoms:
            if not g.collision:
                continue
            c, r = geom_spheres(g)
            if g.link in cover:
                c0, r0 = cover[g.link]
                c, r = np.vstack([c0, c]), np.concatenate([r0, r])
            cover[g.link] = (c, r)
        self._cover = cover

    # ---------------------------------------------------------------- configuration
    def q_full(self, q: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """7-vector (6 joints + opening) or 6-vector → Pinocchio configuration (8,)."""
        q = np.asarray(q, dtype=np.float64)
        if q.shape not in ((ARM_JOINTS,), (JOINT_DIM,)):
            raise KinematicsError(f"q must have shape (6,) or (7,), got {q.shape}")
        if not np.all(np.isfinite(q)):
            raise KinematicsError("q contains NaN or inf")
        opening = float(np.clip(q[6], 0.0, GRIPPER_MAX_OPENING)) if q.shape == (JOINT_DIM,) else 0.0
        full = np.zeros(self.model.nq)
        full[:ARM_JOINTS] = q[:ARM_JOINTS]
        full[6] = opening / 2
        full[7] = -opening / 2
        return full

    def within_limits(self, q: npt.ArrayLike, tol: float = 1e-9) -> bool:
        q = np.asarray(q)[:ARM_JOINTS]
        return bool(np.all(q >= self.lower - tol) and np.all(q <= self.upper + tol))

    # ---------------------------------------------------------------- forward kinematics
    def _update(self, q: npt.ArrayLike) -> None:
        pin.framesForwardKinematics(self.model, self.data, self.q_full(q))

    def _world(self, frame: str) -> Mat4:
        try:
            fid = self._frame_ids[frame]
        except KeyError:
            raise KinematicsError(f"no frame {frame!r} in {self.urdf.name}") from None
        return self.base @ self.data.oMf[fid].homogeneous

    def frame(self, q: npt.ArrayLike, name: str = TCP_FRAME) -> Mat4:
        """World pose (4×4) of a URDF frame (link or joint name) at configuration ``q``."""
        self._update(q)
        return self._world(name)

    def tcp(self, q: npt.ArrayLike) -> Mat4:
        return self.frame(q, TCP_FRAME)

    def flange(self, q: npt.ArrayLike) -> Mat4:
        return self.frame(q, FLANGE_FRAME)

    def link_poses(self, q: npt.ArrayLike) -> dict[str, Mat4]:
        """World pose of every link at ``q``."""
        self._update(q)
        return {name: self._world(name) for name in self._link_frames}

    def tcp_path(self, traj: npt.ArrayLike, frame: str = TCP_FRAME) -> npt.NDArray[np.float64]:
        """TCP positions (T, 3) along a joint trajectory (T, 6|7): ``FK(D_a(q, U))`` of eq. 5."""
        traj = np.asarray(traj, dtype=np.float64)
        if traj.ndim != 2:
            raise KinematicsError(f"trajectory must be (T, 6|7), got {traj.shape}")
        if traj.shape[1:] not in ((ARM_JOINTS,), (JOINT_DIM,)):
            raise KinematicsError(f"trajectory must be (T, 6|7), got {traj.shape}")
        if not np.all(np.isfinite(traj)):
            raise KinematicsError("trajectory contains NaN or inf")
        fid = self._frame_ids[frame]
        # validate once, build every Pinocchio configuration at once (a hot path: corridor,
        # self-motion support and ground truth call this every frame)
        full = np.zeros((len(traj), self.model.nq))
        full[:, :ARM_JOINTS] = traj[:, :ARM_JOINTS]
        if traj.shape[1] == JOINT_DIM:
            opening = np.clip(traj[:, 6], 0.0, GRIPPER_MAX_OPENING)
            full[:, 6], full[:, 7] = opening / 2, -opening / 2
        out = np.empty((len(traj), 3))
        for k in range(len(traj)):
            pin.forwardKinematics(self.model, self.data, full[k])
            out[k] = pin.updateFramePlacement(self.model, self.data, fid).translation
        return transform_points(self.base, out)

    def body_spheres(self, q: npt.ArrayLike, links: tuple[str, ...] | None = None):
        """Sphere cover of the arm's collision geometry at ``q``, in the world.

        Returns ``(centers (n, 3), radii (n,), link_index (n,))`` where ``link_index`` indexes
        :attr:`cover_links`.
        """
        self._update(q)
        centers, radii, index = [], [], []
        for k, link in enumerate(self.cover_links):
            if links is not None and link not in links:
                continue
            c, r = self._cover[link]
            centers.append(transform_points(self._world(link), c))
            radii.append(r)
            index.append(np.full(len(r), k))
        return np.vstack(centers), np.concatenate(radii), np.concatenate(index)

    @property
    def cover_links(self) -> tuple[str, ...]:
        return tuple(self._cover)

    # ---------------------------------------------------------------- inverse kinematics
    def ik(
        self,
        position: npt.ArrayLike,
        rotation: npt.ArrayLike | None = None,
        q0: npt.ArrayLike | None = None,
        *,
        frame: str = TCP_FRAME,
        iters: int = 200,
        tol: float = 1e-4,
        rot_weight: float = 0.3,
        damping: float = 1e-3,
    ) -> tuple[npt.NDArray[np.float64], bool, float]:
        """Damped-least-squares IK for ``frame`` to a world position (and optional rotation).

        Returns ``(q6, converged, position_error_m)``. Joint limits are enforced by clamping.
        """
        target = np.linalg.inv(self.base) @ make_transform(position, rotation)
        fid = self._frame_ids[frame]
        q = np.zeros(self.model.nq)
        if q0 is not None:
            q[:ARM_JOINTS] = np.asarray(q0, dtype=np.float64)[:ARM_JOINTS]
        else:
            q[:ARM_JOINTS] = (self.lower + self.upper) / 2
        w = np.array([1, 1, 1] + [rot_weight] * 3) if rotation is not None else None
        err_p = np.inf
        for _ in range(iters):
            pin.framesForwardKinematics(self.model, self.data, q)
            cur = self.data.oMf[fid]
            err_p_vec = target[:3, 3] - cur.translation
            err_p = float(np.linalg.norm(err_p_vec))
            pin.computeJointJacobians(self.model, self.data, q)
            J = pin.getFrameJacobian(
                self.model, self.data, fid, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
            )[:, :ARM_JOINTS]
            if rotation is not None:
                err_r = pin.log3(target[:3, :3] @ cur.rotation.T)
                err = np.concatenate([err_p_vec, err_r]) * w
                Jw = J * w[:, None]
                if err_p < tol and np.linalg.norm(err_r) < 10 * tol:
                    return q[:ARM_JOINTS].copy(), True, err_p
            else:
                err, Jw = err_p_vec, J[:3]
                if err_p < tol:
                    return q[:ARM_JOINTS].copy(), True, err_p
            dq = Jw.T @ np.linalg.solve(Jw @ Jw.T + damping * np.eye(len(err)), err)
            step = np.linalg.norm(dq)
            if step > 0.3:
                dq *= 0.3 / step
            q[:ARM_JOINTS] = np.clip(q[:ARM_JOINTS] + dq, self.lower, self.upper)
        return q[:ARM_JOINTS].copy(), False, err_p
