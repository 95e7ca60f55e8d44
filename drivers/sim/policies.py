"""Scripted chunked policies: ACT stand-ins for the simulated cell.

A :class:`ScriptedChunkPolicy` follows a task's list of :class:`Segment` s (approach, grasp,
lift, …). Targets are grip-point poses computed from the simulator's object state (the
policy is privileged, as a stand-in for a trained visuomotor policy), converted to joint
space by the shared Piper IK and joined by minimum-jerk joint trajectories.

Like ACT, it acts through action chunks: every ``replan_every`` ticks it re-plans and emits
the next ``horizon`` joint-position targets (100 × 7); between re-plans the executor plays the
chunk open-loop, row ``chunk_step``. It can be paused and resumed mid-chunk without reset:
resumption re-anchors the interrupted segment at the arm's current configuration. At every
re-plan it also draws ``n_samples`` alternative chunks with noise in the plan (joint-space
waypoint jitter and timing jitter), the spread a generative policy would show; FIPER-style
action-chunk entropy uses them.

A blocked arm really fails: a segment only completes when the arm has arrived
(``settle_tol``), so an obstacle on the path stalls the plan while the servos push on it.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from patchmon.contracts import ARM_JOINTS, CHUNK_HORIZON, JOINT_DIM, ArmState, PolicyContext
from patchmon.kinematics import PiperKinematics
from patchmon.policy import PolicyError

log = logging.getLogger(__name__)

Pose = tuple[np.ndarray, np.ndarray]
"""(grip-point position (3,), tool rotation (3, 3)) in the world."""


@dataclass
class Segment:
    """One stretch of a task. ``target`` returns the grip-point pose at the segment's end, given
    the poses of the segments before it (by name); ``joints`` instead gives a fixed joint
    configuration (6,) (e.g. home). ``grip`` is the tool-z offset of the grip point from the
    TCP (m): the TCP target is ``pos - R[:, 2] * grip``."""

    name: str
    duration: float
    gripper: float
    target: Callable[[dict[str, Pose]], Pose] | None = None
    joints: np.ndarray | None = None
    grip: float = 0.0
    settle_tol: float | None = 0.06
    """Max joint-space distance (rad, norm over 6 joints) to count as arrived; None: no wait."""


def min_jerk(s: np.ndarray) -> np.ndarray:
    s = np.clip(s, 0.0, 1.0)
    return s**3 * (10 - 15 * s + 6 * s**2)


@dataclass
class _Plan:
    starts: np.ndarray  # (n,) segment start times on the plan clock
    durations: np.ndarray  # (n,)
    anchors: np.ndarray  # (n, 7) configuration each segment starts from
    targets: np.ndarray  # (n, 7) configuration each segment ends at


@dataclass
class PolicyStats:
    ik_failures: int = 0
    replans: int = 0
    stalled_ticks: int = 0
    pauses: int = 0
    notes: list[str] = field(default_factory=list)


class ScriptedChunkPolicy:
    """A chunked scripted policy for one arm (implements :class:`patchmon.policy.ChunkPolicy`)."""

    def __init__(
        self,
        arm: str,
        policy_id: str,
        segments_fn: Callable[[], list[Segment]],
        kin: PiperKinematics,
        *,
        rate_hz: float = 30.0,
        horizon: int = CHUNK_HORIZON,
        replan_every: int = 10,
        n_samples: int = 4,
        sample_noise: float = 0.03,
        seed: int = 0,
    ) -> None:
        self.arm = arm
        self.policy_id = policy_id
        self._segments_fn = segments_fn
        self.kin = kin
        self.dt = 1.0 / rate_hz
        self.horizon = horizon
        self.replan_every = replan_every
        self.n_samples = n_samples
        self.sample_noise = sample_noise
        self._rng = np.random.default_rng(seed)
        self.stats = PolicyStats()
        self._paused = False
        self._ctx: PolicyContext | None = None

    # ------------------------------------------------------------------ lifecycle
    def reset(self, state: ArmState) -> None:
        self.segments = self._segments_fn()
        n = len(self.segments)
        durations = np.array([s.duration for s in self.segments], dtype=np.float64)
        q0 = np.asarray(state.q, dtype=np.float64).copy()
        self._plan = _Plan(
            starts=np.concatenate([[0.0], np.cumsum(durations)[:-1]]),
            durations=durations,
            anchors=np.tile(q0, (n, 1)),
            targets=np.tile(q0, (n, 1)),
        )
        self._poses: dict[str, Pose] = {}
        self._solved: dict[int, tuple[Pose, np.ndarray]] = {}
        self.t_plan = 0.0
        self._completed = 0  # segments strictly before this index are done
        self._since_replan = self.replan_every
        self._paused = False
        self._ctx = None
        self.stats = PolicyStats()

    @property
    def paused(self) -> bool:
        return self._paused

    @property
    def done(self) -> bool:
        return self._completed >= len(self.segments)

    @property
    def phase(self) -> str:
        if self.done:
            return "done"
        return self.segments[self._current_index()].name

    def pause(self) -> None:
        if not self._paused:
            self._paused = True
            self.stats.pauses += 1

    def resume(self, state: ArmState) -> None:
        """Continue the preserved task: the current segment restarts from where the arm is."""
        if not self._paused:
            return
        self._paused = False
        if not self.done:
            i = self._current_index()
            shift = self.t_plan - self._plan.starts[i]
            self._plan.starts[i:] += shift
            self._plan.anchors[i] = np.asarray(state.q, dtype=np.float64)
        self._since_replan = self.replan_every  # re-plan on the next tick

    def context(self) -> PolicyContext:
        if self._ctx is None:
            raise PolicyError(
                f"policy {self.policy_id!r} ({self.arm} arm) has no context yet: "
                "call reset(state) and step(state) once before context()"
            )
        if self._ctx.paused != self._paused:
            c = self._ctx
            self._ctx = PolicyContext(c.policy_id, c.chunk, c.chunk_step, c.samples, self._paused)
        return self._ctx

    # ------------------------------------------------------------------ stepping
    def step(self, state: ArmState) -> PolicyContext:
        if not hasattr(self, "_plan"):
            raise PolicyError(
                f"policy {self.policy_id!r} ({self.arm} arm) was stepped before reset(state); "
                "reset it at the arm's current state first"
            )
        if self._paused:
            return self.context()
        self._advance(state)
        if self._since_replan >= self.replan_every or self._ctx is None:
            self._replan(state)
            self._since_replan = 0
            step = 0
        else:
            step = self._ctx.chunk_step + 1
        self._since_replan += 1
        c = self._ctx
        self._ctx = PolicyContext(c.policy_id, c.chunk, min(step, len(c.chunk) - 1), c.samples)
        return self._ctx

    def _current_index(self) -> int:
        return min(self._completed, len(self.segments) - 1)

    def _advance(self, state: ArmState) -> None:
        """Move the plan clock one tick, waiting at a segment end until the arm has arrived."""
        if self.done or self._ctx is None:
            return
        i = self._completed
        end = self._plan.starts[i] + self._plan.durations[i]
        nxt = self.t_plan + self.dt
        if nxt < end - 1e-9:
            self.t_plan = nxt
            return
        self.t_plan = min(nxt, end)
        seg = self.segments[i]
        err = float(np.linalg.norm(state.q[:ARM_JOINTS] - self._plan.targets[i, :ARM_JOINTS]))
        if seg.settle_tol is None or err <= seg.settle_tol:
            self._completed += 1
            if self._completed < len(self.segments):
                self._plan.anchors[self._completed] = self._plan.targets[i]
        else:
            self.stats.stalled_ticks += 1

    # ------------------------------------------------------------------ planning
    def _solve(self, i: int, seed_q: np.ndarray) -> np.ndarray:
        seg = self.segments[i]
        if seg.joints is not None:
            q6 = np.asarray(seg.joints, dtype=np.float64)[:ARM_JOINTS]
            return np.concatenate([q6, [seg.gripper]])
        pose = seg.target(self._poses)
        self._poses[seg.name] = pose
        pos, R = pose
        cached = self._solved.get(i)
        if cached is not None:
            (p0, R0), q_prev = cached
            if np.linalg.norm(p0 - pos) < 2e-3 and np.abs(R0 - R).max() < 0.02:
                return np.concatenate([q_prev, [seg.gripper]])
        tcp = pos - R[:, 2] * seg.grip
        q6, ok, err = self.kin.ik(tcp, R, q0=seed_q[:ARM_JOINTS])
        if not ok:
            # retry from the arm's rest-like configuration before accepting a best effort
            q6b, okb, errb = self.kin.ik(tcp, R, q0=np.array([0.0, 1.2, -1.0, 0.0, 0.9, 0.0]))
            if okb or errb < err:
                q6, ok, err = q6b, okb, errb
        if not ok and err > 5e-3:
            self.stats.ik_failures += 1
            log.debug("%s: IK for segment %s missed by %.1f mm", self.arm, seg.name, err * 1e3)
        self._solved[i] = ((pos.copy(), R.copy()), q6)
        return np.concatenate([q6, [seg.gripper]])

    def _replan(self, state: ArmState) -> None:
        self.stats.replans += 1
        plan = self._plan
        first = self._current_index()
        seed = plan.anchors[first]
        for i in range(first, len(self.segments)):
            plan.targets[i] = self._solve(i, seed)
            seed = plan.targets[i]
            if i + 1 < len(self.segments):
                plan.anchors[i + 1] = plan.targets[i]
        times = self.t_plan + self.dt * np.arange(self.horizon)
        chunk = self._evaluate(times, plan.starts, plan.durations, plan.anchors, plan.targets)
        samples = None
        if self.n_samples > 0:
            samples = np.stack([self._sample(times) for _ in range(self.n_samples)])
        self._ctx = PolicyContext(self.policy_id, chunk, 0, samples)

    def preview(self, times: np.ndarray) -> np.ndarray:
        """The nominal joint trajectory at plan-clock ``times`` (T, 7), as currently planned.

        Used by the simulator's scenarios to place disturbances on (or off) the path; a real
        policy has no such method.
        """
        p = self._plan
        return self._evaluate(
            np.asarray(times, dtype=np.float64), p.starts, p.durations, p.anchors, p.targets
        )

    def segment_window(self, name: str) -> tuple[float, float]:
        """Plan-clock start and end of the named segment."""
        for i, seg in enumerate(self.segments):
            if seg.name == name:
                return float(self._plan.starts[i]), float(
                    self._plan.starts[i] + self._plan.durations[i]
                )
        raise KeyError(name)

    def _sample(self, times: np.ndarray) -> np.ndarray:
        """One alternative chunk: future waypoints jittered in joint space, durations ±10%."""
        plan = self._plan
        first = self._current_index()
        targets = plan.targets.copy()
        noise = self._rng.normal(0.0, self.sample_noise, size=(len(targets), ARM_JOINTS))
        noise[:first] = 0.0
        targets[:, :ARM_JOINTS] += noise
        anchors = plan.anchors.copy()
        anchors[first + 1 :] = targets[first:-1]
        durations = plan.durations * self._rng.uniform(0.9, 1.1, size=len(plan.durations))
        durations[:first] = plan.durations[:first]
        starts = plan.starts.copy()
        for i in range(first + 1, len(starts)):
            starts[i] = starts[i - 1] + durations[i - 1]
        return self._evaluate(times, starts, durations, anchors, targets)

    @staticmethod
    def _evaluate(times, starts, durations, anchors, targets) -> np.ndarray:
        """Minimum-jerk joint trajectory through the segments, sampled at ``times``."""
        idx = np.searchsorted(starts, times, side="right") - 1
        idx = np.clip(idx, 0, len(starts) - 1)
        s = (times - starts[idx]) / np.maximum(durations[idx], 1e-6)
        w = min_jerk(s)[:, None]
        out = anchors[idx] + (targets[idx] - anchors[idx]) * w
        return np.ascontiguousarray(out.reshape(len(times), JOINT_DIM))
