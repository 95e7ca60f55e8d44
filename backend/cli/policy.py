"""``patchmon policy ...``: remote policies from the shell.

    patchmon policy serve [--host 127.0.0.1] [--port 8080] [--latency S] [--policy learned]

``serve`` answers LeRobot's async-inference protocol (``transport.AsyncInference`` over gRPC)
with the simulated cell's scripted policies, so a :class:`~policies.lerobot.RemotePolicy` (or
the dashboard's remote-policy cell) can be tried without a GPU or LeRobot: point a client at
``host:port`` with ``policy_type = "patchmon_sim"`` and ``pretrained_name_or_path =
"patchmon-sim:<scenario>?seed=<N>&arm=<left|right>"`` (docs/hardware.md). It listens on the
loopback address unless told otherwise — the protocol carries pickles and has no
authentication, so never expose it to a network you do not trust. Ctrl-C stops it.

Errors are :class:`~patchmon.errors.PatchmonError` s that ``backend.cli.main`` prints as one
``error:`` line (exit code 2). The server and the simulator are imported when the command
runs, so ``patchmon --help`` stays fast.
"""

from __future__ import annotations

import logging
import signal
import threading
from typing import Annotated

import typer

from backend.cli._common import MAX_THREADS, CheckpointsOpt
from patchmon.errors import ConfigError
from patchmon.settings import default_threads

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
            help="scripted | learned (serves both kinds; a client asks for one with &policy= "
            "in its URI).",
        ),
    ] = "scripted",
    checkpoints: CheckpointsOpt = None,
    threads: Annotated[
        int,
        typer.Option(
            "--threads",
            min=0,
            max=MAX_THREADS,
            help="--policy learned: torch threads (0: PATCHMON_THREADS).",
        ),
    ] = 0,
) -> None:
    """Serve the simulated cell's policies (scripted, and with --policy learned the ACT-style
    ones too) over LeRobot's async-inference protocol."""
    if not 0 <= port <= 65535:
        raise ConfigError(f"--port must be 0…65535, got {port}")
    from backend.runtime.policy_kinds import policy_factory
    from policies.lerobot.sim_server import serve  # the simulator loads only for this command

    threads = threads or default_threads()
    factory = policy_factory(policy, checkpoints=checkpoints, threads=threads)
    server, bound, servicer = serve(host, port, latency_s=latency, policies=factory)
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
