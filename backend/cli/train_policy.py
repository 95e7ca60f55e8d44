"""``patchmon train-policy``: train the learned ACT-style policy of one simulated task, and the
learned side of ``patchmon bench sim --policy learned``.

    patchmon sim dataset --out DIR --train 60 --clean 0 --eval-per-class 0 --rack 0 \\
        --unseen-per-class 0 --unseen-rack 0          # clean scripted demonstrations
    patchmon train-policy --task towel --data DIR --out towel.pt [--steps N] [--resume]
    patchmon bench sim --policy learned [--checkpoints DIR]   # clean success vs the experts

The demonstrations are the dataset's clean episodes (splits ``train`` and ``clean``) in which
the task's arm succeeded; their image features (frozen EfficientNet-Lite0) are computed once and
cached in ``DIR/.act_cache``. Training writes ``--out`` and a resume state beside it every
``--eval-every`` steps; ``--resume`` continues an interrupted (or extends a finished) run. The
backend is where the encoder (``monitor``) meets the policy (``policies``): this module builds
the one and hands it to the other.
"""

from __future__ import annotations

import logging
import os
import time
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table

from patchmon.errors import ConfigError
from patchmon.outputs import check_output
from patchmon.settings import default_threads

log = logging.getLogger(__name__)
console = Console()
err = Console(stderr=True)
TASKS = ("towel", "cup_rack")


def _default_threads() -> int:
    return default_threads()


def _progress() -> Progress:
    return Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeRemainingColumn(),
        TextColumn("{task.fields[figures]}"),
        console=err,
    )


def _bar(prog: Progress, name: str, total: int | None = None):
    """A new bar on ``prog`` and its ``progress(k, n)`` callback."""
    tid = prog.add_task(name, total=total, figures="")
    return lambda k, n: prog.update(tid, completed=k, total=n)


def train_policy_cmd(
    task: Annotated[str, typer.Option("--task", help="towel | cup_rack")],
    data: Annotated[Path, typer.Option("--data", help="A dataset folder (patchmon sim dataset).")],
    out: Annotated[Path, typer.Option("--out", "-o", help="The policy checkpoint (.pt).")],
    steps: Annotated[int, typer.Option(min=1, help="Optimizer steps in all.")] = 4000,
    batch_size: Annotated[int, typer.Option(min=1, help="Samples per step.")] = 64,
    lr: Annotated[float, typer.Option(help="Peak learning rate (AdamW).")] = 3e-4,
    beta: Annotated[float, typer.Option(help="KL weight of the CVAE (ACT: 10).")] = 10.0,
    every: Annotated[
        int, typer.Option(min=1, help="Use every N-th demo frame as a sample (features cached).")
    ] = 2,
    val_fraction: Annotated[float, typer.Option(help="Episodes held out for validation.")] = 0.1,
    eval_every: Annotated[
        int, typer.Option(min=1, help="Steps between validation + checkpoint writes.")
    ] = 250,
    seed: Annotated[int, typer.Option(help="Random seed of the initialisation and batches.")] = 0,
    threads: Annotated[
        int, typer.Option(min=1, help="Torch threads (PATCHMON_THREADS; 1 on a busy machine).")
    ] = _default_threads(),
    resume: Annotated[
        bool, typer.Option("--resume", help="Continue from --out's training state.")
    ] = False,
    force: Annotated[bool, typer.Option("--force", help="Replace an existing --out.")] = False,
) -> None:
    """Train the learned ACT-style policy of one task on clean scripted demonstrations."""
    import torch

    from drivers.sim.tasks import TASK_ARM
    from monitor.encoders import make_encoder
    from patchmon.dataset import Dataset
    from policies.act.demos import load_demos
    from policies.act.train import TrainConfig, train_policy, train_state_path

    if task not in TASKS:
        raise ConfigError(f"--task must be one of {TASKS}, got {task!r}")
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
    with _progress() as prog:
        demos = load_demos(data, arm, encoder, every=every, progress=_bar(prog, "demo features"))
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
    """Clean success of the learned policies (``bench sim --policy learned``): a
    :class:`backend.bench.sim.SuccessReport` over ``episodes`` randomised C1 episodes (seeds
    ``seed …``); ``checkpoints`` from :func:`policies.act.sim.load_task_checkpoints`."""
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
    """``patchmon bench sim --policy learned``: the learned policies' clean success beside the
    scripted experts' on the same seeds, printed as a table; returns the figures. The
    checkpoints (``<folder>/act_<task>.pt``) are loaded and checked before any episode runs,
    so a missing or damaged one is one error line, not a failure minutes in. ``ensemble``:
    the temporal-ensembling weight decay (None: the cell's default,
    :data:`policies.act.sim.ENSEMBLE`), ``no_ensemble``: play each chunk as planned."""
    import torch

    from backend.bench.sim import machine, policy_success
    from drivers.sim.tasks import TASK_ARM
    from policies.act.sim import ENSEMBLE, default_checkpoint, load_task_checkpoints

    if no_ensemble and ensemble is not None:
        raise ConfigError("give --ensemble M or --no-ensemble, not both")
    ensemble = None if no_ensemble else ENSEMBLE if ensemble is None else ensemble

    if task not in (*TASKS, "both"):
        raise ConfigError(f"--task must be one of {(*TASKS, 'both')}, got {task!r}")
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
    with _progress() as prog:
        scripted = policy_success(
            episodes, seed, task=task, progress=_bar(prog, "scripted experts", episodes)
        )
        learned = learned_success(
            episodes,
            seed,
            cks,
            task=task,
            replan_every=replan_every,
            ensemble=ensemble,
            progress=_bar(prog, "learned policies", episodes),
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


__all__ = ["bench_sim_learned", "learned_success", "train_policy_cmd"]
