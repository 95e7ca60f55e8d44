"""Signed distances from points to MuJoCo collision geoms, for the simulator's ground truth.

A sphere cover (``scenarios.geom_cover``) is fine for drawing a box around an obstacle, but it
inflates thin geometry: a foam sheet 0.8 cm thick becomes a chain of 8.5 cm spheres, a
17 cm slab. Whether an obstacle is *physically* in an arm's way, or how close a planned
transient comes to an arm, is measured here instead against the geom itself: the exact signed
distance to a sphere, capsule, box or cylinder, and a close approximation for an ellipsoid
(others fall back to their bounding sphere).

Geoms are snapshotted (:func:`shapes_of`: type, size, pose), so a distance can be taken to a
geom where it stood earlier (the knocked rack's home) or where it will be after a translation
(a mocap obstacle moves without turning: ``offset``).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
import numpy.typing as npt

_T = mujoco.mjtGeom


@dataclass(frozen=True)
class Shape:
    """One collision geom's shape and pose in the world."""

    kind: int
    size: np.ndarray
    pos: np.ndarray
    rot: np.ndarray
    """(3, 3): columns are the geom's axes in the world."""
    rbound: float


def shapes_of(model: mujoco.MjModel, data: mujoco.MjData, geoms: npt.ArrayLike) -> list[Shape]:
    """Snapshots of ``geoms`` (ids) as they are in ``data`` now."""
    return [
        Shape(
            int(model.geom_type[g]),
            model.geom_size[g].copy(),
            data.geom_xpos[g].copy(),
            data.geom_xmat[g].reshape(3, 3).copy(),
            float(model.geom_rbound[g]),
        )
        for g in np.asarray(geoms, dtype=int).tolist()
    ]


def _sdf(shape: Shape, p: np.ndarray) -> np.ndarray:
    """Signed distance (m) of world points ``p`` (n, 3) to one shape (negative inside)."""
    local = (p - shape.pos) @ shape.rot  # the points in the geom's frame
    s = shape.size
    if shape.kind == _T.mjGEOM_SPHERE:
        return np.linalg.norm(local, axis=1) - s[0]
    if shape.kind == _T.mjGEOM_CAPSULE:
        z = np.clip(local[:, 2], -s[1], s[1])
        return np.linalg.norm(local - np.column_stack([0 * z, 0 * z, z]), axis=1) - s[0]
    if shape.kind == _T.mjGEOM_BOX:
        q = np.abs(local) - s[:3]
        outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
        return outside + np.minimum(q.max(axis=1), 0.0)
    if shape.kind == _T.mjGEOM_CYLINDER:
        radial = np.linalg.norm(local[:, :2], axis=1) - s[0]
        d = np.column_stack([radial, np.abs(local[:, 2]) - s[1]])
        return np.linalg.norm(np.maximum(d, 0.0), axis=1) + np.minimum(d.max(axis=1), 0.0)
    if shape.kind == _T.mjGEOM_ELLIPSOID:  # the usual first-order approximation, exact on axes
        r = s[:3]
        k0 = np.linalg.norm(local / r, axis=1)
        k1 = np.linalg.norm(local / (r * r), axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            out = k0 * (k0 - 1.0) / k1
        return np.where(k1 > 0, out, -float(r.min()))
    return np.linalg.norm(p - shape.pos, axis=1) - shape.rbound


def distance(
    shapes: list[Shape], points: npt.ArrayLike, offset: npt.ArrayLike | None = None
) -> np.ndarray:
    """Signed distance (m) from each point (n, 3) to the nearest of ``shapes`` — translated
    by ``offset`` (3,) when given. ``inf`` for no shapes."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if offset is not None:
        p = p - np.asarray(offset, dtype=np.float64)
    if not shapes:
        return np.full(len(p), np.inf)
    return np.min(np.stack([_sdf(sh, p) for sh in shapes]), axis=0)


def gap(
    shapes: list[Shape],
    centers: npt.ArrayLike,
    radii: npt.ArrayLike,
    offset: npt.ArrayLike | None = None,
) -> float:
    """Smallest clearance (m) between spheres (``centers`` (n, 3), ``radii`` (n,)) and the
    shapes; negative where they overlap."""
    d = distance(shapes, centers, offset) - np.asarray(radii, dtype=np.float64)
    return float(d.min()) if d.size else float("inf")


__all__ = ["Shape", "distance", "gap", "shapes_of"]
