"""The data contracts every patchmon package speaks (DESIGN.md, "Contracts").

One tick of the system is one :class:`Frame`: what a driver (the simulated cell, the real
Pipers, a replayed recording) observed at one instant, plus each arm's active policy context.
The monitor turns a frame into one :class:`InterventionSignal` per arm (eq. 9 of the paper);
the router turns signals into one :class:`Decision` per arm.

Units and conventions, fixed here once:

- Arm ids are ``"left"`` and ``"right"`` (:data:`ARMS`).
- A 7-vector of joint quantities is 6 arm joints + the gripper. Joint positions are radians;
  the gripper position is the opening between the fingers in metres (0 closed, 0.07 open).
  Efforts are N·m for the joints and N for the gripper.
- An action is a 7-vector of absolute targets in the same units (ACT-style joint-position
  control). An action chunk ``U_t`` is ``(H, 7)`` with ``H = 100`` by default.
- Images are ``(H, W, 3)`` ``uint8`` RGB. A camera that delivered nothing this tick is
  ``None``: consumers must treat that as missing data, never as a black image.
- Time ``t`` is the session clock in seconds; ``seq`` counts frames from 0.

Ground truth (:class:`FrameTruth`) travels beside frames, never inside them, so a monitor
cannot see it by accident.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from patchmon.errors import PatchmonError

ArmId = Literal["left", "right"]
ARMS: tuple[ArmId, ArmId] = ("left", "right")
JOINT_DIM = 7
"""6 revolute joints + the gripper opening."""
ARM_JOINTS = 6
CHUNK_HORIZON = 100
"""Default action-chunk length H (ACT, paper appendix)."""

EventClass = Literal["C1", "C2", "C3", "C4"]
EVENT_CLASSES: tuple[str, ...] = ("C1", "C2", "C3", "C4")
SCENARIOS: tuple[str, ...] = ("C1", "C2", "C3", "C4", "rack")

FloatArray = npt.NDArray[np.float64]
ImageArray = npt.NDArray[np.uint8]


class ContractError(PatchmonError, ValueError):
    """A value does not have the shape or type its contract promises."""


def peer_of(arm: str) -> ArmId:
    """The other arm of the cell."""
    if arm == "left":
        return "right"
    if arm == "right":
        return "left"
    raise ContractError(f"unknown arm id {arm!r}; expected one of {ARMS}")


def _vector(name: str, value: object, n: int) -> FloatArray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != (n,):
        raise ContractError(f"{name} must have shape ({n},), got {arr.shape}")
    return arr


def _image(name: str, value: object) -> ImageArray | None:
    if value is None:
        return None
    if not isinstance(value, np.ndarray) or value.dtype != np.uint8:
        raise ContractError(f"{name} must be a uint8 numpy array or None")
    if value.ndim != 3 or value.shape[2] != 3:
        raise ContractError(f"{name} must be (H, W, 3) RGB, got shape {value.shape}")
    return value


@dataclass(frozen=True)
class ArmState:
    """Proprioception of one arm at one instant.

    ``q`` (7,): joint angles (rad) + gripper opening (m). ``tau`` (7,): joint efforts (N·m) +
    gripper force (N). ``gripper_effort``: squeezing force of the gripper (N), the quantity
    the router's ``free(r)`` test thresholds (paper, Table "rule-based interface", line 4).
    NaNs are allowed here (a broken encoder reading is data); consumers check :meth:`finite`.
    """

    q: FloatArray
    tau: FloatArray
    gripper_effort: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "q", _vector("ArmState.q", self.q, JOINT_DIM))
        object.__setattr__(self, "tau", _vector("ArmState.tau", self.tau, JOINT_DIM))
        object.__setattr__(self, "gripper_effort", float(self.gripper_effort))

    def finite(self) -> bool:
        return bool(
            np.all(np.isfinite(self.q))
            and np.all(np.isfinite(self.tau))
            and math.isfinite(self.gripper_effort)
        )


@dataclass(frozen=True)
class PolicyContext:
    """The active policy of one arm: identity, action chunk and position inside it.

    ``chunk`` (H, 7): the active chunk ``U_t``; row ``chunk_step`` is the action being
    executed at this frame, so ``chunk[chunk_step:]`` is the future the corridor projects.
    ``samples`` (N, H, 7) or None: alternative chunks the policy sampled at its last
    re-plan (a generative policy's spread; FIPER's action-chunk entropy uses them).
    ``paused``: the executor is holding this arm; the chunk is preserved, not advancing.
    ``embedding`` (D,) or None: the policy's own observation embedding at its last re-plan (a
    learned policy's encoder output; FIPER's observation RND reads it). A scripted policy has
    none. ``sample_ends`` (M, 7) or None: the last row of each of M chunks sampled at the last
    re-plan — more draws than ``samples`` keeps whole, for FIPER's action-chunk entropy, which
    reads only the endpoints (a scripted policy has none: its ``samples`` are used).
    """

    policy_id: str
    chunk: FloatArray
    chunk_step: int
    samples: FloatArray | None = None
    paused: bool = False
    embedding: FloatArray | None = None
    sample_ends: FloatArray | None = None

    def __post_init__(self) -> None:
        chunk = np.asarray(self.chunk, dtype=np.float64)
        if chunk.ndim != 2 or chunk.shape[1] != JOINT_DIM or chunk.shape[0] < 1:
            raise ContractError(f"PolicyContext.chunk must be (H, {JOINT_DIM}), got {chunk.shape}")
        if not 0 <= int(self.chunk_step) < chunk.shape[0]:
            raise ContractError(
                f"PolicyContext.chunk_step {self.chunk_step} outside a chunk of "
                f"length {chunk.shape[0]}"
            )
        object.__setattr__(self, "chunk", chunk)
        object.__setattr__(self, "chunk_step", int(self.chunk_step))
        if self.samples is not None:
            samples = np.asarray(self.samples, dtype=np.float64)
            if samples.ndim != 3 or samples.shape[1:] != chunk.shape:
                raise ContractError(
                    f"PolicyContext.samples must be (N, {chunk.shape[0]}, {JOINT_DIM}), "
                    f"got {samples.shape}"
                )
            object.__setattr__(self, "samples", samples)
        if self.embedding is not None:
            emb = np.asarray(self.embedding, dtype=np.float32)
            if emb.ndim != 1 or emb.size == 0:
                raise ContractError(
                    f"PolicyContext.embedding must be a (D,) vector, got shape {emb.shape}"
                )
            object.__setattr__(self, "embedding", emb)
        if self.sample_ends is not None:
            ends = np.asarray(self.sample_ends, dtype=np.float64)
            if ends.ndim != 2 or ends.shape[1] != JOINT_DIM:
                raise ContractError(
                    f"PolicyContext.sample_ends must be (M, {JOINT_DIM}), got {ends.shape}"
                )
            object.__setattr__(self, "sample_ends", ends)

    @property
    def remaining(self) -> FloatArray:
        """The not-yet-executed part of the chunk, ``(H - chunk_step, 7)``."""
        return self.chunk[self.chunk_step :]


@dataclass(frozen=True)
class Frame:
    """Everything observed at one tick (paper eq. 1, for both arms)."""

    seq: int
    t: float
    top: ImageArray | None
    wrist: Mapping[str, ImageArray | None]
    arms: Mapping[str, ArmState]
    policy: Mapping[str, PolicyContext]

    def __post_init__(self) -> None:
        _image("Frame.top", self.top)
        for arm, img in self.wrist.items():
            _image(f"Frame.wrist[{arm}]", img)
        for arm in self.arms:
            if arm not in ARMS:
                raise ContractError(f"Frame.arms has unknown arm id {arm!r}")


@dataclass(frozen=True)
class SceneObject:
    """A known object of the cell in world coordinates, for the 3D view. ``shape`` and ``size``
    follow MuJoCo's geom conventions: ``box`` half-extents (3), ``cylinder`` / ``capsule``
    (radius, half-length), ``sphere`` (radius,). ``quat`` is w, x, y, z.

    Drivers that know their scene (the simulator) list these; the live service passes them to the
    view in each snapshot."""

    name: str
    shape: str
    size: tuple[float, ...]
    pos: tuple[float, float, float]
    quat: tuple[float, float, float, float]
    rgba: tuple[float, float, float, float]


@dataclass(frozen=True)
class LiveSnapshot:
    """The newest control tick, as the live view and ``GET /api/live`` see it.

    ``signals`` are each arm's newest monitor signal (it may come from an earlier tick than
    ``frame``: the monitor runs at its own rate); ``wall`` is ``time.time()`` when the frame was
    read from the cell (frame-to-browser latency is measured from it)."""

    seq: int
    t: float
    wall: float
    session_id: int | None
    frame: Frame
    signals: Mapping[str, InterventionSignal]
    decisions: Mapping[str, Decision]
    objects: tuple[SceneObject, ...] = ()
    episode: Mapping[str, Any] = field(default_factory=dict)
    tcp_paths: Mapping[str, np.ndarray] = field(default_factory=dict)
    """Per arm the world-frame TCP path (N, 3) of the active chunk (empty: the view computes
    it from ``frame.policy[arm].chunk`` with the cell's FK)."""


# --------------------------------------------------------------------------- ground truth


@dataclass(frozen=True)
class ArmTruth:
    """What really happened around one arm at one frame (simulator ground truth).

    ``event_class``: the episode's class for this arm (C1–C4; None: it fits no class here).
    ``event_present``: the disturbance body is in the workspace. ``in_corridor``: it lies in
    this arm's way, in 3-D: within a small margin of the volume the arm's links and held object
    sweep along the rest of the chunk (``drivers.sim.scenarios.GT_MARGIN``).
    ``in_corridor_tcp``: within the corridor tolerance of the TCP sweep instead (the monitor's
    own corridor model). ``contact_force``: the obstacle's normal force (N) on the arm and its
    task objects. ``obstacle_box``: its top-image box (px). ``phase``: the scripted task phase.
    """

    event_class: str | None
    event_present: bool
    in_corridor: bool
    obstacle: str | None = None
    obstacle_box: tuple[float, float, float, float] | None = None
    phase: str = ""
    task_success: bool = False
    in_corridor_tcp: bool | None = None
    contact_force: float = 0.0


@dataclass(frozen=True)
class FrameTruth:
    scenario: str
    target_arm: str | None
    arms: Mapping[str, ArmTruth]


# --------------------------------------------------------------------------- monitor / router


@dataclass(frozen=True)
class LatchStatus:
    """Where a monitor's trigger latch stands (eq. 8), for the router's release rule and the UI.

    ``count_on`` / ``n_on``: counted active frames toward a rise, and how many it needs;
    ``count_off`` / ``n_off``: consecutive release frames toward clearing y, and how many it
    needs (the release window). ``gated``: ``""`` or why this frame was not counted
    (``"transient"``, ``"contact"``, ``"occluded"``: a rise count held, not reset, through a frame
    the robot's own body hides; ``"occluded-contact"``: such a frame in sustained contact,
    counted toward a rise; ``"contact-hold"``: a rise count held, not reset,
    through a frame the arm's own body covers during high-effort contact; all of them:
    ``monitor.equations.Latch``).
    A monitor without a latch reports ``n_on = n_off = 1``.
    """

    count_on: int = 0
    count_off: int = 0
    n_on: int = 1
    n_off: int = 1
    gated: str = ""


@dataclass(frozen=True)
class InterventionSignal:
    """The structured intervention signal I_t of one arm (paper eq. 9) plus its audit trail.

    ``y``: latched trigger. ``region``: the evidence region K_t as a boolean patch mask
    ``(h, w)``; ``box``: the same region in top-image pixels ``(x0, y0, x1, y1)`` or None.
    ``rho``: corridor evidence score (eq. 7). ``reason``: set when the monitor could not
    decide and failed safe (``y`` is then True and ``failsafe`` is True).
    ``seq`` / ``t``: the frame the signal decides (-1 / NaN when unknown); ``monitor``: the
    name of the monitor that produced it; ``latch``: its latch state (None: no latch);
    ``threshold``: the operating point ``score`` is compared with (ρ_on for PATCH).
    The maps (``e``, ``X``, ``S``, ``P``, ``R_bar``) are optional ``(h, w)`` arrays that explain
    the decision; ``tau_innov``/``overlap_*``/``corridor_count`` are the paper's audit fields.
    """

    arm: str
    y: bool
    rho: float
    policy_id: str
    q: FloatArray
    tau: FloatArray
    region: npt.NDArray[np.bool_] | None = None
    box: tuple[float, float, float, float] | None = None
    failsafe: bool = False
    reason: str = ""
    e: FloatArray | None = None
    X: FloatArray | None = None
    S: FloatArray | None = None
    P: FloatArray | None = None
    R_bar: FloatArray | None = None
    tau_innov: float = float("nan")
    overlap_fraction: float = 0.0
    overlap_count: int = 0
    corridor_count: int = 0
    score: float = 0.0
    """A method's raw scalar score before latching (for baselines and ROC-style audits)."""
    seq: int = -1
    t: float = float("nan")
    monitor: str = ""
    latch: LatchStatus | None = None
    threshold: float = float("nan")

    @property
    def clear(self) -> bool:
        """The monitor decided and sees nothing: not triggered and not failed safe."""
        return not self.y and not self.failsafe


DecisionMode = Literal["run", "hold", "self_recovery", "peer_robot_int", "human_int"]
DECISION_MODES: tuple[str, ...] = ("run", "hold", "self_recovery", "peer_robot_int", "human_int")


@dataclass(frozen=True)
class Decision:
    """The router's decision for one arm (paper eq. 10 and its rule table)."""

    arm: str
    mode: str
    skill: str | None = None
    actor: str | None = None
    """Who acts: the arm itself, its peer, or ``"human"``."""
    target_box: tuple[float, float, float, float] | None = None
    resume_policy_id: str | None = None
    resume_chunk_step: int | None = None
    reason: str = ""
    extras: dict[str, object] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.mode not in DECISION_MODES:
            raise ContractError(f"Decision.mode must be one of {DECISION_MODES}, got {self.mode!r}")
