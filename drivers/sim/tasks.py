"""The two tasks of the simulated cell, run in parallel like the paper's rig.

- Left arm, ``cup_rack``: pick a cup from the table and place it upright on a rack.
- Right arm, ``towel``: pinch a corner of a cloth (a MuJoCo flex) and fold it across to the
  opposite corner.

A task randomises its object poses, produces the segment list its scripted policy follows,
reports its phase names and decides success from the physical state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from drivers.sim.policies import Pose, Segment
from drivers.sim.scene import (
    CUP_HALF_HEIGHT,
    PINCH_POINT,
    RACK_PLATE_HALF,
    RACK_TOP_Z,
    SceneSpec,
    towel_corners,
)
from drivers.sim.world import SimWorld
from patchmon.kinematics import rpy_matrix

TASKS = ("cup_rack", "towel")
TASK_ARM = {"cup_rack": "left", "towel": "right"}
POLICY_IDS = {"cup_rack": "act_cup_rack_v1", "towel": "act_towel_fold_v1"}
OPEN = 0.07
CLOSED = 0.0


def tool_rotation(base_xy: np.ndarray, target_xy: np.ndarray, tilt_deg: float) -> np.ndarray:
    """Tool orientation for a grasp at ``target_xy``: z tilted ``tilt_deg`` from straight down,
    leaning outward along the base→target direction; fingers close horizontally across it."""
    d = np.asarray(target_xy) - np.asarray(base_xy)
    yaw = math.atan2(d[1], d[0])
    return (
        rpy_matrix(0, 0, yaw)
        @ rpy_matrix(0, -math.radians(tilt_deg), 0)
        @ np.diag([-1.0, 1.0, -1.0])
    )


def _up(pose: Pose, dz: float) -> Pose:
    return pose[0] + np.array([0.0, 0.0, dz]), pose[1]


def _back(pose: Pose, d: float) -> Pose:
    """Back off along the tool axis (the approach direction)."""
    return pose[0] - pose[1][:, 2] * d, pose[1]


@dataclass
class Placement:
    cup_xy: tuple[float, float]
    cup_yaw: float
    rack_xy: tuple[float, float]
    rack_yaw: float
    towel_xy: tuple[float, float]
    towel_yaw: float


def random_placement(rng: np.random.Generator) -> Placement:
    """Object poses for one episode (uniform ranges around the nominal layout)."""
    cup_xy = (-0.30 + rng.uniform(-0.035, 0.035), 0.27 + rng.uniform(-0.035, 0.035))
    # the handle points roughly toward or away from the robot, clear of the fingers
    radial = math.atan2(cup_xy[1], cup_xy[0] + 0.25)
    cup_yaw = radial + rng.uniform(-0.5, 0.5) + (math.pi if rng.random() < 0.5 else 0.0)
    rack_xy = (-0.06 + rng.uniform(-0.02, 0.02), 0.42 + rng.uniform(-0.02, 0.02))
    towel_xy = (0.25 + rng.uniform(-0.025, 0.025), 0.31 + rng.uniform(-0.025, 0.025))
    return Placement(
        cup_xy=cup_xy,
        cup_yaw=cup_yaw,
        rack_xy=rack_xy,
        rack_yaw=rng.uniform(-0.3, 0.3),
        towel_xy=towel_xy,
        towel_yaw=rng.uniform(-0.25, 0.25),
    )


def apply_placement(spec: SceneSpec, p: Placement) -> SceneSpec:
    spec.cup_xy, spec.cup_yaw = p.cup_xy, p.cup_yaw
    spec.rack_xy, spec.rack_yaw = p.rack_xy, p.rack_yaw
    spec.towel_xy, spec.towel_yaw = p.towel_xy, p.towel_yaw
    return spec


class CupRackTask:
    """Pick the cup, place it upright on the rack's top plate."""

    name = "cup_rack"
    arm = "left"
    policy_id = POLICY_IDS["cup_rack"]
    tilt = 35.0
    grasp_below_rim = 0.014

    def __init__(self, world: SimWorld, rng: np.random.Generator) -> None:
        self.world = world
        self.base_xy = world.cell.arms[self.arm].base[:2, 3]
        self.home = world.cell.arms[self.arm].home_q
        # the policy learned where the rack stands; it does not re-track a knocked rack
        self.rack_pos0 = world.body_pos("rack")
        self.rack_rot0 = world.body_rot("rack")
        self.jitter = rng.uniform(-0.004, 0.004, size=3)

    def _grasp(self, _poses) -> Pose:
        c = self.world.body_pos("cup")
        z = c[2] + CUP_HALF_HEIGHT - self.grasp_below_rim
        p = np.array([c[0], c[1], z]) + self.jitter * np.array([1, 1, 0.5])
        return p, tool_rotation(self.base_xy, p[:2], self.tilt)

    def _place(self, poses) -> Pose:
        top = self.rack_pos0 + self.rack_rot0 @ np.array([0.0, 0.0, RACK_TOP_Z])
        grip_h = CUP_HALF_HEIGHT - self.grasp_below_rim  # grip point above the cup centre
        p = top + np.array([0.0, 0.0, CUP_HALF_HEIGHT + grip_h + 0.006])
        return p, tool_rotation(self.base_xy, p[:2], self.tilt)

    def segments(self) -> list[Segment]:
        home = self.home[:6]
        return [
            Segment("approach", 2.0, OPEN, target=lambda P: _back(self._grasp(P), 0.08)),
            Segment("descend", 1.0, OPEN, target=self._grasp, settle_tol=0.03),
            Segment("close", 0.6, CLOSED, target=lambda P: P["descend"], settle_tol=None),
            Segment("lift", 0.9, CLOSED, target=lambda P: _up(P["descend"], 0.12)),
            Segment("transfer", 2.0, CLOSED, target=lambda P: _up(self._place(P), 0.05)),
            Segment("lower", 0.9, CLOSED, target=self._place, settle_tol=0.03),
            Segment("release", 0.5, OPEN, target=lambda P: P["lower"], settle_tol=None),
            Segment("retreat", 0.8, OPEN, target=lambda P: _back(P["lower"], 0.08)),
            Segment("home", 1.5, OPEN, joints=home, settle_tol=0.08),
        ]

    def success(self) -> bool:
        w = self.world
        cup = w.body_pos("cup")
        up = w.body_rot("cup")[:, 2]
        rack = w.body_pos("rack")
        rack_up = w.body_rot("rack")[:, 2]
        local = w.body_rot("rack").T @ (cup - rack)
        return bool(
            up[2] > math.cos(math.radians(20))
            and rack_up[2] > math.cos(math.radians(20))
            and abs(local[0]) < RACK_PLATE_HALF - 0.01
            and abs(local[1]) < RACK_PLATE_HALF - 0.01
            and abs(local[2] - (RACK_TOP_Z + CUP_HALF_HEIGHT)) < 0.015
        )


class TowelTask:
    """Pinch the towel's far-outer corner and lay it on the opposite corner (diagonal fold)."""

    name = "towel"
    arm = "right"
    policy_id = POLICY_IDS["towel"]
    tilt = 20.0
    grip = PINCH_POINT[2] - 0.1358  # pinch near the fingertips, beyond the TCP
    pinch_z = 0.012  # the fingers' lowest corner then clears the table

    def __init__(self, world: SimWorld, rng: np.random.Generator) -> None:
        self.world = world
        self.base_xy = world.cell.arms[self.arm].base[:2, 3]
        self.home = world.cell.arms[self.arm].home_q
        v = world.towel_vertices()
        corners = list(towel_corners())
        score = [v[c, 0] + v[c, 1] for c in corners]
        self.corner = corners[int(np.argmax(score))]
        self.opposite = corners[int(np.argmin(score))]
        self.target0 = v[self.opposite].copy()
        self.jitter = rng.uniform(-0.003, 0.003, size=2)

    def _pinch(self, _poses) -> Pose:
        """Fingertips just above the table, bracketing the corner vertex."""
        c = self.world.towel_vertices()[self.corner]
        p = np.array([c[0] + self.jitter[0], c[1] + self.jitter[1], self.pinch_z])
        return p, tool_rotation(self.base_xy, p[:2], self.tilt)

    def _lay(self, _poses) -> Pose:
        t = self.target0
        p = np.array([t[0], t[1], 0.014])
        return p, tool_rotation(self.base_xy, p[:2], self.tilt)

    def _midway(self, poses) -> Pose:
        a, b = poses["descend"][0], self._lay(poses)[0]
        p = (a + b) / 2 + np.array([0.0, 0.0, 0.10])
        return p, tool_rotation(self.base_xy, p[:2], self.tilt)

    def segments(self) -> list[Segment]:
        home = self.home[:6]
        return [
            Segment(
                "approach", 1.8, OPEN, target=lambda P: _back(self._pinch(P), 0.06), grip=self.grip
            ),
            Segment("descend", 1.0, OPEN, target=self._pinch, grip=self.grip, settle_tol=0.03),
            Segment(
                "close", 0.6, CLOSED, target=lambda P: P["descend"], grip=self.grip, settle_tol=None
            ),
            Segment("lift", 0.8, CLOSED, target=lambda P: _up(P["descend"], 0.07), grip=self.grip),
            Segment("carry", 1.4, CLOSED, target=self._midway, grip=self.grip),
            Segment("over", 1.2, CLOSED, target=lambda P: _up(self._lay(P), 0.05), grip=self.grip),
            Segment("lay", 0.8, CLOSED, target=self._lay, grip=self.grip, settle_tol=0.03),
            Segment(
                "release", 0.7, OPEN, target=lambda P: P["lay"], grip=self.grip, settle_tol=None
            ),
            # back out along the approach axis first so no finger hooks the folded cloth
            Segment("withdraw", 0.6, OPEN, target=lambda P: _back(P["lay"], 0.05), grip=self.grip),
            Segment(
                "retreat", 0.6, OPEN, target=lambda P: _up(P["withdraw"], 0.06), grip=self.grip
            ),
            Segment("home", 1.5, OPEN, joints=home, settle_tol=0.08),
        ]

    def success(self) -> bool:
        v = self.world.towel_vertices()
        c, o = v[self.corner], v[self.opposite]
        return bool(np.linalg.norm(c[:2] - o[:2]) < 0.05 and c[2] < 0.03)


TASK_CLASSES = {"cup_rack": CupRackTask, "towel": TowelTask}
