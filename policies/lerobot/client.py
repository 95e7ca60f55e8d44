"""RemotePolicy: chunked policies served by a LeRobot async-inference server.

Two shapes, one wire: :class:`RemotePolicy` is one arm's :class:`patchmon.policy.ChunkPolicy`
(7 values); :class:`RemotePlanner` is a :class:`patchmon.joint.JointPlanner` for one policy that
drives several arms (a LeRobot ``bi_*`` policy of 14 values), played per arm by
:func:`remote_joint_policy` (a :class:`~patchmon.joint.JointPolicy`, whose ``views`` the executor
steps, holds and resumes arm by arm). Both talk through one :class:`LeRobotLink`: the vector is
laid out by a :class:`~patchmon.joint.JointLayout` (names, units, which values are whose, which
cell camera is which policy camera key); a one-arm policy is the layout with one part.

Every ``replan_every`` ticks (and on the first tick after a reset or a resume) the observation —
``observation.state`` = :meth:`JointLayout.raw_state` of the arms' q, and the images by the
layout's camera keys — goes to the server as a LeRobot ``TimedObservation``, and the chunk
(``list[TimedAction]``) predicted for it is awaited, at most ``timeout_s``; in between the chunk
plays open-loop, row ``chunk_step``. The protocol (``Ready`` → ``SendPolicyInstructions`` → per
re-plan ``SendObservations`` + ``GetActions``) is that of LeRobot's ``robot_client.py`` at
:data:`~policies.lerobot.wire.LEROBOT_COMMIT`; the payloads are read with the restricted
unpickler of :mod:`policies.lerobot.wire`.

Setup checks: at reset the policy's declared features (LeRobot's ``config.json``:
``input_features`` / ``output_features``, read from ``pretrained_name_or_path`` or the
``policy_config`` option when readable here) are held against what the layout sends; a missing
camera or a size that does not match is a :class:`~patchmon.errors.ConfigError` naming both
sides, before anything streams (:func:`check_features`).

Anything that keeps a usable chunk from arriving — the server unreachable, slower than
``timeout_s``, an empty, unreadable, unsafe or wrongly shaped reply, a camera without an image —
raises :class:`~policies.lerobot.wire.RemotePolicyError` (a :class:`patchmon.policy.PolicyError`)
from ``step``; the executor holds the arm(s) with that message. The next step after a failure
starts a new session with the server (``Ready`` and the instructions again).

Images: the executor calls ``step(state)`` with proprioception only, so a one-arm policy gets its
images through :meth:`RemotePolicy.observe` (or an ``images`` callable given at construction),
and a joint policy the whole observation through ``observe_cell``
(:func:`patchmon.policy.observe_images`).
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
import uuid
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import grpc
import numpy as np
import numpy.typing as npt

from patchmon.contracts import ARMS, CHUNK_HORIZON, ArmState, ImageArray, PolicyContext
from patchmon.errors import ConfigError
from patchmon.joint import DEFAULT_STATE_NAMES, JointLayout, JointPolicy
from patchmon.policy import PolicyError, current_context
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
ACTION = "action"
CAMERA_ROLES = ("top", "wrist")
"""A one-arm table's camera roles: the top camera and this arm's wrist camera."""
CELL_CAMERAS = ("top", *(f"wrist_{a}" for a in ARMS))
"""The cell's camera names (a joint table's ``cameras`` keys)."""
ImageSource = Callable[[], Mapping[str, ImageArray | None]]


@dataclass
class RemotePolicyOptions:
    """How a remote policy talks to its server (TOML table ``[policy.<arm>]`` for one arm,
    ``[policy.both]`` for one policy driving both; see docs/hardware.md).

    ``policy_type`` / ``pretrained_name_or_path`` / ``device`` / ``actions_per_chunk`` /
    ``rename_map`` go to the server as LeRobot's ``RemotePolicyConfig``. ``task``: the language
    instruction a VLA policy needs (None: none sent). The layout keys (:meth:`layout`):
    ``state_names`` (the policy's value names in order; default ``joint_1.pos … gripper.pos``
    for one arm, LeRobot's ``left_joint_1.pos … right_gripper.pos`` for both), ``arms`` (each
    arm's 7 indices or names; default: found by the ``<arm>_`` prefix), ``joint_unit`` (``rad``
    | ``deg``), ``gripper_unit`` (``m`` | ``mm``) and ``cameras``: our camera → the policy's
    camera key (one arm: roles ``top`` and ``wrist``, default ``{top = "top", wrist =
    "wrist"}``; both: the cell's ``top``, ``wrist_left``, ``wrist_right``, default the same
    names; ``{}``: send no images). ``policy_config``: a local copy of the policy's
    ``config.json`` to check its features against (default ``<pretrained_name_or_path>/
    config.json`` when that is readable here).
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
    state_names: tuple[str, ...] | None = None
    cameras: dict[str, str] | None = None
    arms: dict[str, list] | None = None
    joint_unit: str = "rad"
    gripper_unit: str = "m"
    task: str | None = None
    rename_map: dict[str, str] | None = None
    policy_id: str | None = None
    """The id in each PolicyContext (default ``<policy_type>:<pretrained_name_or_path>``)."""
    policy_config: str | None = None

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
        if self.state_names is not None:
            if isinstance(self.state_names, str) or not all(
                isinstance(n, str) for n in self.state_names
            ):
                raise ConfigError(
                    f"policy option state_names must be a list of names, got {self.state_names!r}"
                )
            names = tuple(self.state_names)
            if not names or len(set(names)) != len(names):
                raise ConfigError(
                    "policy option state_names must name each of the policy's state values once, "
                    f"got {list(names)}"
                )
            self.state_names = names
        if self.cameras is not None:
            if not isinstance(self.cameras, Mapping):
                raise ConfigError("policy option cameras must map our cameras to the policy's")
            bad = sorted(set(self.cameras) - {*CAMERA_ROLES, *CELL_CAMERAS})
            if bad:
                raise ConfigError(
                    f"policy option cameras maps our cameras ('top' and 'wrist' for one arm; "
                    f"{', '.join(repr(c) for c in CELL_CAMERAS)} for both) to the policy's "
                    f"camera names; unknown camera {bad[0]!r}"
                )
            self.cameras = dict(self.cameras)
        if self.rename_map is None:
            self.rename_map = {}
        if not self.policy_type:
            raise ConfigError("policy option policy_type is empty (e.g. 'act', 'smolvla')")

    @property
    def id(self) -> str:
        return self.policy_id or f"{self.policy_type}:{self.pretrained_name_or_path}"

    def layout(self, arm: str | None = None) -> JointLayout:
        """The policy's vector layout: for one ``arm`` (7 values, our order), or — ``arm`` None
        — for a policy driving the arms its names or ``arms`` say (default both)."""
        units = {"joint_unit": self.joint_unit, "gripper_unit": self.gripper_unit}
        if arm is not None:
            if self.arms is not None:
                raise ConfigError(
                    "policy option arms is for one policy driving both arms ([policy.both]); a "
                    "one-arm policy's 7 state_names are in our order (joints 1–6, gripper)"
                )
            names = self.state_names or DEFAULT_STATE_NAMES
            if len(names) != len(DEFAULT_STATE_NAMES):
                raise ConfigError(
                    f"a one-arm policy has 7 state values (6 joints + gripper); state_names has "
                    f"{len(names)}. For one policy that drives both arms use [policy.both]"
                )
            cams = {"top": "top", "wrist": "wrist"} if self.cameras is None else self.cameras
            mapped = {}
            for ours, key in cams.items():
                if ours == "wrist":
                    ours = f"wrist_{arm}"
                elif ours not in ("top", f"wrist_{arm}"):
                    raise ConfigError(
                        f"policy option cameras: the {arm} arm's policy sees 'top' and 'wrist' "
                        f"(its own wrist camera), not {ours!r}"
                    )
                mapped[ours] = key
            return JointLayout.single(arm, names, cameras=mapped, **units)
        if self.cameras is not None and "wrist" in self.cameras:
            raise ConfigError(
                "policy option cameras: a policy driving both arms names the cell's cameras "
                f"({', '.join(CELL_CAMERAS)}), not 'wrist'"
            )
        table: dict[str, Any] = {**units, "cameras": self.cameras}
        if self.state_names is not None:
            table["state_names"] = list(self.state_names)
        if self.arms is not None:
            table["arms"] = self.arms
        return JointLayout.from_mapping(table, where="policy options")


def lerobot_features(layout: JointLayout, shapes: Mapping[str, tuple[int, ...]]) -> dict[str, dict]:
    """LeRobot dataset features of what the robot sends (``hw_to_dataset_features`` form):
    the state vector by name and one image feature per camera key (``shapes``: the policy's
    camera key → (H, W, 3))."""
    out: dict[str, dict] = {
        OBS_STATE: {"dtype": "float32", "shape": (layout.dim,), "names": list(layout.names)}
    }
    for key in layout.cameras.values():
        out[f"{OBS_IMAGES}.{key}"] = {
            "dtype": "image",
            "shape": tuple(int(v) for v in shapes[key]),
            "names": ["height", "width", "channels"],
        }
    return out


# ----------------------------------------------------------------------------- setup checks


def policy_config_path(options: RemotePolicyOptions) -> Path | None:
    """Where the policy's ``config.json`` is read from: ``policy_config``, else
    ``<pretrained_name_or_path>/config.json``; None for the simulated cell's policies."""
    if options.policy_config:
        p = Path(options.policy_config).expanduser()
        return p / "config.json" if p.is_dir() else p
    if options.policy_type == SIM_POLICY_TYPE or not options.pretrained_name_or_path:
        return None
    return Path(options.pretrained_name_or_path).expanduser() / "config.json"


def _shape(feature: object) -> tuple[int, ...] | None:
    shape = feature.get("shape") if isinstance(feature, Mapping) else None
    try:
        return tuple(int(v) for v in shape) if shape is not None else None
    except (TypeError, ValueError):
        return None


def _names(names: tuple[str, ...]) -> str:
    return ", ".join(names) if len(names) <= 3 else f"{names[0]} … {names[-1]}"


def check_features(
    config: Mapping[str, Any], layout: JointLayout, *, where: str = "the policy"
) -> None:
    """Hold a LeRobot policy config's ``input_features`` / ``output_features`` against what
    ``layout`` sends and takes; a :class:`ConfigError` names every mismatch and what the layout
    sends. Images need only their keys to match (LeRobot's server resizes them)."""
    inputs = config.get("input_features") or {}
    outputs = config.get("output_features") or {}
    if not isinstance(inputs, Mapping) or not isinstance(outputs, Mapping):
        raise ConfigError(f"{where}: input_features / output_features are not tables")
    sent_cams = {f"{OBS_IMAGES}.{k}": ours for ours, k in layout.cameras.items()}
    problems = []
    state = inputs.get(OBS_STATE)
    if state is not None and _shape(state) != (layout.dim,):
        problems.append(
            f"it reads {OBS_STATE} of shape {list(_shape(state) or [])}, the layout sends "
            f"{layout.dim} values ({_names(layout.names)})"
        )
    wanted = [k for k in inputs if k != OBS_STATE]
    missing = [k for k in wanted if k not in sent_cams]
    if missing:
        problems.append(
            "it needs "
            + ", ".join(k.removeprefix(f"{OBS_IMAGES}.") for k in missing)
            + " that the layout does not send"
        )
    unread = [k for k in sent_cams if k not in inputs]
    if unread:
        problems.append(
            "the layout sends camera key(s) "
            + ", ".join(k.removeprefix(f"{OBS_IMAGES}.") for k in unread)
            + " that the policy does not read (LeRobot's server fails on them)"
        )
    action = outputs.get(ACTION)
    if action is not None and _shape(action) != (layout.dim,):
        problems.append(
            f"it writes {ACTION} of shape {list(_shape(action) or [])}, the layout takes "
            f"{layout.dim} values"
        )
    if problems:
        cams = ", ".join(f"{ours} → {k}" for ours, k in layout.cameras.items()) or "none"
        raise ConfigError(
            f"{where} does not match what the cell sends: {'; '.join(problems)}. The layout "
            f"sends {layout.dim} state values for the {' and '.join(layout.arms)} arm(s) and "
            f"cameras {cams}; fix state_names / cameras / arms in the cell file "
            "([policy.both] for one policy that drives both arms)"
        )


# ----------------------------------------------------------------------------- the wire


class LeRobotLink:
    """One client's session with a LeRobot async-inference server for one layout: the
    handshake, one observation out and its chunk back (rows in the policy's units).

    ``who``: what a hold names in messages ("the left arm")."""

    def __init__(
        self, address: str, options: RemotePolicyOptions, layout: JointLayout, who: str
    ) -> None:
        if not isinstance(address, str) or ":" not in address:
            raise ConfigError(f"policy server address must be 'host:port', got {address!r}")
        self.address = address
        self.options = options
        self.layout = layout
        self.who = who
        self._channel: grpc.Channel | None = None
        self._stub: pb_grpc.AsyncInferenceStub | None = None
        self.session = False
        self._chunks = 0
        """Chunks received in this session (0: the first is still to come)."""
        self._meta = ((CLIENT_METADATA, uuid.uuid4().hex),)
        self._checked = False

    def check(self) -> None:
        """Hold the policy's declared features against the layout, once (see
        :func:`check_features`); a config that is not readable here is said once in the log."""
        if self._checked:
            return
        path = policy_config_path(self.options)
        self._checked = True
        if path is None:
            return
        try:
            config = json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            if self.options.policy_config:
                self._checked = False
                raise ConfigError(
                    f"policy_config {self.options.policy_config!r} is not a readable LeRobot "
                    f"config.json ({exc})"
                ) from None
            log.warning(
                "%s: the policy's features could not be checked (no readable %s here; set "
                "policy_config to a local copy of its config.json to check them at setup)",
                self.who,
                path,
            )
            return
        if not isinstance(config, Mapping):
            self._checked = False
            raise ConfigError(f"{path} is not a LeRobot policy config (not a JSON object)")
        try:
            check_features(config, self.layout, where=f"policy {self.options.id!r} ({path})")
        except ConfigError:
            self._checked = False
            raise

    def close(self) -> None:
        if self._channel is not None:
            self._channel.close()
        self._channel = self._stub = None
        self.session = False

    def _fail(self, what: str, exc: grpc.RpcError | None = None) -> RemotePolicyError:
        detail = ""
        if exc is not None:
            code = exc.code() if hasattr(exc, "code") else None
            text = exc.details() if hasattr(exc, "details") else str(exc)
            if code == grpc.StatusCode.DEADLINE_EXCEEDED:
                return RemotePolicyError(
                    f"policy server {self.address} did not answer {what} within its timeout; "
                    f"holding {self.who}. {self._hint()}"
                )
            if code == grpc.StatusCode.UNAVAILABLE:
                return RemotePolicyError(
                    f"policy server {self.address} is not reachable ({what}: {text}); holding "
                    f"{self.who} — is the server running (LeRobot's policy_server or "
                    "`patchmon policy serve`)?"
                )
            detail = f" ({code.name if code else 'error'}: {text})"
        return RemotePolicyError(
            f"policy server {self.address} failed {what}{detail}; holding {self.who}"
        )

    def _hint(self) -> str:
        first = (
            "No chunk has come since the handshake succeeded: that is the usual sign of a "
            "feature mismatch. "
            if self.session and self._chunks == 0
            else ""
        )
        return (
            f"{first}The server may have failed on the observation (its state names or size, "
            f"or its camera keys, against the policy's input_features: this sends "
            f"{self.layout.dim} values, cameras "
            f"{', '.join(self.layout.cameras.values()) or 'none'}); check the server's log, or "
            "set policy_config to check the features here at setup. If the policy is only "
            f"slow, raise timeout_s ({self.options.timeout_s:g} s)."
        )

    def images(self, got: Mapping[str, ImageArray | None]) -> dict[str, ImageArray]:
        """The layout's cameras out of ``got`` (the cell's camera names → images); a missing or
        malformed one is a RemotePolicyError (a hold, never a black image)."""
        out: dict[str, ImageArray] = {}
        for cam in self.layout.cameras:
            img = got.get(cam)
            if img is None:
                raise RemotePolicyError(
                    f"camera '{cam}' gave no image for the policy of {self.who}; holding it "
                    "(feed images each tick, or set cameras = {} for a state-only policy)"
                )
            if not (
                isinstance(img, np.ndarray)
                and img.dtype == np.uint8
                and img.ndim == 3
                and img.shape[2] == 3
            ):
                raise RemotePolicyError(
                    f"camera '{cam}' image is not (H, W, 3) uint8 RGB; holding {self.who}"
                )
            out[cam] = img
        return out

    def connect(self, images: Mapping[str, ImageArray]) -> None:
        if self._stub is None:
            opts = [
                ("grpc.max_receive_message_length", MAX_MESSAGE_BYTES),
                ("grpc.max_send_message_length", MAX_MESSAGE_BYTES),
            ]
            self._channel = grpc.insecure_channel(self.address, options=opts)
            self._stub = pb_grpc.AsyncInferenceStub(self._channel)
        o = self.options
        shapes = {key: tuple(images[cam].shape) for cam, key in self.layout.cameras.items()}
        config = RemotePolicyConfig(
            policy_type=o.policy_type,
            pretrained_name_or_path=o.pretrained_name_or_path,
            lerobot_features=lerobot_features(self.layout, shapes),
            actions_per_chunk=o.actions_per_chunk,
            device=o.device,
            rename_map=dict(o.rename_map or {}),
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
        self.session = True
        self._chunks = 0
        log.info("%s: policy server %s ready (%s)", self.who, self.address, o.policy_type)

    def fetch(
        self,
        raw: Mapping[str, object],
        images: Mapping[str, ImageArray],
        timestep: int,
    ) -> npt.NDArray[np.float64]:
        """Send one observation (``raw`` state values + ``images`` by the cell's camera names)
        and return its chunk, rows ``(n, D)`` in the policy's units."""
        if not self.session:
            self.connect(images)
        assert self._stub is not None
        o = self.options
        obs_raw = dict(raw)
        for cam, key in self.layout.cameras.items():
            obs_raw[key] = images[cam]
        if o.task is not None:
            obs_raw["task"] = o.task
        obs = TimedObservation(
            timestamp=time.time(), timestep=timestep, observation=obs_raw, must_go=True
        )
        deadline = time.monotonic() + o.timeout_s
        try:
            self._stub.SendObservations(
                split(dumps(obs), pb.Observation), timeout=o.timeout_s, metadata=self._meta
            )
        except grpc.RpcError as exc:
            raise self._fail("the observation", exc) from None

        def no_chunk() -> RemotePolicyError:
            return RemotePolicyError(
                f"policy server {self.address} sent no chunk for step {timestep} within "
                f"timeout_s={o.timeout_s:g} s; holding {self.who}. {self._hint()}"
            )

        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise no_chunk()
            try:
                reply = self._stub.GetActions(pb.Empty(), timeout=left, metadata=self._meta)
            except grpc.RpcError as exc:
                # the deadline of the last wait is this step's: the same "no chunk" either way
                if getattr(exc, "code", lambda: None)() == grpc.StatusCode.DEADLINE_EXCEEDED:
                    raise no_chunk() from None
                raise self._fail("GetActions", exc) from None
            if not reply.data:
                continue  # LeRobot's "no chunk yet" (its observation queue timed out)
            decoded = loads(reply.data, what=f"the chunk from {self.address}")
            try:
                t0, rows = action_rows(decoded, dim=self.layout.dim)
            except RemotePolicyError as exc:
                extra = (
                    f" (the policy of {self.who} takes {self.layout.dim}: "
                    f"{_names(self.layout.names)})"
                    if len(self.layout.arms) > 1
                    else ""
                )
                raise RemotePolicyError(
                    f"policy server {self.address} sent an unusable chunk: {exc}{extra}; "
                    f"holding {self.who}"
                ) from None
            if t0 < timestep:
                log.debug("%s: dropped a stale chunk for step %d (now %d)", self.who, t0, timestep)
                continue  # an earlier observation's chunk: ours is still queued on the server
            if t0 > timestep:
                raise RemotePolicyError(
                    f"policy server {self.address} sent a chunk for step {t0}, ahead of step "
                    f"{timestep}; holding {self.who}"
                )
            self._chunks += 1
            return rows


def _finite(arm: str, q: object) -> npt.NDArray[np.float64]:
    v = np.asarray(q, dtype=np.float64)
    if not np.all(np.isfinite(v)):
        raise RemotePolicyError(
            f"the {arm} arm's state is not finite ({v.tolist()}); not sent to the policy"
        )
    return v


class RemotePolicy:
    """A :class:`~patchmon.policy.ChunkPolicy` for one arm whose chunks (7 values) come from a
    LeRobot async-inference server at ``address`` (``host:port``; see the module docstring)."""

    def __init__(
        self,
        arm: str,
        address: str,
        options: RemotePolicyOptions | None = None,
        *,
        images: ImageSource | None = None,
    ) -> None:
        self.arm = arm
        self.address = address
        self.options = options or RemotePolicyOptions()
        self.layout = self.options.layout(arm)
        self.link = LeRobotLink(address, self.options, self.layout, f"the {arm} arm")
        self.policy_id = self.options.id
        self._source = images
        self._images: dict[str, ImageArray | None] = {}
        self._lock = threading.Lock()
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
            got = dict(self._source())
        else:
            with self._lock:
                got = dict(self._images)
        if "wrist" in got:  # our roles → the cell's camera names
            got[f"wrist_{self.arm}"] = got.pop("wrist")
        return got

    # ------------------------------------------------------------------ lifecycle
    def reset(self, state: ArmState) -> None:
        """Start over: a fresh server session on the next step (``Ready`` resets the server).
        The first reset checks the policy's declared features (a ConfigError names any
        mismatch)."""
        self.link.check()
        self._reset_done = True
        self._q0 = np.asarray(state.q, dtype=np.float64).copy()
        self._paused = False
        self._ctx = None
        self._t = 0
        self._since_replan = self.options.replan_every
        self._events = []
        self._event_id = 0
        self.link.session = False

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
        c = current_context(
            self._ctx, policy_id=self.policy_id, arm=self.arm, q0=self._q0,
            paused=self._paused, rows=self.options.replan_every,
        )  # fmt: skip
        if self._ctx is not None:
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
        self.link.close()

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
                self.link.session = False  # start over with the server next time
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

    def _log_event(self, kind: str, q: np.ndarray | None) -> None:
        if self.options.policy_type != SIM_POLICY_TYPE:
            return  # only the simulated cell's server replays the policy's history
        self._event_id += 1
        qq = None if q is None else [float(v) for v in np.asarray(q, dtype=np.float64)]
        self._events.append((self._event_id, kind, qq))

    def _fetch(self, state: ArmState) -> np.ndarray:
        images = self.link.images(self._current_images())
        raw: dict[str, object] = self.layout.raw_state({self.arm: _finite(self.arm, state.q)})
        if self.options.policy_type == SIM_POLICY_TYPE:
            raw[EVENTS_KEY] = list(self._events)
        rows = self.link.fetch(raw, images, self._t)
        return self.layout.from_policy(rows)[self.arm]


class RemotePlanner:
    """A :class:`~patchmon.joint.JointPlanner` over LeRobot's protocol: one policy (one gRPC
    session) for every arm of ``layout`` (default: ``options.layout()``, both arms). Each plan
    sends :meth:`JointLayout.raw_state` of the arms' q and the layout's cameras, and splits the
    chunk of ``layout.dim`` values per arm (:meth:`JointLayout.from_policy`). Play it with
    :func:`remote_joint_policy`."""

    def __init__(
        self,
        address: str,
        options: RemotePolicyOptions | None = None,
        layout: JointLayout | None = None,
    ) -> None:
        self.options = options or RemotePolicyOptions()
        self.layout = layout or self.options.layout()
        if self.options.policy_type == SIM_POLICY_TYPE:
            raise ConfigError(
                f"policy_type {SIM_POLICY_TYPE!r} serves one arm per session (it replays that "
                "arm's history): use [policy.left] / [policy.right] tables for it"
            )
        self.arms = self.layout.arms
        self.address = address
        self.policy_id = self.options.id
        self.link = LeRobotLink(
            address, self.options, self.layout, f"the {' and '.join(self.arms)} arm(s)"
        )
        self.replans = 0
        self.failures = 0

    def reset(self) -> None:
        """A fresh server session at the next plan; the first reset checks the policy's
        declared features (a ConfigError names any mismatch)."""
        self.link.check()
        self.link.session = False

    def plan(
        self,
        states: Mapping[str, ArmState],
        images: Mapping[str, ImageArray | None],
        timestep: int,
    ) -> dict[str, npt.NDArray[np.float64]]:
        try:
            missing = [a for a in self.arms if a not in states]
            if missing:
                raise RemotePolicyError(f"no state of the {', '.join(missing)} arm to plan from")
            got = self.link.images(images)
            raw = self.layout.raw_state({a: _finite(a, states[a].q) for a in self.arms})
            rows = self.link.fetch(raw, got, timestep)
        except RemotePolicyError:
            self.failures += 1
            self.link.session = False  # start over with the server next time
            raise
        self.replans += 1
        return self.layout.from_policy(rows)

    def close(self) -> None:
        self.link.close()


def remote_joint_policy(
    address: str,
    options: RemotePolicyOptions | None = None,
    layout: JointLayout | None = None,
) -> JointPolicy:
    """One remote policy for several arms: a :class:`~patchmon.joint.JointPolicy` over a
    :class:`RemotePlanner`, re-planning every ``options.replan_every`` ticks; its ``views`` are
    the arms' chunk policies."""
    planner = RemotePlanner(address, options, layout)
    return JointPolicy(planner, replan_every=planner.options.replan_every)


__all__ = [
    "CAMERA_ROLES",
    "CELL_CAMERAS",
    "CLIENT_METADATA",
    "DEFAULT_STATE_NAMES",
    "EVENTS_KEY",
    "SIM_POLICY_TYPE",
    "ImageSource",
    "LeRobotLink",
    "RemotePlanner",
    "RemotePolicy",
    "RemotePolicyOptions",
    "check_features",
    "lerobot_features",
    "policy_config_path",
    "remote_joint_policy",
]
