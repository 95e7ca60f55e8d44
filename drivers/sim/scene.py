"""MJCF for one episode of the simulated two-Piper cell.

The arms are converted from the project's URDF (one source for sim, monitor and view); the
table, task objects, lights and cameras come from the :class:`~patchmon.cell.CellConfig` and
the episode's :class:`SceneSpec`. Each episode compiles its own model, so a scenario's
disturbance bodies exist only where the scenario uses them.

Collision groups: environment geoms collide with everything; an arm does not collide with
itself (adjacent Piper links overlap by design) but does with the other arm and the world.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from xml.sax.saxutils import quoteattr

import mujoco
import numpy as np

from patchmon.calibration import Board
from patchmon.camera import PINHOLE, Camera, Intrinsics
from patchmon.cell import CellConfig
from patchmon.contracts import ARMS
from patchmon.kinematics import RobotDescription, load_urdf

# contype / conaffinity bits
ENV_BIT, LEFT_BIT, RIGHT_BIT = 1, 2, 4
ARM_BITS = {"left": LEFT_BIT, "right": RIGHT_BIT}
ALL_BITS = ENV_BIT | LEFT_BIT | RIGHT_BIT
CLOTH_BIT, PINCH_FINGER_BIT = 8, 16
"""The cloth's own bit, and the towel arm's fingers' bit: those fingers touch everything but the
cloth, which the pinch constraint holds instead (rigid fingers pierce a flex shell and snag it)."""

SUBSTEPS = 16
"""Physics steps per 30 Hz frame (timestep = 1 / (30 * 16) s)."""

# joint servo gains: (kp, kv, force limit) — stiff position servos like the Piper's own
JOINT_SERVO = {
    "joint1": (120.0, 6.0, 30.0),
    "joint2": (160.0, 8.0, 40.0),
    "joint3": (120.0, 6.0, 30.0),
    "joint4": (30.0, 1.5, 8.0),
    "joint5": (30.0, 1.5, 8.0),
    "joint6": (20.0, 1.0, 6.0),
}
FINGER_SERVO = (2000.0, 25.0, 12.0)
PUSHER_KP = 1.0e4
"""N/m: the position servos of a pushing body (:attr:`Body.push_n`): held against 100 N it
gives 1 cm; its damping is critical for the body's mass."""
ARMATURE = {
    "joint1": 0.05,
    "joint2": 0.05,
    "joint3": 0.05,
    "joint4": 0.02,
    "joint5": 0.02,
    "joint6": 0.01,
}

# task objects (metres)
CUP_RADIUS, CUP_HALF_HEIGHT = 0.028, 0.042
RACK_PLATE_HALF, RACK_TOP_Z = 0.065, 0.07
TOWEL_SIZE, TOWEL_COUNT, TOWEL_RADIUS = 0.24, 7, 0.005
TOWEL_ARM = "right"
PINCH_POINT = (0.0, 0.0, 0.1358 + 0.026)
"""Where the fingertips pinch, in link6 coordinates (26 mm beyond the TCP)."""


def towel_corners(n: int = TOWEL_COUNT) -> tuple[int, int, int, int]:
    return (0, n - 1, n * (n - 1), n * n - 1)


def _f(v) -> str:
    return " ".join(f"{float(x):.6g}" for x in np.ravel(v))


def _quat(R) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.asarray(R, dtype=np.float64).ravel())
    return q


def _rgba(c) -> str:
    return _f(c)


@dataclass
class Appearance:
    """What the cameras see, independent of the physics: mat, lighting, object colours."""

    mat_rgb1: tuple[float, float, float] = (0.22, 0.36, 0.30)
    mat_rgb2: tuple[float, float, float] = (0.20, 0.33, 0.28)
    mat_builtin: str = "flat"
    mat_mark: str = "none"
    light_dir: tuple[float, float, float] = (0.0, 0.0, -1.0)
    light_diffuse: float = 0.7
    light_rgb: tuple[float, float, float] = (1.0, 1.0, 1.0)
    ambient: float = 0.35
    cup_rgb: tuple[float, float, float] = (0.85, 0.85, 0.82)
    rack_rgb: tuple[float, float, float] = (0.55, 0.38, 0.22)
    towel_rgb: tuple[float, float, float] = (0.20, 0.45, 0.80)
    unseen: bool = False
    top_drift: tuple[float, float, float, float, float, float] = (0.0,) * 6
    """Where the top camera really is, against its calibration: ``(dx, dy, dz)`` m in the world
    frame and ``(rx, ry, rz)`` rad, a rotation about the world axes through the camera centre.
    The simulator renders from the drifted pose; the cell (what the monitor is told) keeps the
    calibrated one — a camera knocked or re-mounted since it was calibrated."""


@dataclass
class Body:
    """An extra body of the episode (clutter, an obstacle, a hand). ``mocap`` bodies are moved
    kinematically by the scenario; free bodies fall and collide. ``xml`` is the body's geoms."""

    name: str
    xml: str
    pos: tuple[float, float, float]
    quat: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    mocap: bool = False
    mass_hint: str = ""
    push_n: float = 0.0
    """A moved body (``mocap``) that pushes with at most this force (N) per world axis: built as
    a gravity-compensated body on three slide joints whose position servos (``PUSHER_KP``)
    follow :meth:`~drivers.sim.world.SimWorld.move`, so what it runs into feels a push, not a
    body of infinite mass. 0: a kinematic mocap body (it goes where it is put, whatever is
    there)."""


@dataclass
class BoardBody:
    """A flat calibration board (off unless a :class:`SceneSpec` carries one).

    Built from geoms, so its geometry is exact: a white plate covering ``extent`` and one thin
    black box per rectangle of ``black`` (``(x0, y0, x1, y1)`` m), both in the board frame
    (OpenCV's: +x right, +y down, +z into the board; the printed face is z = 0 and faces -z).
    ``parent`` is ``"world"`` (a mocap body named ``board``, posed with
    :meth:`~drivers.sim.world.SimWorld.set_mocap`) or ``"<arm>/<fixed URDF frame>"`` (rides on
    the arm, e.g. ``"left/tcp"``); ``pose`` is ``T_parent_board``. It has no mass and collides
    with nothing."""

    black: list[tuple[float, float, float, float]]
    extent: tuple[float, float, float, float]
    parent: str = "world"
    pose: np.ndarray = field(default_factory=lambda: np.eye(4))
    thickness: float = 0.004

    @property
    def arm(self) -> str | None:
        return None if self.parent == "world" else self.parent.split("/", 1)[0]

    @property
    def frame(self) -> str | None:
        return None if self.parent == "world" else self.parent.split("/", 1)[1]

    @staticmethod
    def from_board(
        board: Board,
        parent: str = "world",
        pose: np.ndarray | None = None,
        margin: float | None = None,
    ) -> BoardBody:
        """The sim body of a :class:`patchmon.calibration.Board` with a white ``margin`` (m,
        default one square) around its grid."""
        m = board.square if margin is None else margin
        w, h = board.size
        return BoardBody(
            board.black_rects(), (-m, -m, w + m, h + m), parent, np.eye(4) if pose is None else pose
        )


BOARD_OFFSAMPLES = 4
"""Multisampling of scenes with a board (antialiased edges locate corners as a real camera's
optics do; task scenes render without, unchanged)."""
BOARD_FACE_OFFSET = 0.0001
"""The black squares stand this far (m) in front of the white plate (no z-fighting)."""


def board_geoms_xml(board: BoardBody) -> str:
    """The board's geoms in its own frame (materials ``board_white`` / ``board_black``)."""
    x0, y0, x1, y1 = board.extent
    t = board.thickness
    parts = [
        f'<geom name="board/plate" type="box" size="{_f([(x1 - x0) / 2, (y1 - y0) / 2, t / 2])}" '
        f'pos="{_f([(x0 + x1) / 2, (y0 + y1) / 2, t / 2])}" material="board_white" mass="0" '
        f'contype="0" conaffinity="0"/>'
    ]
    d = BOARD_FACE_OFFSET
    for k, (a0, b0, a1, b1) in enumerate(board.black):
        parts.append(
            f'<geom name="board/black{k}" type="box" size="{_f([(a1 - a0) / 2, (b1 - b0) / 2, d])}" '
            f'pos="{_f([(a0 + a1) / 2, (b0 + b1) / 2, 0.0])}" material="board_black" mass="0" '
            f'contype="0" conaffinity="0"/>'
        )
    return "".join(parts)


BOARD_ASSETS = (
    '\n    <material name="board_white" rgba="0.92 0.92 0.92 1" specular="0" shininess="0"/>'
    '\n    <material name="board_black" rgba="0.04 0.04 0.04 1" specular="0" shininess="0"/>'
)


@dataclass
class SceneSpec:
    cell: CellConfig
    appearance: Appearance = field(default_factory=Appearance)
    cup_xy: tuple[float, float] = (-0.30, 0.30)
    cup_yaw: float = 0.0
    rack_xy: tuple[float, float] = (-0.07, 0.40)
    rack_yaw: float = 0.0
    towel_xy: tuple[float, float] = (0.24, 0.33)
    towel_yaw: float = 0.0
    bodies: list[Body] = field(default_factory=list)
    with_towel: bool = True
    equalities: list[str] = field(default_factory=list)
    """Extra MJCF equality constraints (e.g. the recovery skills' inactive grasp welds), placed
    after the cloth pinch constraints so those keep their ids."""
    board: BoardBody | None = None
    """A calibration board (none by default: the scene is then exactly the task scene)."""


# --------------------------------------------------------------------------- arms


def _geom_xml(geom, bits: tuple[int, int], name: str, friction: str | None = None) -> str:
    """URDF primitive → MJCF geom (long cylinders become capsules of the same envelope)."""
    pos, quat = geom.origin[:3, 3], _quat(geom.origin[:3, :3])
    kind, size = geom.kind, geom.size
    if kind == "cylinder":
        r, length = size
        if length > 2.5 * r:
            kind, size_s = "capsule", _f([r, length / 2 - r])
        else:
            size_s = _f([r, length / 2])
    elif kind == "box":
        size_s = _f(np.asarray(size) / 2)
    else:
        size_s = _f(size)
    extra = f' friction="{friction}"' if friction else ""
    return (
        f'<geom name={quoteattr(name)} type="{kind}" size="{size_s}" pos="{_f(pos)}" '
        f'quat="{_f(quat)}" rgba="{_rgba(geom.rgba)}" contype="{bits[0]}" '
        f'conaffinity="{bits[1]}"{extra}/>'
    )


def arm_xml(
    desc: RobotDescription, arm: str, base: np.ndarray, mounts: dict[str, str] | None = None
) -> tuple[str, str]:
    """The MJCF body tree and actuators of one arm, names prefixed ``<arm>/``.

    ``mounts`` maps a fixed URDF frame (e.g. ``wrist_cam_mount``) to MJCF placed in that frame
    (a camera riding on the arm)."""
    mounts = mounts or {}
    own = ARM_BITS[arm]
    bits = (own, ALL_BITS & ~own)
    visuals = {(g.link, g.name): g for g in desc.geoms if not g.collision}

    def link_xml(link: str) -> str:
        parts = []
        inert = desc.inertials.get(link)
        if inert is not None:
            ixx, iyy, izz, ixy, ixz, iyz = inert.inertia
            parts.append(
                f'<inertial pos="{_f(inert.origin[:3, 3])}" mass="{inert.mass:.6g}" '
                f'fullinertia="{_f([ixx, iyy, izz, ixy, ixz, iyz])}"/>'
            )
        for k, g in enumerate(gg for gg in desc.geoms if gg.collision and gg.link == link):
            vis = visuals.get((link, g.name))
            if vis is not None:
                g = type(g)(**{**g.__dict__, "rgba": vis.rgba})
            finger = link in ("link7", "link8")
            gbits = (PINCH_FINGER_BIT, bits[1]) if finger and arm == TOWEL_ARM else bits
            parts.append(
                _geom_xml(
                    g, gbits, f"{arm}/{link}/{g.name}{k}", "1.5 0.02 0.002" if finger else None
                )
            )
        for j in desc.children(link):
            pos, quat = j.origin[:3, 3], _quat(j.origin[:3, :3])
            if j.kind == "fixed":
                parts.append(
                    f'<site name="{arm}/{j.child}" pos="{_f(pos)}" quat="{_f(quat)}" size="0.004" group="4"/>'
                )
                if j.child in mounts:
                    parts.append(
                        f'<frame pos="{_f(pos)}" quat="{_f(quat)}">{mounts[j.child]}</frame>'
                    )
                continue
            jtype = "hinge" if j.kind == "revolute" else "slide"
            arm_joint = j.name in JOINT_SERVO
            damping = 0.5 if arm_joint else 2.0
            armature = ARMATURE.get(j.name, 0.002)
            child = (
                f'<body name="{arm}/{j.child}" pos="{_f(pos)}" quat="{_f(quat)}" gravcomp="1">'
                f'<joint name="{arm}/{j.name}" type="{jtype}" axis="{_f(j.axis)}" '
                f'range="{j.lower:.6g} {j.upper:.6g}" damping="{damping}" armature="{armature}" '
                f'actuatorgravcomp="true"/>'
                f"{link_xml(j.child)}</body>"
            )
            parts.append(child)
        return "".join(parts)

    base_pos, base_quat = base[:3, 3], _quat(base[:3, :3])
    body = (
        f'<body name="{arm}/{desc.root}" pos="{_f(base_pos)}" quat="{_f(base_quat)}">'
        f"{link_xml(desc.root)}</body>"
    )
    acts = []
    for j in desc.joints:
        if j.name in JOINT_SERVO:
            kp, kv, fmax = JOINT_SERVO[j.name]
        elif j.kind == "prismatic":
            kp, kv, fmax = FINGER_SERVO
        else:
            continue
        acts.append(
            f'<position name="{arm}/{j.name}" joint="{arm}/{j.name}" kp="{kp}" kv="{kv}" '
            f'ctrlrange="{j.lower:.6g} {j.upper:.6g}" forcerange="{-fmax} {fmax}"/>'
        )
    return body, "".join(acts)


# --------------------------------------------------------------------------- cameras


def drifted(T_world_cam: np.ndarray, drift) -> np.ndarray:
    """``T_world_cam`` moved by ``drift`` = ``(dx, dy, dz, rx, ry, rz)``: translated in the
    world frame and rotated about the world axes through the camera centre (rotation vector)."""
    d = np.asarray(drift, dtype=float)
    if d.shape != (6,) or not np.all(np.isfinite(d)):
        raise ValueError(f"camera drift must be 6 finite numbers, got {drift!r}")
    T = np.array(T_world_cam, dtype=float)
    if not d.any():
        return T
    rv = d[3:]
    angle = float(np.linalg.norm(rv))
    R = np.eye(3)
    if angle > 0:
        k = rv / angle
        K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
        R = np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K
    out = T.copy()
    out[:3, :3] = R @ T[:3, :3]
    out[:3, 3] = T[:3, 3] + d[:3]
    return out


def mj_camera_quat(T_world_cam_cv: np.ndarray) -> np.ndarray:
    """MuJoCo cameras look along -z with +y up; OpenCV's look along +z with +y down."""
    return _quat(T_world_cam_cv[:3, :3] @ np.diag([1.0, -1.0, -1.0]))


def wrist_render_intrinsics(fisheye: Intrinsics, scale: float = 0.75) -> Intrinsics:
    """The wide pinhole MuJoCo renders a wrist view with, before it is remapped to the
    fisheye: it must see every ray of the fisheye's border."""
    cam = Camera(fisheye, np.eye(4))
    w, h = fisheye.width, fisheye.height
    border = np.concatenate(
        [
            np.stack([np.arange(w), np.zeros(w)], 1),
            np.stack([np.arange(w), np.full(w, h - 1)], 1),
            np.stack([np.zeros(h), np.arange(h)], 1),
            np.stack([np.full(h, w - 1), np.arange(h)], 1),
        ]
    )
    xy = np.abs(cam.rays(border))
    f = fisheye.fx * scale
    half_w = math.ceil(xy[:, 0].max() * f) + 2
    half_h = math.ceil(xy[:, 1].max() * f) + 2
    W, H = 2 * half_w, 2 * half_h
    return Intrinsics(PINHOLE, W, H, f, f, (W - 1) / 2, (H - 1) / 2)


# --------------------------------------------------------------------------- objects


def cup_xml(rgb) -> str:
    r, hh = CUP_RADIUS, CUP_HALF_HEIGHT
    return (
        f'<geom name="cup/body" type="cylinder" size="{r} {hh}" rgba="{_rgba((*rgb, 1))}" '
        f'mass="0.07" friction="1.2 0.02 0.002" condim="4" contype="{ENV_BIT}" conaffinity="{ALL_BITS}"/>'
        f'<geom name="cup/inside" type="cylinder" size="{r * 0.8} 0.001" pos="0 0 {hh}" '
        f'rgba="0.25 0.22 0.2 1" contype="0" conaffinity="0" mass="0"/>'
        f'<geom name="cup/handle" type="box" size="0.006 0.012 0.022" pos="{r + 0.008} 0 0.002" '
        f'rgba="{_rgba((*rgb, 1))}" mass="0.005" contype="{ENV_BIT}" conaffinity="{ALL_BITS}"/>'
    )


def rack_xml(rgb) -> str:
    p, top = RACK_PLATE_HALF, RACK_TOP_Z
    col = (*rgb, 1)
    dark = (rgb[0] * 0.7, rgb[1] * 0.7, rgb[2] * 0.7, 1)
    posts = "".join(
        f'<geom name="rack/post{i}" type="capsule" size="0.006 0.012" '
        f'pos="{sx * (p - 0.008)} {sy * (p - 0.008)} {top + 0.016}" rgba="{_rgba(dark)}" '
        f'mass="0.01" contype="{ENV_BIT}" conaffinity="{ALL_BITS}"/>'
        for i, (sx, sy) in enumerate([(1, 1), (1, -1), (-1, 1), (-1, -1)])
    )
    return (
        f'<geom name="rack/base" type="box" size="{p * 0.6} {p * 0.6} 0.006" pos="0 0 0.006" '
        f'rgba="{_rgba(dark)}" mass="0.07" friction="1.2 0.02 0.002" contype="{ENV_BIT}" '
        f'conaffinity="{ALL_BITS}"/>'
        f'<geom name="rack/column" type="box" size="0.012 0.012 {(top - 0.012) / 2}" '
        f'pos="0 0 {top / 2}" rgba="{_rgba(col)}" mass="0.05" contype="{ENV_BIT}" conaffinity="{ALL_BITS}"/>'
        f'<geom name="rack/top" type="box" size="{p} {p} 0.005" pos="0 0 {top - 0.005}" '
        f'rgba="{_rgba(col)}" mass="0.13" friction="1.0 0.02 0.002" contype="{ENV_BIT}" conaffinity="{ALL_BITS}"/>'
        + posts
    )


def towel_xml(xy, yaw, rgb) -> str:
    n, size = TOWEL_COUNT, TOWEL_SIZE
    spacing = size / (n - 1)
    quat = _quat(
        np.array([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]])
    )
    return (
        f'<flexcomp name="towel" type="grid" dim="2" count="{n} {n} 1" '
        f'spacing="{spacing:.6g} {spacing:.6g} 0.05" pos="{xy[0]:.6g} {xy[1]:.6g} {TOWEL_RADIUS + 0.001}" '
        f'quat="{_f(quat)}" radius="{TOWEL_RADIUS}" mass="0.06" rgba="{_rgba((*rgb, 1))}">'
        f'<contact condim="3" friction="1.0 0.01 0.001" solref="0.005 1" selfcollide="none" '
        f'contype="{CLOTH_BIT}" conaffinity="{ALL_BITS}"/>'
        f'<edge damping="0.02"/>'
        f'<elasticity young="3e3" poisson="0.2" thickness="0.004" damping="0.002"/>'
        f"</flexcomp>"
    )


# --------------------------------------------------------------------------- the scene


def build_mjcf(spec: SceneSpec) -> str:
    """The episode's MJCF text."""
    cell, ap = spec.cell, spec.appearance
    desc = {arm: load_urdf(cell.arms[arm].urdf) for arm in ARMS}
    arms_xml, acts_xml = [], []

    top = cell.top
    ti = top.intrinsics
    if (
        ti.model != PINHOLE
        or abs(ti.fx - ti.fy) > 1e-6 * ti.fx
        or abs(ti.cx - (ti.width - 1) / 2) > 1e-6
        or abs(ti.cy - (ti.height - 1) / 2) > 1e-6
        or any(abs(d) > 0 for d in ti.dist)
    ):
        raise ValueError(
            f"cell {cell.name!r}: the simulator renders the top camera as an ideal centred pinhole "
            "(fx == fy, principal point at the image centre, no distortion); give it with fovy_deg"
        )
    T_top = drifted(top.T_parent_cam, ap.top_drift)
    cams = [
        f'<camera name="top" pos="{_f(T_top[:3, 3])}" '
        f'quat="{_f(mj_camera_quat(T_top))}" fovy="{top.intrinsics.fovy_deg:.8g}"/>'
    ]
    render_sizes = [(top.intrinsics.width, top.intrinsics.height)]
    wrist_cams = {}
    for arm in ARMS:
        wc = cell.wrist(arm)
        ri = wrist_render_intrinsics(wc.intrinsics)
        render_sizes.append((ri.width, ri.height))
        wrist_cams[arm] = (
            f'<camera name="{arm}/wrist" pos="{_f(wc.T_parent_cam[:3, 3])}" '
            f'quat="{_f(mj_camera_quat(wc.T_parent_cam))}" fovy="{ri.fovy_deg:.8g}"/>'
        )
    board = spec.board
    if board is not None and board.arm is not None and board.arm not in ARMS:
        raise ValueError(f"board parent {board.parent!r} names no arm of the cell {ARMS}")
    for arm in ARMS:
        mounts = {cell.wrist(arm).parent_frame: wrist_cams[arm]}
        if board is not None and board.arm == arm:
            fixed = {j.child for j in desc[arm].joints if j.kind == "fixed"}
            if board.frame not in fixed:
                raise ValueError(
                    f"board parent {board.parent!r}: {board.frame!r} is not a fixed frame of "
                    f"the arm's URDF; use one of {sorted(fixed)}"
                )
            T = board.pose
            board_xml = (
                f'<frame pos="{_f(T[:3, 3])}" quat="{_f(_quat(T[:3, :3]))}">'
                f"{board_geoms_xml(board)}</frame>"
            )
            mounts[board.frame] = mounts.get(board.frame, "") + board_xml
        b, a = arm_xml(desc[arm], arm, cell.arms[arm].base, mounts)
        arms_xml.append(b)
        acts_xml.append(a)

    offw = max(w for w, _ in render_sizes)
    offh = max(h for _, h in render_sizes)
    ws = cell.workspace
    tx, ty = (ws.x[0] + ws.x[1]) / 2, (ws.y[0] + ws.y[1]) / 2
    hx, hy = (ws.x[1] - ws.x[0]) / 2, (ws.y[1] - ws.y[0]) / 2
    ld = np.asarray(ap.light_dir, dtype=float)
    ld = ld / np.linalg.norm(ld)
    light_pos = np.array([tx, ty, 0]) - ld * 1.5
    diffuse = _f(np.asarray(ap.light_rgb) * ap.light_diffuse)

    objects = [
        f'<body name="cup" pos="{spec.cup_xy[0]:.6g} {spec.cup_xy[1]:.6g} {CUP_HALF_HEIGHT + 0.0005}" '
        f'euler="0 0 {spec.cup_yaw:.6g}"><freejoint name="cup"/>{cup_xml(ap.cup_rgb)}</body>',
        f'<body name="rack" pos="{spec.rack_xy[0]:.6g} {spec.rack_xy[1]:.6g} 0.0005" '
        f'euler="0 0 {spec.rack_yaw:.6g}"><freejoint name="rack"/>{rack_xml(ap.rack_rgb)}</body>',
    ]
    if spec.with_towel:
        objects.append(towel_xml(spec.towel_xy, spec.towel_yaw, ap.towel_rgb))
    pushers = []
    for b in spec.bodies:
        if b.mocap and b.push_n > 0:
            joints = "".join(
                f'<joint name="{b.name}/{ax}" type="slide" axis="{axis}"/>'
                for ax, axis in zip("xyz", ("1 0 0", "0 1 0", "0 0 1"), strict=True)
            )
            objects.append(
                f'<body name="{b.name}" pos="{_f(b.pos)}" quat="{_f(b.quat)}" gravcomp="1">'
                f"{joints}{b.xml}</body>"
            )
            # kv is set from the body's compiled mass (SimWorld): critically damped at PUSHER_KP
            pushers += [
                f'<position name="{b.name}/{ax}" joint="{b.name}/{ax}" kp="{PUSHER_KP}" kv="1" '
                f'forcerange="{-b.push_n:.6g} {b.push_n:.6g}"/>'
                for ax in "xyz"
            ]
            continue
        joint = "" if b.mocap else f'<freejoint name="{b.name}"/>'
        mocap = ' mocap="true"' if b.mocap else ""
        objects.append(
            f'<body name="{b.name}" pos="{_f(b.pos)}" quat="{_f(b.quat)}"{mocap}>{joint}{b.xml}</body>'
        )
    if board is not None and board.arm is None:
        T = board.pose
        objects.append(
            f'<body name="board" pos="{_f(T[:3, 3])}" quat="{_f(_quat(T[:3, :3]))}" mocap="true">'
            f"{board_geoms_xml(board)}</body>"
        )

    # Cloth pinch: MuJoCo's rigid fingers cannot hold a flex shell reliably (they pierce it and
    # then cannot let go), so a pinch is modelled by a point constraint between the fingertips
    # and a corner vertex, engaged only while the closed fingers bracket that vertex.
    pinch_xml = ""
    if spec.with_towel:
        pinch_xml = (
            "<equality>"
            + "".join(
                f'<connect name="pinch{c}" body1="{TOWEL_ARM}/link6" body2="towel_{c}" '
                f'anchor="{_f(PINCH_POINT)}" active="false" solref="0.01 1"/>'
                for c in towel_corners()
            )
            + "</equality>"
        )
    if spec.equalities:
        extra = "".join(spec.equalities)
        pinch_xml = (
            pinch_xml.replace("</equality>", extra + "</equality>")
            if pinch_xml
            else f"<equality>{extra}</equality>"
        )
    mark = ""
    if ap.mat_mark != "none":
        mark = f' mark="{ap.mat_mark}" markrgb="0.9 0.9 0.85"'
    return f"""<mujoco model="patchmon-two-piper">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{1.0 / (cell.rate_hz * SUBSTEPS):.8g}" integrator="implicitfast" cone="elliptic"
          impratio="10"/>
  <visual>
    <quality shadowsize="0" offsamples="{BOARD_OFFSAMPLES if board is not None else 0}" numslices="12" numstacks="4" numquads="1"/>
    <global offwidth="{offw}" offheight="{offh}"/>
    <headlight ambient="{ap.ambient} {ap.ambient} {ap.ambient}" diffuse="0.15 0.15 0.15" specular="0 0 0"/>
  </visual>
  <asset>
    <texture name="sky" type="skybox" builtin="gradient" rgb1="0.62 0.64 0.68" rgb2="0.32 0.33 0.36"
             width="32" height="32"/>
    <texture name="mat" type="2d" builtin="{ap.mat_builtin}" rgb1="{_f(ap.mat_rgb1)}" rgb2="{_f(ap.mat_rgb2)}"
             width="256" height="256"{mark}/>
    <material name="mat" texture="mat" texrepeat="4 3" specular="0.05" shininess="0.05"/>
    <material name="floor" rgba="0.38 0.36 0.34 1"/>
    <material name="legs" rgba="0.3 0.3 0.3 1"/>{BOARD_ASSETS if board is not None else ""}
  </asset>
  <worldbody>
    <light name="key" pos="{_f(light_pos)}" dir="{_f(ld)}" directional="true" diffuse="{diffuse}"
           specular="0.1 0.1 0.1" castshadow="false"/>
    <geom name="floor" type="plane" size="4 4 0.1" pos="0 0 -0.75" material="floor"
          contype="{ENV_BIT}" conaffinity="{ALL_BITS}"/>
    <geom name="table" type="box" size="{hx:.6g} {hy:.6g} 0.02" pos="{tx:.6g} {ty:.6g} -0.02" material="mat"
          friction="0.8 0.01 0.001" contype="{ENV_BIT}" conaffinity="{ALL_BITS}"/>
    {"".join(cams)}
    {"".join(arms_xml)}
    {"".join(objects)}
  </worldbody>
  <actuator>
    {"".join(acts_xml)}{"".join(pushers)}
  </actuator>
  {pinch_xml}
</mujoco>
"""
