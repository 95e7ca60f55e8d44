"""SimCell: the simulated two-Piper cell as a driver — the world only.

It is the physical cell in MuJoCo: two position-servoed Pipers, the task objects, the cameras,
and the scenario's disturbance (a hand, a box, clutter, a knocked rack). It produces the same
streams as the real rig: a top image, one fisheye wrist image per arm, q, τ and gripper effort
per arm, at the cell's rate (30 Hz) of sim time.

It owns no policy. Whoever runs the loop creates the policies beside it (the scripted experts:
:func:`drivers.sim.episode.make_policies`; a learned one: ``policies.act.sim``), steps them, and
tells the world once they have planned (:meth:`SimCell.prepare_scenario`), so the scenario can
place its disturbance on their paths — for an arm whose policy is not the scripted expert, on
the path its task's expert would take in this episode (:meth:`SimCell.expert`). Ground truth is
a separate call beside the frame (:meth:`SimCell.truth`), never inside an observation; task
success is a world query (:meth:`SimCell.success`).

``connect()`` builds the episode's world from the config (same seed → same world);
``disconnect()`` releases its renderers. A new ``connect()`` starts the episode over.
"""

from __future__ import annotations

from collections.abc import Mapping

import mujoco
import numpy as np

from drivers.base import Cell, Observation, register_driver
from drivers.sim.appearance import make_appearance
from drivers.sim.config_sim_cell import SimCellConfig
from drivers.sim.human import add_intervention_bodies, grasp_weld
from drivers.sim.policies import ScriptedChunkPolicy
from drivers.sim.scenarios import InfeasibleSeed, Scenario
from drivers.sim.scene import TOWEL_COUNT, TOWEL_RADIUS, SceneSpec, towel_corners
from drivers.sim.tasks import TASK_ARM, TASK_CLASSES, apply_placement, random_placement
from drivers.sim.world import SimError, SimWorld
from patchmon.camera import Camera
from patchmon.cell import CellConfig, load_cell
from patchmon.contracts import (
    ARMS,
    ArmState,
    FloatArray,
    FrameTruth,
    PolicyContext,
    SceneObject,
)
from patchmon.kinematics import PiperKinematics
from patchmon.policy import ChunkPolicy

SETTLE_FRAMES = 6
"""Frames of physics before the clock starts, so objects come to rest on the table."""
SCENE_MARGIN = 0.2
"""How far beyond the table's edge (m) a body still counts as in the scene (parked
disturbance bodies wait far outside it)."""
HIDDEN_GEOM_GROUP = 3
"""Geoms in this MuJoCo group or above are not drawn (the inert intervention hand)."""
_SHAPES = {
    int(mujoco.mjtGeom.mjGEOM_BOX): "box",
    int(mujoco.mjtGeom.mjGEOM_CYLINDER): "cylinder",
    int(mujoco.mjtGeom.mjGEOM_CAPSULE): "capsule",
    int(mujoco.mjtGeom.mjGEOM_SPHERE): "sphere",
    int(mujoco.mjtGeom.mjGEOM_ELLIPSOID): "ellipsoid",
}


@register_driver("sim", SimCellConfig)
class SimCell(Cell):
    """The simulated cell for one episode (see the module docstring)."""

    config: SimCellConfig

    def __init__(self, config: SimCellConfig, cell: CellConfig | None = None) -> None:
        super().__init__(config)
        self.cell = cell or load_cell(config.cell_path)
        self.kins: dict[str, PiperKinematics] = {
            arm: self.cell.arms[arm].kinematics() for arm in ARMS
        }
        self.top_camera: Camera = self.cell.top_camera()
        self.n_frames = config.frames_at(self.cell.rate_hz)
        """Frames in the episode (``config.seconds`` at the cell's rate)."""
        self._world: SimWorld | None = None
        self._scenario: Scenario | None = None
        self._tasks: dict = {}
        self._policy_seeds: dict[str, int] = {}
        self._start_states: dict[str, ArmState] = {}
        self._scenario_ready = False
        self._shadowed: tuple[str, ...] = ()
        self.seq = 0

    # ------------------------------------------------------------------ device
    def _connect(self) -> None:
        cfg = self.config
        rng = np.random.default_rng(cfg.seed)
        rng_scene, rng_task, rng_scen = (
            np.random.default_rng(s) for s in rng.integers(0, 2**31, 3)
        )
        spec = SceneSpec(self.cell, appearance=make_appearance(cfg.appearance, rng_scene))
        apply_placement(spec, random_placement(rng_scene))
        scenario = Scenario(
            cfg.scenario,
            rng_scen,
            appearance=cfg.appearance,
            target_arm=cfg.target_arm,
            variant=cfg.variant,
            active_arms=cfg.active_arms,
        )
        scenario.add_bodies(spec)
        add_intervention_bodies(spec)  # inert unless a recovery skill uses them
        world = SimWorld(spec, render=cfg.render)
        for arm in ARMS:
            world.set_arm_q(arm, self.cell.arms[arm].home_q)
        for _ in range(SETTLE_FRAMES):
            world.step_frame()
        world.data.time = 0.0
        self._world, self._scenario = world, scenario
        self._tasks = {TASK_ARM[t]: TASK_CLASSES[t](world, rng_task) for t in cfg.tasks}
        # drawn from the same stream as the tasks' jitter, so the episode seed fixes them too
        self._policy_seeds = {
            arm: int(rng_task.integers(2**31)) for arm in ARMS if arm in self._tasks
        }
        self._start_states = {arm: world.arm_state(arm) for arm in ARMS}
        self._scenario_ready = False
        self._shadowed = ()
        self.seq = 0

    def _read(self) -> Observation:
        w = self.world
        render = self.config.render
        return Observation(
            seq=self.seq,
            t=w.time,
            top=w.render_top() if render else None,
            wrist={arm: (w.render_wrist(arm) if render else None) for arm in ARMS},
            arms={arm: w.arm_state(arm) for arm in ARMS},
        )

    def _send(self, actions: dict[str, FloatArray]) -> None:
        w = self.world
        for arm, a in actions.items():
            w.command(arm, a)
        if self._scenario_ready:
            self.scenario.update(w.time)
        w.update_pinch()
        w.step_frame()
        self.seq += 1

    def _disconnect(self) -> None:
        if self._world is not None:
            self._world.close()

    # ------------------------------------------------------------------ the world
    @property
    def world(self) -> SimWorld:
        """The MuJoCo world (physics, objects, cameras) of the connected episode."""
        self.require_connected("the world")
        assert self._world is not None
        return self._world

    @property
    def scenario(self) -> Scenario:
        """The episode's disturbance (its plan, bodies and ground truth)."""
        self.require_connected("the scenario")
        assert self._scenario is not None
        return self._scenario

    @property
    def tasks(self) -> dict:
        """The task objects by arm (``CupRackTask`` left, ``TowelTask`` right): their segments
        drive the scripted policies, their ``success()`` is the world's verdict."""
        self.require_connected("the tasks")
        return self._tasks

    @property
    def policy_seeds(self) -> dict[str, int]:
        """Per arm with a task, the seed its scripted policy samples alternative chunks with."""
        self.require_connected("the policy seeds")
        return dict(self._policy_seeds)

    @property
    def time(self) -> float:
        """Sim time (s) of the connected episode."""
        return self.world.time

    def arm_states(self) -> dict[str, ArmState]:
        """Each arm's proprioception now (no images; for resetting policies)."""
        return {arm: self.world.arm_state(arm) for arm in ARMS}

    @property
    def scenario_ready(self) -> bool:
        return self._scenario_ready

    def expert(
        self, arm: str, *, replan_every: int = 10, n_samples: int = 4
    ) -> ScriptedChunkPolicy:
        """A fresh scripted expert for the arm's task in this episode, reset at the arm's state
        at the start of the episode (what :func:`drivers.sim.episode.make_policies` runs, and
        the nominal path a disturbance is planned on when another policy drives the arm)."""
        self.require_connected("expert()")
        task = self.tasks.get(arm)
        if task is None:
            raise SimError(f"the {arm} arm has no task in this episode, so it has no expert")
        pol = ScriptedChunkPolicy(
            arm,
            task.policy_id,
            task.segments,
            self.kins[arm],
            rate_hz=self.cell.rate_hz,
            replan_every=replan_every,
            n_samples=n_samples,
            seed=self._policy_seeds[arm],
        )
        pol.reset(self._start_states[arm])
        return pol

    @property
    def shadowed_arms(self) -> tuple[str, ...]:
        """Arms whose disturbance was planned on their task's scripted expert because another
        policy (learned, remote) drives them (set by :meth:`prepare_scenario`)."""
        return self._shadowed

    def prepare_scenario(self, policies: Mapping[str, ChunkPolicy]) -> None:
        """Plan the disturbance on the policies' nominal paths, once (call every tick after the
        policies stepped; only the first call plans). Scripted policies expose their plan
        (``preview``). An arm with a task driven by any other policy (learned, remote) has no
        plan to read: the scenario is planned on the path of its task's scripted expert in
        this episode (:meth:`expert`; the learned policies imitate it), and the scenario's
        description says so (``planned_on``). An arm without a task stays where it is."""
        self.require_connected("prepare_scenario()")
        if self._scenario_ready:
            return
        plans: dict[str, ScriptedChunkPolicy] = {}
        for arm, pol in policies.items():
            if isinstance(pol, ScriptedChunkPolicy):
                plans[arm] = pol
            elif arm in self.tasks:
                shadow = self.expert(arm, n_samples=0)
                shadow.step(self._start_states[arm])
                plans[arm] = shadow
        self._shadowed = tuple(a for a in plans if plans[a] is not policies[a])
        try:
            self.scenario.setup(self.world, plans, self.kins)
        except InfeasibleSeed as exc:
            raise InfeasibleSeed(f"episode seed {self.config.seed}: {exc}") from None
        if self._shadowed:
            self.scenario.plan.notes["planned_on"] = {
                a: ("scripted expert (shadow)" if a in self._shadowed else "policy") for a in plans
            }
        self._scenario_ready = True

    def holding_object(self, arm: str) -> bool:
        """Whether the arm holds something now (physical state): a cloth corner in its pinch,
        the rack in its grasp weld, or one body squeezed between both of its fingers."""
        self.require_connected("holding_object()")
        m, d = self.world.model, self.world.data
        flange = m.body(f"{arm}/link6").id
        for i in range(m.neq):
            name = m.equality(i).name
            mine = name == grasp_weld(arm) or (
                name.startswith("pinch") and int(m.eq_obj1id[i]) == flange
            )
            if mine and d.eq_active[i]:
                return True
        fingers = {m.body(f"{arm}/link7").id: 0, m.body(f"{arm}/link8").id: 1}
        touched: list[set[int]] = [set(), set()]
        for k in range(d.ncon):
            c = d.contact[k]
            b1, b2 = int(m.geom_bodyid[c.geom1]), int(m.geom_bodyid[c.geom2])
            for fb, other in ((b1, b2), (b2, b1)):
                root = int(m.body_rootid[other])
                if fb in fingers and root != 0 and not m.body(root).name.startswith(f"{arm}/"):
                    touched[fingers[fb]].add(root)
        return bool(touched[0] & touched[1])

    def scene_objects(self) -> tuple[SceneObject, ...]:
        """What the 3D view draws besides the arms, as it stands now: the table, the task
        objects (cup, rack, towel) and any disturbance body inside the scene (parked bodies
        and hidden geoms are left out), one :class:`SceneObject` per MuJoCo geom, named
        ``<body>/<geom>`` (stable across ticks). The towel is a cloth; it is given as one thin
        box spanning its four corners."""
        self.require_connected("scene_objects()")
        w = self.world
        m, d = w.model, w.data
        ws = self.cell.workspace
        out: list[SceneObject] = []
        per_body: dict[int, int] = {}
        quat = np.zeros(4)
        for g in range(m.ngeom):
            body = int(m.geom_bodyid[g])
            k = per_body.get(body, 0)
            per_body[body] = k + 1
            shape = _SHAPES.get(int(m.geom_type[g]))
            if shape is None or int(m.geom_group[g]) >= HIDDEN_GEOM_GROUP:
                continue  # the floor plane, meshes, hidden bodies
            bname = m.body(body).name
            if bname.startswith(tuple(f"{a}/" for a in ARMS)):
                continue  # the arms are drawn from the URDF
            pos = d.geom_xpos[g]
            root = int(m.body_rootid[body])
            anchor = d.xpos[root] if root != 0 else pos
            if not (
                ws.x[0] - SCENE_MARGIN <= anchor[0] <= ws.x[1] + SCENE_MARGIN
                and ws.y[0] - SCENE_MARGIN <= anchor[1] <= ws.y[1] + SCENE_MARGIN
                and anchor[2] > ws.z - SCENE_MARGIN
            ):
                continue
            size = m.geom_size[g]
            if shape == "sphere":
                dims: tuple[float, ...] = (float(size[0]),)
            elif shape == "ellipsoid":
                shape, dims = "sphere", (float(np.max(size)),)
            elif shape == "box":
                dims = tuple(float(v) for v in size[:3])
            else:
                dims = (float(size[0]), float(size[1]))
            mujoco.mju_mat2Quat(quat, d.geom_xmat[g])
            gname = m.geom(g).name or str(k)
            gname = gname.split("/", 1)[1] if gname.startswith(f"{bname}/") else gname
            rgba = m.geom_rgba[g]
            if bname == "world" and gname == "table":
                rgba = (*w.spec.appearance.mat_rgb1, 1.0)  # its material is a texture
            out.append(
                SceneObject(
                    name=f"{bname}/{gname}",
                    shape=shape,
                    size=dims,
                    pos=(float(pos[0]), float(pos[1]), float(pos[2])),
                    quat=(float(quat[0]), float(quat[1]), float(quat[2]), float(quat[3])),
                    rgba=tuple(float(v) for v in rgba),
                )
            )
        if len(w.towel_bodies):
            out.append(self._towel_object())
        return tuple(out)

    def _towel_object(self) -> SceneObject:
        w = self.world
        verts = w.towel_vertices()
        c00, c01, c10, _ = (verts[i] for i in towel_corners(TOWEL_COUNT))
        ax, ay = c01 - c00, c10 - c00
        x = ax / max(float(np.linalg.norm(ax)), 1e-9)
        y = ay - x * float(ay @ x)
        y = y / max(float(np.linalg.norm(y)), 1e-9)
        R = np.column_stack([x, y, np.cross(x, y)])
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, R.ravel())
        centre = verts.mean(axis=0)
        half = (float(np.linalg.norm(ax)) / 2, float(np.linalg.norm(ay)) / 2, TOWEL_RADIUS)
        rgb = w.spec.appearance.towel_rgb
        return SceneObject(
            name="towel",
            shape="box",
            size=half,
            pos=(float(centre[0]), float(centre[1]), float(centre[2])),
            quat=tuple(float(v) for v in quat),
            rgba=(float(rgb[0]), float(rgb[1]), float(rgb[2]), 1.0),
        )

    def success(self) -> dict[str, bool]:
        """Task success right now (physical state), per arm with a task."""
        self.require_connected("success()")
        return {arm: task.success() for arm, task in self._tasks.items()}

    def truth(
        self,
        contexts: Mapping[str, PolicyContext],
        phases: Mapping[str, str] | None = None,
    ) -> FrameTruth:
        """Ground truth for the current instant, beside (never inside) the observation.

        ``contexts``: each arm's active policy context (the corridor is the TCP sweep of its
        remaining chunk); ``phases``: each arm's task phase name, reported as
        ``ArmTruth.phase`` ("" where not given).
        """
        self.require_connected("truth()")
        return self.scenario.truth(
            self.world.time,
            dict(contexts),
            dict(phases or {}),
            self.success(),
            self.top_camera,
            self.cell.corridor_tolerance,
            holding=self.holding_object,
        )


__all__ = ["SETTLE_FRAMES", "SimCell", "SimCellConfig"]
