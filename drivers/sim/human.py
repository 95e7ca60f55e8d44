"""Bodies and constraints the recovery skills need, added to every episode but inert by default.

- ``human_hand``: a mocap hand (no collisions, geom group 3 so no camera draws it) parked far
  below the floor. The human intervention shows it (:func:`show_human_hand`) and moves it.
- ``human/<body>``: inactive weld constraints between that hand and each free body a person may
  take (the rack, a dropped box, clutter), engaged when the hand has reached the body — the
  hand then carries it (constraint forces, the body stays a physical body that collides).
- ``grasp/<arm>/rack``: inactive welds between an arm's flange and the rack: a firm grasp of the
  rack's top plate, engaged only while both closed fingers touch the rack (like the cloth
  pinch of the towel arm), released when the fingers open.

None of them collides or renders while parked, and inactive equality constraints add no rows
to the solver, so an episode that never uses them is the same episode, frame for frame.
"""

from __future__ import annotations

import mujoco
import numpy as np

from drivers.sim.scene import Body, SceneSpec, _f
from patchmon.contracts import ARMS

HUMAN_HAND = "human_hand"
HIDDEN_GROUP = 3
"""MuJoCo's default visual options draw geom groups 0–2 only."""
HAND_PARK = (0.0, 0.25, -0.02)
"""Inside the table top (hidden and collision-free there), so the model's bounding box — and
with it the cameras' clip planes — stays what it was without the hand."""
HAND_SKIN = (0.82, 0.64, 0.52)
RACK = "rack"


def _hand_geoms(skin=HAND_SKIN) -> str:
    """A hand reaching in from the far side, palm down, fingers toward -y (visual only)."""
    rgba = _f((*skin, 1.0))

    def g(kind, size, pos, quat=None) -> str:
        q = f' quat="{_f(quat)}"' if quat is not None else ""
        return (
            f'<geom type="{kind}" size="{_f(size)}" pos="{_f(pos)}"{q} rgba="{rgba}" '
            f'contype="0" conaffinity="0" group="{HIDDEN_GROUP}" mass="0"/>'
        )

    parts = [
        g("box", (0.042, 0.05, 0.014), (0, 0, 0)),
        g("capsule", (0.03, 0.12), (0, 0.17, 0.015), (0.7071, 0.7071, 0, 0)),
        g("capsule", (0.011, 0.025), (0.05, -0.02, -0.004), (0.92, 0.0, 0.0, -0.38)),
    ]
    for k, x in enumerate((-0.03, -0.01, 0.01, 0.03)):
        length = 0.028 if k in (0, 3) else 0.034
        parts.append(
            g("capsule", (0.009, length), (x, -0.05 - length, -0.004), (0.7071, 0.7071, 0, 0))
        )
    return "".join(parts)


def human_weld(body: str) -> str:
    return f"human/{body}"


def grasp_weld(arm: str, body: str = RACK) -> str:
    return f"grasp/{arm}/{body}"


def add_intervention_bodies(spec: SceneSpec) -> None:
    """Declare the hand and the inactive welds (call after the scenario added its bodies)."""
    free = [RACK] + [b.name for b in spec.bodies if not b.mocap]
    spec.bodies.append(Body(HUMAN_HAND, _hand_geoms(), HAND_PARK, mocap=True))
    welds = [
        f'<weld name="{human_weld(b)}" body1="{HUMAN_HAND}" body2="{b}" active="false" '
        f'solref="0.02 1"/>'
        for b in free
    ]
    welds += [
        f'<weld name="{grasp_weld(arm)}" body1="{arm}/link6" body2="{RACK}" active="false" '
        f'solref="0.02 1"/>'
        for arm in ARMS
    ]
    spec.equalities.extend(welds)


def show_human_hand(model: mujoco.MjModel, visible: bool) -> None:
    """Let the cameras draw the hand (group 0) or hide it again (group 3)."""
    bid = model.body(HUMAN_HAND).id
    ids = np.flatnonzero(model.geom_bodyid == bid)
    model.geom_group[ids] = 0 if visible else HIDDEN_GROUP


def engage_weld(model: mujoco.MjModel, data: mujoco.MjData, name: str) -> None:
    """Activate a weld holding body2 at its *current* pose relative to body1."""
    eq = model.equality(name)
    b1, b2 = int(eq.obj1id[0]), int(eq.obj2id[0])
    R1 = data.xmat[b1].reshape(3, 3)
    rel_pos = R1.T @ (data.xpos[b2] - data.xpos[b1])
    q1_inv = np.zeros(4)
    mujoco.mju_negQuat(q1_inv, data.xquat[b1])
    rel_quat = np.zeros(4)
    mujoco.mju_mulQuat(rel_quat, q1_inv, data.xquat[b2])
    model.eq_data[eq.id, 0:3] = 0.0
    model.eq_data[eq.id, 3:6] = rel_pos
    model.eq_data[eq.id, 6:10] = rel_quat
    data.eq_active[eq.id] = 1


def release_weld(model: mujoco.MjModel, data: mujoco.MjData, name: str) -> None:
    data.eq_active[model.equality(name).id] = 0


def weld_active(model: mujoco.MjModel, data: mujoco.MjData, name: str) -> bool:
    return bool(data.eq_active[model.equality(name).id])


__all__ = [
    "HAND_PARK",
    "HUMAN_HAND",
    "add_intervention_bodies",
    "engage_weld",
    "grasp_weld",
    "human_weld",
    "release_weld",
    "show_human_hand",
    "weld_active",
]
