"""``patchmon monitor``: the monitor's versions and the jobs that make and compare them.

    patchmon monitor list [--cell CELL]            every version; the active one marked
    patchmon monitor register CKPT [--note TEXT]   a checkpoint file as a version ("imported")
    patchmon monitor promote ID [--cell CELL]      run ID from the cell's next episode on
    patchmon monitor rollback [--cell CELL]        run again the version that ran before
    patchmon monitor calibrate [--from ID] [--alpha A] [--sessions 1,2]
                                                   recalibrate from the labels (a job)
    patchmon monitor train [--from ID] [--mode finetune|scratch] [--epochs N]
                           [--base-data DIR] [--yes]
                                                   retrain on the sessions labelled clean
    patchmon monitor compare CANDIDATE [--against ID] [--sessions 1,2]
                                                   both versions on the labelled windows
    patchmon monitor job-run JOB_ID [--url URL --data-dir DIR]   run one job here (hidden;
                                                                 the dashboard's job runner
                                                                 starts it in the background)

``calibrate``, ``train`` and ``compare`` are the dashboard's jobs: each is a row in the
database, runs in its own niced process (``job-run``), shows its progress here, and stops (to
be resumed from the dashboard) on Ctrl-C. ``train`` prints the measured estimate first and asks
before it starts (``--yes``: do not ask). Changes are audited without a user (the local shell).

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


MAX_ID = 2**31 - 1
"""The largest row id (PostgreSQL's ``integer``)."""
UrlOpt = Annotated[
    str | None,
    typer.Option("--url", help="SQLAlchemy database URL (default: the setting database_url)."),
]
CellOpt = Annotated[
    str | None,
    typer.Option("--cell", help="The cell (its name in the cell file; default: every cell)."),
]
SessionsOpt = Annotated[
    str | None,
    typer.Option("--sessions", help="Comma-separated session ids (default: every labelled one)."),
]
FromOpt = Annotated[
    int | None,
    typer.Option(
        "--from", min=1, max=MAX_ID, help="The version to start from (default: the active one)."
    ),
]
DataDirOpt = Annotated[
    Path | None, typer.Option("--data-dir", help="Data folder (default the setting data_dir).")
]


def _store(url: str | None):
    from backend.cli.admin import _migrated_store, _url

    return _migrated_store(_url(url)), _url(url)


def _ids(text: str | None) -> list[int] | None:
    if text is None:
        return None
    try:
        ids = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise ConfigError(f"--sessions must be comma-separated session ids, got {text!r}") from None
    if not ids or min(ids) < 1:
        raise ConfigError(f"--sessions must name session ids >= 1, got {text!r}")
    return ids


def _figures(v: dict[str, Any]) -> str:
    """A version's key figures in a few words (its recalibration, its last compare)."""
    m = v.get("metrics") or {}
    out = []
    cal = m.get("calibration") or {}
    if isinstance(cal, dict) and cal.get("rho_on_after") is not None:
        out.append(
            f"ρ_on {cal.get('rho_on_before'):.3g}→{cal['rho_on_after']:.3g} (α {cal.get('alpha')})"
        )
    cmp_ = m.get("compare") or {}
    rates = ((cmp_.get("candidate") or {}).get("rates") or {}) if isinstance(cmp_, dict) else {}
    if rates:
        out.append(f"vs v{cmp_.get('current_id')}: " + _rates_words(rates))
    return "; ".join(out)


def _rates_words(rates: dict[str, Any]) -> str:
    def f(key: str) -> str:
        x = rates.get(key)
        return f"{x:.2f}" if isinstance(x, int | float) else "–"

    return f"FPR C1 {f('FPR_C1')} C2 {f('FPR_C2')} C3 {f('FPR_C3')}, TPR C4 {f('TPR_C4')}"


@monitor_app.command("list")
def monitor_list(url: UrlOpt = None, cell: CellOpt = None) -> None:
    """Every monitor version, newest first; '*' marks the one the cell runs."""
    from rich.table import Table

    from backend.cli._common import console

    store, _ = _store(url)
    try:
        rows = store.list_versions(cell=cell)
    finally:
        store.close()
    if not rows:
        typer.echo("no monitor versions yet (the live cell registers its checkpoint at start)")
        return
    t = Table("", "id", "kind", "parent", "created", "by", "sha256", "note / figures")
    for v in rows:
        t.add_row(
            "*" if v["active"] else "",
            str(v["id"]),
            v["kind"],
            str(v["parent_id"] or ""),
            (v["created_at"] or "")[:19].replace("T", " "),
            v["created_by_name"] or "",
            v["sha256"][:12],
            "; ".join(x for x in (v["note"], _figures(v)) if x),
        )
    console.print(t)


@monitor_app.command("register")
def monitor_register(
    checkpoint: Annotated[Path, typer.Argument(help="A PATCH checkpoint file.")],
    url: UrlOpt = None,
    note: Annotated[str, typer.Option(help="What it is.")] = "",
) -> None:
    """Register a checkpoint file as a version (kind 'imported'; the same file twice: its row)."""
    from monitor import PatchMonitor

    if not checkpoint.is_file():
        raise ConfigError(f"no checkpoint file at {checkpoint}")
    PatchMonitor.from_checkpoint(checkpoint)  # a damaged or foreign file: one clear error
    store, _ = _store(url)
    try:
        v = store.register_version(path=checkpoint, kind="imported", note=note)
    finally:
        store.close()
    typer.echo(f"version {v['id']} ({v['kind']}, sha256 {v['sha256'][:12]}) {v['path']}")


@monitor_app.command("promote")
def monitor_promote(
    version_id: Annotated[int, typer.Argument(min=1, max=MAX_ID, help="The version to run.")],
    url: UrlOpt = None,
    cell: CellOpt = None,
    reason: Annotated[str, typer.Option(help="Why (in the audit log).")] = "",
) -> None:
    """Run VERSION_ID from the cell's next episode on."""
    store, _ = _store(url)
    try:
        v = store.promote_version(version_id, by=None, cell=cell, reason=reason)
    finally:
        store.close()
    where = f"cell {cell}" if cell else "every cell"
    typer.echo(f"version {v['id']} ({v['kind']}) runs on {where} from its next episode")


@monitor_app.command("rollback")
def monitor_rollback(url: UrlOpt = None, cell: CellOpt = None) -> None:
    """Run again the version that ran before the current one."""
    store, _ = _store(url)
    try:
        v = store.rollback_version(by=None, cell=cell)
    finally:
        store.close()
    typer.echo(f"rolled back: version {v['id']} ({v['kind']}) runs from the next episode")


def _run(
    kind: str, params: dict[str, Any], *, url: str | None, data_dir: Path | None, ask: bool = False
) -> dict[str, Any]:
    """Submit a job like the dashboard does, follow it with a progress bar, and return its
    final row (Ctrl-C cancels it; the dashboard can resume it)."""
    import time

    from backend.cli._common import err, progress
    from backend.runtime.jobs import JobRunner

    store, db_url = _store(url)
    runner = JobRunner(store, data_dir or SETTINGS.data_dir, db_url=db_url)
    try:
        est = runner.estimate(kind, params)
        err.print(f"estimate: {_estimate_words(est)}", highlight=False)
        if ask and not typer.confirm("start it?", default=True, err=True):
            raise typer.Abort()
        job = runner.submit(kind, params, by=None)
        jid = job["id"]
        err.print(f"job {jid} ({kind}) started; its log: {job['work_dir']}/job.log")
        tasks: dict[str, int] = {}
        try:
            with progress() as prog:
                while job["status"] in ("queued", "running"):
                    time.sleep(0.5)
                    runner.poll()
                    job = store.get_job(jid)
                    p = job["progress"] or {}
                    stage = p.get("stage")
                    if stage and p.get("total"):
                        if stage not in tasks:
                            tasks[stage] = prog.add_task(stage, total=float(p["total"]))
                        prog.update(
                            tasks[stage],
                            completed=float(p.get("done") or 0),
                            total=float(p["total"]),
                        )
        except KeyboardInterrupt:
            runner.cancel(jid, by=None)
            err.print(f"job {jid}: cancelling (resume it from the dashboard's Monitors page)")
            while store.get_job(jid)["status"] == "running":
                time.sleep(0.5)
                runner.poll()
            job = store.get_job(jid)
        if job["status"] == "failed":
            raise ConfigError(
                f"job {jid} failed: {job['error']} (its log: {job['work_dir']}/job.log)"
            )
        return job
    finally:
        runner.close()
        store.close()


def _estimate_words(est: dict[str, Any]) -> str:
    parts = []
    for key, word in (("sessions", "sessions"), ("frames", "frames"), ("windows", "windows")):
        if isinstance(est.get(key), int | float):
            parts.append(f"{est[key]:,} {word}")
    if isinstance(est.get("seconds"), int | float):
        parts.append(f"about {est['seconds'] / 60:.1f} min on this machine")
    if est.get("base_note"):
        parts.append(str(est["base_note"]))
    return ", ".join(parts) or str(est)


def _new_version(job: dict[str, Any]) -> str:
    res = job.get("result") or {}
    vid = res.get("version_id")
    return (
        f"version {vid} registered (promote it with `patchmon monitor promote {vid}`)"
        if vid
        else ""
    )


@monitor_app.command("calibrate")
def monitor_calibrate(
    url: UrlOpt = None,
    data_dir: DataDirOpt = None,
    from_version: FromOpt = None,
    alpha: Annotated[
        float, typer.Option(min=1e-6, max=0.5, help="At most this share of clean windows alarms.")
    ] = 0.05,
    sessions: SessionsOpt = None,
) -> None:
    """Recalibrate η, s_η and ρ_on from the labels (split conformal at ALPHA) as a new version."""
    params: dict[str, Any] = {"alpha": alpha}
    if from_version is not None:
        params["version_id"] = from_version
    if (ids := _ids(sessions)) is not None:
        params["session_ids"] = ids
    job = _run("calibrate", params, url=url, data_dir=data_dir)
    typer.echo(f"job {job['id']} {job['status']}. {_new_version(job)}")


@monitor_app.command("train")
def monitor_train(
    url: UrlOpt = None,
    data_dir: DataDirOpt = None,
    from_version: FromOpt = None,
    mode: Annotated[str, typer.Option(help="finetune (from the version's F_θ) or scratch.")] = (
        "finetune"
    ),
    epochs: Annotated[int | None, typer.Option(min=1, max=1000, help="Epochs.")] = None,
    base_data: Annotated[
        Path | None, typer.Option("--base-data", help="The original D_train's dataset folder.")
    ] = None,
    sessions: SessionsOpt = None,
    yes: Annotated[bool, typer.Option("--yes", help="Start without asking.")] = False,
) -> None:
    """Retrain F_θ on the base D_train plus the sessions labelled clean, as a new version."""
    from backend.cli._common import one_of

    params: dict[str, Any] = {"mode": one_of("--mode", mode, ("finetune", "scratch"))}
    if from_version is not None:
        params["version_id"] = from_version
    if epochs is not None:
        params["epochs"] = epochs
    if base_data is not None:
        params["base_data"] = str(base_data)
    if (ids := _ids(sessions)) is not None:
        params["session_ids"] = ids
    job = _run("train", params, url=url, data_dir=data_dir, ask=not yes)
    typer.echo(f"job {job['id']} {job['status']}. {_new_version(job)}")


@monitor_app.command("compare")
def monitor_compare(
    candidate: Annotated[int, typer.Argument(min=1, max=MAX_ID, help="The candidate version.")],
    url: UrlOpt = None,
    data_dir: DataDirOpt = None,
    against: Annotated[
        int | None,
        typer.Option("--against", min=1, max=MAX_ID, help="Default: the active version."),
    ] = None,
    sessions: SessionsOpt = None,
) -> None:
    """Score CANDIDATE and the active version on every labelled window; print both tables and
    the windows whose decision changes."""
    params: dict[str, Any] = {"candidate_id": candidate}
    if against is not None:
        params["current_id"] = against
    if (ids := _ids(sessions)) is not None:
        params["session_ids"] = ids
    job = _run("compare", params, url=url, data_dir=data_dir)
    res = job.get("result") or {}
    typer.echo(
        _compare_words(res) if job["status"] == "done" else f"job {job['id']} {job['status']}"
    )


def _compare_words(res: dict[str, Any]) -> str:
    lines = [
        "| version | FPR_C1 | FPR_C2 | FPR_C3 | TPR_C4 | BalAcc | windows C1 / C2 / C3 / C4 |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for key in ("current", "candidate"):
        side = res.get(key) or {}
        rates, counts = side.get("rates") or {}, side.get("counts") or {}
        cells = []
        for m in ("FPR_C1", "FPR_C2", "FPR_C3", "TPR_C4", "BalAcc"):
            x = rates.get(m)
            cells.append(f"{x:.3f}" if isinstance(x, int | float) else "–")
        by = counts.get("by_class") or {}
        n = " / ".join(str(by.get(c, 0)) for c in ("C1", "C2", "C3", "C4"))
        lines.append(f"| {key} (v{res.get(key + '_id', '?')}) | " + " | ".join(cells) + f" | {n} |")
    changes = res.get("changes") or {}
    lines.append(
        ", ".join(
            f"{k.replace('_', ' ')}: {changes.get(k, 0)}"
            for k in (
                "false_alarm_removed",
                "false_alarm_added",
                "detection_lost",
                "detection_gained",
            )
        )
    )
    return "\n".join(lines)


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
