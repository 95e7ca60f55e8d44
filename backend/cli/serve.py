"""``patchmon serve`` and ``patchmon demo``: the operator dashboard (``backend.serve``), and the
demo on the simulated cell — the dashboard, or with ``--headless`` one recorded, summarised and
scored episode."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from backend.cli._common import (
    SETTINGS,
    CheckpointsOpt,
    MonitorCkptOpt,
    MonitorOpt,
    PolicyOpt,
    PortOpt,
    SecondsOpt,
    SeedOpt,
    ThreadsOpt,
    acting_policies,
    check_ckpt,
    console,
    one_of,
    open_recording,
    set_threads,
)
from backend.cli.recording import recording_info
from backend.cli.replay import replay_cmd
from backend.cli.sim import Episode, sim_record
from patchmon.errors import ConfigError
from patchmon.outputs import check_output
from patchmon.settings import get_settings, load_settings

DEMO_OUT = Path("out/demo.mcap")

serve_app = typer.Typer()
"""Mounted without a name: ``serve`` and ``demo`` are top-level commands."""


@serve_app.command("serve")
def serve_cmd(
    host: Annotated[
        str | None, typer.Option(help="Address to bind (default 127.0.0.1: this machine only).")
    ] = None,
    port: PortOpt = None,
    driver: Annotated[
        str,
        typer.Option(
            help="sim (the simulated cell), replay (recordings played back), piper (a real "
            "rig of two Pipers over CAN: --cell; docs/hardware.md) or none (no local cell: a "
            "dashboard of cell agents only, docs/deploy.md)."
        ),
    ] = "sim",
    recording: Annotated[
        Path | None,
        typer.Option(help="--driver replay: an .mcap recording or a folder of them."),
    ] = None,
    cell: Annotated[
        Path | None,
        typer.Option(
            "--cell",
            help="--driver piper: the rig's CELL.toml (arms, CAN channels, cameras, [piper], "
            "[policy.<arm>]; default: the shipped cell file).",
        ),
    ] = None,
    monitor: MonitorOpt = "patch",
    ckpt: MonitorCkptOpt = None,
    policy: PolicyOpt = "scripted",
    checkpoints: CheckpointsOpt = None,
    threads: ThreadsOpt = SETTINGS.threads,
    autostart: Annotated[
        bool, typer.Option(help="Start the live cell's loop at once (sim, replay or rig).")
    ] = True,
    keep_gb: Annotated[
        float | None,
        typer.Option(
            min=0.0,
            max=1e6,
            help="Retention: recordings may use this many GB; the oldest unlabelled ones go "
            "first (0: no size limit; default PATCHMON_KEEP_GB, 20).",
        ),
    ] = None,
    keep_days: Annotated[
        float | None,
        typer.Option(
            min=0.0,
            max=36500.0,
            help="Retention: unlabelled recordings older than this go (0: no age limit; default "
            "PATCHMON_KEEP_DAYS, 30). Labelled sessions and those with interventions are kept.",
        ),
    ] = None,
    min_free_mb: Annotated[
        float | None,
        typer.Option(
            min=0.0,
            max=1e7,
            help="Free MB the data dir's disk must keep; below it the cell holds instead of "
            "starting a session (default PATCHMON_MIN_FREE_MB, 500).",
        ),
    ] = None,
    proxy_headers: Annotated[
        bool,
        typer.Option(
            "--proxy-headers",
            help="Behind a reverse proxy (TLS): take the client's address and https from its "
            "X-Forwarded-For / X-Forwarded-Proto, from --forwarded-allow-ips only. Off: those "
            "headers are ignored.",
        ),
    ] = False,
    forwarded_allow_ips: Annotated[
        str | None,
        typer.Option(
            "--forwarded-allow-ips",
            help="With --proxy-headers: the proxy's addresses or networks, comma-separated "
            "(default 127.0.0.1: a proxy on this machine).",
        ),
    ] = None,
) -> None:
    """The operator dashboard: the REST app, the live cell (executor, monitor, router) and the
    live 3D / image view, in one process, until Ctrl-C. Data (database, recordings) go to
    PATCHMON_DATA_DIR (default ./data)."""
    from backend.serve import forwarded_allow_ips as check_proxy
    from backend.serve import serve

    check_proxy(proxy_headers, forwarded_allow_ips)  # a bad proxy option before any work
    set_threads(threads)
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
    if driver == "none" and (cell is not None or ckpt is not None):
        raise ConfigError("--cell and --checkpoint are for a local cell; --driver none has none")
    if policy != "scripted" and driver != "sim":
        raise ConfigError(
            "--policy is for --driver sim (a replay plays its recorded policy; a rig's policies "
            "are its [policy.<arm>] servers)"
        )
    factory = acting_policies(policy, checkpoints, threads)
    limits = {"keep_gb": keep_gb, "keep_days": keep_days, "min_free_mb": min_free_mb}
    limits = {k: v for k, v in limits.items() if v is not None}
    serve(
        load_settings(**limits) if limits else get_settings(),
        host=host,
        port=port,
        driver=one_of("--driver", driver, ("sim", "replay", "piper", "none")),
        cell_path=cell,
        monitor=monitor,
        checkpoint=ckpt,
        autostart=autostart,
        recordings=recordings,
        echo=console.print,
        policy=policy,
        policies=factory,
        proxy_headers=proxy_headers,
        allow_ips=forwarded_allow_ips,
    )


@serve_app.command("demo")
def demo(
    headless: Annotated[
        bool,
        typer.Option(
            "--headless",
            help="No dashboard: record one episode and score it with PATCH (no browser needed).",
        ),
    ] = False,
    port: PortOpt = None,
    out: Annotated[Path, typer.Option(help="Where the demo recording goes.")] = DEMO_OUT,
    seconds: SecondsOpt = 13.0,
    seed: SeedOpt = 7,
    threads: ThreadsOpt = SETTINGS.threads,
    force: Annotated[
        bool, typer.Option("--force", help="Replace existing outputs at a non-default --out.")
    ] = False,
) -> None:
    """The main job on the embedded default: the operator dashboard on the simulated two-Piper
    cell with the shipped PATCH checkpoint (`patchmon serve`; open the printed URL and log in).

    With --headless: run the simulated cell once (both tasks, a persistent obstruction in the
    towel arm's corridor), record it, summarise it, and run the PATCH monitor over it (scores
    CSV + evidence trace beside the recording). It replaces its own default outputs
    (out/demo.*) on every run; at another --out, existing files are replaced only with --force.
    """
    if not headless:
        serve_cmd(
            host=None,
            port=port,
            driver="sim",
            recording=None,
            cell=None,
            monitor="patch",
            ckpt=None,
            threads=threads,
            autostart=True,
            keep_gb=None,
            keep_days=None,
            min_free_mb=None,
            proxy_headers=False,
            forwarded_allow_ips=None,
        )
        return
    force = force or out.absolute() == DEMO_OUT.absolute()
    scores = out.with_suffix(".scores.csv")
    for path in (out, scores, scores.with_suffix(".png")):  # all refused before any work
        check_output(path, force=force)
    console.print(
        "[bold]patchmon demo[/]: simulated two-Piper cell, towel + cup-to-rack, C4 obstruction"
    )
    sim_record(
        out=out,
        episode=Episode(task="both", scenario="C4", seconds=seconds, seed=seed),
        appearance="train",
        target_arm="right",
        variant=None,
        image_format="jpeg",
        force=force,
    )
    recording_info(out)
    console.print("[bold]PATCH monitor[/] over the recording (shipped checkpoint):")
    replay_cmd(
        recording=out,
        out=scores,
        ckpt=None,
        figure=None,
        arm="right",
        threads=threads,
        force=force,
    )
