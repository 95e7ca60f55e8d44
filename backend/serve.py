"""``patchmon serve``: the dashboard in one process.

The FastAPI app under uvicorn (REST API, pages, the authenticated ``/view/`` proxy), the live
service's executor loop in its own thread, and the viser live view bound to loopback (reached
only through ``/view/``). Everything lives under the settings' ``data_dir``.
"""

from __future__ import annotations

import faulthandler
import ipaddress
import logging
import signal
import socket
import sys
import threading
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from patchmon.errors import ConfigError
from patchmon.settings import Settings

log = logging.getLogger(__name__)

JOB_POLL_S = 2.0
"""How often the server starts queued monitor jobs and reaps ended ones (the job routes
also do, on every read)."""

DRIVERS = ("sim", "replay", "piper", "lerobot-proxy")
"""Cells ``serve`` drives: the simulated cell, recordings played back, a real rig of two
Pipers (``--driver piper --cell CELL.toml``, docs/hardware.md), or the LeRobot client passing
through the monitoring proxy (``patchmon proxy --dashboard``)."""
NO_CELL = "none"
"""``--driver none``: a dashboard of cell agents only (no local cell, no live view)."""


@dataclass
class Server:
    """What :func:`build_server` assembled; :meth:`close` stops it all."""

    app: Any
    store: Any
    live: Any
    view: Any
    admin_password: str | None
    settings: Settings
    jobs: Any = None
    fleet: Any = None
    _poller: Any = None

    def poll_jobs(self, every_s: float = JOB_POLL_S) -> None:
        """Start the thread that starts queued jobs and reaps ended ones every ``every_s``."""
        if self.jobs is None or self._poller is not None:
            return
        stop = threading.Event()

        def loop() -> None:
            while not stop.wait(every_s):
                try:
                    self.jobs.poll()
                except Exception:  # the next round tries again; the routes poll too
                    log.exception("polling the monitor jobs failed")

        thread = threading.Thread(target=loop, name="patchmon-jobs", daemon=True)
        self._poller = (stop, thread)
        thread.start()

    def close(self) -> None:
        try:
            if self._poller is not None:
                stop, thread = self._poller
                stop.set()
                thread.join(timeout=5)
            if self.jobs is not None:  # a running job goes on in its own process
                self.jobs.close()
            if self.live is not None:
                closer = getattr(self.live.source, "close", None)
                if closer is not None:  # a source with a server of its own (the proxy)
                    self.live.stop(timeout=0)  # asks the loop to end after this tick ...
                    closer()  # ... and wakes it if it waits for its client
                self.live.stop()
        finally:
            try:
                if self.view is not None:
                    self.view.stop()
            finally:
                self.store.close()


def forwarded_allow_ips(proxy_headers: bool, allow_ips: str | None) -> str | None:
    """The addresses whose ``X-Forwarded-For`` / ``X-Forwarded-Proto`` uvicorn trusts: None
    without ``proxy_headers`` (the peer's own address counts, whatever it sends), else
    ``allow_ips`` (comma-separated addresses or networks, ``*`` for any; default
    ``127.0.0.1``, a proxy on this machine). A malformed entry is a ConfigError naming it."""
    if not proxy_headers:
        if allow_ips:
            raise ConfigError(
                "--forwarded-allow-ips names the proxy to trust; it needs --proxy-headers"
            )
        return None
    entries = [e.strip() for e in (allow_ips or "127.0.0.1").split(",") if e.strip()]
    if not entries:
        raise ConfigError("--forwarded-allow-ips is empty; name the proxy's address (or '*')")
    for entry in entries:
        if entry == "*":
            continue
        try:
            ipaddress.ip_network(entry, strict=False)
        except ValueError:
            raise ConfigError(
                f"--forwarded-allow-ips: {entry!r} is not an IP address or network "
                "(e.g. 127.0.0.1,10.0.0.0/8, or '*')"
            ) from None
    return ",".join(entries)


def uvicorn_config(
    app: Any,
    *,
    host: str,
    port: int,
    proxy_headers: bool = False,
    allow_ips: str | None = None,
) -> Any:
    """uvicorn's configuration of the dashboard: forwarded headers trusted only with
    ``proxy_headers`` and only from ``allow_ips`` (:func:`forwarded_allow_ips`; uvicorn's own
    default would trust them from 127.0.0.1, so a local process could pick the client address
    the login throttle counts)."""
    import uvicorn

    trusted = forwarded_allow_ips(proxy_headers, allow_ips)
    return uvicorn.Config(
        app,
        host=host,
        port=port,
        log_level="warning",
        proxy_headers=trusted is not None,
        forwarded_allow_ips=trusted,
    )


def transport_warnings(host: str, port: int, trusted: str | None) -> list[str]:
    """What ``serve`` says at start about how browsers reach it: plain HTTP on a non-loopback
    address (the Secure login cookie would not come back), and which proxy it trusts."""
    from backend.api.auth import is_loopback

    out = []
    if trusted is not None:
        out.append(f"trusting X-Forwarded-For / X-Forwarded-Proto from {trusted} only")
        if "*" in trusted.split(","):
            out.append(
                "warning: --forwarded-allow-ips '*' trusts forwarded headers from any client: "
                "anyone can choose the address the login throttle counts; name the proxy"
            )
    elif not is_loopback(host):
        out.append(
            f"warning: serving plain HTTP on {host}:{port}, reachable from the network. The "
            "login cookie is Secure off loopback, so browsers send it back only over HTTPS: "
            f"a login at http://{host}:{port}/ will not hold, and passwords would cross the "
            "network in clear. Put a TLS proxy in front (serve on 127.0.0.1 with "
            "--proxy-headers; docs/dashboard.md, Security)."
        )
    return out


def _port_free(host: str, port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def live_source(
    driver: str = "sim",
    *,
    cell_path: Path | None = None,
    recordings: tuple[Path, ...] = (),
    policy: str = "scripted",
    policies: Any = None,
    proxy: Any = None,
):
    """The session source ``serve`` drives, from its options (each checked with one clear
    message): the simulated cell, recordings played back, a rig's cell file and its remote
    policies, or the monitoring proxy (``proxy``: its
    :class:`~policies.lerobot.proxy.ProxySettings`)."""
    from drivers.session import make_source

    if driver not in DRIVERS:
        raise ConfigError(f"driver {driver!r} cannot be served; choose one of {DRIVERS}")
    if driver == "lerobot-proxy":
        from policies.lerobot.proxy import ProxySettings
        from policies.lerobot.proxy_source import KIND

        return make_source(KIND, settings=proxy or ProxySettings(), cell_file=cell_path)
    if cell_path is not None and driver not in ("piper", "lerobot-proxy"):
        raise ConfigError(
            "--cell is for a real rig (--driver piper); the simulated cell uses its shipped "
            "cell file and replay the cell inside each recording"
        )
    if driver == "piper":
        from patchmon.cell import DEFAULT_CELL
        from policies.lerobot.config import RigPolicies

        path = Path(cell_path) if cell_path is not None else DEFAULT_CELL
        if not path.is_file():
            raise ConfigError(f"the rig's cell file {path} does not exist (--cell CELL.toml)")
        return make_source("piper", cell_file=path, policies=RigPolicies(path))
    if driver == "replay":
        return make_source("replay", recordings=tuple(recordings))
    from backend.runtime.live import default_source

    src = default_source()
    if policy != "scripted" or policies is not None:
        src = make_source("sim", episode=replace(src.episode, policy=policy), policies=policies)
    return src


def preflight_monitor(monitor: str, checkpoint: Path | None) -> None:
    """Load the monitor the cell will run through its real loader, so an unknown monitor or a
    missing, damaged or wrong-kind checkpoint is one clear error before anything is created or
    bound (not when the first session starts)."""
    from backend.runtime.session import build_monitor

    build_monitor(monitor, checkpoint=checkpoint)


def make_live_config(
    *,
    driver: str = "sim",
    cell_path: Path | None = None,
    monitor: str = "patch",
    checkpoint: Path | None = None,
    recordings: tuple[Path, ...] = (),
    policy: str = "scripted",
    policies: Any = None,
    proxy: Any = None,
) -> Any:
    """The live cell's :class:`~backend.runtime.live.LiveConfig` from ``serve``'s options (the
    dashboard's and ``patchmon agent``'s one path): the source (:func:`live_source`), checked
    (a rig: its cell file and CAN interfaces) and the monitor loaded once, before anything is
    created or moves."""
    from backend.runtime.live import LiveConfig

    source = live_source(
        driver,
        cell_path=cell_path,
        recordings=recordings,
        policy=policy,
        policies=policies,
        proxy=proxy,
    )
    source.preflight()
    preflight_monitor(monitor, checkpoint)
    return LiveConfig(source=source, monitor=monitor, checkpoint=checkpoint)


def open_store(settings: Settings) -> tuple[Any, Any]:
    """The data dir's store, migrated, with a dead process's sessions closed (their recordings
    recovered) before retention looks — it never prunes a session that still counts as running
    — and retention run once; ``(store, retention)`` (``serve``'s and ``patchmon agent``'s)."""
    from backend.data.migrate import upgrade
    from backend.data.retention import Retention, StorageLimits
    from backend.data.store import Store

    data = Path(settings.data_dir)
    data.mkdir(parents=True, exist_ok=True)
    upgrade(settings.database_url)
    store = Store(settings.database_url)
    abandoned = store.mark_abandoned()
    if abandoned:
        log.warning("%d session(s) of a dead process marked ended_abnormally", abandoned)
    retention = Retention(
        store, data, StorageLimits.from_settings(settings), recordings_url=settings.recordings_url
    )
    retention.run(why="startup")
    return store, retention


def build_server(
    settings: Settings,
    *,
    driver: str = "sim",
    cell_path: Path | None = None,
    monitor: str = "patch",
    checkpoint: Path | None = None,
    view: bool = True,
    live_config: Any = None,
    recordings: tuple[Path, ...] = (),
    policy: str = "scripted",
    policies: Any = None,
    proxy: Any = None,
) -> Server:
    """Migrate the database, create the first admin if there is none, and build the app, the
    live service, the view and the fleet of cell agents (nothing runs yet: :func:`serve`
    starts them). ``driver`` :data:`NO_CELL`: no live service and no view, agents only."""
    from backend.api.app import create_app
    from backend.api.auth import user_from_connection
    from backend.data.recordings import RecordingUploader
    from backend.runtime.fleet import Fleet
    from backend.runtime.jobs import JobRunner
    from backend.runtime.live import LiveService

    no_cell = driver == NO_CELL and live_config is None
    cfg = live_config
    if cfg is None and not no_cell:
        cfg = make_live_config(
            driver=driver,
            cell_path=cell_path,
            monitor=monitor,
            checkpoint=checkpoint,
            recordings=recordings,
            policy=policy,
            policies=policies,
            proxy=proxy,
        )
    data = Path(settings.data_dir)
    url = settings.database_url
    store, retention = open_store(settings)
    password = store.ensure_admin()
    jobs = JobRunner(store, data, db_url=url)
    jobs.recover()  # a running job whose process is gone: failed (an admin resumes it)
    uploads = RecordingUploader.from_settings(store, settings)  # None: recordings_url unset
    live = (
        None if no_cell else LiveService(store, data, cfg, retention=retention, recordings=uploads)
    )
    fleet = Fleet(store)
    lv = None
    proxy = None
    if view and live is not None:
        from backend.api.view_proxy import make_view_router
        from frontend.view import LiveView

        port = int(settings.viser_port)
        if not _port_free("127.0.0.1", port):
            jobs.close()
            store.close()
            raise ConfigError(
                f"the live view's port {port} on 127.0.0.1 is in use; set PATCHMON_VISER_PORT "
                "to a free port"
            )
        view_cell = cfg.source.cell_config()
        lv = LiveView(view_cell, host="127.0.0.1", port=port)
        live.subscribe(lv.update)

        async def authorize(conn) -> bool:
            return await user_from_connection(conn) is not None

        proxy = make_view_router(port, authorize, upstream_headers=lv.upstream_headers)
    app = create_app(
        settings=settings, store=store, live=live, jobs=jobs, fleet=fleet, view_proxy=proxy
    )
    return Server(app, store, live, lv, password, settings, jobs, fleet)


def _terminated(signum: int, frame: Any) -> None:
    raise SystemExit(0)


def _register_stack_dump() -> None:
    """`kill -USR1 <pid>` writes every thread's Python stack to stderr (a hung server's story).
    faulthandler needs a file descriptor: where stderr has none (an in-process runner that
    captures it), the process's original stderr is used, or there is no dump."""
    for stream in (sys.stderr, sys.__stderr__):
        try:
            faulthandler.register(signal.SIGUSR1, file=stream, all_threads=True)
            return
        except (AttributeError, OSError, ValueError, RuntimeError):  # no usable fileno()
            continue
    log.debug("no file descriptor for the SIGUSR1 stack dump")


def serve(
    settings: Settings,
    *,
    host: str | None = None,
    port: int | None = None,
    driver: str = "sim",
    cell_path: Path | None = None,
    monitor: str = "patch",
    checkpoint: Path | None = None,
    autostart: bool = True,
    recordings: tuple[Path, ...] = (),
    echo=print,
    policy: str = "scripted",
    policies: Any = None,
    proxy_headers: bool = False,
    allow_ips: str | None = None,
    proxy: Any = None,
) -> None:
    """Run the dashboard until Ctrl-C or ``SIGTERM`` (a service manager's stop): both end the
    running session cleanly (``ended``, its recording finished) before the process exits.
    ``proxy_headers``/``allow_ips``: trust a proxy's forwarded headers (:func:`uvicorn_config`)."""
    import uvicorn

    # uvicorn handles SIGTERM while it serves, then raises it again once it has shut down; with
    # the default handler that would end the process before the session and recording close
    signal.signal(signal.SIGTERM, _terminated)
    _register_stack_dump()

    host = host or settings.host
    port = int(port or settings.port)
    trusted = forwarded_allow_ips(proxy_headers, allow_ips)
    if not _port_free(host, port):
        raise ConfigError(f"port {port} on {host} is in use; pass --port or set PATCHMON_PORT")
    settings = settings.model_copy(update={"host": host, "port": port})  # the app's bind address
    srv = build_server(
        settings,
        driver=driver,
        cell_path=cell_path,
        monitor=monitor,
        checkpoint=checkpoint,
        recordings=recordings,
        policy=policy,
        policies=policies,
        proxy=proxy,
    )
    try:
        if srv.view is not None:
            srv.view.start()
        srv.poll_jobs()
        url = f"http://{host}:{port}/"
        echo(f"patchmon dashboard: {url}  (data in {Path(settings.data_dir).absolute()})")
        if srv.admin_password:
            echo(
                "first start: created the account 'admin' with password "
                f"{srv.admin_password}  (shown once; add operators with `patchmon users add NAME`)"
            )
        else:
            echo("log in with your patchmon account (`patchmon users add NAME` creates one)")
        for line in transport_warnings(host, port, trusted):
            echo(line)
        if srv.live is None:
            echo("no local cell (--driver none): cell agents only (`patchmon admin cell add`)")
        elif autostart:
            srv.live.start()
        echo("Ctrl-C stops it.")
        config = uvicorn_config(
            srv.app, host=host, port=port, proxy_headers=proxy_headers, allow_ips=allow_ips
        )
        uvicorn.Server(config).run()
    finally:
        srv.close()


__all__ = [
    "DRIVERS",
    "NO_CELL",
    "Server",
    "build_server",
    "forwarded_allow_ips",
    "live_source",
    "make_live_config",
    "open_store",
    "preflight_monitor",
    "serve",
    "transport_warnings",
    "uvicorn_config",
]
