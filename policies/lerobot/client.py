"""RemotePolicy: one arm's chunked policy served by a LeRobot async-inference server.

The executor steps it like any :class:`patchmon.policy.ChunkPolicy`. Every ``replan_every``
ticks (and on the first tick after a reset or a resume) it sends the arm's observation —
``observation.state`` = the arm's q (7,: 6 joints rad + gripper opening m) and the top and
wrist images — as a LeRobot ``TimedObservation`` and waits, at most ``timeout_s``, for the
chunk (``list[TimedAction]``) predicted for it; in between it plays the chunk open-loop, row
``chunk_step``, as the scripted policies do. The protocol (``Ready`` → ``SendPolicyInstructions``
→ per re-plan ``SendObservations`` + ``GetActions``) is that of LeRobot's ``robot_client.py``
at :data:`~policies.lerobot.wire.LEROBOT_COMMIT`; the payloads are read with the restricted
unpickler of :mod:`policies.lerobot.wire`.

Anything that keeps a usable chunk from arriving — the server unreachable, slower than
``timeout_s``, an empty, unreadable, unsafe or wrongly shaped reply, a camera without an image —
raises :class:`~policies.lerobot.wire.RemotePolicyError` (a :class:`patchmon.policy.PolicyError`)
from :meth:`RemotePolicy.step`; the executor holds the arm with that message. The next step after
a failure starts a new session with the server (``Ready`` and the instructions again).

Images: the executor calls ``step(state)`` with proprioception only, so the policy gets its
images through :meth:`RemotePolicy.observe` (push the newest frame's images before stepping) or
an ``images`` callable given at construction (pulled at each re-plan).
"""

from __future__ import annotations

import logging
import math
import threading
import time
import uuid
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import grpc
import numpy as np

from patchmon.contracts import CHUNK_HORIZON, JOINT_DIM, ArmState, ImageArray, PolicyContext
from patchmon.errors import ConfigError
from patchmon.policy import PolicyError
from policies.lerobot import services_pb2 as pb
from policies.lerobot import services_pb2_grpc as pb_grpc
from policies.lerobot.wire import (
    MAX_MESSAGE_BYTES,
    OBS_IMAGES,
    OBS_STATE,
    RemotePolicyConfig,
    RemotePolicyError,
    TimedObservation,
    action_rows,
    dumps,
    loads,
    split,
)

log = logging.getLogger(__name__)

SIM_POLICY_TYPE = "patchmon_sim"
"""The policy type ``patchmon policy serve`` answers (the simulated cell's scripted policies)."""
CLIENT_METADATA = "patchmon-client"
"""gRPC metadata key naming the client (one id per RemotePolicy): ``patchmon policy serve`` keeps
one session per id, so two arms may share one server. LeRobot's server ignores it."""
EVENTS_KEY = "patchmon.events"
"""Raw-observation key with the policy's step/pause/resume log (sent to the sim server only)."""
DEFAULT_STATE_NAMES = (
    "joint_1.pos",
    "joint_2.pos",
    "joint_3.pos",
    "joint_4.pos",
    "joint_5.pos",
    "joint_6.pos",
    "gripper.pos",
)
"""Names of the 7 state values in the raw observation (LeRobot's ``<motor>.pos`` style)."""
ImageSource = Callable[[], Mapping[str, ImageArray | None]]


@dataclass
class RemotePolicyOptions:
    """How a :class:`RemotePolicy` talks to its server (TOML table ``[policy.<arm>]``, see
    docs/hardware.md).

    ``policy_type`` / ``pretrained_name_or_path`` / ``device`` / ``actions_per_chunk`` /
    ``rename_map`` go to the server as LeRobot's ``RemotePolicyConfig``. ``cameras`` maps our
    camera roles (``top``, ``wrist`` = this arm's wrist camera) to the camera names the policy
    was trained with (empty: send no images). ``task``: the language instruction a VLA policy
    needs (None: none sent).
    """

    policy_type: str = "act"
    pretrained_name_or_path: str = ""
    device: str = "cpu"
    actions_per_chunk: int = CHUNK_HORIZON
    replan_every: int = 10
    """Ticks between re-plans (the executed row walks 0..replan_every-1)."""
    timeout_s: float = 0.5
    """Longest wait (s) for one chunk: sending the observation and getting its actions."""
    connect_timeout_s: float = 5.0
    """Longest wait (s) for the handshake (``Ready`` + ``SendPolicyInstructions``; a LeRobot
    server loads the checkpoint in the latter, so the first one may need more)."""
    state_names: tuple[str, ...] = DEFAULT_STATE_NAMES
    cameras: dict[str, str] = field(default_factory=lambda: {"top": "top", "wrist": "wrist"})
    task: str | None = None
    rename_map: dict[str, str] = field(default_factory=dict)
    policy_id: str | None = None
    """The id in each PolicyContext (default ``<policy_type>:<pretrained_name_or_path>``)."""

    def __post_init__(self) -> None:
        for name in ("replan_every", "actions_per_chunk"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ConfigError(f"policy option {name} must be a whole number ≥ 1, got {v!r}")
        for name in ("timeout_s", "connect_timeout_s"):
            v = getattr(self, name)
            if (
                isinstance(v, bool)
                or not isinstance(v, int | float)
                or not (math.isfinite(v) and v > 0)
            ):
                raise ConfigError(f"policy option {name} must be a positive number of s, got {v!r}")
        if len(self.state_names) != JOINT_DIM or len(set(self.state_names)) != JOINT_DIM:
            raise ConfigError(
                f"policy option state_names must name the {JOINT_DIM} state values "
                f"(6 joints + gripper) once each, got {list(self.state_names)}"
            )
        bad = sorted(set(self.cameras) - {"top", "wrist"})
        if bad:
            raise ConfigError(
                f"policy option cameras maps our cameras 'top' and 'wrist' to the policy's "
                f"camera names; unknown camera {bad[0]!r}"
            )
        if not self.policy_type:
            raise ConfigError("policy option policy_type is empty (e.g. 'act', 'smolvla')")

    @property
    def id(self) -> str:
        return self.policy_id or f"{self.policy_type}:{self.pretrained_name_or_path}"


def lerobot_features(
    options: RemotePolicyOptions, shapes: Mapping[str, tuple[int, ...]]
) -> dict[str, dict]:
    """LeRobot dataset features of what the robot sends (``hw_to_dataset_features`` form):
    the state vector by name and one image feature per camera (``shapes``: camera name →
    (H, W, 3))."""
    out: dict[str, dict] = {
        OBS_STATE: {
            "dtype": "float32",
            "shape": (JOINT_DIM,),
            "names": list(options.state_names),
        }
    }
    for cam in options.cameras.values():
        out[f"{OBS_IMAGES}.{cam}"] = {
            "dtype": "image",
            "shape": tuple(int(v) for v in shapes[cam]),
            "names": ["height", "width", "channels"],
        }
    return out


class RemotePolicy:
    """A :class:`~patchmon.policy.ChunkPolicy` for one arm whose chunks come from a LeRobot
    async-inference server at ``address`` (``host:port``; see the module docstring)."""

    def __init__(
        self,
        arm: str,
        address: str,
        options: RemotePolicyOptions | None = None,
        *,
        images: ImageSource | None = None,
    ) -> None:
        if not isinstance(address, str) or ":" not in address:
            raise ConfigError(f"policy server address must be 'host:port', got {address!r}")
        self.arm = arm
        self.address = address
        self.options = options or RemotePolicyOptions()
        self.policy_id = self.options.id
        self._source = images
        self._images: dict[str, ImageArray | None] = {}
        self._lock = threading.Lock()
        self._channel: grpc.Channel | None = None
        self._stub: pb_grpc.AsyncInferenceStub | None = None
        self._session = False
        self._meta = ((CLIENT_METADATA, uuid.uuid4().hex),)
        self._reset_done = False
        self._q0: np.ndarray | None = None
        self._paused = False
        self._ctx: PolicyContext | None = None
        self._t = 0
        self._since_replan = self.options.replan_every
        self._events: list[tuple] = []
        self._event_id = 0
        self.replans = 0
        self.failures = 0

    # ------------------------------------------------------------------ images
    def observe(self, images: Mapping[str, ImageArray | None]) -> None:
        """Give the newest images: ``{"top": (H, W, 3) uint8 RGB, "wrist": …}`` (this arm's wrist
        camera). Call once per tick before :meth:`step`; a missing or None image at a re-plan is a
        hold (never a black image)."""
        with self._lock:
            self._images = dict(images)

    def _current_images(self) -> dict[str, ImageArray | None]:
        if self._source is not None:
            return dict(self._source())
        with self._lock:
            return dict(self._images)

    # ------------------------------------------------------------------ lifecycle
    def reset(self, state: ArmState) -> None:
        """Start over: a fresh server session on the next step (``Ready`` resets the server)."""
        self._reset_done = True
        self._q0 = np.asarray(state.q, dtype=np.float64).copy()
        self._paused = False
        self._ctx = None
        self._t = 0
        self._since_replan = self.options.replan_every
        self._events = []
        self._event_id = 0
        self._session = False

    def pause(self) -> None:
        if not self._paused:
            self._paused = True
            self._log_event("pause", None)

    def resume(self, state: ArmState) -> None:
        """Continue from the arm's current state: the next step re-plans from it."""
        if not self._paused:
            return
        self._paused = False
        self._log_event("resume", state.q)
        self._since_replan = self.options.replan_every

    def context(self) -> PolicyContext:
        """The current context without advancing. Before the first chunk came (reset, but the
        first step failed): a constant chunk at the state the policy was reset at."""
        if self._ctx is None:
            if self._q0 is None:
                raise PolicyError(
                    f"remote policy {self.policy_id!r} ({self.arm} arm) has no chunk yet: "
                    "reset(state) and step(state) it once before context()"
                )
            return PolicyContext(
                self.policy_id, np.tile(self._q0, (self.options.replan_every, 1)), 0,
                paused=self._paused,
            )  # fmt: skip
        c = self._ctx
        if c.paused != self._paused:
            c = PolicyContext(c.policy_id, c.chunk, c.chunk_step, c.samples, self._paused)
            self._ctx = c
        return c

    @property
    def paused(self) -> bool:
        return self._paused

    @property
    def done(self) -> bool:
        """A learned policy does not say when its task is over: always False."""
        return False

    def close(self) -> None:
        """Close the gRPC channel (a later step opens a new one)."""
        if self._channel is not None:
            self._channel.close()
        self._channel = self._stub = None
        self._session = False

    # ------------------------------------------------------------------ stepping
    def step(self, state: ArmState) -> PolicyContext:
        """One control tick: the active context (action = ``chunk[chunk_step]``); re-plans
        through the server when due. Raises :class:`RemotePolicyError` when no usable chunk
        came in time (the executor holds the arm; nothing advanced)."""
        if not self._reset_done:
            raise PolicyError(
                f"remote policy {self.policy_id!r} ({self.arm} arm) was stepped before "
                "reset(state); reset it at the arm's current state first"
            )
        if self._paused:
            return self.context()
        self._log_event("step", state.q)
        if self._ctx is None or self._since_replan >= self.options.replan_every:
            try:
                rows = self._fetch(state)
            except RemotePolicyError:
                if self._events and self._events[-1][1] == "step":
                    self._events.pop()  # not executed: the executor holds the arm
                    self._event_id -= 1
                self.failures += 1
                self._session = False  # start over with the server next time
                raise
            self._ctx = PolicyContext(self.policy_id, rows, 0)
            self._since_replan = 0
            self.replans += 1
            if len(rows) < self.options.replan_every:
                log.warning(
                    "%s: the server sent %d actions, fewer than replan_every=%d; the last one "
                    "repeats until the next re-plan",
                    self.arm,
                    len(rows),
                    self.options.replan_every,
                )
        else:
            c = self._ctx
            self._ctx = PolicyContext(c.policy_id, c.chunk, min(c.chunk_step + 1, len(c.chunk) - 1))
        self._since_replan += 1
        self._t += 1
        return self._ctx

    # ------------------------------------------------------------------ the wire
    def _log_event(self, kind: str, q: np.ndarray | None) -> None:
        if self.options.policy_type != SIM_POLICY_TYPE:
            return  # only the simulated cell's server replays the policy's history
        self._event_id += 1
        qq = None if q is None else [float(v) for v in np.asarray(q, dtype=np.float64)]
        self._events.append((self._event_id, kind, qq))

    def _fail(self, what: str, exc: grpc.RpcError | None = None) -> RemotePolicyError:
        detail = ""
        if exc is not None:
            code = exc.code() if hasattr(exc, "code") else None
            text = exc.details() if hasattr(exc, "details") else str(exc)
            if code == grpc.StatusCode.DEADLINE_EXCEEDED:
                return RemotePolicyError(
                    f"policy server {self.address} did not answer {what} within its timeout; "
                    f"holding the {self.arm} arm (raise timeout_s if the policy is just slow)"
                )
            if code == grpc.StatusCode.UNAVAILABLE:
                return RemotePolicyError(
                    f"policy server {self.address} is not reachable ({what}: {text}); holding "
                    f"the {self.arm} arm — is the server running (LeRobot's policy_server or "
                    "`patchmon policy serve`)?"
                )
            detail = f" ({code.name if code else 'error'}: {text})"
        return RemotePolicyError(
            f"policy server {self.address} failed {what}{detail}; holding the {self.arm} arm"
        )

    def _connect(self, state: ArmState, images: Mapping[str, ImageArray]) -> None:
        if self._stub is None:
            opts = [
                ("grpc.max_receive_message_length", MAX_MESSAGE_BYTES),
                ("grpc.max_send_message_length", MAX_MESSAGE_BYTES),
            ]
            self._channel = grpc.insecure_channel(self.address, options=opts)
            self._stub = pb_grpc.AsyncInferenceStub(self._channel)
        o = self.options
        shapes = {o.cameras[role]: tuple(images[role].shape) for role in o.cameras}
        config = RemotePolicyConfig(
            policy_type=o.policy_type,
            pretrained_name_or_path=o.pretrained_name_or_path,
            lerobot_features=lerobot_features(o, shapes),
            actions_per_chunk=o.actions_per_chunk,
            device=o.device,
            rename_map=dict(o.rename_map),
        )
        deadline = time.monotonic() + o.connect_timeout_s
        try:
            self._stub.Ready(pb.Empty(), timeout=o.connect_timeout_s, metadata=self._meta)
            left = max(deadline - time.monotonic(), 1e-3)
            self._stub.SendPolicyInstructions(
                pb.PolicySetup(data=dumps(config)), timeout=left, metadata=self._meta
            )
        except grpc.RpcError as exc:
            raise self._fail("the handshake (Ready, SendPolicyInstructions)", exc) from None
        self._session = True
        log.info("%s: policy server %s ready (%s)", self.arm, self.address, o.policy_type)

    def _raw_observation(
        self, state: ArmState, images: Mapping[str, ImageArray]
    ) -> dict[str, object]:
        o = self.options
        q = np.asarray(state.q, dtype=np.float64)
        if not np.all(np.isfinite(q)):
            raise RemotePolicyError(
                f"the {self.arm} arm's state is not finite ({q.tolist()}); not sent to the policy"
            )
        raw: dict[str, object] = {name: float(v) for name, v in zip(o.state_names, q, strict=True)}
        for role, cam in o.cameras.items():
            raw[cam] = images[role]
        if o.task is not None:
            raw["task"] = o.task
        if o.policy_type == SIM_POLICY_TYPE:
            raw[EVENTS_KEY] = list(self._events)
        return raw

    def _images_for_replan(self) -> dict[str, ImageArray]:
        got = self._current_images()
        out: dict[str, ImageArray] = {}
        for role in self.options.cameras:
            img = got.get(role)
            if img is None:
                raise RemotePolicyError(
                    f"camera '{role}' gave no image for the {self.arm} arm's policy; holding "
                    "it (feed images with observe() each tick, or set cameras = {} for a "
                    "state-only policy)"
                )
            if not (
                isinstance(img, np.ndarray)
                and img.dtype == np.uint8
                and img.ndim == 3
                and img.shape[2] == 3
            ):
                raise RemotePolicyError(
                    f"camera '{role}' image is not (H, W, 3) uint8 RGB; holding the {self.arm} arm"
                )
            out[role] = img
        return out

    def _fetch(self, state: ArmState) -> np.ndarray:
        images = self._images_for_replan()
        if not self._session:
            self._connect(state, images)
        assert self._stub is not None
        o = self.options
        obs = TimedObservation(
            timestamp=time.time(),
            timestep=self._t,
            observation=self._raw_observation(state, images),
            must_go=True,
        )
        deadline = time.monotonic() + o.timeout_s
        try:
            self._stub.SendObservations(
                split(dumps(obs), pb.Observation), timeout=o.timeout_s, metadata=self._meta
            )
        except grpc.RpcError as exc:
            raise self._fail("the observation", exc) from None
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise RemotePolicyError(
                    f"policy server {self.address} sent no chunk for step {self._t} within "
                    f"timeout_s={o.timeout_s:g} s; holding the {self.arm} arm"
                )
            try:
                reply = self._stub.GetActions(pb.Empty(), timeout=left, metadata=self._meta)
            except grpc.RpcError as exc:
                raise self._fail("GetActions", exc) from None
            if not reply.data:
                continue  # LeRobot's "no chunk yet" (its observation queue timed out)
            decoded = loads(reply.data, what=f"the chunk from {self.address}")
            try:
                t0, rows = action_rows(decoded, dim=JOINT_DIM)
            except RemotePolicyError as exc:
                raise RemotePolicyError(
                    f"policy server {self.address} sent an unusable chunk: {exc}; holding the "
                    f"{self.arm} arm"
                ) from None
            if t0 < self._t:
                log.debug("%s: dropped a stale chunk for step %d (now %d)", self.arm, t0, self._t)
                continue  # an earlier observation's chunk: ours is still queued on the server
            if t0 > self._t:
                raise RemotePolicyError(
                    f"policy server {self.address} sent a chunk for step {t0}, ahead of step "
                    f"{self._t}; holding the {self.arm} arm"
                )
            return rows


__all__ = [
    "DEFAULT_STATE_NAMES",
    "CLIENT_METADATA",
    "EVENTS_KEY",
    "SIM_POLICY_TYPE",
    "ImageSource",
    "RemotePolicy",
    "RemotePolicyOptions",
    "lerobot_features",
]
