"""``patchmon recording info FILE.mcap``: what a session recording holds, and whether it is
intact (exit code 1 where it is damaged). ``patchmon recording recover FILE...``: give a killed
session's recording its summary back (:func:`patchmon.recording.recover`)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from backend.cli._common import console, existing_file, open_recording

rec_app = typer.Typer(no_args_is_help=True, help="Session recordings (MCAP).")


@rec_app.command("info")
def recording_info(path: Annotated[Path, typer.Argument(help="An .mcap recording.")]) -> None:
    """Summarise a recording: cell, episode, frames, labels; reports damage with its offset."""
    from patchmon.recording import RecordingReader

    reader: RecordingReader = open_recording(path)
    n, classes = 0, {}
    t_last = 0.0
    for rf in reader.frames():
        n += 1
        t_last = rf.frame.t
        if rf.truth is not None:
            for arm, at in rf.truth.arms.items():
                classes.setdefault(arm, set()).add(at.event_class)
    t = Table(title=str(path), show_header=False)
    t.add_row("cell", reader.cell.name)
    ep = reader.meta.get("episode", {})
    t.add_row(
        "episode",
        json.dumps(
            {
                **{k: ep.get(k) for k in ("task", "scenario", "seed", "appearance", "target_arm")},
                "policy": ep.get("policy", "scripted"),
            }
        ),
    )
    t.add_row("frames", f"{n} intact ({t_last:.2f} s)")
    t.add_row("classes", json.dumps({a: sorted(str(c) for c in v) for a, v in classes.items()}))
    t.add_row("integrity", "ok" if reader.error is None else f"[red]{reader.error}[/]")
    console.print(t)
    if reader.error is not None:
        raise typer.Exit(1)


@rec_app.command("recover")
def recording_recover(
    paths: Annotated[list[Path], typer.Argument(help="MCAP files a killed process left.")],
) -> None:
    """Rewrite each file as a complete MCAP file with everything intact in it (the torn tail
    dropped), in place and atomically; an intact file is left as it is."""
    from patchmon.recording import check_mcap, recover

    for path in paths:  # every file checked before any is rewritten
        existing_file("recording", path, "an .mcap recording")
        check_mcap(path)
    for path in paths:
        console.print(recover(path).describe(), highlight=False, soft_wrap=True)
