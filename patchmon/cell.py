"""CellConfig: the physical cell — arms, cameras, workspace — from one TOML file.

The simulated two-Piper cell ships as the default (``patchmon/cells/sim_two_piper.toml``); a
real cell is the same file with measured numbers. Everything that needs geometry (the
simulator, the corridor, the self-motion support, the 3D view) reads it from here.

Camera extrinsics are given in the parent frame (``"world"`` or ``"<arm>/<urdf frame>"``) as
``xyz`` plus either ``forward``/``down`` (the camera's +z and +y axes, OpenCV convention) or
``rpy_deg``.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import numpy.typing as npt

from patchmon.camera import (
    FISHEYE,
    PINHOLE,
    Camera,
    CameraError,
    Intrinsics,
    fisheye_for_fov,
    look_rotation,
)
from patchmon.contracts import ARMS, JOINT_DIM
from patchmon.errors import PatchmonError
from patchmon.kinematics import PIPER_URDF, PiperKinematics, load_urdf, make_transform, pose_xyz_rpy

CELLS_DIR = Path(__file__).parent / "cells"
DEFAULT_CELL = CELLS_DIR / "sim_two_piper.toml"


class CellConfigError(PatchmonError, ValueError):
    pass


@dataclass(frozen=True)
class ArmConfig:
    name: str
    urdf: Path
    base: npt.NDArray[np.float64]
    """4×4 pose of the arm's base_link in the world."""
    can_channel: str
    home_q: npt.NDArray[np.float64]
    holding_effort: float
    """Gripper effort (N) above which the gripper counts as holding an object (router free())."""

    def kinematics(self) -> PiperKinematics:
        return PiperKinematics(self.base, self.urdf)


@dataclass(frozen=True)
class CameraConfig:
    name: str
    intrinsics: Intrinsics
    parent: str
    """``"world"`` or ``"<arm>/<frame>"`` (a wrist camera rides on its arm)."""
    T_parent_cam: npt.NDArray[np.float64]
    rate_hz: float = 30.0

    @property
    def arm(self) -> str | None:
        return None if self.parent == "world" else self.parent.split("/", 1)[0]

    @property
    def parent_frame(self) -> str | None:
        return None if self.parent == "world" else self.parent.split("/", 1)[1]


@dataclass(frozen=True)
class Workspace:
    """The table: the region of interest V (eq. 5) is its rectangle at height ``z``."""

    x: tuple[float, float]
    y: tuple[float, float]
    z: float

    def corners(self) -> npt.NDArray[np.float64]:
        (x0, x1), (y0, y1) = self.x, self.y
        return np.array([[x0, y0, self.z], [x1, y0, self.z], [x1, y1, self.z], [x0, y1, self.z]])

    def contains_xy(self, xy: npt.ArrayLike) -> npt.NDArray[np.bool_]:
        xy = np.atleast_2d(xy)
        return (
            (xy[:, 0] >= self.x[0])
            & (xy[:, 0] <= self.x[1])
            & (xy[:, 1] >= self.y[0])
            & (xy[:, 1] <= self.y[1])
        )


@dataclass(frozen=True)
class CellConfig:
    name: str
    arms: dict[str, ArmConfig]
    cameras: dict[str, CameraConfig]
    workspace: Workspace
    rate_hz: float = 30.0
    corridor_tolerance: float = 0.05
    """Metres the TCP path is dilated by: execution tolerance plus end-effector extent."""
    source: Path | None = None
    extras: dict = field(default_factory=dict)

    @property
    def top(self) -> CameraConfig:
        return self.cameras["top"]

    def wrist(self, arm: str) -> CameraConfig:
        for cam in self.cameras.values():
            if cam.arm == arm:
                return cam
        raise CellConfigError(f"cell {self.name!r} has no wrist camera on arm {arm!r}")

    def top_camera(self) -> Camera:
        cam = self.top
        if cam.parent != "world":
            raise CellConfigError("the top camera must be mounted in the world frame")
        return Camera(cam.intrinsics, cam.T_parent_cam)

    def wrist_camera(
        self, arm: str, q: npt.ArrayLike, kin: PiperKinematics | None = None
    ) -> Camera:
        """The wrist camera of ``arm`` posed by the arm's configuration ``q``."""
        cam = self.wrist(arm)
        kin = kin or self.arms[arm].kinematics()
        T = kin.frame(q, cam.parent_frame) @ cam.T_parent_cam
        return Camera(cam.intrinsics, T)

    def to_dict(self) -> dict:
        """A JSON-friendly description (stored in every recording's metadata)."""
        return {
            "name": self.name,
            "rate_hz": self.rate_hz,
            "corridor_tolerance": self.corridor_tolerance,
            "source": str(self.source) if self.source else None,
            "workspace": {
                "x": list(self.workspace.x),
                "y": list(self.workspace.y),
                "z": self.workspace.z,
            },
            "arms": {
                a.name: {
                    "urdf": a.urdf.name,
                    "base": a.base.tolist(),
                    "can_channel": a.can_channel,
                    "home_q": a.home_q.tolist(),
                    "holding_effort": a.holding_effort,
                }
                for a in self.arms.values()
            },
            "cameras": {
                c.name: {
                    "model": c.intrinsics.model,
                    "width": c.intrinsics.width,
                    "height": c.intrinsics.height,
                    "fx": c.intrinsics.fx,
                    "fy": c.intrinsics.fy,
                    "cx": c.intrinsics.cx,
                    "cy": c.intrinsics.cy,
                    "dist": list(c.intrinsics.dist),
                    "parent": c.parent,
                    "T_parent_cam": c.T_parent_cam.tolist(),
                    "rate_hz": c.rate_hz,
                }
                for c in self.cameras.values()
            },
            "extras": self.extras,
        }

    @staticmethod
    def from_dict(d: dict) -> CellConfig:
        """Inverse of :meth:`to_dict` (reads the cell back out of a recording)."""
        try:
            arms = {
                name: ArmConfig(
                    name=name,
                    urdf=_resolve_urdf(a["urdf"], None),
                    base=np.asarray(a["base"], dtype=np.float64),
                    can_channel=a["can_channel"],
                    home_q=np.asarray(a["home_q"], dtype=np.float64),
                    holding_effort=float(a["holding_effort"]),
                )
                for name, a in d["arms"].items()
            }
            cams = {
                name: CameraConfig(
                    name=name,
                    intrinsics=Intrinsics(
                        c["model"],
                        int(c["width"]),
                        int(c["height"]),
                        c["fx"],
                        c["fy"],
                        c["cx"],
                        c["cy"],
                        tuple(c["dist"]),
                    ),
                    parent=c["parent"],
                    T_parent_cam=np.asarray(c["T_parent_cam"], dtype=np.float64),
                    rate_hz=float(c.get("rate_hz", 30.0)),
                )
                for name, c in d["cameras"].items()
            }
            ws = d["workspace"]
            return CellConfig(
                name=d["name"],
                arms=arms,
                cameras=cams,
                workspace=Workspace(tuple(ws["x"]), tuple(ws["y"]), float(ws["z"])),
                rate_hz=float(d.get("rate_hz", 30.0)),
                corridor_tolerance=float(d.get("corridor_tolerance", 0.05)),
                source=Path(d["source"]) if d.get("source") else None,
                extras=d.get("extras", {}),
            )
        except (KeyError, TypeError, ValueError, CameraError) as exc:
            raise CellConfigError(f"malformed cell description: {exc}") from exc


def _resolve_urdf(name: str, base_dir: Path | None) -> Path:
    p = Path(name)
    for candidate in ([base_dir / p] if base_dir else []) + [PIPER_URDF.parent / p.name]:
        if candidate.exists():
            return candidate
    if p.is_absolute() and p.exists():
        return p
    raise CellConfigError(
        f"URDF {name!r} not found (looked beside the cell file and in patchmon/assets)"
    )


def _urdf_frames(urdf: Path) -> set[str]:
    return set(load_urdf(urdf).links)


def _pose(d: dict, where: str) -> npt.NDArray[np.float64]:
    xyz = d.get("xyz", [0.0, 0.0, 0.0])
    if "forward" in d:
        rot = look_rotation(d["forward"], d.get("down", [0.0, 0.0, -1.0]))
        return make_transform(xyz, rot)
    if "rpy_deg" in d:
        return pose_xyz_rpy(xyz, d["rpy_deg"])
    raise CellConfigError(f"{where}: give the camera orientation as forward/down or rpy_deg")


def _intrinsics(d: dict, where: str) -> Intrinsics:
    model = d.get("model", PINHOLE)
    w, h = int(d["width"]), int(d["height"])
    if "fovy_deg" in d and model == PINHOLE:
        base = Intrinsics.pinhole_from_fovy(w, h, float(d["fovy_deg"]))
        return Intrinsics(
            PINHOLE, w, h, base.fx, base.fy, base.cx, base.cy, tuple(d.get("dist", ()))
        )
    if "diagonal_fov_deg" in d and model == FISHEYE:
        dist = tuple(float(v) for v in d.get("dist", (0.0, 0.0, 0.0, 0.0)))
        return fisheye_for_fov(w, h, float(d["diagonal_fov_deg"]), dist)
    try:
        return Intrinsics(
            model,
            w,
            h,
            float(d["fx"]),
            float(d["fy"]),
            float(d.get("cx", (w - 1) / 2)),
            float(d.get("cy", (h - 1) / 2)),
            tuple(float(v) for v in d.get("dist", ())),
        )
    except KeyError as exc:
        raise CellConfigError(f"{where}: missing intrinsics field {exc}") from exc


def load_cell(path: Path | str = DEFAULT_CELL) -> CellConfig:
    """Read a cell TOML file; errors name the file and the field."""
    path = Path(path)
    try:
        raw = tomllib.loads(path.read_text())
    except OSError as exc:
        raise CellConfigError(f"cannot read cell config {path}: {exc}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise CellConfigError(f"{path} is not valid TOML: {exc}") from exc
    try:
        arms = {}
        for name in ARMS:
            a = raw["arms"][name]
            home = np.asarray(a.get("home_q", [0.0] * JOINT_DIM), dtype=np.float64)
            if home.shape != (JOINT_DIM,):
                raise CellConfigError(f"{path}: arms.{name}.home_q must have {JOINT_DIM} values")
            arms[name] = ArmConfig(
                name=name,
                urdf=_resolve_urdf(a.get("urdf", "piper.urdf"), path.parent),
                base=pose_xyz_rpy(a["base_xyz"], a.get("base_rpy_deg", [0, 0, 0])),
                can_channel=a.get("can_channel", f"can_{name}"),
                home_q=home,
                holding_effort=float(a.get("holding_effort", 0.4)),
            )
        cams = {}
        for name, c in raw["cameras"].items():
            where = f"{path}: cameras.{name}"
            intr = _intrinsics(c, where)
            parent = c.get("parent", "world")
            if parent != "world":
                arm_name, _, frame = parent.partition("/")
                if arm_name not in arms:
                    raise CellConfigError(f"{where}.parent {parent!r} names no arm of this cell")
                if frame not in _urdf_frames(arms[arm_name].urdf):
                    raise CellConfigError(
                        f"{where}.parent {parent!r}: {frame!r} is not a link of "
                        f"{arms[arm_name].urdf.name}"
                    )
            cams[name] = CameraConfig(
                name, intr, parent, _pose(c, where), float(c.get("rate_hz", 30))
            )
        if "top" not in cams:
            raise CellConfigError(f"{path}: the cell needs a camera named 'top'")
        ws = raw["workspace"]
        return CellConfig(
            name=raw.get("name", path.stem),
            arms=arms,
            cameras=cams,
            workspace=Workspace(tuple(ws["x"]), tuple(ws["y"]), float(ws.get("z", 0.0))),
            rate_hz=float(raw.get("rate_hz", 30.0)),
            corridor_tolerance=float(raw.get("corridor_tolerance", 0.05)),
            source=path,
            extras={k: v for k, v in raw.items() if k not in ("arms", "cameras", "workspace")},
        )
    except KeyError as exc:
        raise CellConfigError(f"{path}: missing field {exc}") from exc
    except CameraError as exc:
        raise CellConfigError(f"{path}: {exc}") from exc
