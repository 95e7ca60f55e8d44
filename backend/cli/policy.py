"""``patchmon policy ...``: remote policies from the shell.

    patchmon policy serve [--host 127.0.0.1] [--port 8080] [--latency S] [--policy learned]
                          [--checkpoints DIR] [--threads N]

``serve`` answers LeRobot's async-inference protocol (``transport.AsyncInference`` over gRPC)
with the simulated cell's policies (:mod:`policies.lerobot.sim_server`), in two modes:

- standard: an unchanged LeRobot ``RobotClient`` with ``policy_type = "act"`` and
  ``pretrained_name_or_path = "patchmon-act:cup_rack"`` (one arm), ``"patchmon-act:bimanual"``
  (both arms, ``bi_*`` names) or a checkpoint file / folder runs patchmon's ACT-style policies;
- history replay: patchmon's :class:`~policies.lerobot.RemotePolicy` with ``policy_type =
  "patchmon_sim"`` and ``"patchmon-sim:<scenario>?seed=<N>&arm=<left|right>"``.

See docs/hardware.md. It listens on the loopback address unless told otherwise — the protocol
carries pickles and has no authentication, so never expose it to a network you do not trust.
Ctrl-C stops it.

Errors are :class:`~patchmon.errors.PatchmonError` s that ``backend.cli.main`` prints as one
``error:`` line (exit code 2). The server and the simulator are imported when the command
runs, so ``patchmon --help`` stays fast.
"""

from __future__ import annotations

import logging
import signal
import threading
from functools import lru_cache
from pathlib import Path
from typing import Annotated

import typer

from backend.cli._common import MAX_THREADS
from patchmon.errors import ConfigError
from patchmon.settings import default_threads

CheckpointsOpt = Annotated[
    Path | None,
    typer.Option(
        "--checkpoints",
        help="Folder of act_<task>.pt for 'patchmon-act:<task>' requests and --policy learned "
        "(default: the shipped ones).",
    ),
]

policy_app = typer.Typer(
    no_args_is_help=True, help="Remote policies (LeRobot async inference over gRPC)."
)
log = logging.getLogger(__name__)


@policy_app.callback()
def _group() -> None:
    """Remote policies (LeRobot async inference over gRPC)."""


@policy_app.command("serve")
def serve_cmd(
    host: Annotated[
        str, typer.Option("--host", help="Address to listen on (loopback by default).")
    ] = "127.0.0.1",
    port: Annotated[
        int, typer.Option("--port", help="TCP port, 0…65535 (0: any free port).")
    ] = 8080,
    latency: Annotated[
        float,
        typer.Option(
            "--latency",
            min=0.0,
            max=60.0,
            help="Answer each chunk no sooner than this (s; a stand-in for inference time).",
        ),
    ] = 0.0,
    policy: Annotated[
        str,
        typer.Option(
            "--policy",
            help="History replay: scripted | learned (learned serves both kinds; a client asks "
            "for one with &policy= in its patchmon-sim URI).",
        ),
    ] = "scripted",
    checkpoints: CheckpointsOpt = None,
    threads: Annotated[
        int,
        typer.Option(
            "--threads",
            min=0,
            max=MAX_THREADS,
            help="Torch threads of the learned policies (0: PATCHMON_THREADS).",
        ),
    ] = 0,
) -> None:
    """Serve the simulated cell's policies over LeRobot's async-inference protocol.

    Standard mode (an unchanged LeRobot RobotClient): policy_type "act";
    pretrained_name_or_path "patchmon-act:<task>" (one arm: 7 values
    joint_1.pos … gripper.pos, cameras top, wrist),
    "patchmon-act:bimanual[?left=cup_rack&right=towel]" (14 values left_… /
    right_…, cameras top, wrist_left, wrist_right), or a checkpoint file or
    folder on this machine.

    History replay (patchmon's RemotePolicy): policy_type "patchmon_sim";
    "patchmon-sim:<scenario>?seed=<N>&arm=<left|right>" (the scripted
    experts; with --policy learned the ACT-style ones too).
    """
    if not 0 <= port <= 65535:
        raise ConfigError(f"--port must be 0…65535, got {port}")
    if checkpoints is not None and not checkpoints.is_dir():
        raise ConfigError(f"--checkpoints {checkpoints} is not a folder (of act_<task>.pt files)")
    import torch

    from backend.runtime.policy_kinds import policy_factory
    from monitor.encoders import make_encoder
    from policies.lerobot.sim_server import ActPolicies, serve  # the simulator loads only here

    threads = threads or default_threads()
    torch.set_num_threads(threads)
    factory = policy_factory(
        policy, checkpoints=checkpoints if policy == "learned" else None, threads=threads
    )
    act = ActPolicies(lru_cache(maxsize=None)(make_encoder), folder=checkpoints)
    server, bound, servicer = serve(host, port, latency_s=latency, policies=factory, act=act)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    typer.echo(f"patchmon policy server listening on {host}:{bound} (Ctrl-C stops it)", err=True)
    try:
        stop.wait()
    finally:
        server.stop(1.0).wait()
        servicer.close()
        typer.echo("policy server stopped", err=True)


__all__ = ["policy_app"]
