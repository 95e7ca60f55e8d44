"""``patchmon``: the one command-line entry point, one module per command family.

    patchmon demo [--headless]                the dashboard (or one scored episode) serve.py
    patchmon serve                            REST app, live cell and live view     serve.py
    patchmon agent --dashboard URL --name N   one cell on its robot PC, linked      agent.py
    patchmon sim record|session|dataset       episodes, sessions, the dataset       sim.py
    patchmon recording info FILE.mcap         what a recording holds, intact?       recording.py
    patchmon train | train-policy             fit PATCH | a learned policy          train.py
    patchmon replay FILE.mcap                 PATCH over a recording                replay.py
    patchmon score --checkpoint CKPT          a monitor on the operator's labels    score.py
    patchmon bench sim|speed|offline|...      the benchmarks                        bench.py
    patchmon db | users | admin cell ...      database, accounts, cell agents       admin.py
    patchmon policy serve                     policies over LeRobot's gRPC          policy.py
    patchmon proxy --upstream HOST:PORT       monitor a LeRobot client's policy     proxy.py
    patchmon calibrate board|intrinsics|...   cameras, arm bases into the cell      calibrate.py
    patchmon dataset import-|export-lerobot   LeRobot datasets in and out           dataset.py
    patchmon monitor ...                      monitor versions and their jobs       monitor.py

Options, checks and progress bars the commands share are in ``_common``. Errors are reported as
one clear line on stderr (``error: ...``, exit code 2), never a bare traceback: every
:class:`patchmon.errors.PatchmonError`, a usage error, and the stdlib errors of a bad input (a
missing file, a bad value). Anything else is a bug and keeps its traceback.

Outputs: options are checked before any work starts, and an existing output file is replaced
only with ``--force``. The folders of ``sim dataset`` and ``bench offline`` are resumable: an
existing folder of the same kind is continued without ``--force``. ``demo`` replaces its own
default outputs (``out/demo.*``). Shared defaults (monitor stride, threads, workers, data
folder) come from :func:`patchmon.settings.get_settings` (``PATCHMON_*`` environment variables).
"""

from __future__ import annotations

import logging
import os
import sys
from typing import Annotated

os.environ.setdefault("MUJOCO_GL", "egl")

import typer  # noqa: E402
from rich.markup import escape  # noqa: E402

# typer (>= 0.2x) vendors click: its usage errors are these classes, not the `click` package's
from typer._click.exceptions import ClickException, NoArgsIsHelpError, UsageError  # noqa: E402

from backend.cli import (  # noqa: E402
    admin,
    agent,
    bench,
    calibrate,
    dataset,
    monitor,
    policy,
    proxy,
    recording,
    replay,
    score,
    serve,
    sim,
    train,
)
from backend.cli._common import SETTINGS_ERROR, err  # noqa: E402
from patchmon.errors import PatchmonError  # noqa: E402

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    help="patchmon: PATCH runtime monitor for chunked robot policies.",
)
app.add_typer(train.train_app)  # train-policy, train
app.add_typer(replay.replay_app)  # replay
app.add_typer(score.score_app)  # score
app.add_typer(serve.serve_app)  # serve, demo
app.add_typer(agent.agent_app)  # agent
app.add_typer(sim.sim_app, name="sim")
app.add_typer(recording.rec_app, name="recording")
app.add_typer(bench.bench_app, name="bench")
app.add_typer(admin.db_app, name="db")
app.add_typer(admin.users_app, name="users")
app.add_typer(admin.admin_app, name="admin")
app.add_typer(policy.policy_app, name="policy")
app.add_typer(proxy.proxy_app)  # proxy
app.add_typer(calibrate.calibrate_app, name="calibrate")
app.add_typer(dataset.dataset_app, name="dataset")
app.add_typer(monitor.monitor_app, name="monitor")


@app.callback()
def _main(
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help="Debug logging.")] = False,
) -> None:
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.WARNING,
        format="%(levelname)s %(name)s: %(message)s",
    )


def _fail(message: str, code: int = 2) -> None:
    err.print(f"[red]error:[/] {escape(message)}", soft_wrap=True, highlight=False)
    sys.exit(code)


def _one_line(exc: BaseException | str) -> str:
    if isinstance(exc, BaseException):
        logging.getLogger(__name__).debug("the error in full", exc_info=exc)  # -v shows it
    return " ".join(str(exc).split()) or type(exc).__name__


def main(argv: list[str] | None = None) -> None:
    """Run the CLI: user errors become one ``error: ...`` line on stderr and exit code 2
    (a :class:`~patchmon.errors.PatchmonError`, a usage error, a bad value or a file problem);
    anything else is a bug and keeps its traceback."""
    try:
        if SETTINGS_ERROR is not None:
            raise SETTINGS_ERROR
        rv = app(args=argv, prog_name="patchmon", standalone_mode=False)
    except NoArgsIsHelpError as exc:  # the help is already printed (typer's rich help)
        if exc.message.strip():
            print(exc.message)
        sys.exit(exc.exit_code)
    except UsageError as exc:  # typer's own: unknown option, missing value, out of range
        hint = f" (see `{exc.ctx.command_path} --help`)" if exc.ctx is not None else ""
        _fail(_one_line(exc.format_message()) + hint, exc.exit_code)
    except ClickException as exc:
        _fail(_one_line(exc.format_message()), exc.exit_code)
    except typer.Abort:
        err.print("aborted")
        sys.exit(1)
    except PatchmonError as exc:
        _fail(_one_line(exc), exc.exit_code)
    except (ValueError, OSError) as exc:  # a bad value, a missing or unreadable file, disk full
        _fail(_one_line(exc))
    sys.exit(rv if isinstance(rv, int) else 0)


__all__ = ["app", "main"]

if __name__ == "__main__":
    main()
