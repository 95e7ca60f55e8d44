"""``patchmon policy serve``: LeRobot's ``AsyncInference`` service answered by the simulated
cell's policies — the scripted experts, or the learned ACT-style ones — over real gRPC.

A client (patchmon's :class:`~policies.lerobot.RemotePolicy`, or anything speaking LeRobot's
protocol the same way) sends ``Ready``, then a ``RemotePolicyConfig`` whose ``policy_type`` is
``patchmon_sim`` and whose ``pretrained_name_or_path`` names the episode and the arm::

    patchmon-sim:<scenario>?seed=<N>&arm=<left|right>[&task=both][&replan_every=10]
                           [&appearance=train][&target_arm=left][&variant=hand]
                           [&policy=scripted|learned]

The server builds that episode's world (:class:`~drivers.sim.sim_cell.SimCell`, rendering off)
and the arm's policy. Each observation carries the client's policy history since its reset
(``patchmon.events``: every step's q, pauses and resumes, numbered); the server replays the
events it has not seen into its policy, so it is stepped exactly as a local one, and answers
with the rest of its active chunk as LeRobot ``TimedAction`` s. A learned policy also plans from
the images the observation carries (cameras ``top`` and ``wrist``).

The world is not stepped: object poses are those the episode starts with (the scripted policy
reads its targets from the world), so an object the client's arm nudged is not seen. Sessions
are kept per client (its ``patchmon-client`` gRPC metadata, else its connection), so both arms
may share one server.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import OrderedDict
from concurrent import futures
from dataclasses import dataclass, field
from urllib.parse import parse_qs, urlsplit

import grpc
import numpy as np
import torch

from drivers.sim.episode import EpisodeConfig, PolicyFactory, episode_policies
from drivers.sim.sim_cell import SimCell
from patchmon.contracts import ARMS, JOINT_DIM, ArmState
from patchmon.errors import ConfigError, PatchmonError
from patchmon.policy import ChunkPolicy
from policies.lerobot import services_pb2 as pb
from policies.lerobot import services_pb2_grpc as pb_grpc
from policies.lerobot.client import CLIENT_METADATA, EVENTS_KEY, SIM_POLICY_TYPE
from policies.lerobot.wire import (
    MAX_MESSAGE_BYTES,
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


class SimPolicyServicer(pb_grpc.AsyncInferenceServicer):
    """The ``AsyncInference`` service over scripted policies (see the module docstring).

    ``latency_s``: each chunk is answered no sooner than this after its observation (a stand-in
    for inference time; 0 = as fast as possible). ``obs_queue_timeout_s``: how long
    ``GetActions`` waits for an observation before answering an empty ``Actions`` (LeRobot's
    ``obs_queue_timeout``).
    """

    def __init__(
        self,
        *,
        latency_s: float = 0.0,
        obs_queue_timeout_s: float = 1.0,
        policies: PolicyFactory | None = None,
    ) -> None:
        self.policies = policies
        """The learned policies' factory (None: this server serves the scripted ones only)."""
        self.latency_s = float(latency_s)
        self.obs_queue_timeout_s = float(obs_queue_timeout_s)
        self._sessions: OrderedDict[str, _Session | None] = OrderedDict()
        self._lock = threading.Lock()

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

    def _session(self, context: grpc.ServicerContext) -> _Session:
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
            if cfg.policy_type != SIM_POLICY_TYPE:
                raise ConfigError(
                    f"this server serves policy_type {SIM_POLICY_TYPE!r} only, got "
                    f"{cfg.policy_type!r} (serve that policy with LeRobot's policy_server)"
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

    def GetActions(self, request, context):  # noqa: N802
        s = self._session(context)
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
) -> tuple[grpc.Server, int, SimPolicyServicer]:
    """Start the server (not blocking); returns (server, the bound port, the servicer).
    ``port`` 0 picks a free port. Stop with ``server.stop(grace)`` and ``servicer.close()``.
    ``policies``: the learned policies' factory, to serve ``policy=learned`` too."""
    servicer = SimPolicyServicer(latency_s=latency_s, policies=policies)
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
    log.info("patchmon policy server on %s:%d (the sim cell's scripted policies)", host, bound)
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


__all__ = ["SIM_URI_SCHEME", "SimPolicyServicer", "SimPolicySpec", "serve", "sim_policy_uri"]
