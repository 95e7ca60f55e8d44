"""``patchmon score --checkpoint CKPT``: a monitor scored on the operator's labels — Table 1's
row over the windows of the labelled sessions in the dashboard's database, with how many
windows came from labels, approved interventions and false-alarm labels
(:mod:`backend.bench.score`)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.markup import escape

from backend.cli._common import (
    SETTINGS,
    ForceOpt,
    ThreadsOpt,
    bar,
    console,
    err,
    existing_file,
    progress,
    set_threads,
)
from backend.cli.admin import UrlOpt, _migrated_store, _url
from patchmon.errors import ConfigError
from patchmon.outputs import atomic_output, check_output

score_app = typer.Typer()
"""Mounted without a name: ``score`` is a top-level command."""


def session_ids(text: str | None) -> list[int] | None:
    """``--sessions 1,2,5`` as ids (None: every labelled session)."""
    if text is None:
        return None
    ids = []
    for part in text.split(","):
        part = part.strip()
        if not part.isdigit():
            raise ConfigError(f"--sessions takes session ids like 1,2,5; {part!r} is not one")
        ids.append(int(part))
    if not ids:
        raise ConfigError("--sessions names no session")
    return ids


@score_app.command("score")
def score_cmd(
    checkpoint: Annotated[
        Path, typer.Option("--checkpoint", help="The monitor's checkpoint (PATCH or a baseline).")
    ],
    sessions: Annotated[
        str | None,
        typer.Option("--sessions", help="Session ids, e.g. 1,2,5 (default: every labelled one)."),
    ] = None,
    url: UrlOpt = None,
    out: Annotated[
        Path | None, typer.Option("--out", help="Folder for score.json and windows.csv.")
    ] = None,
    threads: ThreadsOpt = SETTINGS.threads,
    force: ForceOpt = False,
) -> None:
    """Score a monitor on the labelled sessions of the dashboard's database: each session's
    recording replayed once, every labelled window decided, Table 1's metrics."""
    from backend.bench.score import require_sessions, score_sessions, write_windows_csv
    from backend.data.labelled import labelled_sessions
    from monitor.base import load_monitor

    ids = session_ids(sessions)
    existing_file("--checkpoint", checkpoint, "a monitor checkpoint (.pt)")
    if out is not None:
        check_output(out / "score.json", force=force)
        check_output(out / "windows.csv", force=force)
    set_threads(threads)
    mon = load_monitor(checkpoint)
    config = getattr(mon, "config", None)
    stride = int(getattr(config, "stride", SETTINGS.monitor_stride))
    store = _migrated_store(_url(url))
    try:
        lset = require_sessions(labelled_sessions(store, ids, stride=stride))
        with progress() as prog:
            report = score_sessions(
                lset,
                mon,
                stride=stride,
                progress=bar(prog, "replay the labelled sessions"),
                checkpoint=str(checkpoint),
            )
    finally:
        store.close()
    typer.echo(report.table(f"{report.monitor} ({checkpoint.name})"))
    for s in report.skipped:
        err.print(f"[yellow]skipped[/] session {s['session_id']}: {escape(s['reason'])}")
    for w in report.warnings:
        err.print(f"[yellow]warning:[/] {escape(w)}")
    if out is not None:
        import json

        with atomic_output(out / "score.json", force=force) as tmp:
            tmp.write_text(json.dumps(report.to_dict(), indent=1, allow_nan=False))
        with atomic_output(out / "windows.csv", force=force) as tmp:
            write_windows_csv(report.rows(), tmp)
        console.print(f"score → {out / 'score.json'}\nwindows → {out / 'windows.csv'}")
