"""``patchmon bench ...``: the benchmarks (``backend.bench``), each printing its figures.

patchmon bench sim [--policy learned]     frame generation speed, the policies' clean success
patchmon bench calibration                calibration accuracy against the simulator's truth
patchmon bench speed [--json]             PATCH's and FIPER-style's per-tick milliseconds
patchmon bench dashboard                  a served dashboard watched by headless Chromium
patchmon bench soak --minutes N           a served dashboard worked, killed, restarted, audited
patchmon bench offline --out DIR          Table 1 (docs/benchmark.md)
patchmon bench closed-loop --out DIR      Table 2 (docs/benchmark.md)
patchmon bench feedback --out DIR         labels → recalibrate, retrain, compare, promote
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from backend.cli._common import (
    DATA,
    MAX_EPISODES,
    MAX_SECONDS,
    MAX_THREADS,
    MAX_WORKERS,
    SEED_MAX,
    SETTINGS,
    TASKS,
    ApproveAfterOpt,
    BeliefFillOpt,
    CheckpointsOpt,
    DataOpt,
    ForceOpt,
    MonitorOpt,
    PatchCkptOpt,
    PolicyOpt,
    TaskOpt,
    ThreadsOpt,
    acting_policies,
    bar,
    check_ckpt,
    console,
    episode_seconds,
    load_monitor,
    names,
    one_of,
    progress,
    set_threads,
    train_dataset,
    with_stage_bars,
)
from patchmon.errors import ConfigError
from patchmon.outputs import atomic_output, check_output, check_resumable_dir

bench_app = typer.Typer(no_args_is_help=True, help="Benchmarks (print figures).")

# --------------------------------------------------------------------------- sim


@bench_app.command("sim")
def bench_sim(
    episodes: Annotated[
        int,
        typer.Option(min=1, max=MAX_EPISODES, help="Clean episodes for the policy success rate."),
    ] = 30,
    seconds: Annotated[
        float,
        typer.Option(min=0.0, max=MAX_SECONDS, help="Length of the speed-test episode."),
    ] = 10.0,
    seed: Annotated[int, typer.Option(min=0, max=SEED_MAX, help="First seed.")] = 0,
    policy: Annotated[
        str, typer.Option(help="scripted | learned (the ACT-style policies, beside the experts)")
    ] = "scripted",
    checkpoints: CheckpointsOpt = None,
    task: TaskOpt = "both",
    replan_every: Annotated[
        int, typer.Option(min=1, max=100, help="--policy learned: ticks between re-plans.")
    ] = 10,
    ensemble: Annotated[
        float | None,
        typer.Option(
            min=0.0,
            max=10.0,
            help="--policy learned: temporal-ensembling weight decay (default ACT's 0.01).",
        ),
    ] = None,
    no_ensemble: Annotated[
        bool, typer.Option("--no-ensemble", help="--policy learned: play each chunk as planned.")
    ] = False,
    threads: Annotated[
        int,
        typer.Option(
            min=1, max=MAX_THREADS, help="--policy learned: torch threads (1 on a busy machine)."
        ),
    ] = SETTINGS.threads,
) -> None:
    """Frame-generation speed (all three cameras) and the scripted policies' clean success;
    with ``--policy learned``, the learned policies' clean success beside the scripted experts'
    on the same seeds (rendered episodes; no speed test)."""
    from backend.bench.sim import frame_speed, machine, policy_success

    episode_seconds("--seconds", seconds)
    one_of("--task", task, (*TASKS, "both"))
    if one_of("--policy", policy, ("scripted", "learned")) == "scripted" and checkpoints:
        raise ConfigError("--checkpoints is for --policy learned (the scripted experts have none)")
    if policy == "learned":
        bench_sim_learned(
            episodes, seed, folder=checkpoints, task=task, replan_every=replan_every,
            ensemble=ensemble, no_ensemble=no_ensemble, threads=threads,
        )  # fmt: skip
        return

    console.print(f"machine: {machine()}")
    for record in (False, True):
        s = frame_speed(seconds, seed, record=record)
        what = "render + MCAP (jpeg)" if record else "physics + 3 cameras rendered"
        console.print(
            f"frame generation, {what}: [bold]{s.fps:.1f} frames/s[/] "
            f"({s.frames} frames in {s.wall_seconds:.1f} s)"
        )
    with progress() as prog:
        rep = policy_success(
            episodes, seed, task=task, progress=bar(prog, "clean episodes", episodes)
        )
    for arm, name in (("left", "cup_rack"), ("right", "towel")):
        if arm not in rep.successes:
            continue
        console.print(
            f"{name} ({arm}) clean success: "
            f"[bold]{rep.successes[arm]}/{rep.n} = {rep.rate(arm):.1%}[/]"
            + (f"  failed seeds {rep.failures[arm]}" if rep.failures[arm] else "")
        )


def learned_success(
    episodes: int,
    seed: int,
    checkpoints,
    *,
    task: str = "both",
    replan_every: int = 10,
    ensemble: float | None = None,
    progress=None,
):
    """Clean success of the learned policies: a :class:`backend.bench.sim.SuccessReport` over
    ``episodes`` randomised C1 episodes (seeds ``seed …``); ``checkpoints`` from
    :func:`policies.act.sim.load_task_checkpoints`. The CLI is where the encoder (``monitor``)
    meets the policy (``policies``)."""
    from backend.bench.sim import policy_success
    from monitor.encoders import make_encoder
    from policies.act.sim import make_learned_policies

    encoder = make_encoder("effnet")
    return policy_success(
        episodes,
        seed,
        progress=progress,
        task=task,
        policies=lambda cell: make_learned_policies(
            cell, encoder, checkpoints, replan_every=replan_every, ensemble=ensemble
        ),
    )


def _rate(rep, arm: str) -> str:
    return f"{rep.successes[arm]}/{rep.n} = {rep.rate(arm):.1%}"


def bench_sim_learned(
    episodes: int,
    seed: int,
    *,
    folder: Path | None = None,
    task: str = "both",
    replan_every: int = 10,
    ensemble: float | None = None,
    no_ensemble: bool = False,
    threads: int = 1,
) -> dict:
    """``bench sim --policy learned``: the learned policies' clean success beside the scripted
    experts' on the same seeds, printed as a table; returns the figures. The checkpoints
    (``<folder>/act_<task>.pt``) are loaded before any episode runs, so a missing or damaged
    one is one error line. ``ensemble``: the temporal-ensembling weight decay (None: the
    cell's default, :data:`policies.act.sim.ENSEMBLE`); ``no_ensemble``: each chunk as planned."""
    import torch

    from backend.bench.sim import machine, policy_success
    from drivers.sim.tasks import TASK_ARM
    from policies.act.sim import ENSEMBLE, default_checkpoint, load_task_checkpoints

    if no_ensemble and ensemble is not None:
        raise ConfigError("give --ensemble M or --no-ensemble, not both")
    ensemble = None if no_ensemble else ENSEMBLE if ensemble is None else ensemble

    one_of("--task", task, (*TASKS, "both"))
    tasks = list(TASKS) if task == "both" else [task]
    cks = load_task_checkpoints(tasks=tasks, folder=folder)
    torch.set_num_threads(threads)
    load0 = os.getloadavg()[0]
    console.print(
        f"machine: {machine()}; torch threads {threads}; load average {load0:.2f}", soft_wrap=True
    )
    for t in tasks:
        m = cks[t].meta
        console.print(
            f"{cks[t].policy_id}: {default_checkpoint(t, folder)} ({m.get('step', '?')} steps, "
            f"{m.get('wall_s', 0) / 60:.1f} min training wall)",
            soft_wrap=True,
        )
    with progress() as prog:
        scripted = policy_success(
            episodes, seed, task=task, progress=bar(prog, "scripted experts", episodes)
        )
        learned = learned_success(
            episodes,
            seed,
            cks,
            task=task,
            replan_every=replan_every,
            ensemble=ensemble,
            progress=bar(prog, "learned policies", episodes),
        )
    table = Table(
        title=f"clean (C1) success, {episodes} randomised episodes, seeds {seed}–"
        f"{seed + episodes - 1}, re-plan every {replan_every} ticks, temporal ensembling "
        + ("off" if ensemble is None else f"m = {ensemble:g}")
    )
    for col in ("task", "arm", "learned", "scripted", "learned failed seeds"):
        table.add_column(col)
    figures = {}
    for t in tasks:
        arm = TASK_ARM[t]
        table.add_row(
            t, arm, _rate(learned, arm), _rate(scripted, arm), str(learned.failures[arm] or "—")
        )
        figures[t] = {
            "replan_every": replan_every,
            "ensemble": ensemble,
            "learned": learned.successes[arm],
            "scripted": scripted.successes[arm],
            "n": episodes,
            "learned_failed": learned.failures[arm],
            "scripted_failed": scripted.failures[arm],
        }
    console.print(table)
    console.print(
        f"learned: {learned.wall_seconds / 60:.1f} min wall ({learned.wall_seconds / episodes:.1f}"
        f" s/episode, rendered); scripted: {scripted.wall_seconds:.1f} s; load average "
        f"{load0:.2f} at start, {os.getloadavg()[0]:.2f} now",
        soft_wrap=True,
    )
    return figures


# --------------------------------------------------------------------------- calibration


@bench_app.command("calibration")
def bench_calibration(
    views: Annotated[
        int, typer.Option(min=6, max=200, help="Board views per fit (the tests use 12).")
    ] = 16,
    out: Annotated[Path, typer.Option("--out", "-o", help="The figures as JSON.")] = Path(
        "out/bench_calibration.json"
    ),
    force: ForceOpt = False,
) -> None:
    """Calibration accuracy on images of the simulated cell with known truth: top-camera
    intrinsics (chessboard, ChArUco), fisheye intrinsics, each arm's base pose from a board on
    its gripper (exact mount; rough mount + refine)."""
    from backend.bench.calibration import run, tables

    check_output(out, force=force)
    res = with_stage_bars(run, views)
    with atomic_output(out, force=force) as tmp:
        tmp.write_text(json.dumps(res, indent=2) + "\n")
    for t in tables(res):
        console.print(t)
    console.print(f"{res['wall_s']:.0f} s on {res['machine']} → {out}")


# --------------------------------------------------------------------------- speed


@bench_app.command("speed")
def bench_speed(
    frames: Annotated[
        int,
        typer.Option(min=6, max=MAX_EPISODES, help="Monitor ticks to time (after warm-up)."),
    ] = 40,
    ckpt: PatchCkptOpt = None,
    fiper: Annotated[
        Path | None,
        typer.Option(help="A fitted FIPER-style checkpoint (default: fitted on the bench frames)."),
    ] = None,
    rounds: Annotated[int, typer.Option(min=1, max=100, help="Interleaved timing rounds.")] = 3,
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object only.")] = False,
    components: Annotated[
        bool,
        typer.Option(
            help="Time the encoder and F_θ alone on each runtime instead (--frames calls)."
        ),
    ] = False,
    threads: ThreadsOpt = SETTINGS.threads,
) -> None:
    """Per-tick milliseconds of PATCH's stages (encode / dynamics / corridor+S / evidence+latch)
    for both arms — the default monitor at its stride and at stride 1, on ONNX Runtime and on
    PyTorch, paper-sized and light F_θ — and of FIPER-style, timed in one run."""
    from backend.bench.speed import WARMUP, component_results, speed_results, speed_table
    from drivers.sim.episode import EpisodeConfig, run_episode
    from patchmon.cell import load_cell

    # a bad checkpoint fails now, not after the episode is simulated
    stride = load_monitor(ckpt).config.stride
    if fiper is not None:
        check_ckpt(fiper)
    set_threads(threads)
    n = (frames + WARMUP) * stride  # every camera frame: the default's stride and stride 1
    recorded: list = []
    cfg = EpisodeConfig(scenario="C4", seed=3, seconds=n / 30.0 + 0.1)
    run_episode(cfg, lambda f, t: recorded.append(f))
    if components:
        res = component_results(recorded, threads=threads, repeats=frames)
    else:
        res = speed_results(
            recorded[:n],
            load_cell(cfg.cell_path),
            frames=frames,
            ckpt=ckpt,
            fiper=fiper,
            threads=threads,
            rounds=rounds,
        )
    if as_json:
        typer.echo(json.dumps(res))
        return
    for line in speed_table(res):
        console.print(line, soft_wrap=True)


# --------------------------------------------------------------------------- proxy


@bench_app.command("proxy")
def bench_proxy(
    steps: Annotated[
        int, typer.Option(min=10, max=MAX_EPISODES, help="Chunks per run (one per step).")
    ] = 90,
    monitor: MonitorOpt = "patch",
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object only.")] = False,
    threads: ThreadsOpt = SETTINGS.threads,
) -> None:
    """Latency the monitoring proxy adds per chunk: a LeRobot-protocol client's observation +
    chunk round trip straight to a policy server and through `patchmon proxy` (the monitor's
    session deciding every chunk), on loopback with the simulated cell."""
    from backend.bench.proxy import run, table

    set_threads(threads)
    res = run(steps=steps, monitor=monitor)
    if as_json:
        typer.echo(json.dumps(res))
        return
    for line in table(res):
        console.print(line, soft_wrap=True)


# --------------------------------------------------------------------------- dashboard


@bench_app.command("dashboard")
def bench_dashboard(
    out: Annotated[Path, typer.Option(help="Folder for dashboard.json and the server log.")] = Path(
        "out/bench_dashboard"
    ),
    minutes: Annotated[
        float, typer.Option(min=0.1, max=1440.0, help="Whole run, split over the phases.")
    ] = 10.0,
    clients: Annotated[str, typer.Option(help="Browser clients per phase, e.g. 1,3.")] = "1,3",
    monitor: MonitorOpt = "patch",
    viewport: Annotated[str, typer.Option(help="Browser window WxH.")] = "1280x800",
    client: Annotated[
        str,
        typer.Option(
            help="browser (headless Chromium on /view/) or wire (viser's websocket, no rendering)."
        ),
    ] = "browser",
    nice: Annotated[
        bool, typer.Option(help="Run the browsers at nice 19 (they stand in for other machines).")
    ] = True,
    threads: ThreadsOpt = 1,
    cells: Annotated[
        int,
        typer.Option(
            min=0,
            max=16,
            help="Measure a fleet instead: a dashboard alone (--driver none) and this many "
            "real `patchmon agent` processes with simulated cells (0: the browser benchmark).",
        ),
    ] = 0,
) -> None:
    """Frame-to-browser latency (p50/p95), image rate per client, control-loop and monitor
    rates, backend CPU and memory of a real `patchmon serve` watched by headless Chromium.
    With --cells N: per cell agent, the status age at the dashboard, sync and view-frame rates,
    the view frames' age, the approval round trip, and each process's CPU and memory."""
    if cells:
        _bench_fleet(cells=cells, minutes=minutes, out=out, monitor=monitor, threads=threads)
        return
    from backend.bench.dashboard import run

    try:
        counts = tuple(int(x) for x in clients.split(",") if x.strip())
    except ValueError:
        raise ConfigError(
            f"--clients must be counts separated by commas, got {clients!r}"
        ) from None
    try:
        w, h = (int(x) for x in viewport.lower().split("x"))
    except ValueError:
        raise ConfigError(f"--viewport must be WxH, e.g. 1280x800, got {viewport!r}") from None
    res = run(
        minutes=minutes,
        clients=counts,
        out=out,
        monitor=monitor,
        threads=threads,
        viewport=(w, h),
        nice=nice,
        client=one_of("--client", client, ("browser", "wire")),
        echo=console.print,
    )
    t = Table(
        title=f"dashboard, {res['monitor']} monitor, {res['client']} clients, "
        f"{res['minutes']:g} min"
    )
    for col in (
        "clients",
        "latency p50 ms",
        "p95 ms",
        "image Hz/client",
        "loop Hz (min)",
        "monitor Hz",
        "CPU %",
        "RSS MB first→last",
    ):
        t.add_column(col)
    for ph in res["phases"]:
        t.add_row(
            str(ph["clients"]),
            f"{ph['latency_ms_p50']:.0f}" if ph["latency_ms_p50"] is not None else "–",
            f"{ph['latency_ms_p95']:.0f}" if ph["latency_ms_p95"] is not None else "–",
            ", ".join(f"{x:.1f}" for x in ph["image_hz_per_client"]),
            f"{ph['loop_hz_mean']:.1f} ({ph['loop_hz_min']:.1f})",
            f"{ph['monitor_hz_mean']:.1f}",
            f"{ph['cpu_pct_mean']:.0f}",
            f"{ph['rss_mb_first']:.0f}→{ph['rss_mb_last']:.0f}",
        )
    console.print(t)
    console.print(f"wrote {out / 'dashboard.json'}")


def _bench_fleet(*, cells: int, minutes: float, out: Path, monitor: str, threads: int) -> None:
    from backend.bench.dashboard import run_cells

    res = run_cells(
        cells=cells, minutes=minutes, out=out, monitor=monitor, threads=threads, echo=console.print
    )

    def num(x, fmt: str) -> str:
        return "–" if x is None else format(x, fmt)

    t = Table(
        title=f"dashboard with {res['cells']} cell agent(s), {res['monitor']} monitor, "
        f"{res['seconds']:g} s measured"
    )
    for col in (
        "cell",
        "status age s p50 (p95)",
        "frame → dashboard s p50 (p95)",
        "sync Hz",
        "view Hz",
        "view age s p50 (p95)",
        "approvals",
        "approve ms p50 (max)",
        "agent CPU %",
        "agent RSS MB",
    ):
        t.add_column(col)
    for c in res["per_cell"]:
        t.add_row(
            c["cell"],
            f"{num(c['status_age_s_p50'], '.2f')} ({num(c['status_age_s_p95'], '.2f')})",
            f"{num(c['frame_to_dashboard_s_p50'], '.2f')} "
            f"({num(c['frame_to_dashboard_s_p95'], '.2f')})",
            f"{c['sync_hz']:.2f}",
            f"{c['view_hz']:.2f}",
            ("≈ " if c["view_age_estimated"] else "")
            + f"{num(c['view_age_s_p50'], '.2f')} ({num(c['view_age_s_p95'], '.2f')})",
            f"{c['approvals']} of {c['injected']} injected",
            f"{num(c['approve_ms_p50'], '.0f')} ({num(c['approve_ms_max'], '.0f')})",
            num(c["cpu_pct_mean"], ".0f"),
            num(c["rss_mb_max"], ".0f"),
        )
    console.print(t)
    if any(c["view_age_estimated"] for c in res["per_cell"]):
        console.print("≈: the view frames' age estimated from the cells' session time")
    d = res["dashboard"]
    console.print(
        f"dashboard: CPU {num(d['cpu_pct_mean'], '.0f')} % of one core, "
        f"RSS {num(d['rss_mb_max'], '.0f')} MB"
    )
    for c in res["per_cell"]:
        for e in c["errors"]:
            console.print(f"[yellow]{c['cell']}:[/] {e}", highlight=False)
    console.print(f"wrote {out / 'dashboard.json'}")


# --------------------------------------------------------------------------- soak


@bench_app.command("soak")
def bench_soak(
    minutes: Annotated[
        float, typer.Option(min=1.0, max=1440.0, help="How long the server is worked.")
    ] = 60.0,
    out: Annotated[Path, typer.Option(help="Folder for soak.json and the server log.")] = Path(
        "out/bench_soak"
    ),
    kill_every: Annotated[
        float, typer.Option(min=30.0, max=86400.0, help="Seconds between kill -9 and restart.")
    ] = 360.0,
    inject_every: Annotated[
        float, typer.Option(min=5.0, max=3600.0, help="Seconds between injected disturbances.")
    ] = 45.0,
    keep_gb: Annotated[
        float,
        typer.Option(
            min=0.01, max=1e4, help="The server's retention size limit (PATCHMON_KEEP_GB), GB."
        ),
    ] = 0.2,
    monitor: MonitorOpt = "patch",
    threads: ThreadsOpt = 1,
) -> None:
    """Sessions back to back on a real `patchmon serve` (injects, approvals, an operator and a
    viewer client, periodic kill -9 and restart); memory, open files, DB size, recordings, and
    every session accounted for. Exit 1 when something is not."""
    from backend.bench.soak import SoakConfig, run

    cfg = SoakConfig(
        minutes=minutes,
        kill_every_s=kill_every,
        inject_every_s=inject_every,
        monitor=monitor,
        threads=threads,
        settings={"PATCHMON_KEEP_GB": str(keep_gb)},
    )
    res = run(cfg, out, echo=console.print)
    t = Table(title=f"soak, {res['minutes_run']:g} min, {res['kills']} kill -9")
    for col in ("since (min)", "startup s", "RSS MB first→last (max)", "open files first→last"):
        t.add_column(col)
    for lf in res["lifetimes"]:
        t.add_row(
            f"{lf['start_min']:.1f}",
            f"{lf['startup_s']:.0f}",
            f"{lf['rss_mb_first']:.0f}→{lf['rss_mb_last']:.0f} ({lf['rss_mb_max']:.0f})",
            f"{lf['open_files_first']}→{lf['open_files_last']}",
        )
    console.print(t)
    loss = res["kill_loss_s_max"]
    console.print(
        f"sessions {res['sessions']} {res['by_status']}, events {res['events']} "
        f"(triggers {res['triggers']}), interventions {res['interventions']} "
        f"({res['decided_by_client']} decided by the operator), injects {res['injects']}, "
        f"recorded frames {res['recorded_frames']}, pruned recordings {res['pruned_recordings']}"
    )
    console.print(
        f"kill -9: {res['kills']}, recording lost at a kill ≤ "
        f"{'–' if loss is None else f'{loss:.3f}'} s (bound {cfg.loss_bound_s} s); "
        f"DB {res['db_mb_end']} MB, recordings {res['recordings_end']} "
        f"({res['recordings_mb_end']} MB); requests {res['requests']}, HTTP 5xx "
        f"{res['http_5xx']}; view {res['view_messages']} messages ({res['view_mb']} MB, "
        f"{res['view_connects']} connects); loop {res['loop_hz_median']:.1f} Hz median"
    )
    for p in res["problems"]:
        console.print(f"[red]problem:[/red] {p}")
    console.print(f"wrote {out / 'soak.json'}")
    if res["problems"]:
        raise typer.Exit(1)


# --------------------------------------------------------------------------- offline


def _run_folder(out: Path, what: str, allowed: tuple[str, ...], force: bool) -> None:
    """A benchmark's output folder: new, empty, or one of its own runs (``run.json``) to
    continue; any other folder only with ``--force``."""
    check_resumable_dir(out, what=what, marker="run.json", allowed=allowed, force=force)


@bench_app.command("offline")
def bench_offline(
    out: Annotated[
        Path,
        typer.Option("--out", "-o", help="Output folder: tables, window CSVs, models, figure."),
    ],
    data: DataOpt = DATA,
    splits: Annotated[str, typer.Option(help="Comma-separated splits to score.")] = "eval,unseen",
    methods: Annotated[
        str, typer.Option(help="Comma-separated method keys (default: all Table 1 rows).")
    ] = "",
    n_per_subset: Annotated[
        int, typer.Option(min=1, max=MAX_EPISODES, help="Windows per (task, class) subset.")
    ] = 50,
    epochs: Annotated[
        int, typer.Option(min=1, max=1000, help="Latent-dynamics training epochs.")
    ] = 2,
    workers: Annotated[
        int,
        typer.Option(
            min=1,
            max=MAX_WORKERS,
            help="Processes for features, fitting, scoring (PATCHMON_WORKERS).",
        ),
    ] = SETTINGS.workers,
    refit: Annotated[
        bool, typer.Option(help="Re-train PATCH models even if OUT has them.")
    ] = False,
    trace: Annotated[bool, typer.Option(help="Draw the C2→C4 evidence trace.")] = True,
    policy: Annotated[
        str,
        typer.Option(
            help="The policy the dataset's episodes ran (scripted | learned); a dataset of "
            "another kind is refused."
        ),
    ] = "scripted",
    truth: Annotated[
        str,
        typer.Option(
            help="Per-tick truth of the scored splits: sim (the recordings') | labels (the "
            "folder's labels.json, a dashboard export)."
        ),
    ] = "sim",
    threads: ThreadsOpt = SETTINGS.threads,
    force: Annotated[
        bool,
        typer.Option("--force", help="Write into an existing folder that is not a benchmark run."),
    ] = False,
) -> None:
    """The offline action-corridor trigger benchmark (docs/benchmark.md): Table 1 (split eval)
    and the unseen-appearance table, every method fitted on D_train (scalar baselines' operating
    points on D_clean), mean ± std over ten window-sampling seeds.

    Resumable: OUT keeps the fitted models and a rerun reuses them (--refit retrains).

    An existing benchmark folder (run.json, models/, windows/, tables) continues without --force.

    Any other non-empty folder needs --force.
    """
    from backend.bench.offline import METHODS, TRUTHS, OfflineConfig, run_offline

    keys = names(methods) or tuple(METHODS)
    bad = sorted(set(keys) - set(METHODS))
    if bad:
        raise ConfigError(f"unknown methods {bad}; choose from {', '.join(METHODS)}")
    split_names = names(splits)
    if not split_names:
        raise ConfigError("--splits is empty; give e.g. eval,unseen")
    one_of("--policy", policy, ("scripted", "learned"))
    one_of("--truth", truth, TRUTHS)
    train_dataset(data, split_names, policy)
    _run_folder(out, "benchmark folder", ("models", "windows", "table1*", "evidence_trace*"), force)
    set_threads(threads)
    cfg = OfflineConfig(
        splits=split_names,
        methods=keys,
        n_per_subset=n_per_subset,
        epochs=epochs,
        workers=workers,
        refit=refit,
        trace=trace,
        truth=truth,
    )
    res = with_stage_bars(run_offline, data, out, cfg)
    for split, table in res["tables"].items():
        info = res["splits"][split]
        console.print(f"[bold]{split}[/] ({info['n_episodes']} episodes)")
        console.print(table)
        console.print(f"candidate windows per subset: {info['candidates']}")
        if info["flagged"]:
            console.print(f"[yellow]sampled with replacement / empty:[/] {sorted(info['flagged'])}")
    t = res["timings_s"]
    console.print(
        "time: " + ", ".join(f"{k} {v / 60:.1f} min" for k, v in t.items()) + f"  → {out}"
    )
    ref = res.get("machine_reference_ms") or {}
    if ref.get("before") is not None:
        after = "?" if ref.get("after") is None else f"{ref['after']:.1f}"
        console.print(
            f"machine reference (the top view encoded alone, one thread): {ref['before']:.1f} "
            f"ms at the start, {after} ms at the end"
        )


# --------------------------------------------------------------------------- closed loop


@bench_app.command("closed-loop")
def bench_closed_loop(
    out: Annotated[
        Path, typer.Option("--out", "-o", help="Output folder: table2.md|csv, episodes, models.")
    ],
    episodes: Annotated[
        int,
        typer.Option(
            min=1,
            max=100,  # the disturbed, C3 and C2 seeds of a split are 100 apart
            help="Disturbed episodes per monitor (plus N//4 C3 and C2).",
        ),
    ] = 20,
    monitors: Annotated[
        str, typer.Option(help="Comma-separated: patch, fiper, rnd-a, none.")
    ] = "patch,fiper,rnd-a,none",
    data: Annotated[
        Path | None,
        typer.Option("--data", help="Dataset to fit the baselines on (if OUT/models has none)."),
    ] = None,
    seconds: Annotated[
        float, typer.Option(min=5.0, max=MAX_SECONDS, help="Longest episode (sim seconds).")
    ] = 30.0,
    approve_after: ApproveAfterOpt = 1.0,
    ckpt: PatchCkptOpt = None,
    workers: Annotated[
        int, typer.Option(min=1, max=MAX_WORKERS, help="Parallel sessions.")
    ] = SETTINGS.workers,
    record: Annotated[
        bool, typer.Option(help="Record one PATCH session per disturbance kind (MCAP).")
    ] = True,
    belief_fill: BeliefFillOpt = "memory",
    seed: Annotated[
        int,
        typer.Option(
            min=0,
            max=(SEED_MAX - 500_300) // 1000,  # its seeds, 500 000 + 1000 × N + i, in 32 bits
            help="Episode split: 0 = the study split (seeds 500000+, the committed Table 2); "
            "1, 2, ... are development splits (seeds 500000 + 1000*N) to tune on.",
        ),
    ] = 0,
    policy: PolicyOpt = "scripted",
    checkpoints: CheckpointsOpt = None,
    threads: Annotated[
        int,
        typer.Option(
            min=1, max=MAX_THREADS, help="Torch threads per session process (1 with 2 workers)."
        ),
    ] = 1,
    force: ForceOpt = False,
) -> None:
    """The closed-loop study (Table 2): matched disturbed episodes through the same router,
    executor and recovery skills for each monitor; Intervention Signal / Resume / Task
    Completion accuracy, false holds on C2/C3, reaction times, inference ms (docs/benchmark.md).

    With --policy learned the ACT-style policies act (--data: a dataset of the same policy, and
    --ckpt: a PATCH checkpoint fitted on it, e.g. from `bench offline --policy learned`)."""
    from backend.bench.closed_loop import MONITORS, ClosedLoopConfig, format_table, run_closed_loop
    from monitor import DEFAULT_CHECKPOINT

    one_of("--belief-fill", belief_fill, ("memory", "prediction"))
    keys = names(monitors)
    if not keys or set(keys) - set(MONITORS):
        raise ConfigError(f"--monitors {monitors!r}: choose from {', '.join(MONITORS)}")
    if ckpt is not None:
        check_ckpt(ckpt)
    factory = acting_policies(policy, checkpoints, threads)
    if data is not None:
        train_dataset(data, ("clean",), policy)
    _run_folder(
        out, "closed-loop folder", ("models", "recordings", "table2*", "episodes.json"), force
    )
    cfg = ClosedLoopConfig(
        episodes=episodes,
        monitors=keys,
        seconds=seconds,
        approve_after_s=approve_after,
        workers=workers,
        data=data,
        checkpoint=ckpt or DEFAULT_CHECKPOINT,
        record=record,
        belief_fill=belief_fill,
        seed=seed,
        policy=policy,
        policies=factory,
        threads=threads,
    )
    res = with_stage_bars(run_closed_loop, out, cfg)
    console.print(format_table(res["table"]))
    console.print(f"{len(res['results'])} sessions in {res['wall_s'] / 60:.1f} min → {out}")


# --------------------------------------------------------------------------- feedback


@bench_app.command("feedback")
def bench_feedback(
    out: Annotated[
        Path,
        typer.Option("--out", "-o", help="A new folder: the database, sessions, versions, table."),
    ],
    sessions: Annotated[
        int, typer.Option(min=2, max=MAX_EPISODES, help="Sessions recorded (both halves).")
    ] = 12,
    base_data: Annotated[
        Path, typer.Option("--base-data", help="Dataset whose train split retraining starts from.")
    ] = DATA,
    alpha: Annotated[
        float, typer.Option(min=0.001, max=0.5, help="Recalibration's false-alarm level α.")
    ] = 0.05,
    epochs: Annotated[
        int | None,
        typer.Option(min=1, max=200, help="Retraining epochs (default: the mode's, 3 or 8)."),
    ] = None,
    mode: Annotated[str, typer.Option(help="Retraining: finetune | scratch.")] = "finetune",
    seconds: Annotated[
        float, typer.Option(min=2.0, max=MAX_SECONDS, help="Longest session (sim seconds).")
    ] = 13.0,
    seed: Annotated[
        int,
        typer.Option(
            min=0,
            max=(SEED_MAX - 800_000) // 1000 - 1,
            help="Episode split: session i has the seed 800000 + 1000*SEED + i.",
        ),
    ] = 0,
    force: ForceOpt = False,
) -> None:
    """The feedback loop on the simulated cell: sessions under the unseen appearance, labelled
    from the truth (a calibration and a held-out half), recalibrated and retrained by the
    dashboard's jobs, compared on the held-out half, the better version promoted and run."""
    from backend.bench.feedback import FeedbackConfig, format_table, run_feedback

    one_of("--mode", mode, ("finetune", "scratch"))
    train_dataset(base_data, (), "scripted")
    cfg = FeedbackConfig(
        sessions=sessions,
        seconds=seconds,
        base_data=base_data,
        alpha=alpha,
        epochs=epochs,
        mode=mode,
        seed=seed,
    )
    res = with_stage_bars(run_feedback, out, cfg, force)
    console.print(format_table(res))
    console.print(f"{sessions + 1} sessions, the loop in {res['wall_s'] / 60:.1f} min → {out}")
