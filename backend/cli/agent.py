"""``patchmon agent``: one cell on its robot PC, linked to a dashboard
(:mod:`backend.runtime.agent`; docs/deploy.md, "The cell agent")."""

from __future__ import annotations

import logging
import os
import signal
import stat
import threading
from pathlib import Path
from typing import Annotated

import typer

from backend.cli._common import (
    MAX_EPISODES,
    SETTINGS,
    CheckpointsOpt,
    MonitorCkptOpt,
    MonitorOpt,
    PolicyOpt,
    ThreadsOpt,
    acting_policies,
    check_ckpt,
    console,
    err,
    one_of,
    open_recording,
    set_threads,
)
from patchmon.errors import ConfigError

log = logging.getLogger(__name__)

TOKEN_ENV = "PATCHMON_AGENT_TOKEN"
FLUSH_S = 10.0
"""How long the agent, before it exits, waits for its dashboard to have every row."""

agent_app = typer.Typer()
"""Mounted without a name: ``agent`` is a top-level command."""


def read_token(token_file: Path | None, env: dict[str, str] | None = None) -> str:
    """The cell's token from ``token_file`` (a warning when group or others may read it) or
    the environment's ``PATCHMON_AGENT_TOKEN``; a ConfigError naming what is missing."""
    env = os.environ if env is None else env
    if token_file is not None:
        path = Path(token_file)
        try:
            mode = path.stat().st_mode
            text = path.read_text(encoding="utf-8")
        except FileNotFoundError:
            raise ConfigError(f"--token-file {path} does not exist") from None
        except (PermissionError, IsADirectoryError, UnicodeDecodeError) as exc:
            raise ConfigError(f"--token-file {path} cannot be read: {exc}") from None
        token = text.strip()
        if not token:
            raise ConfigError(f"--token-file {path} is empty")
        if mode & (stat.S_IRWXG | stat.S_IRWXO):
            err.print(
                f"[yellow]warning:[/] the token file {path} may be read by its group or others "
                f"(mode {stat.S_IMODE(mode):03o}); chmod 600 {path}",
                highlight=False,
                soft_wrap=True,
            )
        return token
    token = (env.get(TOKEN_ENV) or "").strip()
    if not token:
        raise ConfigError(
            f"no token: give --token-file FILE or set {TOKEN_ENV} (an admin issues one with "
            "`patchmon admin cell add NAME` on the dashboard)"
        )
    return token


def _terminated(signum, frame) -> None:
    raise KeyboardInterrupt


@agent_app.command("agent")
def agent_cmd(
    dashboard: Annotated[
        str,
        typer.Option(
            help="The dashboard's base URL, e.g. https://dashboard.lab (https verifies its "
            "certificate; --ca-cert for a private CA)."
        ),
    ],
    name: Annotated[
        str,
        typer.Option(
            help="This cell's name on the dashboard (lowercase letters, digits, - and _; the "
            "name its token was issued for)."
        ),
    ],
    token_file: Annotated[
        Path | None,
        typer.Option(
            "--token-file",
            help="A file holding the cell's token (mode 600; `patchmon admin cell add NAME` "
            "prints it). Without it: the environment's PATCHMON_AGENT_TOKEN. Never on the "
            "command line.",
        ),
    ] = None,
    ca_cert: Annotated[
        Path | None,
        typer.Option(
            "--ca-cert", help="A PEM bundle of the CA that signed the dashboard's certificate."
        ),
    ] = None,
    driver: Annotated[
        str,
        typer.Option(
            help="sim (the simulated cell), replay (recordings played back) or piper (a real "
            "rig of two Pipers over CAN: --cell; docs/hardware.md)."
        ),
    ] = "sim",
    cell: Annotated[
        Path | None,
        typer.Option("--cell", help="--driver piper: the rig's CELL.toml (default: the shipped)."),
    ] = None,
    recording: Annotated[
        Path | None,
        typer.Option(help="--driver replay: an .mcap recording or a folder of them."),
    ] = None,
    data_dir: Annotated[
        Path | None,
        typer.Option(
            "--data-dir",
            help="The agent's own store (patchmon.db), recordings (sessions/) and "
            "agent_status.json (default PATCHMON_DATA_DIR).",
        ),
    ] = None,
    monitor: MonitorOpt = "patch",
    ckpt: MonitorCkptOpt = None,
    policy: PolicyOpt = "scripted",
    checkpoints: CheckpointsOpt = None,
    threads: ThreadsOpt = SETTINGS.threads,
    max_episodes: Annotated[
        int | None,
        typer.Option(
            min=1, max=MAX_EPISODES, help="Stop after this many sessions (default: until stopped)."
        ),
    ] = None,
    sync_hz: Annotated[
        float, typer.Option(min=0.01, max=50.0, help="Syncs with the dashboard a second, at most.")
    ] = 2.0,
    view_hz: Annotated[
        float,
        typer.Option(min=0.0, max=30.0, help="View frames (top camera, JPEG) a second (0: none)."),
    ] = 1.0,
    timeout: Annotated[
        float, typer.Option(min=0.1, max=600.0, help="Seconds a sync may take before it fails.")
    ] = 5.0,
    backoff_max: Annotated[
        float,
        typer.Option(min=0.5, max=3600.0, help="The longest wait between reconnect attempts (s)."),
    ] = 30.0,
) -> None:
    """Run this robot PC's cell (executor, monitor, router, recording, its own store) and link
    it to a dashboard: status, events, sessions and a view go up, operators' decisions come
    down. Every safety decision stays here: with the dashboard unreachable, sessions go on
    recording and an arm that needs a human stays held until an operator approves it.
    Ctrl-C or SIGTERM ends the running session as stopped."""
    from backend.runtime.agent import AgentConfig, check_dashboard_url
    from patchmon.settings import load_settings

    dashboard = check_dashboard_url(dashboard)
    driver = one_of("--driver", driver, ("sim", "replay", "piper"))
    verify: bool | str = True
    if ca_cert is not None:
        if not dashboard.startswith("https://"):
            raise ConfigError("--ca-cert is for an https dashboard URL")
        if not ca_cert.is_file():
            raise ConfigError(f"--ca-cert {ca_cert} does not exist")
        verify = str(ca_cert)
    config = AgentConfig(
        dashboard=dashboard,
        token=read_token(token_file),
        name=name,
        sync_hz=sync_hz,
        view_hz=view_hz,
        timeout_s=timeout,
        backoff_max_s=backoff_max,
        verify=verify,
    )
    if ckpt is not None:
        check_ckpt(ckpt)
    recordings: tuple[Path, ...] = ()
    if recording is not None:
        if driver != "replay":
            raise ConfigError("--recording is for --driver replay")
        if recording.is_dir():
            recordings = tuple(sorted(recording.glob("*.mcap")))
            if not recordings:
                raise ConfigError(f"{recording} holds no .mcap recording")
        else:
            recordings = (open_recording(recording).path,)
    elif driver == "replay":
        raise ConfigError("--driver replay needs --recording FILE.mcap (or a folder of them)")
    if policy != "scripted" and driver != "sim":
        raise ConfigError("--policy is for --driver sim")
    set_threads(threads)
    factory = acting_policies(policy, checkpoints, threads)
    data = Path(data_dir) if data_dir is not None else Path(SETTINGS.data_dir)
    settings = load_settings(data_dir=data, database_url=f"sqlite:///{data / 'patchmon.db'}")
    run_agent(
        settings,
        config,
        driver=driver,
        cell_path=cell,
        monitor=monitor,
        checkpoint=ckpt,
        recordings=recordings,
        policy=policy,
        policies=factory,
        max_episodes=max_episodes,
    )


def run_agent(settings, config, *, max_episodes: int | None = None, **cell) -> None:
    """Build the cell as ``serve`` does (:func:`backend.serve.make_live_config`,
    :func:`backend.serve.open_store`), start it and its link, and run until the sessions are
    done (``max_episodes``) or Ctrl-C / SIGTERM; then end the session as stopped, give the
    dashboard FLUSH_S to take the last rows, and close. An operator's stop (from the dashboard)
    leaves the agent running and linked, so a start resumes the cell."""
    from backend.data.recordings import RecordingUploader
    from backend.runtime.agent import Agent
    from backend.runtime.live import LiveService
    from backend.serve import make_live_config, open_store

    signal.signal(signal.SIGTERM, _terminated)
    cfg = make_live_config(**cell)
    cfg.max_episodes = max_episodes
    store, retention = open_store(settings)
    live = None
    agent = None
    try:
        uploads = RecordingUploader.from_settings(store, settings)  # None: recordings_url unset
        live = LiveService(store, settings.data_dir, cfg, retention=retention, recordings=uploads)
        agent = Agent(live, store, config)
        agent.start()
        live.start()
        console.print(
            f"patchmon agent: cell [bold]{config.name}[/] ({cfg.driver}) -> {config.dashboard}  "
            f"(data in {Path(settings.data_dir).absolute()}; status in {agent.status_path})",
            highlight=False,
        )
        console.print("Ctrl-C stops it.")
        done = threading.Event()
        while not done.wait(0.5):
            # an operator's stop leaves the cell stopped and linked (a start resumes it); only
            # the last of --max-episodes ends the agent
            ended = max_episodes is not None and not live.running
            if ended and live.status()["episodes"] >= max_episodes:
                break
        console.print("the sessions are done; uploading what the dashboard lacks")
    except KeyboardInterrupt:
        console.print("stopping: the running session ends as stopped")
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_IGN)  # a second TERM does not cut the close
        try:
            if live is not None:
                live.stop()
            if agent is not None:
                if not agent.flush(FLUSH_S):
                    err.print(
                        "[yellow]warning:[/] the dashboard does not have every row yet; the "
                        "next start uploads them",
                        highlight=False,
                        soft_wrap=True,
                    )
                agent.close()
        finally:
            store.close()
