"""``patchmon policy serve``: LeRobot's ``AsyncInference`` service answered by the simulated
cell's policies over real gRPC, in two modes chosen by the client's ``policy_type``.

**Standard mode** (``policy_type="act"``): an unchanged LeRobot ``RobotClient`` runs patchmon's
learned ACT-style policies (``policies/act/``). Its ``pretrained_name_or_path`` names what to
run, on the server's machine::

    patchmon-act:<task>                         one arm: the task's policy (cup_rack | towel)
    patchmon-act:bimanual[?left=cup_rack][&right=towel]
                                                both arms, one policy per arm (hold: keep still)
    /path/to/act_<task>.pt                      one arm: that checkpoint
    /path/to/folder                             both arms: its act_cup_rack.pt and act_towel.pt
    [?joint_unit=rad|deg][&gripper_unit=m|mm]   (URI forms) the robot's units

``<task>`` checkpoints come from the server's ``--checkpoints`` folder (default the shipped
``policies/act/checkpoints/``). A one-arm robot sends 7 state values ``joint_1.pos`` …
``gripper.pos`` and cameras ``top``, ``wrist``; a bimanual one 14 values ``left_joint_1.pos`` …
``right_gripper.pos`` (any order; :meth:`patchmon.joint.JointLayout.bimanual`) and cameras
``top``, ``wrist_left``, ``wrist_right`` (LeRobot's ``rename_map`` is applied first). The
``RemotePolicyConfig``'s ``lerobot_features`` are checked against that at
``SendPolicyInstructions``, each observation when it arrives; a mismatch is an
``INVALID_ARGUMENT`` naming the missing or mismatched names. Observations are LeRobot's raw
form (``{name: float, camera: (H, W, 3) uint8, "task": str}``); as LeRobot's own server, the
newest observation waits for ``GetActions``, which plans on it (an observation whose timestep
was planned already is dropped unless ``must_go``; LeRobot's joint-similarity filter is not
applied) and answers ``actions_per_chunk`` (≤ 100) ``TimedAction`` s with timesteps from the
observation's, timestamps ``observation.timestamp + i/30 s``, actions float32 tensors ``(D,)``
in the state's order and units. Each arm's chunk is a fresh plan from this observation (no
server-side ensembling: LeRobot's client aggregates overlapping chunks).

**History-replay mode** (``policy_type="patchmon_sim"``), for patchmon's own
:class:`~policies.lerobot.RemotePolicy`: ``pretrained_name_or_path`` names the episode and the
arm::

    patchmon-sim:<scenario>?seed=<N>&arm=<left|right>[&task=both][&replan_every=10]
                           [&appearance=train][&target_arm=left][&variant=hand]
                           [&policy=scripted|learned]

The server builds that episode's world (:class:`~drivers.sim.sim_cell.SimCell`, rendering off)
and the arm's policy. Each observation carries the client's policy history since its reset
(``patchmon.events``: every step's q, pauses and resumes, numbered); the server replays the
events it has not seen into its policy, so it is stepped exactly as a local one, and answers
with the rest of its active chunk as LeRobot ``TimedAction`` s. A learned policy also plans from
the images the observation carries (cameras ``top`` and ``wrist``). The world is not stepped:
object poses are those the episode starts with (the scripted policy reads its targets from the
world), so an object the client's arm nudged is not seen.

Sessions are kept per client (its ``patchmon-client`` gRPC metadata, else its connection), so
several clients may share one server.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from concurrent import futures
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs, urlsplit

import grpc
import numpy as np
import torch

from drivers.sim.episode import EpisodeConfig, PolicyFactory, episode_policies
from drivers.sim.sim_cell import SimCell
from drivers.sim.tasks import TASK_ARM
from patchmon.cell import load_cell
from patchmon.contracts import ARMS, JOINT_DIM, ArmState
from patchmon.errors import ConfigError, PatchmonError
from patchmon.joint import (
    DEFAULT_STATE_NAMES,
    GRIPPER_UNITS,
    JOINT_UNITS,
    ArmPart,
    JointLayout,
    bimanual_names,
)
from patchmon.policy import ChunkPolicy
from policies.act.policy import ACTPolicy, FeatureCache, load_checkpoint
from policies.act.sim import default_checkpoint
from policies.lerobot import services_pb2 as pb
from policies.lerobot import services_pb2_grpc as pb_grpc
from policies.lerobot.client import CLIENT_METADATA, EVENTS_KEY, SIM_POLICY_TYPE
from policies.lerobot.wire import (
    MAX_MESSAGE_BYTES,
    OBS_IMAGES,
    OBS_STATE,
    RemotePolicyConfig,
    RemotePolicyError,
    TimedAction,
    TimedObservation,
    dumps,
    join,
    loads,
)

log = logging.getLogger(__name__)

SIM_URI_SCHEME = "patchmon-sim"
MAX_SESSIONS = 8
"""Sessions kept at once (the oldest is dropped for a new client)."""


@dataclass(frozen=True)
class SimPolicySpec:
    """What ``pretrained_name_or_path`` names: an episode and one of its arms."""

    episode: EpisodeConfig
    arm: str

    @classmethod
    def parse(cls, uri: str) -> SimPolicySpec:
        """Parse ``patchmon-sim:<scenario>?seed=N&arm=left&…`` (see the module docstring)."""
        parts = urlsplit(str(uri))
        if parts.scheme != SIM_URI_SCHEME or not parts.path:
            raise ConfigError(
                f"pretrained_name_or_path {uri!r} is not a simulated policy: use "
                f"'{SIM_URI_SCHEME}:<scenario>?seed=<N>&arm=<left|right>' (e.g. "
                f"'{SIM_URI_SCHEME}:C1?seed=2&arm=left')"
            )
        q = {k: v[-1] for k, v in parse_qs(parts.query, keep_blank_values=True).items()}
        known = {
            "seed",
            "arm",
            "task",
            "replan_every",
            "appearance",
            "target_arm",
            "variant",
            "policy",
        }
        unknown = sorted(set(q) - known)
        if unknown:
            raise ConfigError(f"{uri!r}: unknown option {unknown[0]!r}; known: {sorted(known)}")
        arm = q.get("arm", "")
        if arm not in ARMS:
            raise ConfigError(f"{uri!r}: arm must be one of {ARMS}, got {arm!r}")
        try:
            seed = int(q.get("seed", "0"))
            replan = int(q.get("replan_every", "10"))
        except ValueError:
            raise ConfigError(f"{uri!r}: seed and replan_every must be whole numbers") from None
        episode = EpisodeConfig(
            task=q.get("task", "both"),
            scenario=parts.path,
            seed=seed,
            appearance=q.get("appearance", "train"),
            target_arm=q.get("target_arm") or None,
            variant=q.get("variant") or None,
            render=False,
            replan_every=replan,
            n_samples=0,
            policy=q.get("policy", "scripted"),
        )
        return cls(episode, arm)


@dataclass
class _Session:
    spec: SimPolicySpec
    cell: SimCell
    policy: ChunkPolicy
    horizon: int
    applied: int = 0
    """Id of the last client event replayed into the policy."""
    replies: list[bytes] = field(default_factory=list)
    ready: threading.Condition = field(default_factory=threading.Condition)

    def close(self) -> None:
        self.cell.disconnect()


def _client(context: grpc.ServicerContext) -> str:
    """The session key: the client's ``patchmon-client`` metadata, else its connection."""
    for key, value in context.invocation_metadata() or ():
        if key == CLIENT_METADATA and value:
            return f"id:{value}"
    return f"peer:{context.peer()}"


def _arm_state(q: object) -> ArmState:
    v = np.asarray(q, dtype=np.float64).reshape(-1)
    if v.shape != (JOINT_DIM,) or not np.all(np.isfinite(v)):
        raise RemotePolicyError(f"a state in the observation is not {JOINT_DIM} finite numbers")
    return ArmState(v, np.zeros(JOINT_DIM), 0.0)


def _image(value: object, role: str) -> np.ndarray | None:
    """An observation's image (H, W, 3) uint8, or None where the client sent none."""
    if value is None:
        return None
    img = np.asarray(value)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise RemotePolicyError(
            f"the observation's {role!r} image is not an (H, W, 3) uint8 array "
            f"(shape {img.shape}, {img.dtype})"
        )
    return img


# ----------------------------------------------------------------------------- standard mode
ACT_POLICY_TYPE = "act"
"""LeRobot's ``policy_type`` of what the standard mode serves (patchmon's ACT-style policies)."""
ACT_URI_SCHEME = "patchmon-act"
BIMANUAL = "bimanual"
HOLD = "hold"
"""An arm given ``hold`` in a bimanual request keeps still (its current joint positions)."""
MAX_ACTIONS = 100
"""Most actions per chunk (the ACT policies' horizon)."""

EncoderFactory = Callable[[str], Any]
"""Builds the frozen image encoder of a kind named in a checkpoint (``"effnet"``); the
backend hands it in (``monitor.encoders.make_encoder``), as this layer may not import it."""


@dataclass(frozen=True)
class ActPolicySpec:
    """What a standard request's ``pretrained_name_or_path`` names (see the module docstring):
    per arm its checkpoint file (None: hold), whether the robot is bimanual, its units."""

    arms: dict[str, Path | None]
    bimanual: bool
    joint_unit: str = "rad"
    gripper_unit: str = "m"

    @classmethod
    def parse(cls, uri: str, folder: Path | str | None = None) -> ActPolicySpec:
        """Parse a ``patchmon-act:`` URI or a checkpoint file / folder path; task checkpoints
        come from ``folder`` (default the shipped ones)."""
        uri = str(uri or "")
        forms = (
            f"'{ACT_URI_SCHEME}:<task>' (task {' | '.join(sorted(TASK_ARM))}), "
            f"'{ACT_URI_SCHEME}:{BIMANUAL}?left=cup_rack&right=towel', or a checkpoint file "
            "(act_<task>.pt) / folder on the server's machine"
        )
        if not uri.startswith(f"{ACT_URI_SCHEME}:"):
            path = Path(uri).expanduser()
            if uri and path.is_file():
                return cls({"": path}, False)
            if uri and path.is_dir():
                return cls({TASK_ARM[t]: default_checkpoint(t, path) for t in TASK_ARM}, True)
            raise ConfigError(f"pretrained_name_or_path {uri!r} names nothing served: use {forms}")
        parts = urlsplit(uri)
        q = {k: v[-1] for k, v in parse_qs(parts.query, keep_blank_values=True).items()}
        what = parts.path
        known = {"joint_unit", "gripper_unit"} | ({*ARMS} if what == BIMANUAL else set())
        unknown = sorted(set(q) - known)
        if unknown:
            raise ConfigError(f"{uri!r}: unknown option {unknown[0]!r}; known: {sorted(known)}")
        units = {
            "joint_unit": q.get("joint_unit", "rad"),
            "gripper_unit": q.get("gripper_unit", "m"),
        }
        if units["joint_unit"] not in JOINT_UNITS or units["gripper_unit"] not in GRIPPER_UNITS:
            raise ConfigError(
                f"{uri!r}: joint_unit must be one of {JOINT_UNITS} and gripper_unit one of "
                f"{GRIPPER_UNITS}"
            )
        if what in TASK_ARM:
            return cls({TASK_ARM[what]: default_checkpoint(what, folder)}, False, **units)
        if what != BIMANUAL:
            raise ConfigError(f"{uri!r} names no policy: use {forms}")
        defaults = {arm: task for task, arm in TASK_ARM.items()}
        arms: dict[str, Path | None] = {}
        for arm in ARMS:
            task = q.get(arm, defaults[arm])
            if task == HOLD:
                arms[arm] = None
            elif task in TASK_ARM and TASK_ARM[task] == arm:
                arms[arm] = default_checkpoint(task, folder)
            elif task in TASK_ARM:
                raise ConfigError(
                    f"{uri!r}: the {task} policy was trained on the {TASK_ARM[task]} arm, not the "
                    f"{arm} one; give {arm}={defaults[arm]} or {arm}={HOLD}"
                )
            else:
                raise ConfigError(
                    f"{uri!r}: {arm}={task!r} is no task; give {arm}={defaults[arm]} or "
                    f"{arm}={HOLD}"
                )
        if all(p is None for p in arms.values()):
            raise ConfigError(f"{uri!r}: every arm holds; give at least one arm its task")
        return cls(arms, True, **units)


def _names(features: object) -> list[str]:
    """The state names a ``RemotePolicyConfig``'s ``lerobot_features`` declare."""
    if not isinstance(features, dict) or not features:
        raise ConfigError(
            "the policy instructions carry no lerobot_features: send the robot's features "
            "(LeRobot's map_robot_keys_to_lerobot_features)"
        )
    state = features.get(OBS_STATE)
    names = state.get("names") if isinstance(state, dict) else None
    if not isinstance(names, list | tuple) or not all(isinstance(n, str) for n in names):
        raise ConfigError(
            f"lerobot_features has no '{OBS_STATE}' with the state's names (it has: "
            f"{', '.join(map(str, features)) or 'nothing'})"
        )
    return list(names)


def _layout(spec: ActPolicySpec, names: list[str], arm: str) -> JointLayout:
    """The robot's layout as the policy needs it, from the names it declares (else a
    ConfigError naming the mismatch)."""
    units = {"joint_unit": spec.joint_unit, "gripper_unit": spec.gripper_unit}
    sent = f"the robot sends {len(names)}: {', '.join(names[:8])}{' …' if len(names) > 8 else ''}"
    if not spec.bimanual:
        want = list(DEFAULT_STATE_NAMES)
        if sorted(names) != sorted(want):
            missing = [n for n in want if n not in names]
            extra = [n for n in names if n not in want]
            hint = (
                f" (a bimanual robot: ask for '{ACT_URI_SCHEME}:{BIMANUAL}')"
                if len(names) == 2 * JOINT_DIM
                else ""
            )
            raise ConfigError(
                f"the policy drives one arm: {JOINT_DIM} state values {', '.join(want)}; {sent}"
                + (f"; missing: {', '.join(missing)}" if missing else "")
                + (f"; not expected: {', '.join(extra[:8])}" if extra else "")
                + hint
            )
        idx = tuple(names.index(n) for n in want)
        return JointLayout(
            tuple(names), {arm: ArmPart(arm, idx)}, cameras={"top": "top", f"wrist_{arm}": "wrist"},
            **units,
        )  # fmt: skip
    want = bimanual_names()
    if len(names) != len(want) or sorted(names) != sorted(want):
        missing = [n for n in want if n not in names]
        extra = [n for n in names if n not in want]
        raise ConfigError(
            f"the policy drives both arms: {len(want)} state values {want[0]} … {want[-1]}; {sent}"
            + (f"; missing: {', '.join(missing[:8])}" if missing else "")
            + (f"; not expected: {', '.join(extra[:8])}" if extra else "")
        )
    return JointLayout.bimanual(names, **units)


def _camera_keys(features: dict, rename: dict, needed: list[str]) -> dict[str, str]:
    """Policy camera key → the robot's raw observation key, through LeRobot's ``rename_map``;
    a ConfigError names the cameras missing or not (H, W, 3)."""
    found: dict[str, str] = {}
    bad = []
    for key, ft in features.items():
        renamed = str(rename.get(key, key))
        if not (isinstance(key, str) and renamed.startswith(f"{OBS_IMAGES}.")):
            continue
        cam = renamed.removeprefix(f"{OBS_IMAGES}.")
        shape = tuple(ft.get("shape", ())) if isinstance(ft, dict) else ()
        if cam in needed and (len(shape) != 3 or shape[2] != 3):
            bad.append(f"{cam} has shape {shape}")
        found[cam] = key.removeprefix(f"{OBS_IMAGES}.")
    missing = [c for c in needed if c not in found]
    if missing or bad:
        have = ", ".join(sorted(found)) or "none"
        raise ConfigError(
            (
                f"the robot sends no camera {', '.join(f'{OBS_IMAGES}.{c}' for c in missing)}"
                if missing
                else ""
            )
            + ("; " if missing and bad else "")
            + (f"camera {'; '.join(bad)}, not (H, W, 3)" if bad else "")
            + f" (the policy needs {', '.join(needed)}; the robot sends: {have})"
        )
    return {c: found[c] for c in needed}


class ActPolicies:
    """The standard mode's checkpoints and encoders, loaded once per server (thread-safe).
    ``folder``: where ``patchmon-act:<task>`` checkpoints are (default the shipped ones)."""

    def __init__(self, encoders: EncoderFactory, folder: Path | str | None = None) -> None:
        self.encoders = encoders
        self.folder = None if folder is None else Path(folder)
        self._ckpts: dict[Path, Any] = {}
        self._encs: dict[str, Any] = {}
        self._lock = threading.Lock()

    def load(self, path: Path) -> tuple[Any, Any]:
        """(checkpoint, its encoder); a missing or damaged file is a CheckpointError."""
        with self._lock:
            key = path.resolve()
            if key not in self._ckpts:
                self._ckpts[key] = load_checkpoint(path)
            ck = self._ckpts[key]
            kind = ck.encoder.get("kind", "effnet")
            if kind not in self._encs:
                self._encs[kind] = self.encoders(kind)
            return ck, self._encs[kind]


@dataclass
class _ActSession:
    """One standard client: its layout, per arm a policy (None: hold) and its cameras."""

    spec: ActPolicySpec
    layout: JointLayout
    policies: dict[str, Any]
    cameras: dict[str, dict[str, str]]
    """Per arm: the policy's view (``top``, ``wrist``) → the robot's raw camera key."""
    horizon: int
    dt: float
    pending: TimedObservation | None = None
    predicted: set[int] = field(default_factory=set)
    ready: threading.Condition = field(default_factory=threading.Condition)

    def close(self) -> None:
        """Nothing to release (no world is built in this mode)."""


def _act_session(cfg: RemotePolicyConfig, act: ActPolicies, rate_hz: float) -> _ActSession:
    """A standard session from the client's instructions (ConfigError / CheckpointError naming
    what does not fit)."""
    spec = ActPolicySpec.parse(str(cfg.pretrained_name_or_path or ""), act.folder)
    features = cfg.lerobot_features
    names = _names(features)
    rename = cfg.rename_map if isinstance(cfg.rename_map, dict) else {}
    loaded = {arm: (None if p is None else act.load(p)) for arm, p in spec.arms.items()}
    if not spec.bimanual:  # one arm: the checkpoint's (a file path names no arm)
        ((path, item),) = ((spec.arms[a], loaded[a]) for a in loaded)
        loaded = {item[0].arm: item}
        spec = ActPolicySpec({item[0].arm: path}, False, spec.joint_unit, spec.gripper_unit)
    for arm, item in loaded.items():
        if item is not None and spec.bimanual and item[0].arm != arm:
            raise ConfigError(
                f"{spec.arms[arm]} is the {item[0].arm} arm's policy ({item[0].task}); it cannot "
                f"drive the {arm} arm"
            )
    arm0 = next(iter(loaded))
    layout = _layout(spec, names, arm0)
    wanted = list(layout.cameras.values())
    keys = _camera_keys(features, rename, wanted)
    policies: dict[str, Any] = {}
    cameras: dict[str, dict[str, str]] = {}
    caches: dict[int, Any] = {}
    for arm, item in loaded.items():
        if item is None:
            policies[arm] = None
            continue
        ck, enc = item
        cache = caches.setdefault(ck.grid, FeatureCache(enc, ck.grid))
        policies[arm] = ACTPolicy(
            ck, cache, arm=arm, replan_every=1, n_samples=0, ace_draws=0, ensemble=None
        )
        wrist = layout.cameras[f"wrist_{arm}"]
        views = {"top": keys[layout.cameras["top"]], "wrist": keys[wrist]}
        missing = [v for v in ck.config.views if v not in views]
        if missing:
            raise ConfigError(f"the {ck.task} policy plans from views {missing} this server lacks")
        cameras[arm] = views
    horizon = min(int(cfg.actions_per_chunk or MAX_ACTIONS), MAX_ACTIONS)
    if horizon < 1:
        raise ConfigError(f"actions_per_chunk must be ≥ 1, got {cfg.actions_per_chunk}")
    return _ActSession(spec, layout, policies, cameras, horizon, 1.0 / rate_hz)


def _check_observation(s: _ActSession, obs: TimedObservation) -> dict[str, np.ndarray]:
    """The arms' states (our units) of a raw observation; its images checked now, so a client
    learns at once what it lacks (ConfigError / RemotePolicyError naming it)."""
    raw = obs.observation
    qs = s.layout.state_from_raw(raw)
    for arm, q in qs.items():
        if not np.all(np.isfinite(q)):
            raise RemotePolicyError(f"the {arm} arm's state values are not finite: {q.tolist()}")
    for views in s.cameras.values():
        for key in views.values():
            if raw.get(key) is None:
                have = sorted(k for k, v in raw.items() if isinstance(v, np.ndarray))
                raise ConfigError(
                    f"the observation has no camera {key!r} (it has: {', '.join(have) or 'none'})"
                )
            _image(raw[key], key)
    return qs


def _plan(s: _ActSession, obs: TimedObservation) -> bytes:
    """One chunk for the observation: every arm's plan from it, joined in the robot's order."""
    raw = obs.observation
    qs = s.layout.state_from_raw(raw)
    rows: dict[str, np.ndarray] = {}
    for arm, pol in s.policies.items():
        if pol is None:
            rows[arm] = np.tile(qs[arm], (s.horizon, 1))
            continue
        pol.observe({view: raw[key] for view, key in s.cameras[arm].items()})
        chunk, _ = pol.plan(ArmState(qs[arm], np.zeros(JOINT_DIM), 0.0))
        rows[arm] = chunk[: s.horizon]
    joint = torch.as_tensor(s.layout.to_policy(rows), dtype=torch.float32)
    t0, stamp = obs.get_timestep(), float(obs.timestamp)
    actions = [
        TimedAction(timestamp=stamp + i * s.dt, timestep=t0 + i, action=row)
        for i, row in enumerate(joint)
    ]
    return dumps(actions)


class SimPolicyServicer(pb_grpc.AsyncInferenceServicer):
    """The ``AsyncInference`` service over the simulated cell's policies, in the standard and
    the history-replay mode (see the module docstring).

    ``latency_s``: each chunk is answered no sooner than this after its observation (a stand-in
    for inference time; 0 = as fast as possible). ``obs_queue_timeout_s``: how long
    ``GetActions`` waits for an observation before answering an empty ``Actions`` (LeRobot's
    ``obs_queue_timeout``). ``policies``: the replay mode's learned policies' factory (None:
    it replays the scripted ones only). ``act``: the standard mode's checkpoints and encoders
    (None: ``policy_type="act"`` is refused).
    """

    def __init__(
        self,
        *,
        latency_s: float = 0.0,
        obs_queue_timeout_s: float = 1.0,
        policies: PolicyFactory | None = None,
        act: ActPolicies | None = None,
    ) -> None:
        self.policies = policies
        """The learned policies' factory (None: this server serves the scripted ones only)."""
        self.act = act
        self.latency_s = float(latency_s)
        self.obs_queue_timeout_s = float(obs_queue_timeout_s)
        self._sessions: OrderedDict[str, _Session | _ActSession | None] = OrderedDict()
        self._lock = threading.Lock()
        self._plan_lock = threading.Lock()
        """One plan at a time (the encoder and networks are shared by the sessions)."""
        self._rate_hz = load_cell().rate_hz

    # ------------------------------------------------------------------ sessions
    def _drop(self, peer: str) -> None:
        s = self._sessions.pop(peer, None)
        if s is not None:
            s.close()

    def close(self) -> None:
        """Release every session's world."""
        with self._lock:
            for peer in list(self._sessions):
                self._drop(peer)

    def _session(self, context: grpc.ServicerContext) -> _Session | _ActSession:
        with self._lock:
            s = self._sessions.get(_client(context))
        if s is None:
            context.abort(
                grpc.StatusCode.FAILED_PRECONDITION,
                "no policy for this client: call Ready and SendPolicyInstructions first",
            )
        assert s is not None
        return s

    # ------------------------------------------------------------------ the service
    def Ready(self, request, context):  # noqa: N802 (gRPC method name)
        peer = _client(context)
        log.info("client %s ready", peer)
        with self._lock:
            self._drop(peer)
            self._sessions[peer] = None
            while len(self._sessions) > MAX_SESSIONS:
                self._drop(next(iter(self._sessions)))
        return pb.Empty()

    def SendPolicyInstructions(self, request, context):  # noqa: N802
        peer = _client(context)
        try:
            cfg = loads(request.data, what="the policy instructions")
            if not isinstance(cfg, RemotePolicyConfig):
                raise RemotePolicyError(
                    f"the policy instructions are {type(cfg).__name__}, not a RemotePolicyConfig"
                )
            if cfg.policy_type == ACT_POLICY_TYPE:
                return self._standard_instructions(peer, cfg, context)
            if cfg.policy_type != SIM_POLICY_TYPE:
                raise ConfigError(
                    f"this server serves policy_type {ACT_POLICY_TYPE!r} (patchmon's ACT-style "
                    f"policies) and {SIM_POLICY_TYPE!r} (patchmon's RemotePolicy, history "
                    f"replay), got {cfg.policy_type!r} (serve that policy with LeRobot's "
                    "policy_server)"
                )
            spec = SimPolicySpec.parse(str(cfg.pretrained_name_or_path))
            horizon = int(cfg.actions_per_chunk or 0) or 10**9
            kind = spec.episode.policy
            if kind != "scripted" and (self.policies is None or self.policies.kind != kind):
                raise ConfigError(
                    f"this server does not serve the {kind} policies: start it with "
                    f"`patchmon policy serve --policy {kind}`"
                )
        except PatchmonError as exc:
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, str(exc))
        cell = SimCell(spec.episode)
        cell.connect()
        try:
            factory = self.policies if spec.episode.policy != "scripted" else None
            pols = episode_policies(cell, spec.episode, factory)
        except PatchmonError as exc:
            cell.disconnect()
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, str(exc))
        session = _Session(spec, cell, pols[spec.arm], horizon)
        with self._lock:
            self._drop(peer)
            self._sessions[peer] = session
        log.info("client %s: %s arm of %s", peer, spec.arm, cfg.pretrained_name_or_path)
        return pb.Empty()

    def _standard_instructions(self, peer: str, cfg: RemotePolicyConfig, context):
        try:
            if self.act is None:
                raise ConfigError(
                    f"this server does not serve policy_type {ACT_POLICY_TYPE!r} (started "
                    "without the ACT policies' encoder: use `patchmon policy serve`)"
                )
            session = _act_session(cfg, self.act, self._rate_hz)
        except PatchmonError as exc:
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, str(exc))
        with self._lock:
            self._drop(peer)
            self._sessions[peer] = session
        log.info(
            "client %s: %s (%s)", peer, cfg.pretrained_name_or_path, ", ".join(session.policies)
        )
        return pb.Empty()

    def SendObservations(self, request_iterator, context):  # noqa: N802
        s = self._session(context)
        t_in = time.monotonic()
        try:
            data = join(request_iterator, limit=MAX_MESSAGE_BYTES * 16)
            if data is None:
                raise RemotePolicyError("the observation stream ended before its last piece")
            obs = loads(data, what="the observation")
            if not isinstance(obs, TimedObservation) or not isinstance(obs.observation, dict):
                raise RemotePolicyError(f"the observation is {type(obs).__name__}")
            if isinstance(s, _ActSession):
                return self._standard_observation(s, obs)
            reply = self._answer(s, obs)
        except PatchmonError as exc:
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, str(exc))
        wait = self.latency_s - (time.monotonic() - t_in)
        if wait > 0:
            time.sleep(wait)
        with s.ready:
            s.replies = [reply]
            s.ready.notify_all()
        return pb.Empty()

    def _standard_observation(self, s: _ActSession, obs: TimedObservation):
        """Check it, then keep it as the newest one (LeRobot's queue of one); an observation
        whose timestep was planned already is dropped unless it must go."""
        _check_observation(s, obs)
        with s.ready:
            if obs.must_go or obs.get_timestep() not in s.predicted:
                s.pending = obs
                s.ready.notify_all()
        return pb.Empty()

    def _standard_actions(self, s: _ActSession, context):
        t_in = time.monotonic()
        with s.ready:
            s.ready.wait_for(lambda: s.pending is not None, timeout=self.obs_queue_timeout_s)
            obs, s.pending = s.pending, None
            if obs is None:
                return pb.Actions()  # LeRobot's "no observation in time"
            s.predicted.add(obs.get_timestep())
        try:
            with self._plan_lock:
                data = _plan(s, obs)
        except PatchmonError as exc:
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, str(exc))
        wait = self.latency_s - (time.monotonic() - t_in)
        if wait > 0:
            time.sleep(wait)
        return pb.Actions(data=data)

    def GetActions(self, request, context):  # noqa: N802
        s = self._session(context)
        if isinstance(s, _ActSession):
            return self._standard_actions(s, context)
        with s.ready:
            s.ready.wait_for(lambda: bool(s.replies), timeout=self.obs_queue_timeout_s)
            if not s.replies:
                return pb.Actions()  # LeRobot's "no chunk yet"
            data = s.replies.pop()
        return pb.Actions(data=data)

    # ------------------------------------------------------------------ the policy
    def _answer(self, s: _Session, obs: TimedObservation) -> bytes:
        events = obs.observation.get(EVENTS_KEY)
        if not isinstance(events, list) or not events:
            raise RemotePolicyError(
                f"the observation carries no '{EVENTS_KEY}' list: this server replays the "
                "client's policy history (use patchmon's RemotePolicy with policy_type "
                f"{SIM_POLICY_TYPE!r})"
            )
        pol = s.policy
        observe = getattr(pol, "observe", None)
        if observe is not None:  # a learned policy plans from the images sent with this step
            raw = obs.observation
            observe({role: _image(raw.get(role), role) for role in ("top", "wrist")})
        ctx = None
        for ev in events:
            if not (isinstance(ev, tuple | list) and len(ev) == 3):
                raise RemotePolicyError(f"an event in '{EVENTS_KEY}' is malformed: {ev!r}")
            eid, kind, q = ev
            if int(eid) <= s.applied:
                continue
            if kind == "step":
                ctx = pol.step(_arm_state(q))
            elif kind == "pause":
                pol.pause()
            elif kind == "resume":
                pol.resume(_arm_state(q))
            else:
                raise RemotePolicyError(f"unknown event kind {kind!r} in '{EVENTS_KEY}'")
            s.applied = int(eid)
        if ctx is None:
            raise RemotePolicyError("the observation's history ends without a step to answer")
        rows = torch.as_tensor(ctx.chunk[ctx.chunk_step :][: s.horizon], dtype=torch.float32)
        t0 = obs.get_timestep()
        now, dt = time.time(), 1.0 / s.cell.cell.rate_hz
        actions = [
            TimedAction(timestamp=now + i * dt, timestep=t0 + i, action=row)
            for i, row in enumerate(rows)
        ]
        return dumps(actions)


def serve(
    host: str = "127.0.0.1",
    port: int = 8080,
    *,
    latency_s: float = 0.0,
    max_workers: int = 4,
    policies: PolicyFactory | None = None,
    act: ActPolicies | None = None,
) -> tuple[grpc.Server, int, SimPolicyServicer]:
    """Start the server (not blocking); returns (server, the bound port, the servicer).
    ``port`` 0 picks a free port. Stop with ``server.stop(grace)`` and ``servicer.close()``.
    ``policies``: the learned policies' factory, to replay ``policy=learned`` too; ``act``: the
    standard mode's policies (None: ``policy_type="act"`` is refused)."""
    servicer = SimPolicyServicer(latency_s=latency_s, policies=policies, act=act)
    opts = [
        ("grpc.max_receive_message_length", MAX_MESSAGE_BYTES),
        ("grpc.max_send_message_length", MAX_MESSAGE_BYTES),
    ]
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=max_workers), options=opts)
    pb_grpc.add_AsyncInferenceServicer_to_server(servicer, server)
    bound = server.add_insecure_port(f"{host}:{port}")
    if bound == 0:
        raise ConfigError(f"cannot listen on {host}:{port} (in use, or not this host's address)")
    server.start()
    log.info("patchmon policy server on %s:%d (the sim cell's policies)", host, bound)
    return server, bound, servicer


def sim_policy_uri(cfg: EpisodeConfig, arm: str) -> str:
    """The ``pretrained_name_or_path`` naming ``arm`` of the episode ``cfg`` for this server."""
    q = f"seed={cfg.seed}&arm={arm}&task={cfg.task}&replan_every={cfg.replan_every}"
    q += f"&appearance={cfg.appearance}"
    if cfg.target_arm:
        q += f"&target_arm={cfg.target_arm}"
    if cfg.variant:
        q += f"&variant={cfg.variant}"
    if cfg.policy != "scripted":
        q += f"&policy={cfg.policy}"
    return f"{SIM_URI_SCHEME}:{cfg.scenario}?{q}"


__all__ = [
    "ACT_POLICY_TYPE",
    "ACT_URI_SCHEME",
    "SIM_URI_SCHEME",
    "ActPolicies",
    "ActPolicySpec",
    "SimPolicyServicer",
    "SimPolicySpec",
    "serve",
    "sim_policy_uri",
]
