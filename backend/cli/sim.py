"""``patchmon sim record|session|dataset``: the simulated two-Piper cell's episodes, closed-loop
sessions and the benchmark dataset."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import typer
from rich.markup import escape
from rich.table import Table

from backend.cli._common import (
    DATA,
    MAX_COUNT,
    MAX_THREADS,
    MAX_WORKERS,
    SEED_MAX,
    SETTINGS,
    ApproveAfterOpt,
    BeliefFillOpt,
    CheckpointsOpt,
    ForceOpt,
    ImageFormatOpt,
    LongestOpt,
    MonitorCkptOpt,
    MonitorOpt,
    OutMcapOpt,
    PolicyOpt,
    ScenarioOpt,
    SecondsOpt,
    SeedOpt,
    TargetArmOpt,
    TaskOpt,
    ThreadsOpt,
    VariantOpt,
    acting_policies,
    bar,
    check_image_format,
    console,
    episode_config,
    episode_seconds,
    names,
    one_of,
    option_groups,
    progress,
    set_threads,
)
from patchmon.errors import ConfigError
from patchmon.outputs import atomic_output, check_output, check_resumable_dir

sim_app = typer.Typer(no_args_is_help=True, help="The simulated two-Piper cell.")

DATASET_SEED_MAX = (SEED_MAX - 700_000) // 10_000
"""An episode's seed is its split's base (≤ 600 000) + 10 000 × the dataset seed + its index
(``drivers.sim.dataset``): this keeps every one a 32-bit seed."""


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


@dataclass(frozen=True)
class Episode:
    """The episode options of ``sim record`` and ``sim session`` (each with its defaults)."""

    task: TaskOpt = "both"
    scenario: ScenarioOpt = "C1"
    seconds: SecondsOpt = 13.0
    seed: SeedOpt = 0

    def config(self, **kw):
        """The episode's :class:`~drivers.sim.episode.EpisodeConfig` (``kw``: its other fields)."""
        return episode_config(**dataclasses.asdict(self), **kw)


@dataclass(frozen=True)
class SessionEpisode(Episode):
    """A session's episode: ``--seconds`` is its longest."""

    seconds: LongestOpt = 20.0


def _target_arm(target_arm: str | None) -> None:
    from patchmon.contracts import ARMS

    if target_arm is not None:
        one_of("--target-arm", target_arm, ARMS)


@sim_app.command("record")
@option_groups
def sim_record(
    out: OutMcapOpt,
    episode: Episode = Episode(),
    appearance: Annotated[str, typer.Option(help="train | unseen | drift")] = "train",
    target_arm: TargetArmOpt = None,
    variant: VariantOpt = None,
    image_format: ImageFormatOpt = "jpeg",
    policy: PolicyOpt = "scripted",
    checkpoints: CheckpointsOpt = None,
    threads: ThreadsOpt = 1,
    force: ForceOpt = False,
) -> None:
    """Record one simulated episode to an MCAP file (its metadata says which policy acted)."""
    from drivers.sim.dataset import record_episode

    episode_seconds("--seconds", episode.seconds)
    check_image_format(image_format)
    _target_arm(target_arm)
    check_output(out, force=force)
    factory = acting_policies(policy, checkpoints, threads)
    cfg = episode.config(
        appearance=appearance, target_arm=target_arm, variant=variant, policy=policy
    )
    part = out.with_name(out.name + ".part")  # record_episode's temporary
    try:
        with progress() as prog:
            what = f"{episode.scenario} {episode.task} seed {episode.seed}"
            tick = bar(prog, what, int(episode.seconds * 30))
            result = record_episode(
                cfg, out, image_format=image_format, progress=tick, policies=factory
            )
    except BaseException:  # an error or Ctrl-C: no half-written .part left behind
        part.unlink(missing_ok=True)
        raise
    _print_result(result, out)


@sim_app.command("session")
@option_groups
def sim_session(
    out: OutMcapOpt,
    episode: SessionEpisode = SessionEpisode(scenario="C4", seed=7),
    target_arm: TargetArmOpt = None,
    variant: VariantOpt = None,
    monitor: MonitorOpt = "patch",
    ckpt: MonitorCkptOpt = None,
    modes: Annotated[
        str, typer.Option(help="Recovery sources offered: self_recovery,peer_robot_int,human_int")
    ] = "self_recovery,peer_robot_int,human_int",
    approve_after: ApproveAfterOpt = 1.0,
    belief_fill: BeliefFillOpt = "memory",
    jpeg_quality: Annotated[int, typer.Option(min=1, max=100, help="Image quality.")] = 90,
    policy: PolicyOpt = "scripted",
    checkpoints: CheckpointsOpt = None,
    threads: ThreadsOpt = SETTINGS.threads,
    force: ForceOpt = False,
) -> None:
    """Record one closed-loop session of the simulated cell: the monitor, the router and the
    recovery skills acting (frames + /monitor/<arm> + /router/<arm>), for review."""
    from backend.runtime.executor import ExecutorConfig
    from backend.runtime.session import build_monitor, run_sim_session
    from patchmon.contracts import DECISION_MODES

    episode_seconds("--seconds", episode.seconds)
    _target_arm(target_arm)
    chosen = names(modes)
    for m in chosen:
        one_of("--modes", m, [x for x in DECISION_MODES if x not in ("run", "hold")])
    one_of("--belief-fill", belief_fill, ("memory", "prediction"))
    check_output(out, force=force)
    set_threads(threads)
    factory = acting_policies(policy, checkpoints, threads)
    cfg = episode.config(target_arm=target_arm, variant=variant, policy=policy)
    mon = build_monitor(monitor, checkpoint=ckpt, belief_fill=belief_fill)
    with atomic_output(out, force=force) as tmp:
        res = run_sim_session(
            cfg,
            mon,
            executor=ExecutorConfig(approve_after_s=approve_after),
            modes=chosen,
            record=tmp,
            jpeg_quality=jpeg_quality,
            policies=factory,
        )
    for e in res.events:
        console.print(f"{e.t:6.2f} s  {e.arm:5s}  {e.from_mode} → {e.to_mode}  {escape(e.reason)}")
    console.print(
        f"success {res.success}; {res.n_ticks} ticks, {res.wall_seconds:.0f} s; wrote {out} "
        f"({out.stat().st_size / 2**20:.1f} MB)"
    )


@sim_app.command("dataset")
def sim_dataset(
    out: Annotated[
        Path, typer.Option("--out", "-o", help="Dataset folder (PATCHMON_DATA_DIR/sim).")
    ] = DATA,
    train: Annotated[
        int, typer.Option(min=0, max=MAX_COUNT, help="D_train episodes (clean rollouts).")
    ] = 16,
    clean: Annotated[
        int, typer.Option(min=0, max=MAX_COUNT, help="D_clean episodes (baseline calibration).")
    ] = 6,
    eval_per_class: Annotated[
        int,
        typer.Option(
            min=0, max=MAX_COUNT, help="Eval episodes per class (and per target arm for C3/C4)."
        ),
    ] = 6,
    rack: Annotated[
        int, typer.Option(min=0, max=MAX_COUNT, help="Eval rack-knocked-down episodes.")
    ] = 4,
    unseen_per_class: Annotated[
        int, typer.Option(min=0, max=MAX_COUNT, help="Unseen-appearance episodes per class/arm.")
    ] = 3,
    unseen_rack: Annotated[
        int, typer.Option(min=0, max=MAX_COUNT, help="Unseen-appearance rack episodes.")
    ] = 2,
    seconds: SecondsOpt = 13.0,
    stress: Annotated[
        int,
        typer.Option(
            min=0,
            max=MAX_COUNT,
            help="Stress-split episodes per case (drifted top camera, near misses, new "
            "obstacle shapes and colours); 0: none.",
        ),
    ] = 0,
    seed: Annotated[
        int,
        typer.Option(
            min=0, max=DATASET_SEED_MAX, help="Dataset seed (offsets every episode seed)."
        ),
    ] = 0,
    workers: Annotated[
        int,
        typer.Option(min=1, max=MAX_WORKERS, help="Parallel episode processes (PATCHMON_WORKERS)."),
    ] = SETTINGS.workers,
    image_format: ImageFormatOpt = "jpeg",
    policy: PolicyOpt = "scripted",
    checkpoints: CheckpointsOpt = None,
    threads: Annotated[
        int,
        typer.Option(
            min=1, max=MAX_THREADS, help="--policy learned: torch threads per episode process."
        ),
    ] = 1,
    fresh: Annotated[bool, typer.Option(help="Rebuild episodes already on disk.")] = False,
    force: Annotated[
        bool, typer.Option("--force", help="Write into an existing folder that is not a dataset.")
    ] = False,
) -> None:
    """Build D_train, D_clean, labelled C1–C4/rack evaluation episodes and the unseen split.

    Resumable: a rerun keeps the episodes on disk and records the rest (--fresh rebuilds them).

    An existing dataset folder (manifest.json or split folders) is continued without --force.

    Any other non-empty folder needs --force.
    """
    from drivers.sim.dataset import DatasetSizes, build_dataset, plan_dataset
    from patchmon.dataset import MANIFEST, SPLITS

    episode_seconds("--seconds", seconds)
    check_image_format(image_format)
    check_resumable_dir(out, what="dataset folder", marker=MANIFEST, allowed=SPLITS, force=force)
    sizes = DatasetSizes(
        train, clean, eval_per_class, rack, unseen_per_class, unseen_rack, seconds, stress
    )
    factory = acting_policies(policy, checkpoints, threads)
    total = len(plan_dataset(sizes, seed, policy))
    if total == 0:
        raise ConfigError("nothing to build: every episode count is 0")
    with progress() as prog:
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
            policy=policy,
            policies=factory,
        )
    t = Table(title=f"dataset → {out} ({policy} policy)")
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
