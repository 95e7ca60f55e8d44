"""Signed distances to collision geoms (the simulator's physical ground truth), by hand."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from drivers.sim.distance import Shape, distance, gap, shapes_of

T = mujoco.mjtGeom
EYE = np.eye(3)


def _shape(kind, size, pos=(0, 0, 0), rot=EYE, rbound=1.0) -> Shape:
    size = np.array([*size, 0, 0, 0][:3], float)
    return Shape(int(kind), size, np.asarray(pos, float), np.asarray(rot, float), rbound)


def test_each_shape_by_hand():
    sphere = _shape(T.mjGEOM_SPHERE, [0.1], pos=(1, 0, 0))
    assert distance([sphere], [[1.3, 0, 0], [1, 0, 0]]) == pytest.approx([0.2, -0.1])
    capsule = _shape(T.mjGEOM_CAPSULE, [0.05, 0.2])  # along local z, half-length 0.2
    assert distance([capsule], [[0.15, 0, 0.1], [0, 0, 0.45]]) == pytest.approx([0.1, 0.2])
    box = _shape(T.mjGEOM_BOX, [0.1, 0.004, 0.08])  # a thin sheet: no 8 cm sphere around it
    d = distance([box], [[0, 0.02, 0], [0.13, 0.044, 0], [0, 0, 0]])
    assert d == pytest.approx([0.016, 0.05, -0.004])
    cyl = _shape(T.mjGEOM_CYLINDER, [0.03, 0.05])
    assert distance([cyl], [[0.05, 0, 0], [0, 0, 0.08], [0.06, 0, 0.09]]) == pytest.approx(
        [0.02, 0.03, 0.05]
    )
    ell = _shape(T.mjGEOM_ELLIPSOID, [0.2, 0.1, 0.05])
    assert distance([ell], [[0.3, 0, 0], [0, 0.15, 0], [0, 0, 0.1]]) == pytest.approx(
        [0.1, 0.05, 0.05], abs=1e-9
    )  # exact on the axes
    # a rotated box: its long axis along world y
    rz = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    turned = _shape(T.mjGEOM_BOX, [0.2, 0.01, 0.01], rot=rz)
    assert distance([turned], [[0, 0.25, 0], [0.05, 0, 0]]) == pytest.approx([0.05, 0.04])


def test_nearest_shape_offset_and_sphere_gap():
    a = _shape(T.mjGEOM_SPHERE, [0.1])
    b = _shape(T.mjGEOM_SPHERE, [0.1], pos=(1, 0, 0))
    assert distance([a, b], [[0.8, 0, 0]]) == pytest.approx([0.1])
    # the shapes moved by +0.5 in x: the point is 0.3 from a's centre
    assert distance([a], [[0.8, 0, 0]], offset=[0.5, 0, 0]) == pytest.approx([0.2])
    assert gap([a, b], [[0.5, 0, 0]], [0.3]) == pytest.approx(0.1)
    assert gap([a], [[0.15, 0, 0]], [0.1]) == pytest.approx(-0.05)  # overlap is negative
    assert distance([], [[0, 0, 0]]) == [np.inf]


def test_snapshots_come_from_mujoco():
    xml = """<mujoco><worldbody>
      <body name="b" pos="0.5 0 0"><geom type="box" size="0.1 0.2 0.3"/></body>
    </worldbody></mujoco>"""
    m = mujoco.MjModel.from_xml_string(xml)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    (box,) = shapes_of(m, d, [0])
    assert box.kind == T.mjGEOM_BOX and box.pos == pytest.approx([0.5, 0, 0])
    assert distance([box], [[0.5, 0, 0.5]]) == pytest.approx([0.2])
