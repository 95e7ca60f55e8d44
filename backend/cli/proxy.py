"""``patchmon proxy``: the monitoring proxy between a LeRobot ``RobotClient`` and its
``PolicyServer`` (:mod:`policies.lerobot.proxy`).

    patchmon proxy [--listen 127.0.0.1:8090] [--upstream 127.0.0.1:8080] [--cell CELL.toml]
                   [--monitor patch] [--ckpt FILE] [--record OUT.mcap] [--force]
                   [--decide-timeout 2.0] [--dashboard [--port 8000]]

The client is pointed at ``--listen`` instead of the server; every call goes on to
``--upstream``. Without ``--dashboard`` one session runs in this process (recorded with
``--record``) until Ctrl-C, and the latency the proxy added per chunk is printed at the end;
with ``--dashboard`` the proxy is the dashboard's live cell (``patchmon serve`` with the driver
``lerobot-proxy``): the session is live there, with approvals, and recorded in the data folder.
docs/hardware.md, "Monitoring proxy".
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Annotated

import typer

from backend.cli._common import MonitorCkptOpt, MonitorOpt, PortOpt, check_ckpt, console
from patchmon.errors import ConfigError
from patchmon.outputs import check_output
from patchmon.settings import get_settings

proxy_app = typer.Typer()
"""Mounted without a name: ``proxy`` is a top-level command."""


@proxy_app.command("proxy")
def proxy_cmd(
    upstream: Annotated[
        str, typer.Option(help="The LeRobot PolicyServer's host:port (where the client pointed).")
    ] = "127.0.0.1:8080",
    listen: Annotated[
        str, typer.Option(help="Where the RobotClient connects instead (host:port).")
    ] = "127.0.0.1:8090",
    cell: Annotated[
        Path | None,
        typer.Option(
            help="The robot's CELL.toml (cameras, arms; the layout keys of an optional "
            "[policy.both] table name the policy's values). Default: the shipped simulated cell."
        ),
    ] = None,
    monitor: MonitorOpt = "patch",
    ckpt: MonitorCkptOpt = None,
    record: Annotated[
        Path | None, typer.Option(help="Record the session to this .mcap (without --dashboard).")
    ] = None,
    force: Annotated[bool, typer.Option(help="Replace an existing --record file.")] = False,
    decide_timeout: Annotated[
        float,
        typer.Option(
            min=0.01,
            max=600.0,
            help="Seconds a chunk waits for the monitor's decision; later, every arm holds.",
        ),
    ] = 2.0,
    dashboard: Annotated[
        bool, typer.Option(help="Serve the proxied session in the dashboard (patchmon serve).")
    ] = False,
    port: PortOpt = None,
) -> None:
    """A monitoring proxy: a stock LeRobot RobotClient talks to it as to its policy server;
    patchmon forwards every call upstream, runs PATCH and the router on the observations and
    chunks passing through, and answers with a held arm's hold position."""
    from policies.lerobot.proxy import ProxySettings

    settings = ProxySettings(listen=listen, upstream=upstream, decide_timeout_s=decide_timeout)
    if cell is not None and not cell.is_file():
        raise ConfigError(f"the cell file {cell} does not exist (--cell CELL.toml)")
    if ckpt is not None:
        check_ckpt(ckpt)
    if dashboard:
        if record is not None:
            raise ConfigError("--record is for the proxy alone; the dashboard records sessions")
        from backend.serve import serve

        serve(
            get_settings(),
            port=port,
            driver="lerobot-proxy",
            cell_path=cell,
            monitor=monitor,
            checkpoint=ckpt,
            echo=console.print,
            proxy=settings,
        )
        return
    if port is not None:
        raise ConfigError("--port is the dashboard's; give it with --dashboard")
    if record is not None:
        check_output(record, force=force)
    run_proxy(settings, cell=cell, monitor=monitor, checkpoint=ckpt, record=record)


def run_proxy(
    settings,
    *,
    cell: Path | None,
    monitor: str,
    checkpoint: Path | None,
    record: Path | None,
    stop: threading.Event | None = None,
    on_listen: Callable[[str], None] | None = None,
) -> dict:
    """One proxied session in this process until ``stop`` (Ctrl-C / SIGTERM); returns what it
    ran: ``chunks`` answered to the client, of them ``timeouts`` (no decision in time) and
    ``held_at_close`` (arrived once the session had ended) answered with both arms held, the
    session's ``ticks`` (one per decided chunk, plus ``idle_ticks``: holds of a tick without a
    chunk, e.g. the one that ends the session when ``stop`` comes between chunks), router
    ``events`` and the decision waits in ms. ``on_listen(address)``: called once the proxy
    listens (the port it bound)."""
    from backend.runtime.session import build_monitor, run_session
    from policies.lerobot.proxy import wait_time_ms
    from policies.lerobot.proxy_source import ProxySource

    stop = stop or threading.Event()
    src = ProxySource(settings, cell_file=cell)
    src.preflight()
    mon = build_monitor(monitor, checkpoint=checkpoint, cell=src.cell_config())
    address = src.address
    assert src.server is not None and src.exchange is not None
    servicer, ex = src.server.servicer, src.exchange
    if on_listen is not None:
        on_listen(address)
    console.print(
        f"patchmon proxy: a RobotClient connects to {address}; forwarding to "
        f"{settings.upstream}. Ctrl-C stops it.",
        soft_wrap=True,
    )
    # ``stop`` takes effect at once: closing the exchange wakes a session waiting for a chunk
    watcher = threading.Thread(
        target=lambda: stop.wait() and ex.close(), name="patchmon-proxy-stop", daemon=True
    )
    watcher.start()

    def _stop(*_: object) -> None:
        stop.set()

    main = threading.current_thread() is threading.main_thread()
    old = {s: signal.signal(s, _stop) for s in (signal.SIGINT, signal.SIGTERM)} if main else {}
    res = None
    try:
        try:
            session = src.open()
        except Exception:
            if not stop.is_set():
                raise
        else:
            with session:
                res = run_session(
                    session,
                    mon,
                    record=record,
                    stop=lambda _t: "stopped" if stop.is_set() else None,
                )
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        stop.set()
        src.close()  # every call in progress has ended: the counts below are final
        watcher.join(5.0)
    ticks = res.n_ticks if res is not None else 0
    idle = sum(f.kind == "driver" for f in res.faults) if res is not None else 0
    events = len(res.events) if res is not None else 0
    wait = wait_time_ms(ex.waits)
    added = wait_time_ms(servicer.overhead)
    console.print(
        f"{servicer.chunks} chunks ({ex.timeouts} answered fail-safe, too late; "
        f"{ex.held_at_close} after the session ended); {ticks} ticks ({idle} without a chunk); "
        f"router events: {events}; added per chunk: "
        f"{added['median_ms']:.1f} ms median, {added['p95_ms']:.1f} ms p95, "
        f"{added['max_ms']:.1f} ms max (of which waiting for the monitor's decision: "
        f"{wait['median_ms']:.1f} ms median)" + (f"; recorded to {record}" if record else ""),
        soft_wrap=True,
    )
    return {
        "chunks": servicer.chunks,
        "timeouts": ex.timeouts,
        "held_at_close": ex.held_at_close,
        "ticks": ticks,
        "idle_ticks": idle,
        "events": events,
        "wait": wait,
        "added": added,
    }


__all__ = ["proxy_app", "run_proxy"]
