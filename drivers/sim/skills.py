"""Recovery skills of the simulated cell (implements :mod:`patchmon.skills`).

:func:`sim_skill_library` gives the library the router asks and the executor runs:

- ``sim_self_push`` (``self_recovery``): the blocked arm pushes a dropped box / clutter out of
  its own corridor (off the towel's corner, off the rack's top plate) with its closed gripper,
  then goes back to where it started.
- ``sim_peer_push`` (``peer_robot_int``): the other, free arm does the same for its peer.
- ``sim_peer_rack`` (``peer_robot_int``): the other arm grasps a knocked rack's top plate,
  stands it upright where the cup policy expects it, lets go and returns.
- ``sim_human`` (``human_int``): a person removes the obstacle — withdraws a hand, towel or
  held foam sheet, carries a box or clutter off the table, or stands the rack back up.

The skills are scripted and privileged (they read the simulator's object poses, like the task
policies) and move obstacles physically: pushes are gripper contacts, and a carried body hangs
on a weld engaged only once the hand or both closed fingers reach it; nothing is teleported.
Arm motions are :class:`~drivers.sim.policies.ScriptedChunkPolicy` segments between IK
solutions, so a run answers 100-row chunks like a policy. ``can_clear`` is a real feasibility
test: the obstacle nearest the target (its ``point``, else its image ``box``) must be of a kind
the skill handles and still in the blocked arm's way, the actor right for the mode and holding
nothing, and every waypoint reachable by IK. Arms cannot move a person's hand or held sheet
(mocap bodies).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import mujoco
import numpy as np

from drivers.sim.human import (
    HAND_PARK,
    HUMAN_HAND,
    engage_weld,
    grasp_weld,
    human_weld,
    release_weld,
    show_human_hand,
    weld_active,
)
from drivers.sim.policies import ScriptedChunkPolicy, Segment, min_jerk
from drivers.sim.scenarios import HELD_OBJECT_DROP, PARK_Y, _project_box
from drivers.sim.scene import RACK_PLATE_HALF, RACK_TOP_Z
from drivers.sim.sim_cell import SimCell
from drivers.sim.tasks import CupRackTask, TowelTask, tool_rotation
from patchmon.contracts import ARMS, ArmState, PolicyContext
from patchmon.kinematics import rpy_matrix
from patchmon.skills import HUMAN, SkillLibrary, Target

ARM_PUSHABLE = ("box", "clutter")
HUMAN_KINDS = ("box", "clutter", "hand", "towel", "foam", "rack")
MOCAP_KINDS = ("hand", "towel", "foam")
FINGERTIP = 0.03
"""Fingertips (closed) beyond the TCP along the tool axis (m)."""
RACK_UP_COS = math.cos(math.radians(20))
RACK_HOME_TOL = 0.03
TABLE_X, TABLE_Y = (-0.62, 0.62), (-0.10, 0.70)
HOLD_ROWS = 100


# ----------------------------------------------------------------------------- the world


@dataclass(frozen=True)
class Obstacle:
    """A disturbance body of the episode, as the skills see it."""

    name: str
    kind: str
    """``box``, ``clutter``, ``hand``, ``towel`` (a hand carrying a towel), ``foam``, ``rack``."""
    pos: np.ndarray


def _kind(cell: SimCell, name: str) -> str:
    sc = cell.scenario
    if sc.name == "rack":
        return "rack"
    if sc.name == "C2":
        return "clutter"
    return sc.variant


def rack_restored(cell: SimCell) -> bool:
    """The rack stands upright where the cup policy expects it."""
    w = cell.world
    task = cell.tasks.get("left")
    home = task.rack_pos0 if isinstance(task, CupRackTask) else w.body_pos("rack")
    up = w.body_rot("rack")[:, 2]
    off = np.linalg.norm(w.body_pos("rack")[:2] - home[:2])
    return bool(up[2] > RACK_UP_COS and off < RACK_HOME_TOL)


def present_obstacles(cell: SimCell) -> list[Obstacle]:
    """The scenario's obstacles that are in the workspace now (a knocked rack until restored)."""
    sc, w = cell.scenario, cell.world
    out = []
    for name in sc.plan.obstacles:
        kind = _kind(cell, name)
        if kind == "rack":
            if not rack_restored(cell):
                out.append(Obstacle(name, kind, w.body_pos(name)))
        elif sc.present(name, w.time):
            out.append(Obstacle(name, kind, w.body_pos(name)))
    return out


def locate(cell: SimCell, target: Target) -> Obstacle | None:
    """The present obstacle the target designates: nearest to ``target.point`` (world metres),
    else the one whose image box overlaps ``target.box`` most, else the first present."""
    obs = present_obstacles(cell)
    if not obs or not cell.scenario_ready:
        return None
    sc = cell.scenario
    if target.point is not None:
        pt = np.asarray(target.point, dtype=np.float64)

        def dist(o: Obstacle) -> float:
            c, r = sc.obstacle_spheres(o.name)
            return float(np.min(np.linalg.norm(c[:, :2] - pt[:2], axis=1) - r))

        return min(obs, key=dist)
    if target.box is not None:
        x0, y0, x1, y1 = target.box

        def overlap(o: Obstacle) -> float:
            b = _project_box(cell.top_camera, *sc.obstacle_spheres(o.name))
            if b is None:
                return 0.0
            w = max(0.0, min(x1, b[2]) - max(x0, b[0]))
            h = max(0.0, min(y1, b[3]) - max(y0, b[1]))
            return w * h

        return max(obs, key=overlap)
    return obs[0]


def _polyline(points: list[np.ndarray], step: float = 0.01) -> np.ndarray:
    out = [points[0]]
    for a, b in zip(points[:-1], points[1:], strict=True):
        n = max(1, int(math.ceil(np.linalg.norm(b - a) / step)))
        out += [a + (b - a) * (k / n) for k in range(1, n + 1)]
    return np.array(out)


def task_corridor(cell: SimCell, arm: str) -> np.ndarray:
    """Points (n, 3) of the arm's remaining task path, from its task's key poses (the grip
    points of grasp, lift, transfer, place), with the fingers/held-object extent below them."""
    w, task = cell.world, cell.tasks.get(arm)
    tcp = cell.kins[arm].tcp(w.arm_q(arm))[:3, 3]
    up = np.array([0.0, 0.0, 1.0])
    if isinstance(task, CupRackTask):
        grasp, place = task._grasp(None)[0], task._place(None)[0]
        pts = [tcp, grasp + 0.08 * up, grasp, grasp + 0.12 * up, place + 0.05 * up, place]
    elif isinstance(task, TowelTask):
        pinch, lay = task._pinch(None)[0], task._lay(None)[0]
        mid = (pinch + lay) / 2 + 0.10 * up
        pts = [tcp, pinch + 0.06 * up, pinch, pinch + 0.07 * up, mid, lay + 0.05 * up, lay]
    else:
        pts = [tcp, tcp]
    line = _polyline(pts)
    return np.vstack([line, line - np.array([0.0, 0.0, HELD_OBJECT_DROP])])


def in_corridor(cell: SimCell, arm: str, ob: Obstacle) -> bool:
    """Whether the obstacle is (still) in the blocked arm's way (the rack: not restored)."""
    if ob.kind == "rack":
        return not rack_restored(cell)
    if not cell.scenario.present(ob.name, cell.world.time):
        return False
    c, r = cell.scenario.obstacle_spheres(ob.name)
    pts = task_corridor(cell, arm)
    d = np.linalg.norm(pts[:, None, :] - c[None, :, :], axis=2) - r[None, :]
    return bool(d.min() < cell.cell.corridor_tolerance)


def targets_intact(cell: SimCell, arm: str) -> bool:
    """The blocked arm's task can still succeed from where it was: the cup task's rack stands
    at its home; the towel's target corner has not been dragged off the fold target."""
    task = cell.tasks.get(arm)
    if isinstance(task, CupRackTask):
        return rack_restored(cell)
    if isinstance(task, TowelTask):
        v = cell.world.towel_vertices()[task.opposite]
        return bool(np.linalg.norm(v[:2] - task.target0[:2]) < 0.03)
    return True


def _why_not_cleared(cell: SimCell, arm: str, ob: Obstacle) -> str:
    """Why the obstacle does not count as cleared; empty when it left the arm's corridor and
    the arm's task targets are intact."""
    if in_corridor(cell, arm, ob):
        return f"{ob.name} is still in the {arm} arm's corridor"
    if not targets_intact(cell, arm):
        return f"{ob.name} left the corridor but the {arm} arm's task target was disturbed"
    return ""


def _box_extent(cell: SimCell, name: str) -> tuple[np.ndarray, float, float]:
    """(half extents along world x/y/z of the body's geoms' AABB, footprint radius, bottom z)."""
    w = cell.world
    c, r = cell.scenario.obstacle_spheres(name)
    lo = (c - r[:, None]).min(axis=0)
    m, d = w.model, w.data
    bid = m.body(name).id
    ids = np.flatnonzero(m.geom_bodyid == bid)
    half = np.zeros(3)
    for g in ids:
        R = d.geom_xmat[g].reshape(3, 3)
        size = m.geom_size[g][:3] if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX else r.max()
        half = np.maximum(half, np.abs(R) @ np.broadcast_to(size, 3))
    foot = float(np.hypot(half[0], half[1]))
    bottom = float(w.body_pos(name)[2] - half[2]) if len(ids) else float(lo[2])
    return half, foot, bottom


# ----------------------------------------------------------------------------- arm runs


@dataclass
class _Move:
    """One scripted arm motion: to ``q`` (6 joints + gripper) in ``duration`` s."""

    name: str
    duration: float
    q: np.ndarray
    settle: float | None = 0.05


def _hold_ctx(policy_id: str, q: np.ndarray) -> PolicyContext:
    return PolicyContext(policy_id, np.tile(np.asarray(q, dtype=np.float64), (HOLD_ROWS, 1)), 0)


class _RunStatus:
    """The ``done`` / ``ok`` / ``reason`` of a :class:`patchmon.skills.SkillRun`, from the
    ``_done``, ``_ok`` and ``_reason`` its subclass keeps."""

    _done: bool
    _ok: bool
    _reason: str

    @property
    def done(self) -> bool:
        return self._done

    @property
    def ok(self) -> bool:
        return self._done and self._ok

    @property
    def reason(self) -> str:
        return self._reason


class ArmSkillRun(_RunStatus):
    """One execution of a scripted arm skill (a :class:`patchmon.skills.SkillRun`).

    Plays ``moves`` then a return to the start configuration; gives up (and returns) when a
    segment stalls for ``stall_s`` or the whole run overruns its planned time by ``slack_s``.
    ``hook(run, phase)`` runs every tick before the arm steps (grasp constraints).
    """

    def __init__(
        self,
        skill: str,
        actor: str,
        cell: SimCell,
        state: ArmState,
        moves: list[_Move],
        check_ok: Callable[[], str],
        *,
        hook: Callable[[ArmSkillRun, str], None] | None = None,
        stall_s: float = 1.5,
        slack_s: float = 5.0,
    ) -> None:
        self.skill, self.actor = skill, actor
        self.policy_id = f"skill/{skill}"
        self._cell = cell
        self.q_start = np.asarray(state.q, dtype=np.float64).copy()
        self._check_ok, self._hook = check_ok, hook
        self._rate = cell.cell.rate_hz
        self._stall = int(stall_s * self._rate)
        ret = _Move("return", 2.0, self.q_start, settle=0.03)
        self._pol = self._policy([*moves, ret], state)
        self._limit = int((sum(m.duration for m in moves) + ret.duration + slack_s) * self._rate)
        self._ticks = 0
        self._returning = False
        self._done = False
        self._ok = False
        self._reason = ""
        self.log: list[str] = []

    def _policy(self, moves: list[_Move], state: ArmState) -> ScriptedChunkPolicy:
        segs = [
            Segment(m.name, m.duration, float(m.q[6]), joints=m.q[:6].copy(), settle_tol=m.settle)
            for m in moves
        ]
        pol = ScriptedChunkPolicy(
            self.actor,
            self.policy_id,
            lambda: segs,
            self._cell.kins[self.actor],
            rate_hz=self._rate,
            n_samples=0,
        )
        pol.reset(state)
        return pol

    @property
    def phase(self) -> str:
        return "done" if self._done else self._pol.phase

    def abort(self, reason: str, state: ArmState) -> None:
        """Give up: back off upward, then return to the start configuration."""
        if self._returning:
            return
        self._reason = reason
        self.log.append(f"abort: {reason}")
        self._returning = True
        kin = self._cell.kins[self.actor]
        q = np.asarray(state.q, dtype=np.float64)
        T = kin.tcp(q)
        q6, ok, _ = kin.ik(T[:3, 3] + np.array([0.0, 0.0, 0.06]), T[:3, :3], q0=q[:6])
        moves = []
        if ok:
            moves.append(_Move("backoff", 0.8, np.concatenate([q6, [0.07]]), settle=0.08))
        moves.append(_Move("return", 2.0, self.q_start, settle=0.03))
        self._pol = self._policy(moves, state)
        self._limit = self._ticks + int(6.0 * self._rate)

    def step(self, state: ArmState | None) -> PolicyContext | None:
        if state is None:
            state = self._cell.world.arm_state(self.actor)
        if self._done:
            return _hold_ctx(self.policy_id, self.q_start)
        self._ticks += 1
        if self._hook is not None:
            self._hook(self, self._pol.phase)
        if not self._returning:
            if self._pol.stats.stalled_ticks > self._stall:
                self.abort(f"stalled in {self._pol.phase!r}", state)
            elif self._ticks > self._limit:
                self.abort("took too long", state)
        ctx = self._pol.step(state)
        if self._pol.done:
            self._finish(state)
        elif self._returning and self._ticks > self._limit:
            self._reason += "; could not return to the start configuration"
            self._finish(state)
        return ctx

    def _finish(self, state: ArmState) -> None:
        self._done = True
        back = float(np.linalg.norm(state.q[:6] - self.q_start[:6]))
        why = self._check_ok()
        self._ok = not self._reason and not why
        if not self._reason:
            self._reason = why
        self.log.append(f"done: ok={self._ok} back={back:.3f} rad")


# ----------------------------------------------------------------------------- planning


def _ik_chain(
    cell: SimCell,
    arm: str,
    poses: list[tuple[np.ndarray, np.ndarray]],
    q_seed: np.ndarray,
    tols: list[float] | None = None,
) -> list[np.ndarray] | None:
    """IK of TCP poses in order (each seeded by the previous), or None if one misses by more
    than its tolerance (m; default 4 mm)."""
    kin = cell.kins[arm]
    rest = np.array([0.0, 1.2, -1.0, 0.0, 0.9, 0.0])
    out, seed = [], np.asarray(q_seed, dtype=np.float64)[:6]
    tols = tols or [4e-3] * len(poses)
    for (pos, R), tol in zip(poses, tols, strict=True):
        q6, ok, err = kin.ik(pos, R, q0=seed)
        if not ok:
            q6b, okb, errb = kin.ik(pos, R, q0=rest)
            if okb or errb < err:
                q6, ok, err = q6b, okb, errb
        if not ok and err > tol:
            return None
        R_got = kin.tcp(q6)[:3, :3]
        cos = (np.trace(R_got.T @ R) - 1.0) / 2.0
        if math.degrees(math.acos(max(-1.0, min(1.0, cos)))) > (3.0 if tol < 6e-3 else 8.0):
            return None  # the position is reached with the tool turned the wrong way
        out.append(q6)
        seed = q6
    return out


def _holding(cell: SimCell, arm: str) -> bool:
    return cell.holding_object(arm)


def plan_push(cell: SimCell, actor: str, blocked: str, ob: Obstacle) -> list[_Move] | None:
    """A push of a free body out of ``blocked``'s corridor by ``actor``'s closed gripper, or
    None where no direction is clear, on the table and reachable."""
    w = cell.world
    p = w.body_pos(ob.name)
    half, foot, bottom = _box_extent(cell, ob.name)
    base = cell.cell.arms[actor].base[:2, 3]
    corridor = task_corridor(cell, blocked)
    rack = w.body_pos("rack")
    rot = w.body_rot("rack")
    local = rot.T @ (p - rack)
    on_rack = bool(
        abs(local[0]) < RACK_PLATE_HALF + 0.01
        and abs(local[1]) < RACK_PLATE_HALF + 0.01
        and bottom > RACK_TOP_Z - 0.02
    )
    keep = [w.body_pos("cup")] + ([] if on_rack else [rack + np.array([0, 0, RACK_TOP_Z / 2])])
    towel = w.towel_vertices() if len(w.towel_bodies) else np.zeros((0, 3))
    away = p[:2] - base
    away /= max(np.linalg.norm(away), 1e-6)
    rest_z = half[2] + 0.002
    cands = []
    for a in np.linspace(0.0, 2 * math.pi, 16, endpoint=False):
        d = np.array([math.cos(a), math.sin(a)])
        if on_rack:
            # to beyond the plate's edge along d (in the rack's frame), then off it
            dl = rot[:2, :2].T @ d
            t_edge = min(
                (RACK_PLATE_HALF - np.sign(dl[i]) * local[i]) / max(abs(dl[i]), 1e-6)
                for i in range(2)
            )
            travel = t_edge + foot + 0.03
            end = p[:2] + d * (travel + 0.02)
        else:
            travel = 0.13
            end = p[:2] + d * travel
        if not (TABLE_X[0] < end[0] < TABLE_X[1] and TABLE_Y[0] < end[1] < TABLE_Y[1]):
            continue
        end3 = np.array([end[0], end[1], rest_z])
        clear = float(np.min(np.linalg.norm(corridor - end3, axis=1))) - np.linalg.norm(half)
        if clear < cell.cell.corridor_tolerance + 0.02:
            continue
        obj = min(float(np.linalg.norm(k[:2] - end)) for k in keep) - foot
        if obj < 0.03:
            continue
        off_towel = float(np.min(np.linalg.norm(towel[:, :2] - end, axis=1))) if len(towel) else 1
        score = min(clear, 0.2) + 0.5 * min(obj, 0.12) + 0.5 * min(off_towel, 0.06)
        score += 0.06 * float(d @ away)
        cands.append((score, d, travel))
    cands.sort(key=lambda c: -c[0])
    q0 = w.arm_q(actor)
    top_z = bottom + 2 * half[2]
    tip_z = bottom + max(0.012, 0.3 * 2 * half[2])
    for _, d, travel in cands[:6]:
        d3 = np.array([d[0], d[1], 0.0])
        start = np.array([p[0], p[1], tip_z]) - d3 * (foot + 0.035)
        end = np.array([p[0], p[1], tip_z]) + d3 * (travel - foot * 0.8)
        tips = [
            start + np.array([0.0, 0.0, top_z - tip_z + 0.07]),
            start,
            *(start + (end - start) * s for s in (1 / 3, 2 / 3, 1.0)),
            end - d3 * 0.03 + np.array([0.0, 0.0, top_z - tip_z + 0.05]),
        ]
        qs = None
        for tilt in (12.0, 35.0, 55.0):  # lean the tool outward further for far pushes
            rots = [tool_rotation(base, t[:2], tilt) for t in tips]
            poses = [(t - R[:, 2] * FINGERTIP, R) for t, R in zip(tips, rots, strict=True)]
            tols = [0.012, 4e-3, 4e-3, 4e-3, 4e-3, 0.015]
            qs = _ik_chain(cell, actor, poses, q0, tols)
            if qs is not None:
                break
        if qs is None:
            continue
        grip = 0.0
        names = ["above", "descend", "push1", "push2", "push3", "retreat"]
        durs = [1.6, 0.9, 0.8, 0.8, 0.8, 0.9]
        settle = [0.05, 0.03, 0.08, 0.08, 0.08, 0.06]
        return [
            _Move(n, t, np.concatenate([q, [grip]]), s)
            for n, t, q, s in zip(names, durs, qs, settle, strict=True)
        ]
    return None


def _drop_spots(cell: SimCell, blocked: str, ob: Obstacle, half: np.ndarray) -> list[np.ndarray]:
    """Table spots (x, y), best first, where a body of ``half`` extents is out of ``blocked``'s
    corridor and clear of the task objects."""
    w = cell.world
    p = w.body_pos(ob.name)
    corridor = task_corridor(cell, blocked)
    foot = float(np.hypot(half[0], half[1]))
    keep = [w.body_pos("cup"), w.body_pos("rack")]
    towel = w.towel_vertices() if len(w.towel_bodies) else np.zeros((0, 3))
    out = []
    for radius in (0.16, 0.22):
        for a in np.linspace(0.0, 2 * math.pi, 16, endpoint=False):
            xy = p[:2] + radius * np.array([math.cos(a), math.sin(a)])
            if not (TABLE_X[0] < xy[0] < TABLE_X[1] and TABLE_Y[0] + 0.1 < xy[1] < TABLE_Y[1]):
                continue
            e3 = np.array([xy[0], xy[1], half[2]])
            clear = float(np.min(np.linalg.norm(corridor - e3, axis=1))) - float(
                np.linalg.norm(half)
            )
            obj = min(float(np.linalg.norm(k[:2] - xy)) for k in keep) - foot - RACK_PLATE_HALF
            if clear < cell.cell.corridor_tolerance + 0.03 or obj < 0.02:
                continue
            off = float(np.min(np.linalg.norm(towel[:, :2] - xy, axis=1))) if len(towel) else 1.0
            out.append((min(clear, 0.2) + 0.5 * min(obj, 0.1) + 0.5 * min(off, 0.06), xy))
    out.sort(key=lambda c: -c[0])
    return [xy for _, xy in out]


def plan_lift(cell: SimCell, actor: str, blocked: str, ob: Obstacle) -> list[_Move] | None:
    """Grasp a box across its narrow side, lift it, set it down on a clear table spot."""
    w = cell.world
    p = w.body_pos(ob.name)
    m = w.model
    gid = [g for g in np.flatnonzero(m.geom_bodyid == m.body(ob.name).id)]
    if len(gid) != 1 or m.geom_type[gid[0]] != mujoco.mjtGeom.mjGEOM_BOX:
        return None
    size = m.geom_size[gid[0]]
    R_box = w.data.geom_xmat[gid[0]].reshape(3, 3)
    # the box's horizontal axes (it rests on a face: the axis nearest vertical is its height)
    k_up = int(np.argmax(np.abs(R_box[2])))
    horiz = [i for i in range(3) if i != k_up]
    axes = [i for i in horiz if 2 * size[i] <= 0.062]  # fits the open gripper with a margin
    if not axes:
        return None
    half = np.abs(R_box) @ size
    spots = _drop_spots(cell, blocked, ob, half)
    base = cell.cell.arms[actor].base[:2, 3]
    q0 = w.arm_q(actor)
    up = np.array([0.0, 0.0, 1.0])
    grasp = p + up * 0.012
    out = np.array([*(p[:2] - base), 0.0])
    out /= max(np.linalg.norm(out), 1e-6)
    frames = []
    for i in axes:
        u = R_box[:, i].copy()
        u[2] = 0.0
        u /= np.linalg.norm(u)
        lean_dir = np.cross(up, u)  # horizontal, across the closing axis
        if lean_dir @ out < 0:
            lean_dir = -lean_dir
        for tilt in (10.0, 25.0, 40.0, 55.0):
            t = math.radians(tilt)
            z_t = -math.cos(t) * up + math.sin(t) * lean_dir
            for y_t in (u, -u):
                frames.append(
                    (abs(float(u @ out)), tilt, np.stack([np.cross(y_t, z_t), y_t, z_t], 1))
                )
    frames.sort(key=lambda f: (f[0] > 0.7, f[1]))  # closing across the reach first, least lean
    for xy in spots[:4]:
        place = np.array([xy[0], xy[1], half[2] + 0.006 + 0.012])
        for _, _, R in frames:
            Rp = R
            poses = [
                (grasp + up * 0.09, R),
                (grasp, R),
                (grasp, R),
                (grasp + up * 0.12, R),
                (place + up * 0.10, Rp),
                (place, Rp),
                (place, Rp),
                (place + up * 0.09, Rp),
            ]
            tols = [0.01, 4e-3, 4e-3, 0.01, 0.01, 5e-3, 5e-3, 0.015]
            qs = _ik_chain(cell, actor, poses, q0, tols)
            if qs is None:
                continue
            names = ["above", "descend", "close", "lift", "carry", "lower", "release", "retreat"]
            durs = [1.6, 1.0, 0.6, 0.9, 1.6, 0.9, 0.5, 0.8]
            grips = [0.07, 0.07, 0.0, 0.0, 0.0, 0.0, 0.07, 0.07]
            settle: list[float | None] = [0.05, 0.03, None, 0.08, 0.06, 0.05, None, 0.06]
            return [
                _Move(n, t, np.concatenate([q, [g]]), st)
                for n, t, q, g, st in zip(names, durs, qs, grips, settle, strict=True)
            ]
    return None


def _on_rack(cell: SimCell, ob: Obstacle) -> bool:
    w = cell.world
    local = w.body_rot("rack").T @ (w.body_pos(ob.name) - w.body_pos("rack"))
    return bool(
        abs(local[0]) < RACK_PLATE_HALF + 0.01
        and abs(local[1]) < RACK_PLATE_HALF + 0.01
        and local[2] > RACK_TOP_Z
    )


def _rack_frames(cell: SimCell) -> tuple[np.ndarray, list[np.ndarray]]:
    """The rack's pose now (4×4) and its possible upright home poses (yaw symmetric by 90°)."""
    w = cell.world
    T_now = np.eye(4)
    T_now[:3, :3], T_now[:3, 3] = w.body_rot("rack"), w.body_pos("rack")
    task = cell.tasks.get("left")
    if isinstance(task, CupRackTask):
        pos0, rot0 = task.rack_pos0, task.rack_rot0
    else:  # no cup task: stand it up where it lies
        pos0, rot0 = T_now[:3, 3] * np.array([1, 1, 0]), np.eye(3)
    yaw0 = math.atan2(rot0[1, 0], rot0[0, 0])
    homes = []
    for k in range(4):
        T = np.eye(4)
        T[:3, :3] = rpy_matrix(0, 0, yaw0 + k * math.pi / 2)
        T[:3, 3] = np.array([pos0[0], pos0[1], pos0[2] + 0.003])
        homes.append(T)
    return T_now, homes


def _plate_grasps() -> list[np.ndarray]:
    """TCP poses in the rack frame that pinch the middle of each top-plate edge."""
    out = []
    zc = RACK_TOP_Z - 0.005
    for e in ([1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0]):
        e = np.array(e, dtype=np.float64)
        z_t = -e
        y_t = np.array([0.0, 0.0, 1.0])
        x_t = np.cross(y_t, z_t)
        G = np.eye(4)
        G[:3, :3] = np.stack([x_t, y_t, z_t], axis=1)
        G[:3, 3] = np.array([0.0, 0.0, zc]) + e * (RACK_PLATE_HALF - 0.012)
        out.append(G)
    return out


def plan_rack(cell: SimCell, actor: str) -> list[_Move] | None:
    """Grasp the knocked rack by a plate edge, lift, turn it upright onto its home, let go."""
    w = cell.world
    T_now, homes = _rack_frames(cell)
    base = cell.cell.arms[actor].base[:2, 3]
    q0 = w.arm_q(actor)
    options = []
    for G in _plate_grasps():
        A = T_now @ G
        if A[2, 2] > 0.2:  # the tool would point upward
            continue
        if A[2, 3] < 0.02 or A[2, 3] > 0.4:
            continue
        for H in homes:
            F = H @ G
            to_rack = F[:2, 3] - base
            to_rack /= max(np.linalg.norm(to_rack), 1e-6)
            align = float(F[:2, 2] @ to_rack)  # tool pointing away from the base
            if align < 0.3:
                continue
            options.append((align - A[2, 2], A, F))
    options.sort(key=lambda o: -o[0])
    up = np.array([0.0, 0.0, 1.0])
    for _, A, F in options[:6]:
        Ra, Rf = A[:3, :3], F[:3, :3]
        pa, pf = A[:3, 3], F[:3, 3]
        poses = [
            (pa - Ra[:, 2] * 0.07 + 0.02 * up, Ra),
            (pa, Ra),
            (pa, Ra),
            (pa + 0.12 * up, Ra),
            (pf + 0.10 * up, Rf),
            (pf, Rf),
            (pf, Rf),
            (pf - Rf[:, 2] * 0.08, Rf),
        ]
        qs = _ik_chain(cell, actor, poses, q0)
        if qs is None:
            continue
        names = ["pregrasp", "reach", "close", "lift", "carry", "place", "release", "backoff"]
        durs = [1.8, 1.0, 0.6, 1.0, 2.4, 1.2, 0.6, 0.9]
        grips = [0.07, 0.07, 0.0, 0.0, 0.0, 0.0, 0.07, 0.07]
        settle: list[float | None] = [0.05, 0.03, None, 0.1, 0.08, 0.05, None, 0.08]
        return [
            _Move(n, t, np.concatenate([q, [g]]), s)
            for n, t, q, g, s in zip(names, durs, qs, grips, settle, strict=True)
        ]
    return None


def _fingers_touch(cell: SimCell, arm: str, body: str) -> bool:
    m, d = cell.world.model, cell.world.data
    target = m.body(body).id
    fingers = {m.body(f"{arm}/link7").id: 0, m.body(f"{arm}/link8").id: 1}
    hit = [False, False]
    for k in range(d.ncon):
        c = d.contact[k]
        b1, b2 = int(m.geom_bodyid[c.geom1]), int(m.geom_bodyid[c.geom2])
        if b1 in fingers and b2 == target:
            hit[fingers[b1]] = True
        elif b2 in fingers and b1 == target:
            hit[fingers[b2]] = True
    return all(hit)


# ----------------------------------------------------------------------------- arm skills


@dataclass
class _ArmSkill:
    name: str
    mode: str
    cell: SimCell
    kinds: tuple[str, ...]
    _cache: dict = field(default_factory=dict, repr=False)

    def _actor_ok(self, actor: str, target: Target) -> bool:
        if actor not in ARMS or target.arm not in ARMS:
            return False
        if self.mode == "self_recovery" and actor != target.arm:
            return False
        if self.mode == "peer_robot_int" and actor == target.arm:
            return False
        return not self.cell.holding_object(actor)

    def _plan(self, actor: str, target: Target) -> tuple[Obstacle, list[_Move]] | None:
        if not self.cell.is_connected or not self.cell.scenario_ready:
            return None
        if not self._actor_ok(actor, target):
            return None
        ob = locate(self.cell, target)
        if ob is None or ob.kind not in self.kinds:
            return None
        if not in_corridor(self.cell, target.arm, ob):
            return None
        key = (
            actor,
            target.arm,
            ob.name,
            tuple(np.round(ob.pos, 3)),
            tuple(np.round(self.cell.world.arm_q(actor), 2)),
        )
        if key not in self._cache:
            self._cache.clear()
            self._cache[key] = self._make_plan(actor, target.arm, ob)
        moves = self._cache[key]
        return None if moves is None else (ob, moves)

    def _make_plan(self, actor: str, blocked: str, ob: Obstacle) -> list[_Move] | None:
        raise NotImplementedError

    def can_clear(self, actor: str, target: Target) -> bool:
        return self._plan(actor, target) is not None

    def start(self, actor: str, target: Target, state: ArmState | None) -> ArmSkillRun:
        plan = self._plan(actor, target)
        if state is None:
            state = self.cell.world.arm_state(actor)
        if plan is None:
            run = ArmSkillRun(self.name, actor, self.cell, state, [], lambda: "no plan")
            run.abort("cannot clear this target", state)
            return run
        ob, moves = plan
        return self._run(actor, target.arm, ob, moves, state)

    def _run(self, actor, blocked, ob, moves, state) -> ArmSkillRun:
        return ArmSkillRun(
            self.name,
            actor,
            self.cell,
            state,
            moves,
            lambda: _why_not_cleared(self.cell, blocked, ob),
        )


class PushSkill(_ArmSkill):
    """Move a free body (dropped box, clutter) out of the blocked arm's corridor: push it
    aside with the closed gripper, or, where a push cannot (a box on the rack's top plate,
    caged by its posts), grasp it across its narrow side and set it down on a clear spot."""

    def _make_plan(self, actor, blocked, ob):
        # a box caged by the rack's posts cannot be pushed off without the rack: lift it
        if _on_rack(self.cell, ob):
            return plan_lift(self.cell, actor, blocked, ob)
        return plan_push(self.cell, actor, blocked, ob) or plan_lift(self.cell, actor, blocked, ob)


class RackSkill(_ArmSkill):
    """Stand the knocked rack back up on its home (grasp a plate edge, lift, turn, place)."""

    def _make_plan(self, actor, blocked, ob):
        return plan_rack(self.cell, actor)

    def _run(self, actor, blocked, ob, moves, state) -> ArmSkillRun:
        cell = self.cell
        weld = grasp_weld(actor)
        m, d = cell.world.model, cell.world.data

        def hook(run: ArmSkillRun, phase: str) -> None:
            held = weld_active(m, d, weld)
            if phase in ("close", "lift", "carry", "place") and not held:
                closed = cell.world.last_action[actor][6] < 0.02
                if closed and _fingers_touch(cell, actor, "rack"):
                    engage_weld(m, d, weld)
                    run.log.append(f"grasp at t={cell.world.time:.2f}")
                elif phase in ("lift", "carry") and not run._returning:
                    run.abort("grasp missed the rack", cell.world.arm_state(actor))
            elif held and (phase in ("release", "backoff", "return") or run._returning):
                release_weld(m, d, weld)
                run.log.append(f"release at t={cell.world.time:.2f}")

        return ArmSkillRun(
            self.name,
            actor,
            cell,
            state,
            moves,
            lambda: "" if rack_restored(cell) else "the rack is not standing at its home",
            hook=hook,
        )


# ----------------------------------------------------------------------------- the human


def _slerp(q0: np.ndarray, q1: np.ndarray, s: float) -> np.ndarray:
    q0, q1 = q0 / np.linalg.norm(q0), q1 / np.linalg.norm(q1)
    dot = float(q0 @ q1)
    if dot < 0:
        q1, dot = -q1, -dot
    if dot > 0.9995:
        q = q0 + (q1 - q0) * s
        return q / np.linalg.norm(q)
    th = math.acos(dot)
    return (math.sin((1 - s) * th) * q0 + math.sin(s * th) * q1) / math.sin(th)


def _quat(R: np.ndarray) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.asarray(R, dtype=np.float64).ravel())
    return q


@dataclass
class _Key:
    """A hand keyframe: reach ``pos``/``quat`` after ``duration`` s, then do ``event``."""

    duration: float
    pos: np.ndarray
    quat: np.ndarray
    event: str = ""


class HumanRun(_RunStatus):
    """A person's intervention (a :class:`patchmon.skills.SkillRun` stepped with None)."""

    actor = HUMAN

    def __init__(self, skill: str, cell: SimCell, blocked: str, ob: Obstacle) -> None:
        self.skill = skill
        self._cell, self._blocked, self._ob = cell, blocked, ob
        self._t = 0.0
        self._done = False
        self._ok = False
        self._reason = ""
        self._keys: list[_Key] = []
        self._k = 0
        self._t_key = 0.0
        self._from: tuple[np.ndarray, np.ndarray] | None = None
        self._end_t: float | None = None
        self._weld = human_weld(ob.name)
        self.log: list[str] = []
        w = cell.world
        if ob.kind in MOCAP_KINDS:
            cell.scenario.withdraw(ob.name, w.time, 0.8)
            self._end_t = 0.8 + 2 / cell.cell.rate_hz
            self.log.append(f"withdrawn at t={w.time:.2f}")
        elif ob.kind == "rack":
            self._plan_rack()
        else:
            self._plan_take()
        if self._keys:
            start = np.array([self._keys[0].pos[0], PARK_Y, 0.45])
            self._from = (start, self._keys[0].quat.copy())
            w.set_mocap(HUMAN_HAND, start, self._keys[0].quat)
            show_human_hand(w.model, True)

    # -- plans
    def _plan_take(self) -> None:
        w, name = self._cell.world, self._ob.name
        p = w.body_pos(name)
        half, _, _ = _box_extent(self._cell, name)
        q = np.array([1.0, 0.0, 0.0, 0.0])
        grab = p + np.array([0.0, 0.0, half[2] + 0.016])
        away = np.array([p[0], PARK_Y, 0.45])
        self._keys = [
            _Key(1.2, grab + np.array([0.0, 0.0, 0.15]), q),
            _Key(0.6, grab, q, "engage"),
            _Key(0.7, grab + np.array([0.0, 0.0, 0.25]), q),
            _Key(2.0, away, q, "release"),
            _Key(0.6, away + np.array([0.0, 0.1, 0.0]), q, "hide"),
        ]

    def _plan_rack(self) -> None:
        T_now, homes = _rack_frames(self._cell)
        q_hand = np.array([1.0, 0.0, 0.0, 0.0])
        R_hand = np.eye(3)
        top = T_now[:3, :3] @ np.array([0.0, 0.0, RACK_TOP_Z + 0.02]) + T_now[:3, 3]
        # the rack in the hand's frame once grabbed there; pick the upright home needing the
        # least turn of the hand
        rel_R = R_hand.T @ T_now[:3, :3]
        rel_p = R_hand.T @ (T_now[:3, 3] - top)
        best = None
        for H in homes:
            Rh = H[:3, :3] @ rel_R.T
            ph = H[:3, 3] - Rh @ rel_p
            ang = math.acos(max(-1.0, min(1.0, (np.trace(Rh) - 1) / 2)))
            if best is None or ang < best[0]:
                best = (ang, ph, Rh)
        assert best is not None
        _, ph, Rh = best
        qh = _quat(Rh)
        lift_z = 0.45
        self._keys = [
            _Key(1.2, top + np.array([0.0, 0.0, 0.12]), q_hand),
            _Key(0.6, top, q_hand, "engage"),
            _Key(1.0, np.array([top[0], top[1], max(lift_z, top[2] + 0.3)]), q_hand),
            _Key(1.6, np.array([ph[0], ph[1], ph[2] + 0.12]), qh),
            _Key(0.9, ph, qh, "release"),
            _Key(0.5, ph + np.array([0.0, 0.0, 0.12]), qh),
            _Key(1.0, np.array([ph[0], PARK_Y, 0.45]), qh, "hide"),
        ]

    # -- stepping
    def step(self, state: ArmState | None = None) -> None:
        if self._done:
            return None
        dt = 1.0 / self._cell.cell.rate_hz
        self._t += dt
        w = self._cell.world
        if self._keys and self._k < len(self._keys):
            key = self._keys[self._k]
            self._t_key += dt
            s = float(min_jerk(np.array(self._t_key / key.duration)))
            p0, q0 = self._from  # type: ignore[misc]
            w.set_mocap(HUMAN_HAND, p0 + (key.pos - p0) * s, _slerp(q0, key.quat, s))
            if self._t_key >= key.duration - 1e-9:
                self._event(key.event)
                self._from = (key.pos.copy(), key.quat.copy())
                self._k += 1
                self._t_key = 0.0
                if self._k == len(self._keys):
                    self._end_t = self._t + 0.5
        if self._end_t is not None and self._t >= self._end_t:
            self._finish()
        return None

    def _event(self, event: str) -> None:
        w = self._cell.world
        if event == "engage":
            w.forward()
            engage_weld(w.model, w.data, self._weld)
            self.log.append(f"took {self._ob.name} at t={w.time:.2f}")
        elif event == "release":
            release_weld(w.model, w.data, self._weld)
            self.log.append(f"let go of {self._ob.name} at t={w.time:.2f}")
        elif event == "hide":
            show_human_hand(w.model, False)
            w.set_mocap(HUMAN_HAND, np.array(HAND_PARK), np.array([1.0, 0.0, 0.0, 0.0]))

    def _finish(self) -> None:
        self._done = True
        w = self._cell.world
        if self._keys and weld_active(w.model, w.data, self._weld):
            release_weld(w.model, w.data, self._weld)
        self._ok = not in_corridor(self._cell, self._blocked, self._ob)
        if not self._ok:
            self._reason = f"{self._ob.name} is still in the {self._blocked} arm's way"


@dataclass
class HumanSkill:
    """A person removes the obstacle (after the operator approved it)."""

    name: str
    cell: SimCell
    mode: str = "human_int"

    def _target(self, actor: str, target: Target) -> Obstacle | None:
        if actor != HUMAN or not self.cell.is_connected or not self.cell.scenario_ready:
            return None
        ob = locate(self.cell, target)
        if ob is None or ob.kind not in HUMAN_KINDS:
            return None
        return ob if in_corridor(self.cell, target.arm, ob) else None

    def can_clear(self, actor: str, target: Target) -> bool:
        return self._target(actor, target) is not None

    def start(self, actor: str, target: Target, state: ArmState | None) -> HumanRun:
        ob = self._target(actor, target)
        if ob is None:
            ob = Obstacle("", "none", np.zeros(3))
            run = HumanRun.__new__(HumanRun)
            run.skill, run._done, run._ok = self.name, True, False
            run._reason, run.log = "nothing a person can clear there", []
            return run
        return HumanRun(self.name, self.cell, target.arm, ob)


def sim_skill_library(cell: SimCell) -> SkillLibrary:
    """The simulated cell's recovery skills: self push, peer push, peer rack, human."""
    return SkillLibrary(
        [
            PushSkill("sim_self_push", "self_recovery", cell, ARM_PUSHABLE),
            PushSkill("sim_peer_push", "peer_robot_int", cell, ARM_PUSHABLE),
            RackSkill("sim_peer_rack", "peer_robot_int", cell, ("rack",)),
            HumanSkill("sim_human", cell),
        ]
    )


__all__ = [
    "ARM_PUSHABLE",
    "HUMAN_KINDS",
    "ArmSkillRun",
    "HumanRun",
    "HumanSkill",
    "Obstacle",
    "PushSkill",
    "RackSkill",
    "in_corridor",
    "locate",
    "plan_push",
    "plan_rack",
    "present_obstacles",
    "rack_restored",
    "sim_skill_library",
    "task_corridor",
]
