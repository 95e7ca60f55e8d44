"""CellConfig: the physical cell — arms, cameras, workspace — from one TOML file.

The simulated two-Piper cell ships as the default (``patchmon/cells/sim_two_piper.toml``); a
real cell is the same file with measured numbers. Everything that needs geometry (the
simulator, the corridor, the self-motion support, the 3D view) reads it from here.

Camera extrinsics are given in the parent frame (``"world"`` or ``"<arm>/<urdf frame>"``) as
``xyz`` plus either ``forward``/``down`` (the camera's +z and +y axes, OpenCV convention) or
``rpy_deg``.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import tempfile
import time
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
from patchmon.errors import OutputExistsError, PatchmonError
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


def read_cell_toml(
    path: Path | str, *, error: type[Exception] = CellConfigError, prefix: str = ""
) -> dict:
    """The parsed cell file at ``path`` (every table, also those only a driver reads), or
    ``error`` saying it cannot be read or is not TOML (``prefix`` names the reader)."""
    path = Path(path)
    try:
        return tomllib.loads(path.read_text())
    except OSError as exc:
        raise error(f"{prefix}cannot read cell config {path}: {exc}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise error(f"{prefix}{path} is not valid TOML: {exc}") from exc


def load_cell(path: Path | str = DEFAULT_CELL) -> CellConfig:
    """Read a cell TOML file; errors name the file and the field."""
    path = Path(path)
    raw = read_cell_toml(path)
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


# --------------------------------------------------------------------------- writing


def rpy_deg_from_matrix(R: npt.ArrayLike) -> tuple[float, float, float]:
    """URDF roll/pitch/yaw (degrees) of a rotation: the inverse of ``pose_xyz_rpy``'s
    ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)`` (at pitch ±90° the roll is set to 0)."""
    R = np.asarray(R, dtype=np.float64)
    pitch = math.asin(float(np.clip(-R[2, 0], -1.0, 1.0)))
    if math.cos(pitch) > 1e-9:
        roll = math.atan2(R[2, 1], R[2, 2])
        yaw = math.atan2(R[1, 0], R[0, 0])
    else:
        roll, yaw = 0.0, math.atan2(-R[0, 1], R[1, 1])
    return math.degrees(roll), math.degrees(pitch), math.degrees(yaw)


def intrinsics_toml(intr: Intrinsics) -> dict:
    """A ``[cameras.<name>]`` entry's intrinsics keys (explicit fx/fy/cx/cy, px)."""
    return {
        "model": intr.model,
        "width": intr.width,
        "height": intr.height,
        "fx": float(intr.fx),
        "fy": float(intr.fy),
        "cx": float(intr.cx),
        "cy": float(intr.cy),
        "dist": [float(d) for d in intr.dist],
    }


def pose_toml(T: npt.ArrayLike, prefix: str = "") -> dict:
    """``{prefix}xyz`` (m) and ``{prefix}rpy_deg`` of a 4×4 pose (``base_`` for an arm)."""
    T = np.asarray(T, dtype=np.float64)
    return {
        f"{prefix}xyz": [float(v) + 0.0 for v in T[:3, 3]],  # + 0.0: no "-0.0"
        f"{prefix}rpy_deg": [v + 0.0 for v in rpy_deg_from_matrix(T[:3, :3])],
    }


_INTRINSICS_KEYS = ("model", "width", "height", "fx", "fy", "cx", "cy", "dist")
_INTRINSICS_SHORTCUTS = ("fovy_deg", "diagonal_fov_deg")
_POSE_KEYS = ("xyz", "forward", "down", "rpy_deg")


def _urdf_toml(urdf: Path) -> str:
    return urdf.name if urdf.parent == PIPER_URDF.parent else str(urdf.resolve())


def cell_toml_dict(cell: CellConfig) -> dict:
    """The TOML tables of a :class:`CellConfig` (poses as xyz + rpy_deg, intrinsics explicit)."""
    skip = ("name", "rate_hz", "corridor_tolerance")
    out: dict = {
        "name": cell.name,
        "rate_hz": float(cell.rate_hz),
        "corridor_tolerance": float(cell.corridor_tolerance),
    }
    out.update({k: v for k, v in cell.extras.items() if k not in skip})
    ws = cell.workspace
    out["workspace"] = {"x": list(ws.x), "y": list(ws.y), "z": float(ws.z)}
    out["arms"] = {
        a.name: {
            "urdf": _urdf_toml(a.urdf),
            **pose_toml(a.base, "base_"),
            "can_channel": a.can_channel,
            "home_q": [float(v) for v in a.home_q],
            "holding_effort": float(a.holding_effort),
        }
        for a in cell.arms.values()
    }
    out["cameras"] = {
        c.name: {
            **intrinsics_toml(c.intrinsics),
            "parent": c.parent,
            **pose_toml(c.T_parent_cam),
            "rate_hz": float(c.rate_hz),
        }
        for c in cell.cameras.values()
    }
    return out


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items()) + "}"
    if isinstance(v, np.generic):
        return _toml_value(v.item())
    raise CellConfigError(f"cannot write a {type(v).__name__} value to a cell TOML file")


def _toml_key(k: str) -> str:
    return k if k and all(c.isalnum() or c in "_-" for c in k) else json.dumps(k)


def dumps_cell_toml(raw: dict, header: str = "") -> str:
    """TOML text of a cell's tables (``header`` lines become ``#`` comments at the top)."""
    lines = [f"# {h}" if h else "#" for h in header.splitlines()]

    def table(d: dict, path: list[str]) -> None:
        scalars = {k: v for k, v in d.items() if not isinstance(v, dict)}
        subs = {k: v for k, v in d.items() if isinstance(v, dict)}
        if path and (scalars or not subs):
            lines.append("")
            lines.append("[" + ".".join(_toml_key(p) for p in path) + "]")
        lines.extend(f"{_toml_key(k)} = {_toml_value(v)}" for k, v in scalars.items())
        for k, v in subs.items():
            table(v, [*path, k])

    table(raw, [])
    return "\n".join(lines).lstrip("\n") + "\n"


def write_cell_toml(cell: CellConfig | dict, path: Path | str, *, overwrite: bool = False) -> Path:
    """Write a cell (a :class:`CellConfig` or raw TOML tables) to ``path``; it is checked by
    :func:`load_cell` before it replaces anything. An existing ``path`` is replaced only with
    ``overwrite``."""
    raw = cell_toml_dict(cell) if isinstance(cell, CellConfig) else cell
    path = Path(path)
    if path.exists() and not overwrite:
        raise OutputExistsError(f"{path} exists; choose another output or allow overwriting")
    _write_checked(dumps_cell_toml(raw), path)
    return path


def _write_checked(text: str, path: Path, backup: Path | None = None) -> None:
    """Write ``text`` to ``path`` atomically, only if it loads as a cell (and after copying
    the file there to ``backup``, when given)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=".toml", dir=path.parent)
    tmp = Path(tmp_name)
    try:
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
        try:
            load_cell(tmp)
        except CellConfigError as exc:
            raise CellConfigError(
                f"the updated cell would not load, nothing was written to {path}: {exc}"
            ) from exc
        if backup is not None:
            shutil.copy2(path, backup)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def backup_path(path: Path) -> Path:
    """``<name>.bak`` beside ``path``, or ``<name>.<timestamp>.bak`` when that exists."""
    bak = path.with_name(path.name + ".bak")
    if bak.exists():
        bak = path.with_name(f"{path.name}.{time.strftime('%Y%m%d-%H%M%S')}.bak")
    return bak


def update_cell_toml(
    src: Path | str,
    dst: Path | str | None = None,
    *,
    cameras: dict[str, dict] | None = None,
    arms: dict[str, dict] | None = None,
    note: str = "",
    overwrite: bool = False,
) -> Path | None:
    """Update camera / arm entries of the cell file ``src`` and write it to ``dst``.

    ``cameras``: name → keys of ``[cameras.<name>]`` (e.g. :func:`intrinsics_toml`; giving any
    intrinsics key replaces the entry's intrinsics, ``fovy_deg``/``diagonal_fov_deg``
    included; any pose key replaces its pose); ``arms``: name → keys of ``[arms.<name>]``
    (e.g. :func:`pose_toml` with prefix ``base_``). ``dst`` defaults to ``src`` (in place): the
    original is first copied to :func:`backup_path`. An existing other ``dst`` is replaced only
    with ``overwrite``. The new file is checked by :func:`load_cell` before anything is
    replaced; on any error the original stays as it was. The original's comments are not
    kept (``note`` becomes the header). Returns the backup's path (``None`` if none)."""
    src = Path(src)
    dst = Path(dst) if dst is not None else src
    in_place = dst.resolve() == src.resolve() if dst.exists() else False
    if dst.exists() and not in_place and not overwrite:
        raise OutputExistsError(f"{dst} exists; choose another output or allow overwriting")
    try:
        raw = tomllib.loads(src.read_text())
    except OSError as exc:
        raise CellConfigError(f"cannot read cell config {src}: {exc}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise CellConfigError(f"{src} is not valid TOML: {exc}") from exc
    load_cell(src)  # the input must be a valid cell to begin with
    for name, entry in (cameras or {}).items():
        cam = raw.setdefault("cameras", {}).setdefault(name, {})
        if any(k in entry for k in _INTRINSICS_KEYS):
            for k in (*_INTRINSICS_KEYS, *_INTRINSICS_SHORTCUTS):
                cam.pop(k, None)
        if any(k in entry for k in _POSE_KEYS):
            for k in _POSE_KEYS:
                cam.pop(k, None)
        cam.update(entry)
    for name, entry in (arms or {}).items():
        if name not in raw.get("arms", {}):
            raise CellConfigError(f"{src} has no arm {name!r} (arms: {', '.join(raw['arms'])})")
        raw["arms"][name].update(entry)
    if not in_place:  # URDFs named relative to the source must still be found from dst
        for a in raw.get("arms", {}).values():
            u = Path(a.get("urdf", "piper.urdf"))
            if not u.is_absolute() and (src.parent / u).exists():
                resolved = (src.parent / u).resolve()
                if resolved.parent != PIPER_URDF.parent:
                    a["urdf"] = str(resolved)
    header = (note + "\n" if note else "") + (
        f"Written by patchmon from {src.name} on {time.strftime('%Y-%m-%d %H:%M:%S')}."
    )
    text = dumps_cell_toml(raw, header)
    backup = backup_path(src) if in_place else None
    _write_checked(text, dst, backup)
    return backup
