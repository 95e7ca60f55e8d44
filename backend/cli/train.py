"""``patchmon train`` and ``patchmon train-policy``: fit PATCH, or a learned ACT-style policy of
one simulated task, on a dataset from ``patchmon sim dataset``.

    patchmon train --data DIR --out CKPT                   PATCH (no labels: D_train only)
    patchmon sim dataset --out DIR --train 60 --clean 0 --eval-per-class 0 --rack 0 \\
        --unseen-per-class 0 --unseen-rack 0               clean scripted demonstrations
    patchmon train-policy --task towel --data DIR --out towel.pt [--steps N] [--resume]

A policy learns from the dataset's clean episodes (splits ``train`` and ``clean``) in which the
task's arm succeeded; their image features (frozen EfficientNet-Lite0) are cached in
``DIR/.act_cache``, and ``--resume`` continues from the state written beside ``--out``. The
backend is where the encoder (``monitor``) meets the policy (``policies``): this module builds
the one and hands it to the other.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from backend.cli._common import (
    DATA,
    SEED_MAX,
    SETTINGS,
    TASKS,
    DataOpt,
    ForceOpt,
    ThreadsOpt,
    bar,
    console,
    one_of,
    progress,
    set_threads,
    train_dataset,
)
from patchmon.errors import ConfigError
from patchmon.outputs import check_output

train_app = typer.Typer()
"""Mounted without a name: its commands are top-level ones."""

MAX_STEPS = 1_000_000
MAX_EPOCHS = 1_000
MAX_BATCH = 4_096
MAX_NPROC = 256


@train_app.command("train-policy")
def train_policy_cmd(
    task: Annotated[str, typer.Option("--task", help="towel | cup_rack")],
    data: DataOpt,
    out: Annotated[Path, typer.Option("--out", "-o", help="The policy checkpoint (.pt).")],
    steps: Annotated[
        int, typer.Option(min=1, max=MAX_STEPS, help="Optimizer steps in all.")
    ] = 4000,
    batch_size: Annotated[int, typer.Option(min=1, max=MAX_BATCH, help="Samples per step.")] = 64,
    lr: Annotated[
        float, typer.Option(min=0.0, max=1.0, help="Peak learning rate (AdamW, > 0).")
    ] = 3e-4,
    beta: Annotated[
        float, typer.Option(min=0.0, max=1000.0, help="KL weight of the CVAE (ACT: 10).")
    ] = 10.0,
    every: Annotated[
        int,
        typer.Option(
            min=1, max=1000, help="Use every N-th demo frame as a sample (features cached)."
        ),
    ] = 2,
    val_fraction: Annotated[
        float, typer.Option(min=0.0, max=0.5, help="Episodes held out for validation.")
    ] = 0.1,
    eval_every: Annotated[
        int,
        typer.Option(min=1, max=MAX_STEPS, help="Steps between validation + checkpoint writes."),
    ] = 250,
    seed: Annotated[
        int,
        typer.Option(min=0, max=SEED_MAX, help="Random seed of the initialisation and batches."),
    ] = 0,
    threads: ThreadsOpt = SETTINGS.threads,
    resume: Annotated[
        bool, typer.Option("--resume", help="Continue from --out's training state.")
    ] = False,
    force: ForceOpt = False,
) -> None:
    """Train the learned ACT-style policy of one task on clean scripted demonstrations."""
    import torch

    from drivers.sim.tasks import TASK_ARM
    from monitor.encoders import make_encoder
    from patchmon.dataset import Dataset
    from policies.act.demos import load_demos
    from policies.act.train import TrainConfig, train_policy, train_state_path

    one_of("--task", task, TASKS)
    cfg = TrainConfig(
        steps=steps,
        batch_size=batch_size,
        lr=lr,
        beta=beta,
        val_fraction=val_fraction,
        eval_every=eval_every,
        seed=seed,
    )
    if not resume:
        check_output(out, force=force)
    elif not train_state_path(out).exists():
        raise ConfigError(
            f"--resume: no training state {train_state_path(out)} beside {out}; start without "
            "--resume"
        )
    Dataset.open(data)  # a missing or broken dataset is one error, before any progress bar
    torch.set_num_threads(threads)
    arm = TASK_ARM[task]
    encoder = make_encoder("effnet")
    t0, load0 = time.perf_counter(), os.getloadavg()[0]
    with progress(figures=True) as prog:
        demos = load_demos(data, arm, encoder, every=every, progress=bar(prog, "demo features"))
        features_s = time.perf_counter() - t0
        tid = prog.add_task(f"training {task}", total=steps, figures="")

        def tick(step: int, n: int, fig: dict[str, float]) -> None:
            text = f"loss {fig['loss']:.4f}" + (f"  val {fig['val']:.4f}" if "val" in fig else "")
            prog.update(tid, completed=step, total=n, figures=text)

        ck = train_policy(
            demos,
            task=task,
            arm=arm,
            encoder=encoder,
            out=out,
            cfg=cfg,
            resume=resume,
            progress=tick,
            meta={"data": str(data), "every": every, "features_wall_s": round(features_s, 1)},
        )
    m = ck.meta
    val = m["history"][-1].get("val") if m["history"] else None
    console.print(
        f"{ck.policy_id} ({arm} arm): {m['step']} steps on {m['train_samples']} samples of "
        f"{m['train_demos']} demos; val L1 {val:.4f} (normalised) on {m['val_demos']} demos"
    )
    console.print(
        f"training {m['wall_s'] / 60:.1f} min wall, {m['cpu_s'] / 60:.1f} min CPU "
        f"({threads} thread(s); load average {load0:.1f} at start, {os.getloadavg()[0]:.1f} "
        f"now); demo features {features_s / 60:.1f} min → {out} "
        f"({out.stat().st_size / 2**20:.1f} MB)"
    )


@train_app.command("train")
def train(
    ctx: typer.Context,
    out: Annotated[Path, typer.Option("--out", "-o", help="PATCH checkpoint to write.")],
    data: DataOpt = DATA,
    dynamics: Annotated[
        str, typer.Option(help="light | paper (the appendix architecture).")
    ] = "light",
    encoder: Annotated[str, typer.Option(help="effnet | effnet-shallow | dinov3")] = "effnet",
    encoder_weights: Annotated[Path | None, typer.Option(help="DINOv3 weights folder.")] = None,
    epochs: Annotated[int, typer.Option(min=1, max=MAX_EPOCHS)] = 8,
    batch_size: Annotated[int, typer.Option(min=1, max=MAX_BATCH)] = 32,
    lr: Annotated[float, typer.Option(min=0.0, max=1.0, help="Learning rate (> 0).")] = 1e-3,
    stride: Annotated[
        int,
        typer.Option(
            min=1, max=30, help="Monitor every k-th camera frame (PATCHMON_MONITOR_STRIDE)."
        ),
    ] = SETTINGS.monitor_stride,
    seed: Annotated[int, typer.Option(min=0, max=SEED_MAX)] = 0,
    resume: Annotated[bool, typer.Option(help="Continue an interrupted run.")] = False,
    max_episodes: Annotated[
        int | None, typer.Option(min=1, max=1_000_000, help="Use at most N training episodes.")
    ] = None,
    log_sigma_min: Annotated[
        float, typer.Option(min=-20.0, max=5.0, help="Floor of log σ (sensor-noise level).")
    ] = -2.5,
    cache_dir: Annotated[
        Path | None,
        typer.Option(
            "--cache-dir",
            help="Latent cache folder (default DATA/train/.latent_cache; DATA/.bench_cache "
            "reuses the offline benchmark's latents).",
        ),
    ] = None,
    effort_gate: Annotated[
        float | None,
        typer.Option(
            "--effort-gate",
            min=0.0,
            max=1000.0,
            help="Keep this stall / contact gate (N·m) instead of the one fitted from "
            "D_train's largest effort (the checkpoint notes both).",
        ),
    ] = None,
    init_from: Annotated[
        Path | None,
        typer.Option(
            "--init-from",
            help="Fine-tune: start F_θ from this PATCH checkpoint's weights (same --dynamics "
            "and --encoder; usually fewer --epochs and a lower --lr).",
        ),
    ] = None,
    threads: ThreadsOpt = SETTINGS.threads,
    nproc: Annotated[
        int,
        typer.Option(
            "--nproc",
            min=1,
            max=MAX_NPROC,
            help="Train F_θ in N processes (torchrun, DistributedDataParallel; gloo on CPU, "
            "NCCL with a GPU per process): --batch-size stays the global batch, --threads is "
            "per process. 1: one process.",
        ),
    ] = 1,
    force: ForceOpt = False,
) -> None:
    """Fit PATCH on D_train (no labels): F_θ per arm, then η (p99.5) and s_η; one checkpoint.
    The options' defaults are :class:`monitor.training.TrainingConfig`'s (a test keeps them so).

    The wrist views are encoded at the ``PATCHMON_WRIST_SIZE`` setting (256 or 128); the
    checkpoint keeps that size. With ``--nproc N`` the command starts itself again under
    ``python -m torch.distributed.run --standalone --nproc_per_node N``; rank 0 writes the
    checkpoint and prints, as one process would."""
    from monitor.distributed import env_world
    from monitor.encoders import ENCODERS
    from monitor.training import DYNAMICS_PRESETS

    launched = env_world()  # torchrun's environment: this is one of the N processes
    if launched is None and nproc > 1:
        cpus = os.cpu_count() or 1
        if nproc > cpus:
            raise ConfigError(
                f"--nproc {nproc} exceeds this machine's {cpus} CPU(s); use at most {cpus}"
            )

    if not lr > 0:
        raise ConfigError(f"--lr {lr:g} must be positive (e.g. 1e-3)")
    one_of("--dynamics", dynamics, DYNAMICS_PRESETS)
    one_of("--encoder", encoder, ENCODERS)
    if encoder == "dinov3" and encoder_weights is None:
        raise ConfigError("--encoder dinov3 needs --encoder-weights DIR (a local DINOv3 folder)")
    if encoder_weights is not None and not encoder_weights.is_dir():
        raise ConfigError(f"--encoder-weights {encoder_weights} is not a folder")
    train_dataset(data)
    if init_from is not None and not init_from.is_file():
        raise ConfigError(f"--init-from {init_from} is not a file (a PATCH checkpoint)")
    check_output(out, force=force)
    if launched is None and nproc > 1:
        raise typer.Exit(_torchrun(nproc, ctx))
    set_threads(threads)
    from monitor.distributed import process_group
    from monitor.patch import PatchConfig, fit_patch
    from monitor.training import TrainingConfig, dynamics_preset

    cfg = PatchConfig(
        encoder=encoder, encoder_weights=str(encoder_weights) if encoder_weights else None
    )
    training = TrainingConfig(
        epochs=epochs,
        batch_size=batch_size,
        lr=lr,
        stride=stride,
        seed=seed,
        max_episodes=max_episodes,
        dynamics=dynamics_preset(dynamics, log_sigma_min=log_sigma_min),
    )
    with process_group() as world:
        # ranks other than 0 train beside rank 0 and keep their copy in a temporary folder
        _, summary = fit_patch(
            data,
            out if world.main else None,
            config=cfg,
            training=training,
            resume=resume,
            cache_dir=cache_dir,
            progress=world.main,
            threads=threads,
            effort_gate=effort_gate,
            init_from=init_from,
        )
    if not world.main:
        return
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
    across = f" in {world.size} processes" if world.distributed else ""
    console.print(f"trained{across} in {summary['wall_seconds'] / 60:.1f} min")


def _torchrun(nproc: int, ctx: typer.Context) -> int:
    """Run this command with the options it was given in ``nproc`` processes on this machine
    (torchrun); the exit status of the group."""
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--standalone",
        f"--nproc_per_node={nproc}",
        "-m",
        "backend.cli",
        *_command_line(ctx),
    ]
    return subprocess.run(cmd, check=False).returncode


def _command_line(ctx: typer.Context) -> list[str]:
    """The arguments that give ``ctx``'s command its parsed options again (``--nproc`` left
    out: torchrun would read it as an abbreviation of its own ``--nproc-per-node``)."""
    args = ctx.command_path.split()[1:]
    for param in ctx.command.params:
        value = ctx.params.get(param.name)
        if param.param_type_name != "option" or value is None or param.name == "nproc":
            continue  # torchrun's environment tells the processes that they are N
        if param.is_flag:
            if value:
                args.append(param.opts[0])
            elif param.secondary_opts:
                args.append(param.secondary_opts[0])
        else:
            args += [param.opts[0], str(value)]
    return args
