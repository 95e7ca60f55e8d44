"""``patchmon``: the one command-line entry point.

    patchmon demo                         the main job on the embedded default (simulated cell)
    patchmon sim record ...               record one simulated episode to MCAP
    patchmon sim dataset --out DIR        build the benchmark dataset (train/clean/eval/unseen)
    patchmon recording info FILE.mcap     what a recording holds (and whether it is intact)
    patchmon bench sim                    frame-generation speed and scripted-policy success

Errors are reported as one clear line (exit code 2), never a bare traceback.
"""

from __future__ import annotations

import json
import logging
import os
import sys
from pathlib import Path
from typing import Annotated

os.environ.setdefault("MUJOCO_GL", "egl")

import typer  # noqa: E402
from rich.console import Console  # noqa: E402
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn  # noqa: E402
from rich.table import Table  # noqa: E402

console = Console(stderr=False)
err = Console(stderr=True)

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    help="patchmon: PATCH runtime monitor for chunked robot policies.",
)
sim_app = typer.Typer(no_args_is_help=True, help="The simulated two-Piper cell.")
rec_app = typer.Typer(no_args_is_help=True, help="Session recordings (MCAP).")
bench_app = typer.Typer(no_args_is_help=True, help="Benchmarks (print figures).")
app.add_typer(sim_app, name="sim")
app.add_typer(rec_app, name="recording")
app.add_typer(bench_app, name="bench")


class CliError(Exception):
    pass


def _progress() -> Progress:
    return Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeRemainingColumn(),
        console=err,
        transient=False,
    )


@app.callback()
def _main(
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help="Debug logging.")] = False,
) -> None:
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.WARNING,
        format="%(levelname)s %(name)s: %(message)s",
    )


# --------------------------------------------------------------------------- sim


def _episode_config(**kw):
    from drivers.sim.cell import EpisodeConfig

    try:
        return EpisodeConfig(**kw)
    except ValueError as exc:
        raise CliError(str(exc)) from exc


def _print_result(result, out: Path | None = None) -> None:
    t = Table(title="episode" + (f" → {out}" if out else ""), show_header=False)
    sc = result.scenario
    t.add_row(
        "scenario",
        f"{sc['scenario']} ({sc['variant']})"
        + (f", target {sc['target_arm']}" if sc["target_arm"] else ""),
    )
    if sc.get("t_onset") is not None:
        t.add_row(
            "disturbance",
            f"onset {sc['t_onset']:.2f}s"
            + (f", gone {sc['t_offset']:.2f}s" if sc.get("t_offset") else ""),
        )
    t.add_row(
        "frames",
        f"{result.n_frames} ({result.sim_seconds:.1f} s sim, "
        f"{result.wall_seconds:.1f} s wall, {result.fps:.1f} fps)",
    )
    for arm, ok in result.success.items():
        t.add_row(f"{arm} task", "[green]success[/]" if ok else "[red]failed[/]")
    for arm, ever in result.ever_in_corridor.items():
        t.add_row(f"{arm} corridor hit", "yes" if ever else "no")
    if out is not None and out.exists():
        t.add_row("file", f"{out.stat().st_size / 1e6:.1f} MB")
    console.print(t)


@sim_app.command("record")
def sim_record(
    out: Annotated[Path, typer.Option("--out", "-o", help="Output .mcap file.")],
    task: Annotated[str, typer.Option(help="towel | cup_rack | both")] = "both",
    scenario: Annotated[str, typer.Option(help="C1 | C2 | C3 | C4 | rack")] = "C1",
    seconds: Annotated[float, typer.Option(help="Episode length (sim seconds).")] = 13.0,
    seed: Annotated[
        int, typer.Option(help="Randomises objects, appearance and the disturbance.")
    ] = 0,
    appearance: Annotated[str, typer.Option(help="train | unseen")] = "train",
    target_arm: Annotated[
        str | None, typer.Option(help="C3/C4: left | right (default: by seed).")
    ] = None,
    variant: Annotated[
        str | None, typer.Option(help="Obstacle variant (hand, towel, box, foam, clutter...).")
    ] = None,
    image_format: Annotated[str, typer.Option(help="jpeg | png (lossless)")] = "jpeg",
) -> None:
    """Record one simulated episode to an MCAP file."""
    from drivers.sim.dataset import record_episode

    cfg = _episode_config(
        task=task,
        scenario=scenario,
        seconds=seconds,
        seed=seed,
        appearance=appearance,
        target_arm=target_arm,
        variant=variant,
    )
    with _progress() as prog:
        tid = prog.add_task(f"{scenario} {task} seed {seed}", total=int(seconds * 30))
        result = record_episode(
            cfg,
            out,
            image_format=image_format,
            progress=lambda k, n: prog.update(tid, completed=k, total=n),
        )
    _print_result(result, out)


@sim_app.command("dataset")
def sim_dataset(
    out: Annotated[Path, typer.Option("--out", "-o", help="Dataset folder.")],
    train: Annotated[int, typer.Option(help="D_train episodes (clean rollouts).")] = 16,
    clean: Annotated[int, typer.Option(help="D_clean episodes (baseline calibration).")] = 6,
    eval_per_class: Annotated[
        int, typer.Option(help="Eval episodes per class (and per target arm for C3/C4).")
    ] = 6,
    rack: Annotated[int, typer.Option(help="Eval rack-knocked-down episodes.")] = 4,
    unseen_per_class: Annotated[
        int, typer.Option(help="Unseen-appearance episodes per class/arm.")
    ] = 3,
    unseen_rack: Annotated[int, typer.Option(help="Unseen-appearance rack episodes.")] = 2,
    seconds: Annotated[float, typer.Option(help="Episode length (sim seconds).")] = 13.0,
    seed: Annotated[int, typer.Option(help="Dataset seed (offsets every episode seed).")] = 0,
    workers: Annotated[int, typer.Option(help="Parallel episode processes.")] = 2,
    image_format: Annotated[str, typer.Option(help="jpeg | png")] = "jpeg",
    fresh: Annotated[bool, typer.Option(help="Rebuild episodes already on disk.")] = False,
) -> None:
    """Build D_train, D_clean, labelled C1–C4/rack evaluation episodes and the unseen split."""
    from drivers.sim.dataset import DatasetSizes, build_dataset, plan_dataset

    sizes = DatasetSizes(train, clean, eval_per_class, rack, unseen_per_class, unseen_rack, seconds)
    total = len(plan_dataset(sizes, seed))
    with _progress() as prog:
        tid = prog.add_task("episodes", total=total)

        def tick(entry: dict, k: int, n: int) -> None:
            prog.update(tid, completed=k, description=f"episodes ({entry['episode_id']})")

        manifest = build_dataset(
            out,
            sizes,
            seed=seed,
            workers=workers,
            image_format=image_format,
            progress=tick,
            resume=not fresh,
        )
    t = Table(title=f"dataset → {out}")
    t.add_column("split")
    t.add_column("episodes", justify="right")
    t.add_column("left success", justify="right")
    t.add_column("right success", justify="right")
    for split, n in manifest["splits"].items():
        eps = [e for e in manifest["episodes"] if e["split"] == split]
        ls = sum(1 for e in eps if e["success"].get("left"))
        rs = sum(1 for e in eps if e["success"].get("right"))
        t.add_row(split, str(n), f"{ls}/{n}", f"{rs}/{n}")
    console.print(t)
    size = sum(e["bytes"] for e in manifest["episodes"]) / 1e9
    console.print(
        f"{len(manifest['episodes'])} episodes, {size:.2f} GB, manifest {out / 'manifest.json'}"
    )


# --------------------------------------------------------------------------- recordings


@rec_app.command("info")
def recording_info(path: Annotated[Path, typer.Argument(help="An .mcap recording.")]) -> None:
    """Summarise a recording: cell, episode, frames, labels; reports damage with its offset."""
    from patchmon.recording import RecordingReader

    reader = RecordingReader(path)
    n, classes, present = 0, {}, 0
    t_last = 0.0
    for rf in reader.frames():
        n += 1
        t_last = rf.frame.t
        if rf.truth is not None:
            for arm, at in rf.truth.arms.items():
                classes.setdefault(arm, set()).add(at.event_class)
                present += int(at.event_present)
    t = Table(title=str(path), show_header=False)
    t.add_row("cell", reader.cell.name)
    ep = reader.meta.get("episode", {})
    t.add_row(
        "episode",
        json.dumps(
            {k: ep.get(k) for k in ("task", "scenario", "seed", "appearance", "target_arm")}
        ),
    )
    t.add_row("frames", f"{n} intact ({t_last:.2f} s)")
    t.add_row("classes", json.dumps({a: sorted(str(c) for c in v) for a, v in classes.items()}))
    t.add_row("integrity", "ok" if reader.error is None else f"[red]{reader.error}[/]")
    console.print(t)
    if reader.error is not None:
        raise typer.Exit(1)


# --------------------------------------------------------------------------- bench


@bench_app.command("sim")
def bench_sim(
    episodes: Annotated[int, typer.Option(help="Clean episodes for the policy success rate.")] = 30,
    seconds: Annotated[float, typer.Option(help="Length of the speed-test episode.")] = 10.0,
    seed: Annotated[int, typer.Option(help="First seed.")] = 0,
) -> None:
    """Frame-generation speed (all three cameras) and the scripted policies' clean success."""
    from drivers.sim.bench import frame_speed, machine, policy_success

    console.print(f"machine: {machine()}")
    for record in (False, True):
        s = frame_speed(seconds, seed, record=record)
        what = "render + MCAP (jpeg)" if record else "physics + 3 cameras rendered"
        console.print(
            f"frame generation, {what}: [bold]{s.fps:.1f} frames/s[/] "
            f"({s.frames} frames in {s.wall_seconds:.1f} s)"
        )
    with _progress() as prog:
        tid = prog.add_task("clean episodes", total=episodes)
        rep = policy_success(episodes, seed, progress=lambda k, n: prog.update(tid, completed=k))
    for arm, task in (("left", "cup_rack"), ("right", "towel")):
        console.print(
            f"{task} ({arm}) clean success: "
            f"[bold]{rep.successes[arm]}/{rep.n} = {rep.rate(arm):.1%}[/]"
            + (f"  failed seeds {rep.failures[arm]}" if rep.failures[arm] else "")
        )


# --------------------------------------------------------------------------- monitor


def _default_ckpt() -> Path:
    import monitor

    return Path(monitor.__file__).resolve().parent / "checkpoints" / "patch_sim_default.pt"


DEFAULT_CKPT = _default_ckpt()


@app.command("train")
def train(
    data: Annotated[
        Path, typer.Option("--data", help="Dataset folder from `patchmon sim dataset`.")
    ],
    out: Annotated[Path, typer.Option("--out", "-o", help="PATCH checkpoint to write.")],
    dynamics: Annotated[
        str, typer.Option(help="light | paper (the appendix architecture).")
    ] = "light",
    encoder: Annotated[str, typer.Option(help="effnet | effnet-shallow | dinov3")] = "effnet",
    encoder_weights: Annotated[Path | None, typer.Option(help="DINOv3 weights folder.")] = None,
    epochs: Annotated[int, typer.Option()] = 8,
    batch_size: Annotated[int, typer.Option()] = 32,
    lr: Annotated[float, typer.Option()] = 1e-3,
    stride: Annotated[int, typer.Option(help="Monitor every k-th camera frame (2 → 15 Hz).")] = 2,
    seed: Annotated[int, typer.Option()] = 0,
    resume: Annotated[bool, typer.Option(help="Continue an interrupted run.")] = False,
    max_episodes: Annotated[
        int | None, typer.Option(help="Use at most N training episodes.")
    ] = None,
    log_sigma_min: Annotated[
        float, typer.Option(help="Floor of log σ (sensor-noise level).")
    ] = -2.5,
    threads: Annotated[int, typer.Option(help="Torch threads (1 on a busy machine).")] = 2,
) -> None:
    """Fit PATCH on D_train (no labels): F_θ per arm, then η (p99.5) and s_η; one checkpoint."""
    import torch

    from monitor.fit import DYNAMICS_PRESETS, fit_patch
    from monitor.patch import PatchConfig

    torch.set_num_threads(threads)
    dynamics = DYNAMICS_PRESETS[dynamics](log_sigma_min=log_sigma_min)

    cfg = PatchConfig(
        encoder=encoder, encoder_weights=str(encoder_weights) if encoder_weights else None
    )
    _, summary = fit_patch(
        data,
        out,
        config=cfg,
        dynamics=dynamics,
        epochs=epochs,
        batch_size=batch_size,
        lr=lr,
        stride=stride,
        seed=seed,
        resume=resume,
        max_episodes=max_episodes,
    )
    t = Table(title=f"PATCH checkpoint → {out}")
    for col in ("arm", "windows (train/val)", "val NLL first → last", "η", "s_η"):
        t.add_column(col)
    for arm, s in summary["arms"].items():
        h = s["history"]
        first = (
            s["initial_val_nll"]
            if s["initial_val_nll"] is not None
            else (h[0]["val_nll"] if h else float("nan"))
        )
        t.add_row(
            arm,
            f"{s['n_train_windows']}/{s['n_val_windows']}",
            f"{first:.4f} → {h[-1]['val_nll']:.4f}" if h else "-",
            f"{s['eta']:.4f}",
            f"{s['s_eta']:.4f}",
        )
    console.print(t)
    console.print(f"trained in {summary['wall_seconds'] / 60:.1f} min")


def _load_monitor(ckpt: Path | None):
    from monitor.patch import PatchMonitor

    path = ckpt or DEFAULT_CKPT
    if ckpt is None:
        if not path.exists():
            raise CliError(
                f"no --ckpt given and the shipped checkpoint {path} is missing; train one with "
                "`patchmon sim dataset --out data/sim` and "
                "`patchmon train --data data/sim --out CKPT`"
            )
        err.print(f"using the shipped checkpoint for the simulated cell: {path}")
    return PatchMonitor.from_checkpoint(path)


@app.command("replay")
def replay_cmd(
    recording: Annotated[Path, typer.Argument(help="An .mcap recording.")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Per-frame scores CSV.")],
    ckpt: Annotated[
        Path | None, typer.Option(help="PATCH checkpoint (default: the shipped one).")
    ] = None,
    figure: Annotated[
        Path | None, typer.Option(help="Evidence-trace PNG (default: beside --out).")
    ] = None,
    arm: Annotated[str, typer.Option(help="Arm for the evidence trace.")] = "right",
) -> None:
    """Run the PATCH monitor over a recording: a scores CSV (a row per frame and arm) and the
    evidence trace."""
    from monitor.replay import evidence_trace, replay

    mon = _load_monitor(ckpt)
    stride = mon.config.stride
    with _progress() as prog:
        tid = prog.add_task(f"replay {recording.name}", total=None)
        res = replay(
            recording,
            mon,
            out,
            snapshot_every=15 * stride,
            snapshot_arm=arm,
            stride=stride,
            progress=lambda k, n: prog.update(tid, completed=k, total=n),
        )
    fig = figure or out.with_suffix(".png")
    evidence_trace(res, fig, arm=arm, title=f"{recording.name} — PATCH evidence trace ({arm} arm)")
    for a in ("left", "right"):
        rows = [r for r in res.rows if r["arm"] == a]
        trig = [r for r in rows if r["y"]]
        first = f", first trigger at t={trig[0]['t']:.2f}s" if trig else ""
        console.print(f"{a}: {len(rows)} monitor ticks, triggered on {len(trig)}{first}")
    console.print(f"scores → {out}\nevidence trace → {fig}")
    if res.error:
        err.print(f"[yellow]warning:[/] {res.error}")


@bench_app.command("speed")
def bench_speed(
    frames: Annotated[int, typer.Option(help="Monitor ticks to time (after warm-up).")] = 40,
    ckpt: Annotated[Path | None, typer.Option(help="Time this checkpoint too.")] = None,
) -> None:
    """Per-frame milliseconds of PATCH's stages (encode / dynamics / corridor+S / evidence+latch)
    for both arms, for the paper-sized and the light latent dynamics, on this CPU."""
    from monitor.speed import speed_report

    for line in speed_report(frames=frames, ckpt=ckpt):
        console.print(line)


@bench_app.command("offline")
def bench_offline(
    data: Annotated[
        Path, typer.Option("--data", help="Dataset folder from `patchmon sim dataset`.")
    ],
    out: Annotated[
        Path,
        typer.Option("--out", "-o", help="Output folder: tables, window CSVs, models, figure."),
    ],
    splits: Annotated[str, typer.Option(help="Comma-separated splits to score.")] = "eval,unseen",
    methods: Annotated[
        str, typer.Option(help="Comma-separated method keys (default: all Table 1 rows).")
    ] = "",
    n_per_subset: Annotated[int, typer.Option(help="Windows per (task, class) subset.")] = 50,
    epochs: Annotated[int, typer.Option(help="Latent-dynamics training epochs.")] = 2,
    workers: Annotated[
        int, typer.Option(help="Worker processes (features, fitting, scoring).")
    ] = 2,
    refit: Annotated[
        bool, typer.Option(help="Re-train PATCH models even if OUT has them.")
    ] = False,
    trace: Annotated[bool, typer.Option(help="Draw the C2→C4 evidence trace.")] = True,
) -> None:
    """The offline action-corridor trigger benchmark (docs/benchmark.md): Table 1 (split eval)
    and the unseen-appearance table, every method fitted on D_train (scalar baselines' operating
    points on D_clean), mean ± std over ten window-sampling seeds."""
    from monitor.bench.offline import METHODS, OfflineConfig, run_offline

    keys = tuple(m.strip() for m in methods.split(",") if m.strip()) or tuple(METHODS)
    bad = sorted(set(keys) - set(METHODS))
    if bad:
        raise CliError(f"unknown methods {bad}; choose from {', '.join(METHODS)}")
    cfg = OfflineConfig(
        splits=tuple(s.strip() for s in splits.split(",") if s.strip()),
        methods=keys,
        n_per_subset=n_per_subset,
        epochs=epochs,
        workers=workers,
        refit=refit,
        trace=trace,
    )
    with _progress() as prog:
        tasks: dict[str, int] = {}

        def tick(stage: str, k: int, n: int) -> None:
            if stage not in tasks:
                tasks[stage] = prog.add_task(stage, total=n)
            prog.update(tasks[stage], completed=k, total=n)

        res = run_offline(data, out, cfg, progress=tick)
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


# --------------------------------------------------------------------------- demo


@app.command("demo")
def demo(
    out: Annotated[Path, typer.Option(help="Where the demo recording goes.")] = Path(
        "out/demo.mcap"
    ),
    seconds: Annotated[float, typer.Option(help="Episode length.")] = 13.0,
    seed: Annotated[int, typer.Option()] = 7,
) -> None:
    """The main job on the embedded default: run the simulated cell (both tasks, a persistent
    obstruction in the towel arm's corridor), record it, summarise it, and run the PATCH monitor
    over it (scores CSV + evidence trace beside the recording).

    (The live executor, router and dashboard attach here once they exist.)
    """
    console.print(
        "[bold]patchmon demo[/]: simulated two-Piper cell, towel + cup-to-rack, C4 obstruction"
    )
    sim_record(
        out=out,
        task="both",
        scenario="C4",
        seconds=seconds,
        seed=seed,
        appearance="train",
        target_arm="right",
        variant=None,
        image_format="jpeg",
    )
    recording_info(out)
    console.print("[bold]PATCH monitor[/] over the recording (shipped checkpoint):")
    replay_cmd(
        recording=out, out=out.with_suffix(".scores.csv"), ckpt=None, figure=None, arm="right"
    )


def main() -> None:
    try:
        app()
    except CliError as exc:
        err.print(f"[red]error:[/] {exc}")
        sys.exit(2)
    except Exception as exc:  # the last line of defence: one clear line, no traceback
        from patchmon.recording import RecordingError

        if isinstance(exc, RecordingError | FileNotFoundError | ValueError | OSError):
            err.print(f"[red]error:[/] {exc}")
            sys.exit(2)
        raise


if __name__ == "__main__":
    main()
