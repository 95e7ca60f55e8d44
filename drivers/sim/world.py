"""SimWorld: one compiled MuJoCo episode — commands in, proprioception and images out.

Nothing here knows about tasks or scenarios; it is the physical cell: two position-servoed
Pipers, the objects, the cameras. Images are rendered offscreen (``MUJOCO_GL=egl``); wrist
views are rendered as a wide pinhole and remapped to the cell's fisheye model with OpenCV, so
the image obeys exactly the camera model the monitor projects with.
"""

from __future__ import annotations

import cv2
import mujoco
import numpy as np

from drivers.sim.scene import (
    PINCH_POINT,
    PUSHER_KP,
    SUBSTEPS,
    TOWEL_ARM,
    SceneSpec,
    build_mjcf,
    towel_corners,
    wrist_render_intrinsics,
)
from patchmon.camera import fisheye_remap_tables
from patchmon.contracts import ARM_JOINTS, ARMS, JOINT_DIM, ArmState
from patchmon.errors import DriverError

ARM_JOINT_NAMES = tuple(f"joint{k}" for k in range(1, ARM_JOINTS + 1))


class SimError(DriverError):
    pass


class SimWorld:
    def __init__(self, spec: SceneSpec, *, render: bool = True) -> None:
        self.spec = spec
        self.cell = spec.cell
        self.xml = build_mjcf(spec)
        try:
            self.model = mujoco.MjModel.from_xml_string(self.xml)
        except ValueError as exc:
            raise SimError(f"the episode's MJCF does not compile: {exc}") from exc
        self.data = mujoco.MjData(self.model)
        m = self.model
        self._qadr, self._dadr, self._act = {}, {}, {}
        for arm in ARMS:
            names = [*ARM_JOINT_NAMES, "joint7", "joint8"]
            self._qadr[arm] = np.array([m.jnt_qposadr[m.joint(f"{arm}/{n}").id] for n in names])
            self._dadr[arm] = np.array([m.jnt_dofadr[m.joint(f"{arm}/{n}").id] for n in names])
            self._act[arm] = np.array([m.actuator(f"{arm}/{n}").id for n in names])
        # the pushing bodies (Body.push_n): their servos, where their joints' zero is, and a
        # critically damped kv for their compiled mass
        self._pushers: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        for b in spec.bodies:
            if b.mocap and b.push_n > 0:
                ids = np.array([m.actuator(f"{b.name}/{ax}").id for ax in "xyz"])
                mass = float(m.body_subtreemass[m.body(b.name).id])
                kv = 2.0 * np.sqrt(PUSHER_KP * max(mass, 1e-3))
                m.actuator_biasprm[ids, 2] = -kv
                rot = np.zeros(9)
                mujoco.mju_quat2Mat(rot, np.asarray(b.quat, dtype=np.float64))
                # the slide axes are the body's own: a world offset is turned into them
                self._pushers[b.name] = (ids, np.asarray(b.pos, np.float64), rot.reshape(3, 3))
        self.towel_bodies = np.array(
            [m.body(i).id for i in range(m.nbody) if m.body(i).name.startswith("towel_")]
        )
        # the pinch constraints join the fingertip point (link6 frame) to the vertex itself
        # (the origin of its body); the compiler would otherwise anchor them at qpos0
        for i in range(m.neq):
            if m.equality(i).name.startswith("pinch"):
                m.eq_data[i, 0:3] = PINCH_POINT
                m.eq_data[i, 3:6] = 0.0
        self._render = render
        self._renderers: dict[tuple[int, int], mujoco.Renderer] = {}
        self._remap = {}
        if render:
            for arm in ARMS:
                fish = self.cell.wrist(arm).intrinsics
                pin_ = wrist_render_intrinsics(fish)
                self._remap[arm] = (pin_, *fisheye_remap_tables(fish, pin_))
        self.last_action = {arm: np.zeros(JOINT_DIM) for arm in ARMS}
        mujoco.mj_forward(m, self.data)

    # ------------------------------------------------------------------ time
    @property
    def time(self) -> float:
        return float(self.data.time)

    @property
    def frame_dt(self) -> float:
        return 1.0 / self.cell.rate_hz

    # ------------------------------------------------------------------ arms
    def set_arm_q(self, arm: str, q: np.ndarray) -> None:
        """Teleport an arm (episode reset only) and aim its servos at the same configuration."""
        q = np.asarray(q, dtype=np.float64)
        full = np.concatenate([q[:ARM_JOINTS], [q[6] / 2, -q[6] / 2]])
        self.data.qpos[self._qadr[arm]] = full
        self.data.qvel[self._dadr[arm]] = 0.0
        self.command(arm, q)
        mujoco.mj_forward(self.model, self.data)

    def command(self, arm: str, action: np.ndarray) -> None:
        """Aim the arm's servos at a 7-D action (6 joint angles + gripper opening)."""
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (JOINT_DIM,) or not np.all(np.isfinite(a)):
            raise SimError(f"action for {arm} must be 7 finite numbers, got {a}")
        self.last_action[arm] = a.copy()
        o = float(np.clip(a[6], 0.0, 0.07))
        target = np.concatenate([a[:ARM_JOINTS], [o / 2, -o / 2]])
        lo = self.model.actuator_ctrlrange[self._act[arm], 0]
        hi = self.model.actuator_ctrlrange[self._act[arm], 1]
        self.data.ctrl[self._act[arm]] = np.clip(target, lo, hi)

    def arm_q(self, arm: str) -> np.ndarray:
        full = self.data.qpos[self._qadr[arm]]
        return np.concatenate([full[:ARM_JOINTS], [full[6] - full[7]]])

    def grip_force(self, arm: str) -> float:
        """Squeezing force of the gripper (N): mean of both fingers' closing forces."""
        f = self.data.actuator_force[self._act[arm][6:]]
        return float((-f[0] + f[1]) / 2)

    def arm_state(self, arm: str) -> ArmState:
        tau = self.data.qfrc_actuator[self._dadr[arm][:ARM_JOINTS]]
        grip = self.grip_force(arm)
        return ArmState(
            q=self.arm_q(arm), tau=np.concatenate([tau, [grip]]), gripper_effort=max(grip, 0.0)
        )

    # ------------------------------------------------------------------ stepping
    def step_frame(self) -> None:
        """Advance one 30 Hz frame of physics."""
        for _ in range(SUBSTEPS):
            mujoco.mj_step(self.model, self.data)
        if not np.all(np.isfinite(self.data.qpos)):
            raise SimError(f"physics diverged at t={self.time:.3f}s (non-finite state)")

    def forward(self) -> None:
        mujoco.mj_forward(self.model, self.data)

    # ------------------------------------------------------------------ bodies
    def body_pos(self, name: str) -> np.ndarray:
        return self.data.body(name).xpos.copy()

    def body_rot(self, name: str) -> np.ndarray:
        return self.data.body(name).xmat.reshape(3, 3).copy()

    def site_pose(self, name: str) -> np.ndarray:
        s = self.data.site(name)
        T = np.eye(4)
        T[:3, :3] = s.xmat.reshape(3, 3)
        T[:3, 3] = s.xpos
        return T

    def set_free_body(self, name: str, pos, quat=(1.0, 0.0, 0.0, 0.0)) -> None:
        j = self.model.joint(name)
        adr, dadr = self.model.jnt_qposadr[j.id], self.model.jnt_dofadr[j.id]
        self.data.qpos[adr : adr + 3] = pos
        self.data.qpos[adr + 3 : adr + 7] = quat
        self.data.qvel[dadr : dadr + 6] = 0.0

    def pushes(self, name: str) -> bool:
        """Whether ``name`` is a pushing body (moved by force-limited servos, not a mocap)."""
        return name in self._pushers

    def move(self, name: str, pos) -> None:
        """Send a moved body (a mocap or a pushing body, :attr:`~drivers.sim.scene.Body.push_n`)
        to ``pos``: a mocap body is put there; a pushing body's servos aim there and it
        follows, pushing what is in its way with at most its ``push_n``."""
        pusher = self._pushers.get(name)
        if pusher is None:
            self.set_mocap(name, pos)
            return
        ids, home, rot = pusher
        self.data.ctrl[ids] = rot.T @ (np.asarray(pos, dtype=np.float64) - home)

    def set_mocap(self, name: str, pos, quat=None) -> None:
        mid = self.model.body(name).mocapid[0]
        if mid < 0:
            raise SimError(f"body {name!r} is not a mocap body")
        self.data.mocap_pos[mid] = pos
        if quat is not None:
            self.data.mocap_quat[mid] = quat

    def update_pinch(self, max_opening: float = 0.02, capture: float = 0.015) -> int | None:
        """Engage/release the cloth pinch (see scene.py): a corner vertex is held while the
        towel arm's fingers are closed around it; opening the fingers lets go. Returns the
        pinched corner or None."""
        if not len(self.towel_bodies):
            return None
        arm = TOWEL_ARM
        closed = self.arm_q(arm)[6] < max_opening and self.last_action[arm][6] < max_opening
        link6 = self.data.body(f"{arm}/link6")
        pinch = link6.xmat.reshape(3, 3) @ np.asarray(PINCH_POINT) + link6.xpos
        held = None
        for c in towel_corners():
            eq = self.model.equality(f"pinch{c}").id
            if self.data.eq_active[eq]:
                if closed:
                    held = c
                else:
                    self.data.eq_active[eq] = 0
        if held is None and closed:
            for c in towel_corners():
                p = self.data.xpos[self.model.body(f"towel_{c}").id]
                if np.linalg.norm(p - pinch) < capture:
                    self.data.eq_active[self.model.equality(f"pinch{c}").id] = 1
                    held = c
                    break
        return held

    def towel_vertices(self) -> np.ndarray:
        return self.data.xpos[self.towel_bodies].copy()

    def geoms_of(self, body_prefix: str) -> np.ndarray:
        m = self.model
        return np.array(
            [g for g in range(m.ngeom) if m.body(m.geom_bodyid[g]).name.startswith(body_prefix)]
        )

    def contact_force_between(self, geoms_a: np.ndarray, geoms_b: np.ndarray) -> float:
        """Total normal contact force (N) between two sets of geoms."""
        total, f6 = 0.0, np.zeros(6)
        sa, sb = set(geoms_a.tolist()), set(geoms_b.tolist())
        for i in range(self.data.ncon):
            c = self.data.contact[i]
            if (c.geom1 in sa and c.geom2 in sb) or (c.geom1 in sb and c.geom2 in sa):
                mujoco.mj_contactForce(self.model, self.data, i, f6)
                total += abs(f6[0])
        return total

    # ------------------------------------------------------------------ cameras
    def _renderer(self, w: int, h: int) -> mujoco.Renderer:
        if (w, h) not in self._renderers:
            r = mujoco.Renderer(self.model, height=h, width=w)
            r.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
            r.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
            self._renderers[(w, h)] = r
        return self._renderers[(w, h)]

    def render_top(self) -> np.ndarray:
        intr = self.cell.top.intrinsics
        r = self._renderer(intr.width, intr.height)
        r.update_scene(self.data, camera="top")
        return r.render().copy()

    def render_wrist(self, arm: str) -> np.ndarray:
        pin_, mx, my = self._remap[arm]
        r = self._renderer(pin_.width, pin_.height)
        r.update_scene(self.data, camera=f"{arm}/wrist")
        raw = r.render()
        return cv2.remap(raw, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)

    def close(self) -> None:
        for r in self._renderers.values():
            r.close()
        self._renderers.clear()

    def __del__(self) -> None:  # renderers hold GL contexts
        try:  # noqa: SIM105 — at interpreter exit contextlib may already be torn down
            self.close()
        except Exception:  # a finaliser never raises
            pass
