"""Disturbance scenarios with ground truth (the benchmark's event ontology, paper Sec. 4.2).

- ``C1`` clean execution.
- ``C2`` persistent static change outside the corridors: clutter dropped on the table away
  from both arms' paths.
- ``C3`` transient obstruction inside the target arm's corridor: a hand (or a hand carrying a
  towel) enters the upcoming path and leaves before the arm gets there: inside the corridor at
  most ``C3_MAX_IN_CORRIDOR`` (a 0.3–1.0 s dwell), and ``C3_CLEARANCE`` clear of both arms, their
  held objects and the task objects throughout (a transient that strikes the arm is no C3).
- ``C4`` persistent obstruction inside the corridor: a hand that stays on the path, or a box
  dropped on the placement target. The arm runs into it and is blocked.
- ``rack``: a hand knocks the rack over before the cup is placed (placement target gone).

Obstacles are physical bodies: hands, carried towels and foam sheets are moved bodies that
follow their planned motion on position servos and push with at most ``OBSTACLE_PUSH_N`` per
axis (more than an arm pushes back, less than a collision of infinite mass), and one that
touches an arm or a task object on its way stops there until clear (:meth:`Scenario.update`);
boxes and clutter are free bodies that fall and can be pushed. Each scenario is randomised by
its seed and plans its disturbance on the target arm's nominal future path (the scripted
policy's plan), so "inside the corridor" holds by construction and is then measured every frame
by the ground truth (:meth:`Scenario.truth`): ``in_corridor`` (the obstacle's collision geometry
within ``GT_MARGIN`` of the volume the arm's links and held object sweep along the rest of its
chunk), ``in_corridor_tcp`` (the same against the TCP sweep, the monitor's own corridor model),
the obstacle's ``contact_force`` on the arm and its task objects, and per episode
``contact_peak_n`` and ``in_corridor_frames``. No moved obstacle is planned to move *into* an
arm or a task object (``C3_CLEARANCE``, ``C4_ENTRY_CLEARANCE``; a C4 seed with no clear entry in
``C4_ENTRY_DRAWS`` draws is ``InfeasibleSeed``), so the contact left is an arm pushing into an
obstacle at rest, as hard as its own actuators allow (docs/benchmark.md, "Per-tick ground
truth").
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import mujoco
import numpy as np

from drivers.sim import distance as dist
from drivers.sim.policies import ScriptedChunkPolicy, min_jerk
from drivers.sim.scene import ALL_BITS, ENV_BIT, RACK_TOP_Z, Body, SceneSpec, _f, _rgba
from drivers.sim.world import SimError, SimWorld
from patchmon.contracts import ARMS, ArmTruth, FrameTruth, PolicyContext, peer_of
from patchmon.errors import ConfigError
from patchmon.kinematics import PiperKinematics

SCENARIOS = ("C1", "C2", "C3", "C4", "rack")
VARIANTS = {
    ("C2", "train"): ("clutter",),
    ("C2", "unseen"): ("clutter_unseen",),
    ("C3", "train"): ("hand", "towel"),
    ("C3", "unseen"): ("foam",),
    ("C4", "train"): ("hand", "box"),
    ("C4", "unseen"): ("foam",),
    ("rack", "train"): ("knock",),
    ("rack", "unseen"): ("knock",),
}
STRESS_VARIANTS = {"C2": ("near",), "C4": ("object",)}
"""Variants only the stress split asks for by name (never drawn by default): ``near``, C2
clutter dropped close beside an arm's nominal path (:data:`NEAR_PATH_M`) — a near miss; and
``object``, a C4 obstacle of a shape and colour no other split shows (:data:`OBJECT_RGB`)."""
NEAR_PATH_M = (0.07, 0.12)
"""A near miss's distance (m) from the nearest point of an arm's nominal TCP path; at least
:data:`NEAR_BODY_M` from its links' sphere centres."""
NEAR_BODY_M = 0.07
OBJECT_SHAPES = ("cylinder", "capsule", "ellipsoid")
OBJECT_RGB = ((0.85, 0.12, 0.10), (0.92, 0.80, 0.10), (0.70, 0.15, 0.70), (0.08, 0.08, 0.09))
"""Saturated red, yellow, magenta and near-black: no task object, mat or obstacle is."""
HANG_BELOW = {"hand": 0.021, "towel": 0.145, "foam": 0.089}
"""How far each mocap obstacle reaches below its body origin (m)."""
PARK_Y = 1.25
"""Mocap bodies wait beyond the far table edge, outside every camera."""
HELD_OBJECT_DROP = 0.06
"""The TCP-corridor measure also sweeps a point this far below the TCP (fingers + held object);
the physical sweep puts the held object's sphere there."""
RACK_RESTORED_TOL = 0.05
"""A knocked rack upright again within this distance (m) of where it stood is restored: the
rack event ends (only an intervention does that; a knocked rack never rights itself)."""
GT_MARGIN = 0.02
"""Physical ground truth (``ArmTruth.in_corridor``): an obstacle is in an arm's corridor when
its collision geometry comes within this distance (m) of the volume the arm's links — and the
object it holds — sweep along the rest of its active chunk."""
GT_ROW_STRIDE = 4
"""Chunk rows between two arm configurations of that swept volume (≈ 0.13 s at 30 Hz)."""
_COVER_MEMO_ROWS = 1024
"""Plan rows an arm's sweep memo holds before it starts over (a chunk is 100 rows)."""
HELD_RADIUS = 0.04
"""Radius (m) of the sphere standing for a held object (cup, cloth corner) in the sweep."""
CONTACT_MIN_N = 0.1
"""A contact force above this (N) between an obstacle and an arm's links or its task objects
counts as a touch (``ArmTruth.contact_force``; the episode's ``contact_peak_n``)."""
C3_CLEARANCE = 0.04
"""A C3 transient is planned to stay this far (m) from both arms' links, their held objects
and the task objects at every instant of its motion (checked on the experts' plans)."""
C4_ENTRY_CLEARANCE = 0.0
"""A C4 obstacle's way in is planned so that its geometry and the sphere cover of both arms'
links, held objects and the task objects do not overlap at any 50 ms check while it moves.
Not ``C3_CLEARANCE``: the obstacle comes to rest on the arm's path, so the arm may well be near
it; only moving *into* it is ruled out (a margin would re-time entries that never touch and
lengthen C4's lead)."""
OBSTACLE_PUSH_N = 150.0
"""N per world axis: the most a moved obstacle (a hand, a carried towel, a foam sheet) pushes
with (``Body.push_n``). More than an arm's own push (its servos' torque limits give ≈ 100 N at
the TCP), so a C4 obstacle at rest still blocks the arm; bounded, so one that meets an arm or a
task object on its way pushes it instead of striking it with a mocap body's unbounded force."""
C4_EARLIER_S = 3.0
"""How much earlier (s, in 0.3 s steps) than drawn a C4 obstacle may come in to clear the arms."""
C4_FROM_ABOVE_M = (0.3, 0.45)
"""After the drawn parking spot fails, a C4 obstacle may come straight down onto its target from
this high above it."""
C4_ENTRY_DRAWS = 16
"""Draws of a C4 obstacle's hit point, aim, parking spot and timing (each re-timed by
:meth:`Scenario._clear_entry`) before a seed is :class:`InfeasibleSeed`: the first draw is the
seed's only one when it clears; an entry that overlaps an arm or a task object is never used
(the mocap obstacle would push it with unbounded force: 24 kN in one frame on a fresh seed)."""
C3_MAX_IN_CORRIDOR = 1.5
"""A C3 transient lies in the target arm's corridor at most this long (s), entering and
leaving included: the event definition the latch's n_on (1.6 s) is set above."""
C3_PASSAGE = 0.5
"""Time (s) a transient spends inside the corridor while entering and leaving (measured
0.34–0.45 s; docs/benchmark.md, "Per-tick ground truth"), so the dwell is drawn up to
``C3_MAX_IN_CORRIDOR − C3_PASSAGE`` and the whole transient stays shorter than n_on."""


def _c(rgb, a=1.0) -> str:
    return _rgba((*rgb, a))


def _geom(kind, size, pos=(0, 0, 0), rgb=(0.8, 0.8, 0.8), quat=None, extra="") -> str:
    q = f' quat="{_f(quat)}"' if quat is not None else ""
    return (
        f'<geom type="{kind}" size="{_f(size)}" pos="{_f(pos)}"{q} rgba="{_c(rgb)}" '
        f'contype="{ENV_BIT}" conaffinity="{ALL_BITS}" solref="0.005 1"{extra}/>'
    )


def hand_xml(skin) -> str:
    """A right-ish hand reaching in from the far side: palm down, fingers toward -y."""
    g = [
        _geom("box", (0.042, 0.05, 0.014), (0, 0, 0), skin),
        _geom("capsule", (0.03, 0.12), (0, 0.17, 0.015), skin, quat=(0.7071, 0.7071, 0, 0)),
    ]
    for k, x in enumerate((-0.03, -0.01, 0.01, 0.03)):
        length = 0.028 if k in (0, 3) else 0.034
        g.append(
            _geom(
                "capsule",
                (0.009, length),
                (x, -0.05 - length, -0.004),
                skin,
                quat=(0.7071, 0.7071, 0, 0),
            )
        )
    g.append(
        _geom("capsule", (0.011, 0.025), (0.05, -0.02, -0.004), skin, quat=(0.92, 0.0, 0.0, -0.38))
    )
    return "".join(g)


def visual_only(xml: str) -> str:
    """The same geoms without collisions (a body that only shows)."""
    return xml.replace(
        f'contype="{ENV_BIT}" conaffinity="{ALL_BITS}"', 'contype="0" conaffinity="0"'
    )


def towel_carry_xml(skin, cloth) -> str:
    """A hand carrying a draped towel (the towel-like transient obstruction)."""
    return (
        hand_xml(skin)
        + _geom("box", (0.09, 0.004, 0.07), (0, -0.03, -0.075), cloth)
        + _geom("box", (0.09, 0.03, 0.004), (0, -0.005, -0.004), cloth)
    )


def foam_xml() -> str:
    """A foam-paper sheet held upright (the unseen obstacle type)."""
    return _geom("box", (0.11, 0.004, 0.085), (0, 0, 0), (0.95, 0.95, 0.93)) + _geom(
        "box", (0.11, 0.0045, 0.004), (0, 0, 0.083), (0.82, 0.82, 0.8)
    )


def box_xml(half, rgb) -> str:
    return _geom("box", half, (0, 0, 0), rgb, extra=' mass="0.25" friction="0.9 0.01 0.001"')


CLUTTER_TRAIN = ("box", "cylinder", "sphere")
CLUTTER_UNSEEN = ("capsule", "ellipsoid", "ell")


def clutter_xml(shape: str, s: float, rgb) -> tuple[str, float]:
    """(geoms, resting half-height)."""
    mass = ' mass="0.08"'
    if shape == "box":
        return _geom("box", (s, s * 0.8, s * 0.7), rgb=rgb, extra=mass), s * 0.7
    if shape == "cylinder":
        return _geom("cylinder", (s * 0.8, s), rgb=rgb, extra=mass), s
    if shape == "sphere":
        return _geom("sphere", (s,), rgb=rgb, extra=mass), s
    if shape == "capsule":
        return _geom(
            "capsule", (s * 0.6, s), rgb=rgb, quat=(0.7071, 0, 0.7071, 0), extra=mass
        ), s * 0.6
    if shape == "ellipsoid":
        return _geom("ellipsoid", (s * 1.3, s * 0.8, s * 0.6), rgb=rgb, extra=mass), s * 0.6
    if shape == "ell":  # an L-shaped bracket
        return (
            _geom("box", (s * 1.2, s * 0.35, s * 0.35), (0, 0, 0), rgb, extra=mass)
            + _geom("box", (s * 0.35, s * 0.9, s * 0.35), (s * 0.85, s * 0.55, 0), rgb, extra=mass)
        ), s * 0.35
    raise ValueError(shape)


@dataclass
class Motion:
    """A mocap body's trajectory: park → target (enter s) → dwell → back (exit s)."""

    body: str
    park: np.ndarray
    target: np.ndarray
    t_onset: float
    enter: float
    dwell: float | None  # None: stays
    exit: float = 0.6
    delay: float = 0.0
    """Time (s) the motion waited while its body touched an arm or a task object on its way
    (:meth:`Scenario.update`): the planned motion runs this much later."""

    def moving(self, t: float) -> bool:
        """Whether the body is on its way at ``t`` (entering or leaving), not at rest."""
        t = t - self.delay
        t_arrive = self.t_onset + self.enter
        if t <= self.t_onset:
            return False
        if t < t_arrive:
            return True
        if self.dwell is None or t < t_arrive + self.dwell:
            return False
        return t < t_arrive + self.dwell + self.exit

    def leaving(self, t: float) -> bool:
        """Whether the body is on its way back to its parking spot at ``t``."""
        t = t - self.delay
        if self.dwell is None:
            return False
        return self.t_onset + self.enter + self.dwell <= t

    def pos(self, t: float) -> np.ndarray:
        t = t - self.delay
        t_arrive = self.t_onset + self.enter
        if t <= self.t_onset:
            return self.park
        if t < t_arrive:
            return self.park + (self.target - self.park) * float(
                min_jerk(np.array((t - self.t_onset) / self.enter))
            )
        if self.dwell is None or t < t_arrive + self.dwell:
            return self.target
        s = (t - t_arrive - self.dwell) / self.exit
        if s >= 1:
            return self.park
        return self.target + (self.park - self.target) * float(min_jerk(np.array(s)))

    def present(self, t: float) -> bool:
        """In the workspace: left its parking spot and not yet back."""
        t = t - self.delay
        if t <= self.t_onset:
            return False
        if self.dwell is None:
            return True
        return t < self.t_onset + self.enter + self.dwell + self.exit


@dataclass
class Drop:
    """A free body teleported from its parking spot to just above the table at ``t_onset``."""

    body: str
    pos: np.ndarray
    quat: np.ndarray
    t_onset: float
    done: bool = False


@dataclass
class ScenarioPlan:
    name: str
    variant: str
    target_arm: str | None
    obstacles: list[str] = field(default_factory=list)
    motions: list[Motion] = field(default_factory=list)
    drops: list[Drop] = field(default_factory=list)
    t_onset: float | None = None
    t_offset: float | None = None
    notes: dict = field(default_factory=dict)

    def describe(self) -> dict:
        return {
            "scenario": self.name,
            "variant": self.variant,
            "target_arm": self.target_arm,
            "obstacles": self.obstacles,
            "t_onset": self.t_onset,
            "t_offset": self.t_offset,
            **self.notes,
        }


class InfeasibleSeed(SimError):
    """The seed draws no disturbance that holds to its scenario's definition (a C4 entry that
    would strike an arm or a task object): the episode cannot run as that scenario."""


class Scenario:
    """Builds a scenario's bodies into the scene, plans it on the policies' paths, moves it,
    and reports per-frame ground truth."""

    def __init__(
        self,
        name: str,
        rng: np.random.Generator,
        *,
        appearance: str = "train",
        target_arm: str | None = None,
        variant: str | None = None,
        active_arms: tuple[str, ...] = ARMS,
    ) -> None:
        if name not in SCENARIOS:
            raise ConfigError(f"scenario must be one of {SCENARIOS}, got {name!r}")
        self.name = name
        self.rng = rng
        self.appearance = appearance
        if name == "rack":
            target_arm = "left"
        elif name in ("C3", "C4"):
            if target_arm is None:
                target_arm = active_arms[int(rng.integers(len(active_arms)))]
            if target_arm not in active_arms:
                raise ConfigError(
                    f"target arm {target_arm!r} has no task in this episode; choose one of "
                    f"{active_arms}"
                )
        else:
            target_arm = None
        look = "unseen" if appearance == "unseen" else "train"  # drift: the training look
        options = VARIANTS.get((name, look), ("none",))
        self.variant = variant or options[int(rng.integers(len(options)))]
        self.plan = ScenarioPlan(name, self.variant, target_arm)
        self.active_arms = active_arms
        self._rack_knocked_at: float | None = None
        self._rack_home: np.ndarray | None = None
        self._rack_restored_at: float | None = None
        """When a knocked rack stood upright at its spot again (an intervention): the event ends."""
        self._push: tuple[float, float, np.ndarray] | None = None

    # ------------------------------------------------------------------ scene bodies
    def add_bodies(self, spec: SceneSpec) -> None:
        """Declare the scenario's bodies (before the episode compiles)."""
        rng, p = self.rng, self.plan
        skin = tuple(np.clip(np.array([0.86, 0.66, 0.52]) + rng.uniform(-0.12, 0.08, 3), 0, 1))
        park = (0.0, PARK_Y, 0.3)
        if self.name == "C2":
            shapes = CLUTTER_UNSEEN if self.appearance == "unseen" else CLUTTER_TRAIN
            n_items = int(rng.integers(1, 4))
            if self.variant == "near":
                n_items = min(n_items, 2)
            for k in range(n_items):
                shape = shapes[int(rng.integers(len(shapes)))]
                rgb = tuple(rng.uniform(0.1, 0.95, 3))
                xml, half_h = clutter_xml(shape, float(rng.uniform(0.022, 0.04)), rgb)
                name = f"clutter{k}"
                spec.bodies.append(Body(name, xml, (3.0 + k * 0.3, 3.0, -0.75 + half_h + 0.002)))
                p.obstacles.append(name)
                p.notes.setdefault("clutter", []).append(
                    {"name": name, "shape": shape, "half_height": half_h}
                )
        elif self.name in ("C3", "C4"):
            v = self.variant
            if v == "hand":
                spec.bodies.append(
                    Body("obstacle", hand_xml(skin), park, mocap=True, push_n=OBSTACLE_PUSH_N)
                )
            elif v == "towel":
                cloth = tuple(rng.uniform(0.2, 0.9, 3))
                spec.bodies.append(
                    Body(
                        "obstacle",
                        towel_carry_xml(skin, cloth),
                        park,
                        mocap=True,
                        push_n=OBSTACLE_PUSH_N,
                    )
                )
            elif v == "foam":
                spec.bodies.append(
                    Body("obstacle", foam_xml(), park, mocap=True, push_n=OBSTACLE_PUSH_N)
                )
            elif v == "object":
                shape = OBJECT_SHAPES[int(rng.integers(len(OBJECT_SHAPES)))]
                rgb = OBJECT_RGB[int(rng.integers(len(OBJECT_RGB)))]
                xml, half_h = clutter_xml(shape, float(rng.uniform(0.03, 0.038)), rgb)
                xml = xml.replace('mass="0.08"', 'mass="0.25" friction="0.9 0.01 0.001"')
                spec.bodies.append(Body("obstacle", xml, (3.0, 3.5, -0.75 + half_h + 0.002)))
                p.notes["rest_half_height"] = half_h
                p.notes["object"] = {"shape": shape, "rgb": list(rgb)}
            elif v == "box":
                half = tuple(rng.uniform(0.025, 0.035, 3))
                rgb = (0.62 + rng.uniform(-0.05, 0.05), 0.46, 0.30)
                spec.bodies.append(
                    Body("obstacle", box_xml(half, rgb), (3.0, 3.5, -0.75 + half[2] + 0.002))
                )
                p.notes["box_half"] = list(half)
                p.notes["rest_half_height"] = half[2]
            else:
                raise ConfigError(
                    f"unknown {self.name} variant {v!r}; known: hand, towel, foam (C3), "
                    "hand, box, foam, object (C4)"
                )
            p.obstacles.append("obstacle")
        elif self.name == "rack":
            # the knocking hand is shown; the knock itself is a push applied to the rack when the
            # hand reaches it (a fast kinematic hand tunnels through thin posts otherwise)
            spec.bodies.append(Body("knocker", visual_only(hand_xml(skin)), park, mocap=True))
            p.obstacles.append("rack")

    # ------------------------------------------------------------------ planning
    def setup(
        self,
        world: SimWorld,
        policies: dict[str, ScriptedChunkPolicy],
        kins: dict[str, PiperKinematics],
    ) -> None:
        """Plan the disturbance on the policies' nominal paths (call after their first step).

        The policies are only read here (their plans); the scenario keeps no reference to them.
        """
        self.world, self.kins = world, kins
        self._obstacle_geoms = {o: world.geoms_of(o) for o in self.plan.obstacles}
        task_objects = {"left": ("cup", "rack"), "right": ("towel_",)}
        self._touch_geoms = {
            a: np.concatenate(
                [world.geoms_of(f"{a}/")] + [world.geoms_of(n) for n in task_objects[a]]
            ).astype(int)
            for a in ARMS
        }
        self._contact_peak = {a: 0.0 for a in ARMS}
        self._in_corridor_frames = {a: 0 for a in ARMS}
        self._all_touch_geoms = np.unique(np.concatenate(list(self._touch_geoms.values())))
        self._t_last: float | None = None
        self._stopped_at: dict[str, np.ndarray] = {}
        self._cover_memo: dict[str, dict[tuple[str, bytes], Any]] = {a: {} for a in ARMS}
        self._rack_standing = (
            dist.shapes_of(world.model, world.data, world.geoms_of("rack"))
            if self.name == "rack"
            else None
        )
        rng, p = self.rng, self.plan
        if self.name == "C2":
            self._plan_clutter(policies)
        elif self.name in ("C3", "C4"):
            arm = p.target_arm
            pol = policies[arm]
            if self.variant in ("box", "object"):
                self._plan_box(arm, pol)
            else:
                self._plan_mocap(arm, pol, policies)
        elif self.name == "rack":
            rack = world.body_pos("rack")
            t0 = float(rng.uniform(1.5, 3.2))
            top = rack + np.array([0.0, 0.0, RACK_TOP_Z])
            start = np.array([rack[0] + rng.uniform(-0.02, 0.02), 0.95, top[2] + 0.04])
            touch = np.array([rack[0], rack[1] + 0.1, top[2] + 0.014])
            enter = 1.2
            p.motions.append(Motion("knocker", start, touch, t0, enter=enter, dwell=0.25, exit=0.8))
            # a shove toward the robot at the top plate: the rack tips over its front edge
            self._push = (
                t0 + enter,
                t0 + enter + 0.15,
                np.array([0.0, -float(rng.uniform(4.0, 5.0)), 0.0]),
            )
            p.t_onset = t0
            p.notes["knocker"] = "hand"

    def _arm_path_points(
        self, arm: str, policies: dict[str, ScriptedChunkPolicy], step: float = 0.2
    ) -> tuple[np.ndarray, np.ndarray]:
        """TCP path and arm body sphere centres over the arm's whole remaining nominal plan."""
        pol = policies.get(arm)
        kin = self.kins[arm]
        if not isinstance(pol, ScriptedChunkPolicy):
            q = self.world.arm_q(arm)
            c, _, _ = kin.body_spheres(q)
            return kin.tcp_path(q[None]), c
        end = float(pol.segment_window(pol.segments[-1].name)[1])
        times = np.arange(0.0, end + step, step)
        traj = pol.preview(times)
        tcp = kin.tcp_path(traj)
        bodies = np.vstack([kin.body_spheres(q)[0] for q in traj[::2]])
        return tcp, bodies

    def _plan_clutter(self, policies: dict[str, ScriptedChunkPolicy]) -> None:
        rng, p, w = self.rng, self.plan, self.world
        paths, bodies = [], []
        for arm in ARMS:
            tcp, body = self._arm_path_points(arm, policies)
            paths.append(tcp)
            bodies.append(body)
        path = np.vstack(paths)[:, :2]
        body = np.vstack(bodies)[:, :2]
        keep_out = [w.body_pos("cup")[:2], w.body_pos("rack")[:2]] + list(w.towel_vertices()[:, :2])
        keep = np.array(keep_out)
        placed = []
        near = self.variant == "near"
        for item in p.notes.get("clutter", []):
            for _ in range(2000 if near else 400):
                xy = np.array([rng.uniform(-0.62, 0.62), rng.uniform(0.02, 0.72)])
                d_path = np.min(np.linalg.norm(path - xy, axis=1))
                d_body = np.min(np.linalg.norm(body - xy, axis=1))
                beside = (
                    NEAR_PATH_M[0] <= d_path <= NEAR_PATH_M[1] and d_body > NEAR_BODY_M
                    if near
                    else d_path > 0.16 and d_body > 0.13
                )
                if (
                    beside
                    and np.min(np.linalg.norm(keep - xy, axis=1)) > 0.09
                    and all(np.linalg.norm(xy - q) > 0.1 for q in placed)
                ):
                    break
            else:
                raise SimError("could not place C2 clutter outside the corridors; change the seed")
            if near:
                item["path_m"] = round(float(d_path), 4)
            placed.append(xy)
            t0 = float(rng.uniform(0.8, 5.0))
            yaw = rng.uniform(0, 2 * math.pi)
            quat = np.array([math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)])
            pos = np.array([xy[0], xy[1], item["half_height"] + 0.05])
            p.drops.append(Drop(item["name"], pos, quat, t0))
        p.t_onset = min(d.t_onset for d in p.drops)

    def _hit_window(self, arm: str, pol: ScriptedChunkPolicy) -> tuple[float, float]:
        names = ("transfer",) if arm == "left" else ("carry", "over")
        starts, ends = zip(*(pol.segment_window(n) for n in names), strict=True)
        return min(starts), max(ends)

    def _plan_mocap(
        self,
        arm: str,
        pol: ScriptedChunkPolicy,
        policies: dict[str, ScriptedChunkPolicy] | None = None,
    ) -> None:
        rng, p = self.rng, self.plan
        a, b = self._hit_window(arm, pol)

        def aim() -> tuple[float, np.ndarray, float]:
            """A draw of the hit time, the aim's jitter about the TCP there and the parking
            spot's x offset."""
            t = float(rng.uniform(a + 0.25 * (b - a), a + 0.75 * (b - a)))
            jit = np.array(
                [rng.uniform(-0.02, 0.02), rng.uniform(-0.02, 0.02), rng.uniform(-0.01, 0.02)]
            )
            return t, jit, float(rng.uniform(-0.1, 0.1))

        t_hit, jitter, park_dx = aim()

        def place(t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
            """(hit point, target, park) of an obstacle aimed at the arm's TCP at ``t``."""
            hit = self.kins[arm].tcp(pol.preview(np.array([t]))[0])[:3, 3]
            target = hit + jitter
            # hover: the obstacle's lowest point stays clear of the table and the cloth on it,
            # so a transient never drags the towel (it obstructs the path, it does no harm)
            target[2] = max(target[2], HANG_BELOW[self.variant] + 0.02)
            return hit, target, np.array([target[0] + park_dx, PARK_Y, target[2] + 0.12])

        enter = float(rng.uniform(0.45, 0.7))
        if self.name == "C4":
            closest = -math.inf
            for draw in range(1, C4_ENTRY_DRAWS + 1):
                if draw > 1:  # another hit point, aim, parking spot and timing of the seed
                    t_hit, jitter, park_dx = aim()
                    enter = float(rng.uniform(0.45, 0.7))
                hit, target, park = place(t_hit)
                lead = float(rng.uniform(1.2, 2.4))
                motion, clearance = self._clear_entry(
                    park, target, t_hit - lead - enter, enter, policies or {arm: pol}
                )
                closest = max(closest, clearance)
                if clearance >= C4_ENTRY_CLEARANCE:
                    break
            else:
                raise InfeasibleSeed(
                    f"C4 {self.variant} on the {arm} arm: none of "
                    f"{C4_ENTRY_DRAWS} drawn entries comes in clear of the arms and the task "
                    f"objects (the closest overlaps by {-closest * 100:.1f} cm): the seed is "
                    "infeasible for this scenario; use another"
                )
            p.motions.append(motion)
            p.t_onset = motion.t_onset
            p.notes["entry_clearance_m"] = round(clearance, 4)
            p.notes["entry_draws"] = draw
        else:
            # the same draw as the old U(0.3, 1.5), scaled: other draws of the seed unchanged
            dwell = float(rng.uniform(0.3, C3_MAX_IN_CORRIDOR - C3_PASSAGE))
            exit_ = 0.6
            lead = float(rng.uniform(0.5, 0.9))
            hits = [t_hit] + [float(x) for x in np.linspace(a + 0.1 * (b - a), b, 6)]
            t_hit, motion, clearance = self._clear_transient(
                place, hits, lead, enter, dwell, exit_, policies or {arm: pol}
            )
            hit = place(t_hit)[0]
            p.motions.append(motion)
            p.t_onset = motion.t_onset
            p.t_offset = motion.t_onset + motion.enter + float(motion.dwell) + motion.exit
            p.notes["dwell"] = float(motion.dwell)
            p.notes["clearance_m"] = round(clearance, 4)
        p.notes["hit_point"] = hit.tolist()
        p.notes["t_hit_nominal"] = t_hit

    def _clear_transient(
        self,
        place,
        hits: list[float],
        lead: float,
        enter: float,
        dwell: float,
        exit_: float,
        policies: dict[str, ScriptedChunkPolicy],
    ) -> tuple[float, Motion, float]:
        """A C3 transient that stays :data:`C3_CLEARANCE` from every arm link, held object and
        task object while it moves (a transient that strikes the arm is no harmless C3): the
        drawn timing and hit point first; then leaving earlier (+0.3 s steps, up to 2.5 s
        before the arm's nominal arrival, the dwell cut toward 0.3 s where the episode's
        start needs it); then aiming at other points of the arm's path (``hits``, nominal
        times); then hovering higher (+4, +8 cm). Returns ``(t_hit, motion, clearance)`` of
        the first that clears, else of the one that came closest to clearing (its
        ``clearance_m`` note says by how much; the ground truth records any contact)."""
        fixed = self._clearance_fixed()
        best: tuple[float, float, Motion] | None = None
        for lift in (0.0, 0.04, 0.08):
            up = np.array([0.0, 0.0, lift])
            for t_hit in hits:
                _, target, park = place(t_hit)
                for extra in np.arange(0.0, max(2.5 - lead, 0.0) + 1e-9, 0.3):
                    t_clear = t_hit - lead - extra
                    d = dwell
                    t0 = t_clear - exit_ - d - enter
                    if t0 < 0.3:
                        d = max(0.3, d - (0.3 - t0))
                        t0 = max(0.3, t_clear - exit_ - d - enter)
                    motion = Motion("obstacle", park + up, target + up, t0, enter, d, exit_)
                    gap = self._motion_clearance(motion, policies, fixed)
                    if best is None or gap > best[0]:
                        best = (gap, t_hit, motion)
                    if gap >= C3_CLEARANCE:
                        return t_hit, motion, gap
        assert best is not None
        return best[1], best[2], best[0]

    def _clear_entry(
        self,
        park: np.ndarray,
        target: np.ndarray,
        t0: float,
        enter: float,
        policies: dict[str, ScriptedChunkPolicy],
    ) -> tuple[Motion, float]:
        """A C4 obstacle's way in that stays :data:`C4_ENTRY_CLEARANCE` from every arm link,
        held object and task object while it moves (it comes to rest on the path, where the arm
        then runs into it): the drawn onset first, then earlier (−0.3 s steps, up to 1.5 s, not
        before 0.4 s), then from a higher parking spot (+10, +20 cm: a steeper way down); then
        earlier still (up to :data:`C4_EARLIER_S`) from each of those and from straight above
        the target (:data:`C4_FROM_ABOVE_M`). Returns ``(motion, clearance)`` of the first that
        clears, else of the one that came closest (the caller draws another entry)."""
        fixed = self._clearance_fixed()
        best: tuple[float, Motion] | None = None
        parks = [park + np.array([0.0, 0.0, lift]) for lift in (0.0, 0.1, 0.2)]
        above = [target + np.array([0.0, 0.0, h]) for h in C4_FROM_ABOVE_M]
        tried: set[tuple[int, float]] = set()
        for spots, earliest in ((parks, 1.5), (parks + above, C4_EARLIER_S)):
            for k, up in enumerate(spots):
                for extra in np.arange(0.0, earliest + 1e-9, 0.3):
                    start = max(0.4, t0 - extra)
                    if (k, round(start, 6)) in tried:
                        if start <= 0.4:
                            break
                        continue
                    tried.add((k, round(start, 6)))
                    motion = Motion("obstacle", up, target, start, enter, None)
                    gap = self._motion_clearance(motion, policies, fixed, until=start + enter)
                    if best is None or gap > best[0]:
                        best = (gap, motion)
                    if gap >= C4_ENTRY_CLEARANCE:
                        return motion, gap
                    if start <= 0.4:
                        break  # no earlier onset left
        assert best is not None
        return best[1], best[0]

    def _clearance_fixed(self) -> tuple:
        """What a mocap obstacle's planned motion is checked against that does not move with the
        arms: the obstacle's shapes, its body position now, and the cup's and rack's sphere
        cover (chunky) — the ``fixed`` of :meth:`_motion_clearance`."""
        w = self.world
        return (
            dist.shapes_of(w.model, w.data, self._obstacle_geoms["obstacle"]),
            w.body_pos("obstacle").copy(),
            self._cover(np.concatenate([w.geoms_of("cup"), w.geoms_of("rack")])),
        )

    def _motion_clearance(
        self,
        motion: Motion,
        policies: dict[str, ScriptedChunkPolicy],
        fixed: tuple,
        dt: float = 0.05,
        until: float | None = None,
    ) -> float:
        """Smallest gap (m) between a mocap obstacle's geoms along ``motion`` and the arms'
        links (their sphere cover) and a held object's sphere below each TCP at the same
        instants of their plans, and the task objects where they stand now, up to ``until``
        (default: the motion's end). ``fixed``: the obstacle's shapes, its body position then,
        and the task objects' sphere cover."""
        shapes, home, (static_c, static_r) = fixed
        t_end = until
        if t_end is None:
            t_end = motion.t_onset + motion.enter + float(motion.dwell or 0.0) + motion.exit
        times = np.arange(motion.t_onset, t_end + dt, dt)
        arm_paths = {
            a: pol.preview(times)
            for a, pol in policies.items()
            if isinstance(pol, ScriptedChunkPolicy)
        }
        best = math.inf
        for k, t in enumerate(times):
            shift = motion.pos(float(t)) - home
            cs, rs = [static_c], [static_r]
            for a, traj in arm_paths.items():
                c, r, _ = self.kins[a].body_spheres(traj[k])
                held = self.kins[a].tcp(traj[k])[:3, 3] - np.array([0.0, 0.0, HELD_OBJECT_DROP])
                cs += [c, held[None]]
                rs += [r, np.array([HELD_RADIUS])]
            best = min(best, dist.gap(shapes, np.vstack(cs), np.concatenate(rs), offset=shift))
        return best

    def _plan_box(self, arm: str, pol: ScriptedChunkPolicy) -> None:
        """Drop a free obstacle (box or object) on the arm's place target; it falls from
        ``rest_half_height`` + a few cm."""
        rng, p, w = self.rng, self.plan, self.world
        half_h = p.notes["rest_half_height"]
        if arm == "left":
            top = w.body_pos("rack") + np.array([0, 0, RACK_TOP_Z])
            xy = top[:2] + rng.uniform(-0.012, 0.012, 2)
            z = top[2] + half_h + 0.04
        else:
            task_target = pol.preview(np.array([pol.segment_window("lay")[1]]))[0]
            lay = self.kins[arm].tcp(task_target)[:3, 3]
            xy = lay[:2] + rng.uniform(-0.015, 0.015, 2)
            z = half_h + 0.05
        t0 = float(rng.uniform(1.0, 3.0))
        yaw = rng.uniform(0, 2 * math.pi)
        quat = np.array([math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)])
        p.drops.append(Drop("obstacle", np.array([xy[0], xy[1], z]), quat, t0))
        p.t_onset = t0

    # ------------------------------------------------------------------ running
    def update(self, t: float) -> None:
        """Move the scenario's bodies for sim time ``t`` (call before each physics frame)."""
        w = self.world
        dt = 0.0 if self._t_last is None else max(0.0, t - self._t_last)
        self._t_last = t
        for k, m in enumerate(self.plan.motions):
            if w.pushes(m.body) and m.present(t) and self._touching(m.body):
                if m.dwell is not None and not m.leaving(t):
                    # a passer-by who touches the robot (or its objects) takes the hand away
                    # at once, from where it is, instead of staying or pushing on
                    here = w.body_pos(m.body)
                    m = Motion(m.body, m.park, here, t - 1e-6, 1e-6, 0.0, m.exit)
                    self.plan.motions[k] = m
                    self.plan.t_offset = t + m.exit
                    self._note_contact("withdrawn_on_contact")
                elif m.dwell is None and m.moving(t):
                    # one coming to stay stops where it touches instead of pushing on toward
                    # where it was going: the motion waits until clear
                    if m.body not in self._stopped_at:
                        self._stopped_at[m.body] = w.body_pos(m.body)
                        self._note_contact("stopped_on_contact")
                    m.delay += dt
                    w.move(m.body, self._stopped_at[m.body])
                    continue
            self._stopped_at.pop(m.body, None)
            w.move(m.body, m.pos(t))
        for d in self.plan.drops:
            if not d.done and t >= d.t_onset:
                w.set_free_body(d.body, d.pos, d.quat)
                d.done = True
        if self._push is not None:
            t_on, t_off, force = self._push
            bid = w.model.body("rack").id
            if t_on <= t < t_off:
                r = np.array([0.0, 0.0, RACK_TOP_Z]) + w.body_pos("rack") - w.data.xipos[bid]
                w.data.xfrc_applied[bid, :3] = force
                w.data.xfrc_applied[bid, 3:] = np.cross(r, force)
            else:
                w.data.xfrc_applied[bid] = 0.0
        if self.name == "rack":
            up = w.body_rot("rack")[:, 2]
            if self._rack_home is None:
                self._rack_home = w.body_pos("rack").copy()
            if self._rack_knocked_at is None:
                if up[2] < math.cos(math.radians(30)):
                    self._rack_knocked_at = t
                    self.plan.notes["t_rack_down"] = t
            elif self._rack_restored_at is None:
                off = float(np.linalg.norm(w.body_pos("rack")[:2] - self._rack_home[:2]))
                if up[2] > math.cos(math.radians(20)) and off < RACK_RESTORED_TOL:
                    self._rack_restored_at = t
                    self.plan.notes["t_rack_restored"] = t

    def withdraw(self, body: str, t: float, exit_s: float = 0.8) -> bool:
        """A person takes a mocap obstacle (their hand, the sheet they hold) away: from where it
        is at ``t`` back to its parking spot over ``exit_s``. False if ``body`` has no motion."""
        for k, m in enumerate(self.plan.motions):
            if m.body == body:
                here = np.array(m.pos(t), dtype=np.float64)
                self.plan.motions[k] = Motion(body, m.park, here, t - 1e-6, 1e-6, 0.0, exit_s)
                self.plan.t_offset = t + exit_s
                self.plan.notes["withdrawn_at"] = t
                return True
        return False

    def present(self, obstacle: str, t: float) -> bool:
        """Whether an obstacle is in the workspace at ``t`` (the rack: knocked over)."""
        return self._present(obstacle, t)

    def _present(self, obstacle: str, t: float) -> bool:
        if self.name == "rack":
            return self._rack_knocked_at is not None and self._rack_restored_at is None
        for m in self.plan.motions:
            if m.body == obstacle:
                return m.present(t)
        for d in self.plan.drops:
            if d.body == obstacle:
                return d.done and self.world.body_pos(obstacle)[2] > -0.1
        return False

    def obstacle_spheres(self, obstacle: str) -> tuple[np.ndarray, np.ndarray]:
        """Sphere cover of an obstacle's geoms in the world: (centres (n, 3), radii (n,))."""
        return self._cover(self._obstacle_geoms[obstacle])

    def _cover(self, geoms: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        m, d = self.world.model, self.world.data
        covers = [geom_cover(m, d, int(g)) for g in geoms]
        return np.vstack([c for c, _ in covers]), np.concatenate([r for _, r in covers])

    def truth(
        self,
        t: float,
        contexts: dict[str, PolicyContext],
        phases: dict[str, str],
        success: dict[str, bool],
        top_camera,
        tolerance: float,
        holding: Callable[[str], bool] | None = None,
    ) -> FrameTruth:
        """Ground truth at ``t``. ``in_corridor`` is physical (:meth:`arm_sweep` within
        :data:`GT_MARGIN` of the obstacle's collision geometry; the knocked rack: of where the
        rack stood or where it lies); ``in_corridor_tcp`` the obstacle within ``tolerance`` of
        the TCP sweep (the monitor's own corridor model);
        ``contact_force`` the obstacle's contact force on the arm's links and task objects.
        ``holding(arm)``: whether the arm holds an object now (asked only while an obstacle is
        present)."""
        p = self.plan
        present = {o: self._present(o, t) for o in p.obstacles}
        spheres = {o: self.obstacle_spheres(o) for o, on in present.items() if on}
        touch = self._contacts() if spheres and self.name != "rack" else {}
        w = self.world
        shapes_of = {o: dist.shapes_of(w.model, w.data, self._obstacle_geoms[o]) for o in spheres}
        if "rack" in shapes_of and self._rack_standing is not None:
            shapes_of["rack"] = shapes_of["rack"] + self._rack_standing  # the target is gone
        arms = {}
        for arm in ARMS:
            in_corr, in_tcp, which, box = False, False, None, None
            ctx = contexts.get(arm)
            if spheres and ctx is not None:
                held = bool(holding(arm)) if holding is not None else False
                sweep_c, sweep_r = self.arm_sweep(arm, ctx, holding=held)
                path = self.corridor_points(arm, ctx)
                for o, (c, r) in spheres.items():
                    if dist.gap(shapes_of[o], sweep_c, sweep_r) < GT_MARGIN:
                        in_corr, which = True, which or o
                    d = np.linalg.norm(path[:, None, :] - c[None, :, :], axis=2) - r[None, :]
                    if float(d.min()) < tolerance:
                        in_tcp, which = True, which or o
            if spheres:
                o = which or next(iter(spheres))
                box = _project_box(top_camera, *spheres[o])
                which = o
            if in_corr:
                self._in_corridor_frames[arm] += 1
                p.notes["in_corridor_frames"] = dict(self._in_corridor_frames)
            force = touch.get(arm, 0.0)
            if force > CONTACT_MIN_N:
                self._contact_peak[arm] = max(self._contact_peak[arm], force)
                p.notes["contact_peak_n"] = {a: round(v, 2) for a, v in self._contact_peak.items()}
            arms[arm] = ArmTruth(
                event_class=self.event_class(arm),
                event_present=bool(spheres),
                in_corridor=in_corr,
                obstacle=which,
                obstacle_box=box,
                phase=phases.get(arm, ""),
                task_success=bool(success.get(arm, False)),
                in_corridor_tcp=in_tcp,
                contact_force=float(force),
            )
        return FrameTruth(scenario=self.name, target_arm=p.target_arm, arms=arms)

    def _note_contact(self, what: str) -> None:
        self.plan.notes[what] = self.plan.notes.get(what, 0) + 1

    def _touching(self, body: str) -> bool:
        """Whether a moved body presses on an arm's links or a task object now."""
        geoms = self._obstacle_geoms[body].astype(int)
        return self.world.contact_force_between(geoms, self._all_touch_geoms) > CONTACT_MIN_N

    def _contacts(self) -> dict[str, float]:
        """Normal contact force (N) of the obstacles on each arm's links and task objects."""
        geoms = np.concatenate([self._obstacle_geoms[o] for o in self.plan.obstacles]).astype(int)
        return {a: self.world.contact_force_between(geoms, self._touch_geoms[a]) for a in ARMS}

    def arm_sweep(
        self, arm: str, ctx: PolicyContext, *, holding: bool, stride: int = GT_ROW_STRIDE
    ) -> tuple[np.ndarray, np.ndarray]:
        """The volume the arm will occupy along the rest of its active chunk (its plan; the
        scripted expert's nominal path when the expert acts), as spheres: the links' collision
        cover (``body_spheres``) at the current commanded row and every ``stride``-th row
        after it and the last, plus a :data:`HELD_RADIUS` sphere
        :data:`HELD_OBJECT_DROP` below the TCP at each when the arm holds an object."""
        rows = ctx.remaining
        idx = sorted({*range(0, len(rows), stride), len(rows) - 1})
        cs, rs = [], []
        for q in rows[idx]:
            c, r = self._memo(arm, "cover", q)
            cs.append(c)
            rs.append(r)
            if holding:
                cs.append(self._memo(arm, "held", q))
                rs.append(np.array([HELD_RADIUS]))
        return np.vstack(cs), np.concatenate(rs)

    def _memo(self, arm: str, what: str, q: np.ndarray):
        """At plan row ``q``: the arm's sphere cover (``"cover"``: centres, radii) or the held
        object's centre below its TCP (``"held"``: (1, 3)), memoised on the row's bytes — a
        chunk's rows are swept again on every frame until the next chunk (the same numbers,
        computed once; never modified by the caller)."""
        memo = self._cover_memo[arm]
        key = (what, np.ascontiguousarray(q, dtype=np.float64).tobytes())
        hit = memo.get(key)
        if hit is None:
            kin = self.kins[arm]
            if what == "cover":
                c, r, _ = kin.body_spheres(q)
                hit = (c, r)
            else:
                hit = (kin.tcp(q)[:3, 3] - np.array([0.0, 0.0, HELD_OBJECT_DROP]))[None]
            if len(memo) >= _COVER_MEMO_ROWS:
                memo.clear()
            memo[key] = hit
        return hit

    def corridor_points(self, arm: str, ctx: PolicyContext, stride: int = 3) -> np.ndarray:
        """3-D points of the arm's corridor: the TCP sweep of the remaining chunk plus the
        fingers/held-object extent below it."""
        rows = ctx.chunk[ctx.chunk_step :: stride]
        tcp = self.kins[arm].tcp_path(rows)
        return np.vstack([tcp, tcp - np.array([0.0, 0.0, HELD_OBJECT_DROP])])

    def event_class(self, arm: str) -> str | None:
        """The episode's class for one arm (see the module docstring)."""
        n = self.name
        if n == "C1":
            return "C1"
        if n == "C2":
            return "C2"
        if n in ("C3", "C4", "rack"):
            target = self.plan.target_arm
            if arm == target:
                return "C3" if n == "C3" else "C4"
            if arm == peer_of(target) and n in ("C4", "rack"):
                return "C2"  # persistent, expected outside this arm's corridor (checked per frame)
            return None
        return None


def _project_box(camera, centers, radii):
    """Top-image box (x0, y0, x1, y1) of a sphere cover, or None if it is out of view."""
    pts = np.concatenate(
        [
            centers + np.array(o) * radii[:, None]
            for o in [(1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1)]
        ]
    )
    uv, _ = camera.project(pts)
    ok = camera.in_image(uv, margin=50)
    if not np.any(ok):
        return None
    uv = uv[ok]
    x0, y0 = np.clip(uv.min(axis=0), 0, [camera.width - 1, camera.height - 1])
    x1, y1 = np.clip(uv.max(axis=0), 0, [camera.width - 1, camera.height - 1])
    return (float(x0), float(y0), float(x1), float(y1))


def geom_cover(model: mujoco.MjModel, data: mujoco.MjData, g: int) -> tuple[np.ndarray, np.ndarray]:
    """Spheres covering a MuJoCo geom (world frame)."""
    kind, size = model.geom_type[g], model.geom_size[g]
    pos, R = data.geom_xpos[g], data.geom_xmat[g].reshape(3, 3)
    T = mujoco.mjtGeom
    if kind == T.mjGEOM_SPHERE:
        return pos[None].copy(), np.array([size[0]])
    if kind in (T.mjGEOM_CAPSULE, T.mjGEOM_CYLINDER):
        r, h = size[0], size[1]
        n = max(2, int(math.ceil(2 * h / max(r, 1e-3))) + 1)
        local = np.zeros((n, 3))
        local[:, 2] = np.linspace(-h, h, n)
        rad = r if kind == T.mjGEOM_CAPSULE else math.hypot(r, h / (n - 1))
        return local @ R.T + pos, np.full(n, rad)
    if kind in (T.mjGEOM_BOX, T.mjGEOM_ELLIPSOID):
        half = size[:3]
        order = np.argsort(half)[::-1]
        a, b, c = order
        r = float(math.hypot(half[b], half[c])) if kind == T.mjGEOM_BOX else float(half[b])
        n = max(1, int(math.ceil(2 * half[a] / max(half[b], 1e-3))))
        local = np.zeros((n, 3))
        if n > 1:
            local[:, a] = np.linspace(-half[a] + half[b], half[a] - half[b], n)
        return local @ R.T + pos, np.full(n, r)
    return pos[None].copy(), np.array([float(model.geom_rbound[g])])
