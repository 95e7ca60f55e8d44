"""A monitoring proxy between a stock LeRobot ``RobotClient`` and its ``PolicyServer``.

The client connects to the proxy as if it were the policy server (same ``AsyncInference``
service); the proxy forwards every call to the real server and reads what passes through:

- ``Ready`` and ``SendPolicyInstructions`` are forwarded; the instructions'
  ``RemotePolicyConfig`` names the state values (``lerobot_features["observation.state"]
  ["names"]``), from which the policy's :class:`~patchmon.joint.JointLayout` is learnt (``bi_*``
  names by their ``left_`` / ``right_`` prefix, or the layout keys of the cell file's
  ``[policy.both]`` table), and its camera keys are checked against the layout's;
- ``SendObservations``: the pieces are joined, read with the restricted unpickler
  (:func:`policies.lerobot.wire.loads`), forwarded upstream as the same bytes, and kept by
  timestep;
- ``GetActions``: forwarded; the chunk is read, paired with the observation it was predicted
  from (its first timestep) and handed to the session (:class:`Exchange`). The call waits for
  that pair's decision — at most ``decide_timeout_s``; a monitor that cannot decide in time
  holds every arm (fail-safe) — and every held arm's values in every ``TimedAction`` are
  replaced by its hold position (its joint positions when it was first held, in the policy's
  units). The answer is pickled with :func:`~policies.lerobot.wire.dumps` (LeRobot's names).

The session side (:mod:`policies.lerobot.proxy_source`) runs each pair as one executor tick:
the cell's :meth:`ProxyCell.read` returns the pair's observation, the arms' policies are the
views of a :class:`~patchmon.joint.JointPolicy` whose planner returns the pair's chunk, and
:meth:`ProxyCell.send` records which arms the executor holds. The wait for the decision is the
latency the proxy adds per chunk (``patchmon bench proxy``).
"""

from __future__ import annotations

import logging
import threading
import time
from collections import OrderedDict, deque
from collections.abc import Mapping
from concurrent import futures
from dataclasses import dataclass, field
from typing import Any

import grpc
import numpy as np
import numpy.typing as npt
import torch

from drivers.base import Cell, DriverConfig, Observation
from patchmon.cell import CellConfig
from patchmon.clock import SYSTEM_CLOCK, Clock
from patchmon.contracts import ARMS, JOINT_DIM, ArmState, ImageArray
from patchmon.errors import ConfigError, DriverError
from patchmon.joint import JointLayout
from patchmon.policy import PolicyError
from policies.lerobot import services_pb2 as pb
from policies.lerobot import services_pb2_grpc as pb_grpc
from policies.lerobot.wire import (
    MAX_MESSAGE_BYTES,
    OBS_STATE,
    RemotePolicyConfig,
    RemotePolicyError,
    TimedAction,
    TimedObservation,
    action_rows,
    dumps,
    join,
    loads,
    split,
)

log = logging.getLogger(__name__)

KEPT_OBSERVATIONS = 64
"""Observations kept by timestep to pair with the chunks predicted from them."""


@dataclass(frozen=True)
class ProxySettings:
    """How the proxy runs. ``listen``: where the RobotClient connects (``host:port``; port 0
    picks a free one); ``upstream``: the real PolicyServer; ``decide_timeout_s``: the longest a
    chunk waits for the monitor's decision (then every arm holds); ``upstream_timeout_s``: the
    deadline of each forwarded call (the server's ``GetActions`` blocks up to its
    ``obs_queue_timeout``); ``idle_s``: how long the session waits for the next chunk before
    a tick holds both arms (no client, or a client that stopped); ``layout``: the policy's
    layout from the cell file's ``[policy.both]`` table (None: learnt from the instructions)."""

    listen: str = "127.0.0.1:8090"
    upstream: str = "127.0.0.1:8080"
    decide_timeout_s: float = 2.0
    upstream_timeout_s: float = 30.0
    idle_s: float = 5.0
    layout: JointLayout | None = None

    def __post_init__(self) -> None:
        for name in ("listen", "upstream"):
            split_address(getattr(self, name), what=f"--{name}")
        for name in ("decide_timeout_s", "upstream_timeout_s", "idle_s"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not v > 0:
                raise ConfigError(f"{name} must be a number of seconds > 0, got {v!r}")


def split_address(address: str, *, what: str = "address") -> tuple[str, int]:
    """``host:port`` → (host, port); a clear error otherwise."""
    host, sep, port = str(address).rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ConfigError(f"{what} must be host:port (e.g. 127.0.0.1:8080), got {address!r}")
    return host, int(port)


def layout_from_instructions(cfg: RemotePolicyConfig, given: JointLayout | None) -> JointLayout:
    """The policy's layout: ``given`` (the cell file's), checked against the instructions'
    state names and camera keys, or learnt from the names (``bi_*``: by prefix). Refused with
    the missing or mismatched names."""
    feats = cfg.lerobot_features if isinstance(cfg.lerobot_features, Mapping) else {}
    state = feats.get(OBS_STATE)
    names = state.get("names") if isinstance(state, Mapping) else None
    if not names:
        raise ConfigError(
            "the client's instructions carry no observation.state names "
            "(lerobot_features['observation.state']['names']); the proxy cannot tell which "
            "values are whose"
        )
    names = tuple(str(n) for n in names)
    keys = {
        k.removeprefix("observation.images.")
        for k in feats
        if isinstance(k, str) and k.startswith("observation.images.")
    }
    if given is not None:
        if tuple(given.names) != names:
            raise ConfigError(
                f"the cell file's [policy.both] layout names {list(given.names)[:4]}…, the "
                f"client sends {list(names)[:4]}…; make the cell file's state_names the robot's"
            )
        layout = given
    else:
        found = [a for a in ARMS if any(n.startswith(f"{a}_") for n in names)]
        if len(found) < len(ARMS):
            raise ConfigError(
                f"the proxy monitors a policy that drives both arms; the client's state names "
                f"({', '.join(names[:3])}…) name {', '.join(found) or 'no arm'} by its prefix "
                f"({' / '.join(f'{a}_' for a in ARMS)}); name each arm's values in the cell "
                "file's [policy.both] table"
            )
        layout = JointLayout.from_mapping({"state_names": list(names)}, where="the client")
    missing_arms = [a for a in ARMS if a not in layout.parts]
    if missing_arms:
        raise ConfigError(
            f"the proxy monitors a policy that drives both arms; this one drives "
            f"{', '.join(layout.arms)} only (no {', '.join(missing_arms)} values in "
            f"{list(names)[:3]}…)"
        )
    if keys:
        missing = sorted(set(layout.cameras.values()) - keys)
        if missing:
            raise ConfigError(
                f"the layout expects camera key(s) {missing}; the client sends "
                f"{sorted(keys)}; name them in the cameras of the cell file's [policy.both] table"
            )
    return layout


# ----------------------------------------------------------------------------- the exchange


@dataclass
class Pair:
    """One chunk with the observation it was predicted from, on its way through the session."""

    timestep: int
    seq: int
    """The session's tick number: ``timestep`` after the client's earlier runs (a client that
    connects again starts its timesteps at 0; the session's time goes on)."""
    obs: TimedObservation
    states: dict[str, npt.NDArray[np.float64]]
    """Each arm's q (7,) at the observation, in our units."""
    images: dict[str, ImageArray | None]
    """By the cell's camera names (``top``, ``wrist_left`` …)."""
    rows: dict[str, npt.NDArray[np.float64]]
    """Each arm's chunk (n, 7) in our units."""
    actions: list[TimedAction]
    received: float
    """When the chunk came back from upstream (the clock's monotonic seconds)."""
    held: dict[str, bool] | None = None
    """The session's decision: which arms hold (None: not decided yet)."""
    hold_q: dict[str, npt.NDArray[np.float64]] = field(default_factory=dict)
    """The held arms' hold positions (our units)."""
    decided: threading.Event = field(default_factory=threading.Event)


class Exchange:
    """Hands each pair from the gRPC threads to the session and its decision back.

    ``clock``: what the decision's deadline and the session's idle wait are measured on."""

    def __init__(self, settings: ProxySettings, *, clock: Clock = SYSTEM_CLOCK) -> None:
        self.settings = settings
        self.clock = clock
        self.layout: JointLayout | None = settings.layout
        self.instructions: RemotePolicyConfig | None = None
        self._observations: OrderedDict[int, TimedObservation] = OrderedDict()
        self._queue: deque[Pair] = deque()
        self._cv = threading.Condition()
        self._closed = False
        self._hold_q: dict[str, npt.NDArray[np.float64]] = {}
        self.generation = 0
        """Counts the client's ``Ready`` calls (a new client run)."""
        self._offset = 0
        self._last_seq = -1
        self.waits: list[float] = []
        """Seconds each answered chunk waited for its decision (the latency the proxy adds)."""
        self.timeouts = 0
        """Chunks answered fail-safe (no decision in ``decide_timeout_s``)."""
        self.held_at_close = 0
        """Chunks answered fail-safe because the proxy closed before a session decided them."""

    # ------------------------------------------------------------------ the gRPC side
    def ready(self) -> None:
        with self._cv:
            self._observations.clear()
            self.generation += 1
            self._offset = self._last_seq + 1

    def instruct(self, cfg: RemotePolicyConfig) -> JointLayout:
        layout = layout_from_instructions(cfg, self.settings.layout)
        with self._cv:
            self.layout = layout
            self.instructions = cfg
        return layout

    def observed(self, obs: TimedObservation) -> None:
        with self._cv:
            self._observations[obs.get_timestep()] = obs
            self._observations.move_to_end(obs.get_timestep())
            while len(self._observations) > KEPT_OBSERVATIONS:
                self._observations.popitem(last=False)

    def pair(self, actions: object) -> Pair:
        """The chunk ``actions`` (a decoded ``list[TimedAction]``) with its observation;
        :class:`RemotePolicyError` when either cannot be used."""
        layout = self.layout
        if layout is None:
            raise RemotePolicyError("a chunk came before the client's policy instructions")
        t0, rows = action_rows(actions, dim=layout.dim)
        with self._cv:
            obs = self._observations.get(t0)
        if obs is None:
            raise RemotePolicyError(
                f"the chunk starts at timestep {t0}, an observation the proxy has not seen"
            )
        raw = obs.observation if isinstance(obs.observation, Mapping) else {}
        try:
            states = layout.state_from_raw(raw)
        except ConfigError as exc:
            raise RemotePolicyError(f"observation {t0}: {exc}") from None
        images: dict[str, ImageArray | None] = {}
        for ours, key in layout.cameras.items():
            img = raw.get(key)
            if isinstance(img, torch.Tensor):
                img = img.detach().cpu().numpy()
            images[ours] = np.asarray(img) if isinstance(img, np.ndarray) else None
        with self._cv:
            seq = max(self._offset + t0, self._last_seq)
            self._last_seq = seq
        return Pair(
            timestep=t0,
            seq=seq,
            obs=obs,
            states=states,
            images=images,
            rows=layout.from_policy(rows),
            actions=list(actions),  # type: ignore[arg-type]
            received=self.clock.monotonic(),
        )

    def submit(self, pair: Pair) -> dict[str, bool]:
        """Queue ``pair`` for the session and wait for its decision (at most
        ``decide_timeout_s``); no decision in time holds every arm."""
        with self._cv:
            if self._closed:  # no session will decide it
                self._fail_safe(pair)
                self.held_at_close += 1
            else:
                self._queue.append(pair)
                self._cv.notify_all()
        if not self.clock.wait(pair.decided, self.settings.decide_timeout_s):
            with self._cv:
                if pair.held is None:  # too late: the session skips it and every arm holds
                    self.timeouts += 1
                    self._fail_safe(pair)
                    log.warning(
                        "the monitor did not decide chunk %d within %.2f s; holding both arms",
                        pair.timestep,
                        self.settings.decide_timeout_s,
                    )
        self.waits.append(self.clock.monotonic() - pair.received)
        assert pair.held is not None
        return pair.held

    def answer(self, pair: Pair) -> list[TimedAction]:
        """The chunk the client gets: each held arm's values replaced by its hold position."""
        layout = self.layout
        assert layout is not None and pair.held is not None
        held = [a for a in ARMS if pair.held.get(a)]
        if not held:
            return pair.actions
        full = layout.to_policy({a: pair.hold_q.get(a, pair.states[a]) for a in layout.arms})
        idx = [i for a in held for i in layout.parts[a].indices]
        out = []
        for ta in pair.actions:
            v = ta.action
            tensor = v if isinstance(v, torch.Tensor) else torch.as_tensor(np.asarray(v))
            row = tensor.detach().cpu().clone()
            row.view(-1)[idx] = torch.as_tensor(full[idx], dtype=row.dtype)
            out.append(TimedAction(ta.timestamp, ta.timestep, row, dict(ta.extra)))
        return out

    # ------------------------------------------------------------------ the session side
    def next_pair(self, timeout: float) -> Pair | None:
        """The oldest pair still waiting for a decision (None after ``timeout`` or close);
        pairs whose chunk was answered fail-safe already are skipped."""
        deadline = self.clock.monotonic() + timeout
        with self._cv:
            while True:
                while self._queue:
                    p = self._queue.popleft()
                    if p.held is None:
                        return p
                if self._closed:
                    return None
                left = deadline - self.clock.monotonic()
                if left <= 0:
                    return None
                self.clock.wait(self._cv, left)

    def decide(self, pair: Pair, held: Mapping[str, bool]) -> None:
        """The session's decision for ``pair``: which arms hold. A newly held arm holds where
        the observation saw it; an arm that runs again forgets its hold position."""
        with self._cv:
            for arm in ARMS:
                if held.get(arm):
                    self._hold_q.setdefault(arm, np.asarray(pair.states[arm]).copy())
                else:
                    self._hold_q.pop(arm, None)
            if pair.held is None:
                pair.hold_q = {a: self._hold_q[a] for a in ARMS if a in self._hold_q}
                pair.held = {a: bool(held.get(a)) for a in ARMS}
        pair.decided.set()

    def _fail_safe(self, pair: Pair) -> None:
        """Answer ``pair`` with every arm at its hold position (the caller holds the lock)."""
        pair.hold_q = {a: self._hold_q.get(a, pair.states[a]) for a in ARMS}
        pair.held = dict.fromkeys(ARMS, True)
        pair.decided.set()

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self) -> None:
        """No more sessions: the session waiting for a chunk wakes (its read fails), and every
        chunk still waiting for a decision, or arriving later, is answered at once with both
        arms held (the client is not kept waiting for ``decide_timeout_s``)."""
        with self._cv:
            self._closed = True
            while self._queue:
                p = self._queue.popleft()
                if p.held is None:
                    self._fail_safe(p)
                    self.held_at_close += 1
            self._cv.notify_all()


# ----------------------------------------------------------------------------- gRPC servicer


def _abort(context: grpc.ServicerContext, code: grpc.StatusCode, msg: str) -> None:
    log.error("%s", msg)
    context.abort(code, msg)


class ProxyServicer(pb_grpc.AsyncInferenceServicer):
    """LeRobot's ``AsyncInference`` service, forwarded to ``settings.upstream`` (see the module
    docstring)."""

    def __init__(self, exchange: Exchange) -> None:
        self.exchange = exchange
        self.settings = exchange.settings
        self.channel = grpc.insecure_channel(
            self.settings.upstream,
            options=[
                ("grpc.max_receive_message_length", MAX_MESSAGE_BYTES),
                ("grpc.max_send_message_length", MAX_MESSAGE_BYTES),
            ],
        )
        self.stub = pb_grpc.AsyncInferenceStub(self.channel)
        self.chunks = 0
        """Chunks answered to the client."""
        self.overhead: list[float] = []
        """Per answered chunk: seconds the proxy's ``GetActions`` took beyond the upstream's
        (reading, pairing, the wait for the decision, rewriting, pickling)."""

    def _forward(self, call, request, context, what: str):
        try:
            return call(request, timeout=self.settings.upstream_timeout_s)
        except grpc.RpcError as exc:
            code = exc.code() if hasattr(exc, "code") else grpc.StatusCode.UNAVAILABLE
            detail = exc.details() if hasattr(exc, "details") else str(exc)
            _abort(
                context,
                code,
                f"patchmon proxy: the policy server at {self.settings.upstream} refused "
                f"{what}: {detail}",
            )

    def Ready(self, request, context):  # noqa: N802
        self.exchange.ready()
        return self._forward(self.stub.Ready, request, context, "Ready")

    def SendPolicyInstructions(self, request, context):  # noqa: N802
        try:
            cfg = loads(request.data, what="the policy instructions")
            if not isinstance(cfg, RemotePolicyConfig):
                raise ConfigError(
                    f"the policy instructions are a {type(cfg).__name__}, not a RemotePolicyConfig"
                )
            layout = self.exchange.instruct(cfg)
        except (ConfigError, PolicyError) as exc:
            _abort(context, grpc.StatusCode.INVALID_ARGUMENT, f"patchmon proxy: {exc}")
        log.info(
            "proxy: policy %s (%s), %d values, arms %s, cameras %s",
            cfg.policy_type,
            cfg.pretrained_name_or_path,
            layout.dim,
            ", ".join(layout.arms),
            dict(layout.cameras),
        )
        return self._forward(
            self.stub.SendPolicyInstructions, request, context, "the policy instructions"
        )

    def SendObservations(self, request_iterator, context):  # noqa: N802
        try:
            data = join(request_iterator)
            if data is None:
                raise RemotePolicyError("the observation stream ended before its last piece")
            obs = loads(data, what="the observation")
            if not isinstance(obs, TimedObservation):
                raise RemotePolicyError(f"the observation is a {type(obs).__name__}")
        except PolicyError as exc:
            _abort(context, grpc.StatusCode.INVALID_ARGUMENT, f"patchmon proxy: {exc}")
        self.exchange.observed(obs)
        return self._forward(
            self.stub.SendObservations, split(data, pb.Observation), context, "the observation"
        )

    def GetActions(self, request, context):  # noqa: N802
        reply = self._forward(self.stub.GetActions, request, context, "GetActions")
        if not reply.data:
            return reply  # the server had nothing to predict on
        t_up = time.perf_counter()
        try:
            pair = self.exchange.pair(loads(reply.data, what="the server's chunk"))
        except PolicyError as exc:
            log.error("patchmon proxy: %s; the chunk is not passed on", exc)
            return pb.Empty()
        self.exchange.submit(pair)
        out = pb.Actions(data=dumps(self.exchange.answer(pair)))
        self.chunks += 1
        self.overhead.append(time.perf_counter() - t_up)
        return out

    def close(self) -> None:
        self.channel.close()


class ProxyServer:
    """The proxy's gRPC server (started by :meth:`start`, bound to ``settings.listen``)."""

    def __init__(self, exchange: Exchange, *, workers: int = 8) -> None:
        self.exchange = exchange
        self.servicer = ProxyServicer(exchange)
        self._pool = futures.ThreadPoolExecutor(max_workers=workers)
        self.server = grpc.server(
            self._pool,
            options=[
                ("grpc.max_receive_message_length", MAX_MESSAGE_BYTES),
                ("grpc.max_send_message_length", MAX_MESSAGE_BYTES),
            ],
        )
        pb_grpc.add_AsyncInferenceServicer_to_server(self.servicer, self.server)
        host, port = split_address(exchange.settings.listen, what="--listen")
        self.port = self.server.add_insecure_port(f"{host}:{port}")
        if self.port == 0:
            raise ConfigError(f"cannot listen on {exchange.settings.listen} (in use?)")
        self.address = f"{host}:{self.port}"

    def start(self) -> ProxyServer:
        self.server.start()
        log.info("patchmon proxy on %s → %s", self.address, self.exchange.settings.upstream)
        return self

    def stop(self) -> None:
        """Close the exchange, stop taking calls, and wait for the calls in progress to end
        (closing the upstream channel ends those still forwarding): afterwards the servicer's
        and the exchange's counts are final."""
        self.exchange.close()
        self.server.stop(0.5).wait()
        self.servicer.close()
        self._pool.shutdown(wait=True)


# ----------------------------------------------------------------------------- the cell


@dataclass
class ProxyCellConfig(DriverConfig):
    """The proxy's cell: the cell file the client's robot is (cameras, arms, rate)."""

    cell: CellConfig | None = None


class ProxyCell(Cell):
    """The cell a LeRobot client drives, seen through the proxy: :meth:`read` returns the next
    chunk's observation (``seq`` = its timestep, continued across the client's reconnects,
    ``t`` = seq / the cell's rate),
    :meth:`send` records the executor's decision for that chunk (which arms hold; the values
    themselves are the chunk's, or the hold position). ``arm_paused``: whether the executor
    holds an arm now (the arm's policy view is paused)."""

    def __init__(self, config: ProxyCellConfig, exchange: Exchange) -> None:
        super().__init__(config)
        if config.cell is None:
            raise ConfigError("the proxy's cell needs a cell file")
        self.cell: CellConfig = config.cell
        self.exchange = exchange
        self.arm_paused: Mapping[str, Any] = {}
        self.current: Pair | None = None
        self._pending: Pair | None = None
        self._decided: Pair | None = None
        self.current_seq = -1
        self._floor = 0
        """The least seq of the next chunk: after a tick without one (the executor's hold
        tick took the next instant), a chunk of the same timestep must not go back in time."""

    def wait_first(self, stop: threading.Event | None = None) -> Pair:
        """Block until the client's first chunk arrives (the session starts with it)."""
        while True:
            p = self.exchange.next_pair(self.exchange.settings.idle_s)
            if p is not None:
                self._pending = p
                return p
            if self.exchange.closed or (stop is not None and stop.is_set()):
                raise DriverError("the proxy closed before a LeRobot client sent a chunk")

    def _connect(self) -> None:
        pass

    def _disconnect(self) -> None:
        if self.current is not None and self.current.held is None:
            self.exchange.decide(self.current, dict.fromkeys(ARMS, True))

    def _read(self) -> Observation:
        p, self._pending = self._pending, None
        if p is None:
            p = self.exchange.next_pair(self.exchange.settings.idle_s)
        if p is None:
            if self.current is not None:
                self._floor = max(self._floor, self.current_seq + 1)
            if self.exchange.closed:
                raise DriverError("the proxy closed; no more chunks for this session")
            raise DriverError(
                f"no chunk from the LeRobot client for {self.exchange.settings.idle_s:.1f} s "
                "(client stopped, or the policy server does not answer)"
            )
        self.current = p
        self.current_seq = max(int(p.seq), self._floor)
        self._floor = self.current_seq
        rate = float(self.cell.rate_hz)
        arms = {
            a: ArmState(np.asarray(p.states[a], np.float64), np.zeros(JOINT_DIM), 0.0) for a in ARMS
        }
        problems = {cam: "the client sent no image" for cam, img in p.images.items() if img is None}
        return Observation(
            seq=self.current_seq,
            t=self.current_seq / rate,
            top=p.images.get("top"),
            wrist={a: p.images.get(f"wrist_{a}") for a in ARMS},
            arms=arms,
            problems=problems,
        )

    def _send(self, actions: dict[str, np.ndarray]) -> None:
        p = self.current
        if p is None or p is self._decided:
            return  # a hold tick without a new chunk (the driver-fault path)
        held = {a: bool(getattr(self.arm_paused.get(a), "paused", False)) for a in ARMS}
        self.exchange.decide(p, held)
        self._decided = p


# ----------------------------------------------------------------------------- the planner


class ProxyPlanner:
    """A :class:`~patchmon.joint.JointPlanner` whose plan is the current pair's chunk."""

    def __init__(self, cell: ProxyCell, policy_id: str = "lerobot") -> None:
        self.cell = cell
        self.policy_id = policy_id
        self.arms = ARMS

    def plan(self, states, images, timestep) -> dict[str, np.ndarray]:
        p = self.cell.current
        if p is None:
            raise PolicyError("the proxy has no chunk yet")
        return {a: p.rows[a] for a in ARMS}

    def reset(self) -> None:
        pass


def wait_time_ms(waits: list[float]) -> dict[str, float]:
    """Median, p95 and max of the decision waits (ms)."""
    if not waits:
        return {"n": 0, "median_ms": float("nan"), "p95_ms": float("nan"), "max_ms": float("nan")}
    w = np.asarray(waits) * 1e3
    return {
        "n": len(w),
        "median_ms": float(np.median(w)),
        "p95_ms": float(np.percentile(w, 95)),
        "max_ms": float(w.max()),
    }


__all__ = [
    "Exchange",
    "Pair",
    "ProxyCell",
    "ProxyCellConfig",
    "ProxyPlanner",
    "ProxyServer",
    "ProxyServicer",
    "ProxySettings",
    "layout_from_instructions",
    "split_address",
    "wait_time_ms",
]
