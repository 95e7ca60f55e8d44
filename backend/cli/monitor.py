"""``patchmon monitor``: the monitor's versions and the jobs that make and compare them.

    patchmon monitor job-run JOB_ID [--url URL --data-dir DIR]   run one job here (hidden;
                                                                 the dashboard's job runner
                                                                 starts it in the background)

The job process is composed here: the compare job's scorer lives with the benchmarks
(``backend.bench.score``), which the runtime does not import, so this module hands it in.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated, Any

import typer

from backend.cli._common import SETTINGS
from patchmon.errors import ConfigError

monitor_app = typer.Typer(
    no_args_is_help=True, help="Monitor versions and the jobs that make and compare them."
)


def job_runners() -> dict[str, Any]:
    """The job functions by kind, the compare job with its scorer."""
    from functools import partial

    from backend.bench.score import compare_reports, score_sessions
    from backend.runtime.monitor_jobs import RUNNERS

    return {
        **RUNNERS,
        "compare": partial(RUNNERS["compare"], score=score_sessions, compare=compare_reports),
    }


@monitor_app.command("job-run", hidden=True)
def job_run(
    job_id: Annotated[int, typer.Argument(min=1, help="The job's id.")],
    url: Annotated[
        str | None, typer.Option("--url", help="Database URL (default the setting).")
    ] = None,
    data_dir: Annotated[
        Path | None, typer.Option("--data-dir", help="Data folder (default the setting).")
    ] = None,
    nice: Annotated[int, typer.Option("--nice", min=0, max=19, help="Niceness increment.")] = 0,
) -> None:
    """Run one monitor job in this process (its row says how it went; exit 1 on failure)."""
    from backend.data.db import sqlite_file
    from backend.runtime.jobs import run_job

    url = url or SETTINGS.database_url
    path = sqlite_file(url)
    if path is not None and not path.is_file():
        raise ConfigError(f"no database at {path}; give the dashboard's --url")
    code = run_job(
        job_id,
        db_url=url,
        data_dir=data_dir or SETTINGS.data_dir,
        runners=job_runners(),
        nice=nice,
    )
    if code:
        sys.exit(code)


__all__ = ["job_runners", "monitor_app"]
