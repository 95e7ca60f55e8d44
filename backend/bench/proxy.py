"""``patchmon bench proxy``: the latency the monitoring proxy adds per chunk (a benchmark).

A LeRobot-protocol policy server on loopback whose bimanual 14-value chunks are the simulated
episode's scripted experts (:class:`ExpertUpstream`), the simulated cell as a LeRobot robot
(:class:`~drivers.sim.lerobot_robot.SimLeRobot`), and a step-driven client that, every control
step, sends the robot's observation (``SendObservations``) and asks for its chunk
(``GetActions``), then executes the chunk's next action. The same episode runs twice: straight
against the server, and through the proxy with a session under the monitor (PATCH by default,
the shipped checkpoint). Per chunk it reports the client's round trip (observation + chunk)
both ways, the proxy's own time per chunk beyond the upstream's (reading, pairing, waiting for
the monitor's decision, rewriting, pickling) and the part of it that was the wait for the
decision.
"""

from __future__ import annotations

import threading
import time
from concurrent import futures
from dataclasses import dataclass
from typing import Any

import grpc
import numpy as np
import torch

from drivers.sim.episode import EpisodeConfig
from patchmon.contracts import ARMS, JOINT_DIM, ArmState
from patchmon.joint import JointLayout
from policies.lerobot import services_pb2 as pb
from policies.lerobot import services_pb2_grpc as pb_grpc
from policies.lerobot.wire import (
    MAX_MESSAGE_BYTES,
    RemotePolicyConfig,
    TimedAction,
    TimedObservation,
    dumps,
    join,
    loads,
    split,
)

HORIZON = 100
"""Rows per chunk (the scripted experts' horizon: the corridor sees as far as they plan)."""


class ExpertUpstream(pb_grpc.AsyncInferenceServicer):
    """A LeRobot-protocol policy server whose bimanual chunks are the episode's scripted experts
    (their world is the episode's start, not stepped): each observation steps both experts once
    with the observed states; the answer is the rest of their chunks (``chunks[timestep]``
    keeps each one sent, ``(n, 14)`` float32 in the ``bi_*`` order)."""

    def __init__(self, episode: EpisodeConfig, horizon: int = HORIZON) -> None:
        from dataclasses import replace

        from drivers.sim.sim_cell import SimCell

        self.cell = SimCell(replace(episode, render=False))
        self.cell.connect()
        self.experts = {a: self.cell.expert(a, n_samples=0) for a in ARMS}
        self.layout = JointLayout.bimanual()
        self.horizon = horizon
        self.obs: TimedObservation | None = None
        self.chunks: dict[int, np.ndarray] = {}
        self.lock = threading.Lock()

    def Ready(self, request, context):  # noqa: N802
        return pb.Empty()

    def SendPolicyInstructions(self, request, context):  # noqa: N802
        cfg = loads(request.data, what="the instructions")
        if not isinstance(cfg, RemotePolicyConfig):
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, "not a RemotePolicyConfig")
        return pb.Empty()

    def SendObservations(self, request_iterator, context):  # noqa: N802
        obs = loads(join(request_iterator) or b"", what="the observation")
        with self.lock:
            self.obs = obs
        return pb.Empty()

    def GetActions(self, request, context):  # noqa: N802
        with self.lock:
            obs, self.obs = self.obs, None
        if obs is None:
            return pb.Empty()
        qs = self.layout.state_from_raw(obs.observation)
        rows = {}
        for a in ARMS:
            ctx = self.experts[a].step(ArmState(qs[a], np.zeros(JOINT_DIM), 0.0))
            rows[a] = ctx.chunk[ctx.chunk_step :][: self.horizon]
        n = min(len(r) for r in rows.values())
        full = self.layout.to_policy({a: r[:n] for a, r in rows.items()}).astype(np.float32)
        self.chunks[obs.timestep] = full
        return pb.Actions(data=dumps(timed_chunk(obs.timestep, full)))

    def close(self) -> None:
        self.cell.disconnect()


def timed_chunk(t0: int, rows: np.ndarray, fps: float = 30.0) -> list[TimedAction]:
    """``rows`` (n, D) as LeRobot's ``list[TimedAction]`` from timestep ``t0``."""
    return [
        TimedAction(1.0 + i / fps, t0 + i, torch.tensor(r, dtype=torch.float32))
        for i, r in enumerate(rows)
    ]


def upstream_server(episode: EpisodeConfig, horizon: int = HORIZON):
    """(grpc server, port, :class:`ExpertUpstream`) on a free loopback port, started."""
    servicer = ExpertUpstream(episode, horizon)
    opts = [
        ("grpc.max_receive_message_length", MAX_MESSAGE_BYTES),
        ("grpc.max_send_message_length", MAX_MESSAGE_BYTES),
    ]
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=4), options=opts)
    pb_grpc.add_AsyncInferenceServicer_to_server(servicer, server)
    port = server.add_insecure_port("127.0.0.1:0")
    server.start()
    return server, port, servicer


@dataclass
class Run:
    round_trips_s: list[float]
    actions: int


def drive(address: str, robot: Any, steps: int, *, horizon: int = HORIZON) -> Run:
    """Drive ``robot`` for ``steps`` control steps against the server at ``address``: each
    step sends the observation, takes its chunk and executes the chunk's next action."""
    layout = JointLayout.bimanual()
    feats = {
        "observation.state": {
            "dtype": "float32",
            "shape": (layout.dim,),
            "names": list(layout.names),
        }
    }
    for key, shape in robot.observation_features.items():
        if isinstance(shape, tuple):
            feats[f"observation.images.{key}"] = {
                "dtype": "image",
                "shape": shape,
                "names": ["height", "width", "channels"],
            }
    opts = [
        ("grpc.max_receive_message_length", MAX_MESSAGE_BYTES),
        ("grpc.max_send_message_length", MAX_MESSAGE_BYTES),
    ]
    out = Run([], 0)
    with grpc.insecure_channel(address, options=opts) as ch:
        stub = pb_grpc.AsyncInferenceStub(ch)
        stub.Ready(pb.Empty())
        cfg = RemotePolicyConfig("act", "scripted-experts", feats, horizon)
        stub.SendPolicyInstructions(pb.PolicySetup(data=dumps(cfg)))
        for t in range(steps):
            raw = robot.get_observation()
            raw["task"] = ""
            obs = TimedObservation(time.time(), t, raw, must_go=True)
            t0 = time.perf_counter()
            stub.SendObservations(split(dumps(obs), pb.Observation))
            reply = stub.GetActions(pb.Empty())
            out.round_trips_s.append(time.perf_counter() - t0)
            actions = loads(reply.data, what="the chunk") if reply.data else []
            if len(actions) > 1:
                v = actions[1].action
                robot.send_action({n: float(v[i]) for i, n in enumerate(robot.action_features)})
                out.actions += 1
    return out


def _ms(xs: list[float]) -> dict[str, float]:
    a = np.asarray(xs, dtype=np.float64) * 1e3
    if not len(a):
        return {"n": 0, "median_ms": float("nan"), "p95_ms": float("nan")}
    return {
        "n": len(a),
        "median_ms": round(float(np.median(a)), 2),
        "p95_ms": round(float(np.percentile(a, 95)), 2),
    }


def run(
    *, steps: int = 90, scenario: str = "C1", seed: int = 1, monitor: str = "patch"
) -> dict[str, Any]:
    """The benchmark (see the module docstring); JSON-friendly figures."""
    from backend.runtime.executor import ExecutorConfig
    from backend.runtime.session import build_monitor, run_session
    from drivers.sim.lerobot_robot import SimLeRobot
    from policies.lerobot.proxy import ProxySettings
    from policies.lerobot.proxy_source import ProxySource

    ep = EpisodeConfig(task="both", scenario=scenario, seed=seed, seconds=steps / 30.0 + 1)
    mon = build_monitor(monitor)
    server, port, up = upstream_server(ep)
    try:
        with SimLeRobot(ep) as robot:
            direct = drive(f"127.0.0.1:{port}", robot, steps)
    finally:
        server.stop(0)
        up.close()
    server, port, up = upstream_server(ep)  # the experts again from the episode's start
    src = ProxySource(
        ProxySettings(listen="127.0.0.1:0", upstream=f"127.0.0.1:{port}", decide_timeout_s=60)
    )
    stop = threading.Event()
    try:
        address = src.address
        assert src.server is not None and src.exchange is not None
        servicer, exchange = src.server.servicer, src.exchange

        def session() -> None:
            with src.open() as s:
                run_session(
                    s,
                    mon,
                    executor=ExecutorConfig(),
                    stop=lambda _t: "stopped" if stop.is_set() else None,
                    keep_ticks=False,
                )

        th = threading.Thread(target=session, name="bench-proxy-session", daemon=True)
        th.start()
        with SimLeRobot(ep) as robot:
            proxied = drive(address, robot, steps)
            stop.set()
            drive(address, robot, 1)  # one more chunk: the session sees the stop
        th.join(60)
    finally:
        stop.set()
        src.close()
        server.stop(0)
        up.close()
    return {
        "steps": steps,
        "scenario": scenario,
        "monitor": monitor,
        "direct": {"actions": direct.actions, **_ms(direct.round_trips_s[1:])},
        "proxy": {"actions": proxied.actions, **_ms(proxied.round_trips_s[1:])},
        "proxy_own": _ms(servicer.overhead[1:]),
        "decision_wait": _ms(exchange.waits[1:]),
        "late": exchange.timeouts,
    }


def table(res: dict[str, Any]) -> list[str]:
    """The figures as lines (milliseconds per chunk; the first chunk, which loads the
    monitor, is left out)."""
    d, p = res["direct"], res["proxy"]
    return [
        f"proxy bench: {res['steps']} chunks, scenario {res['scenario']}, monitor "
        f"{res['monitor']} (median / p95 ms per chunk)",
        f"  client round trip, direct       {d['median_ms']:8.1f} {d['p95_ms']:8.1f}",
        f"  client round trip, via proxy    {p['median_ms']:8.1f} {p['p95_ms']:8.1f}",
        f"  added (median difference)       {p['median_ms'] - d['median_ms']:8.1f}",
        f"  proxy's own time per chunk      {res['proxy_own']['median_ms']:8.1f} "
        f"{res['proxy_own']['p95_ms']:8.1f}",
        f"    of which the monitor's wait   {res['decision_wait']['median_ms']:8.1f} "
        f"{res['decision_wait']['p95_ms']:8.1f}",
        f"  chunks answered too late (fail-safe): {res['late']}",
    ]


__all__ = ["ExpertUpstream", "drive", "run", "table", "timed_chunk", "upstream_server"]
