"""``patchmon replay FILE.mcap --out SCORES.csv``: the PATCH monitor run over a recording, a
scores CSV and an evidence-trace figure (both written together, or neither)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from backend.cli._common import (
    SETTINGS,
    ForceOpt,
    PatchCkptOpt,
    ThreadsOpt,
    bar,
    console,
    err,
    load_monitor,
    one_of,
    open_recording,
    progress,
    set_threads,
)
from patchmon.errors import ConfigError
from patchmon.outputs import atomic_output, check_output

replay_app = typer.Typer()
"""Mounted without a name: ``replay`` is a top-level command."""


@replay_app.command("replay")
def replay_cmd(
    recording: Annotated[Path, typer.Argument(help="An .mcap recording.")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Per-frame scores CSV.")],
    ckpt: PatchCkptOpt = None,
    figure: Annotated[
        Path | None, typer.Option(help="Evidence-trace PNG (default: beside --out).")
    ] = None,
    arm: Annotated[str, typer.Option(help="Arm for the evidence trace: left | right.")] = "right",
    threads: ThreadsOpt = SETTINGS.threads,
    force: ForceOpt = False,
) -> None:
    """Run the PATCH monitor over a recording: a scores CSV (a row per frame and arm) and the
    evidence trace."""
    from monitor.replay import evidence_trace, replay
    from patchmon.contracts import ARMS

    one_of("--arm", arm, ARMS)
    fig = figure or out.with_suffix(".png")
    if fig.absolute() == out.absolute():
        raise ConfigError(f"--figure and --out are the same file ({out}); give two names")
    open_recording(recording)
    check_output(out, force=force)
    check_output(fig, force=force)
    set_threads(threads)
    mon = load_monitor(ckpt)
    stride = mon.config.stride
    # both outputs appear together, complete, or not at all
    with atomic_output(out, force=force) as out_tmp, atomic_output(fig, force=force) as fig_tmp:
        with progress() as prog:
            res = replay(
                recording,
                mon,
                out_tmp,
                snapshot_every=15 * stride,
                snapshot_arm=arm,
                stride=stride,
                progress=bar(prog, f"replay {recording.name}"),
            )
        evidence_trace(
            res, fig_tmp, arm=arm, title=f"{recording.name} — PATCH evidence trace ({arm} arm)"
        )
    for a in ("left", "right"):
        rows = [r for r in res.rows if r["arm"] == a]
        trig = [r for r in rows if r["y"]]
        first = f", first trigger at t={trig[0]['t']:.2f}s" if trig else ""
        console.print(f"{a}: {len(rows)} monitor ticks, triggered on {len(trig)}{first}")
    console.print(f"scores → {out}\nevidence trace → {fig}")
    if res.error:
        err.print(f"[yellow]warning:[/] {res.error}")
