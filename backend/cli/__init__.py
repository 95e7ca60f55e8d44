"""``patchmon``: the one command-line entry point.

    patchmon demo                         the main job: the dashboard on the simulated cell
    patchmon serve                        the dashboard (REST app, live cell, live view)
    patchmon demo --headless              record + score one simulated episode (no browser)
    patchmon sim record ...               record one simulated episode to MCAP
    patchmon sim dataset --out DIR        build the benchmark dataset (train/clean/eval/unseen)
    patchmon recording info FILE.mcap     what a recording holds (and whether it is intact)
    patchmon train / replay               fit PATCH on a dataset / run it over a recording
    patchmon bench sim|speed|offline      benchmarks
    patchmon policy serve                 the simulated cell's policies over LeRobot's gRPC protocol
    patchmon calibrate intrinsics|extrinsics  camera model / arm base poses into the cell TOML

Errors are reported as one clear line on stderr (``error: ...``, exit code 2), never a bare
traceback: every :class:`patchmon.errors.PatchmonError`, a usage error, and the stdlib errors
of a bad input (a missing file, a bad value). Anything else is a bug and keeps its traceback.

Outputs: options are checked before any work starts, and an existing output file is replaced
only with ``--force``. The folders of ``sim dataset`` and ``bench offline`` are resumable: an
existing folder of the same kind is continued without ``--force``. ``demo`` replaces its own
default outputs (``out/demo.*``). Shared defaults (monitor stride, threads, workers, data
folder) come from :func:`patchmon.settings.get_settings` (``PATCHMON_*`` environment variables).
"""

from __future__ import annotations

import importlib.util
import json
import logging
import math
import os
import sys
from collections.abc import Iterable
from pathlib import Path
from typing import Annotated

os.environ.setdefault("MUJOCO_GL", "egl")

import typer  # noqa: E402
from rich.console import Console  # noqa: E402
from rich.markup import escape  # noqa: E402
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn  # noqa: E402
from rich.table import Table  # noqa: E402

# typer (>= 0.2x) vendors click: its usage errors are these classes, not the `click` package's
from typer._click.exceptions import ClickException, NoArgsIsHelpError, UsageError  # noqa: E402

from backend.cli import admin as cli_admin  # noqa: E402
from backend.cli import calibrate as cli_calibrate  # noqa: E402
from backend.cli import policy as cli_policy  # noqa: E402
from backend.cli import train_policy as cli_train_policy  # noqa: E402
from patchmon.errors import CheckpointError, ConfigError, PatchmonError  # noqa: E402
from patchmon.outputs import atomic_output, check_output, check_resumable_dir  # noqa: E402
from patchmon.settings import DEFAULTS, Settings, get_settings  # noqa: E402

console = Console(stderr=False)
err = Console(stderr=True)


def _settings() -> tuple[Settings, ConfigError | None]:
    """The settings for the options' defaults; a bad value is reported by :func:`main`."""
    try:
        return get_settings(), None
    except ConfigError as exc:
        return DEFAULTS, exc


SETTINGS, _SETTINGS_ERROR = _settings()
DATA = SETTINGS.data_dir / "sim"
"""The simulated dataset's default folder (``<data_dir>/sim``)."""
DEMO_OUT = Path("out/demo.mcap")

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
app.add_typer(cli_admin.db_app, name="db")
app.add_typer(cli_admin.users_app, name="users")
app.add_typer(cli_policy.policy_app, name="policy")
app.add_typer(cli_calibrate.calibrate_app, name="calibrate")
app.command("train-policy")(cli_train_policy.train_policy_cmd)

CliError = ConfigError
"""Kept for callers of the old name: a bad option is a :class:`~patchmon.errors.ConfigError`."""

ForceOpt = Annotated[bool, typer.Option("--force", help="Replace an existing output.")]
PolicyOpt = Annotated[
    str,
    typer.Option(
        help="Who acts: scripted (the tasks' experts) | learned (the ACT-style policies)."
    ),
]
PolicyCkptOpt = Annotated[
    Path | None,
    typer.Option(
        "--checkpoints",
        help="--policy learned: folder of act_<task>.pt (default: the shipped ones).",
    ),
]
ThreadsOpt = Annotated[
    int, typer.Option(min=1, help="Torch threads (PATCHMON_THREADS; 1 on a busy machine).")
]


# --------------------------------------------------------------------------- validation


def _choice(option: str, value: str, allowed: Iterable[str]) -> str:
    allowed = list(allowed)
    if value not in allowed:
        raise ConfigError(f"{option} {value!r} is not allowed; choose one of: {', '.join(allowed)}")
    return value


def _seconds(option: str, seconds: float, rate_hz: float = 30.0) -> float:
    """An episode length that holds at least one frame at ``rate_hz``."""
    if not (math.isfinite(seconds) and seconds > 0 and round(seconds * rate_hz) >= 1):
        raise ConfigError(
            f"{option} {seconds:g} is too short for one frame at {rate_hz:g} Hz; "
            f"give at least {1 / rate_hz:.3f} s"
        )
    return seconds


def _image_format(value: str) -> str:
    from patchmon.recording import IMAGE_FORMATS

    return _choice("--image-format", value, IMAGE_FORMATS)


def _existing_file(option: str, path: Path, what: str) -> Path:
    if not path.exists():
        raise ConfigError(f"{option} {path} not found; give the path of {what}")
    if not path.is_file():
        raise ConfigError(f"{option} {path} is not a file; give the path of {what}")
    return path


def _recording(path: Path):
    """Open a recording that holds at least one frame (a clear error otherwise)."""
    from patchmon.recording import RecordingError, RecordingReader

    _existing_file("recording", path, "an .mcap recording")
    reader = RecordingReader(path)
    if reader.n_frames == 0:
        raise RecordingError(path, "holds no frames; record an episode with `patchmon sim record`")
    return reader


def _train_dataset(data: Path, splits: Iterable[str] = (), policy: str | None = None):
    """Open a dataset that has D_train episodes (and every one of ``splits``), of the
    ``policy`` kind where given."""
    from patchmon.dataset import Dataset

    ds = Dataset.open(data)
    if policy is not None:
        ds.require_policy(policy)
    for split in ("train", *splits):
        ds.paths(split, require=True)
    return ds


def _check_ckpt(path: Path) -> Path:
    """A cheap look at a checkpoint before a long job: a file in torch's (zip) format. Its kind
    is checked by the loader."""
    import zipfile

    _existing_file("--ckpt", path, "a PATCH checkpoint (.pt from `patchmon train`)")
    if not zipfile.is_zipfile(path):
        raise CheckpointError(
            f"{path} is not a torch checkpoint file; give a .pt written by `patchmon train`"
        )
    return path


def _threads(n: int) -> None:
    import torch

    torch.set_num_threads(n)


def _progress() -> Progress:
    return Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeRemainingColumn(),
        console=err,
        transient=False,
    )


def _stage_ticker(prog: Progress):
    """A ``progress(stage, k, n)`` callback drawing one bar per stage."""
    tasks: dict[str, int] = {}

    def tick(stage: str, k: int, n: int) -> None:
        if stage not in tasks:
            tasks[stage] = prog.add_task(stage, total=n)
        prog.update(tasks[stage], completed=k, total=n)

    return tick


@app.callback()
def _main(
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help="Debug logging.")] = False,
) -> None:
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.WARNING,
        format="%(levelname)s %(name)s: %(message)s",
    )


# --------------------------------------------------------------------------- sim


def _policies(policy: str, checkpoints: Path | None, threads: int = 1):
    """The policy factory of ``--policy`` (None: the scripted experts), checked now."""
    from backend.runtime.policy_kinds import policy_factory

    return policy_factory(policy, checkpoints=checkpoints, threads=threads)


def _episode_config(**kw):
    from drivers.sim.episode import EpisodeConfig

    try:
        return EpisodeConfig(**kw)
    except ValueError as exc:
        raise ConfigError(str(exc)) from exc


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
    appearance: Annotated[str, typer.Option(help="train | unseen | drift")] = "train",
    target_arm: Annotated[
        str | None, typer.Option(help="C3/C4: left | right (default: by seed).")
    ] = None,
    variant: Annotated[
        str | None, typer.Option(help="Obstacle variant (hand, towel, box, foam, clutter...).")
    ] = None,
    image_format: Annotated[str, typer.Option(help="jpeg | png (lossless)")] = "jpeg",
    policy: PolicyOpt = "scripted",
    checkpoints: PolicyCkptOpt = None,
    threads: ThreadsOpt = 1,
    force: ForceOpt = False,
) -> None:
    """Record one simulated episode to an MCAP file (its metadata says which policy acted)."""
    from drivers.sim.dataset import record_episode
    from patchmon.contracts import ARMS

    _seconds("--seconds", seconds)
    _image_format(image_format)
    if target_arm is not None:
        _choice("--target-arm", target_arm, ARMS)
    check_output(out, force=force)
    factory = _policies(policy, checkpoints, threads)
    cfg = _episode_config(
        task=task,
        scenario=scenario,
        seconds=seconds,
        seed=seed,
        appearance=appearance,
        target_arm=target_arm,
        variant=variant,
        policy=policy,
    )
    part = out.with_name(out.name + ".part")  # record_episode's temporary
    try:
        with _progress() as prog:
            tid = prog.add_task(f"{scenario} {task} seed {seed}", total=int(seconds * 30))
            result = record_episode(
                cfg,
                out,
                image_format=image_format,
                progress=lambda k, n: prog.update(tid, completed=k, total=n),
                policies=factory,
            )
    except BaseException:  # an error or Ctrl-C: no half-written .part left behind
        part.unlink(missing_ok=True)
        raise
    _print_result(result, out)


@sim_app.command("session")
def sim_session(
    out: Annotated[Path, typer.Option("--out", "-o", help="Output .mcap file.")],
    task: Annotated[str, typer.Option(help="towel | cup_rack | both")] = "both",
    scenario: Annotated[str, typer.Option(help="C1 | C2 | C3 | C4 | rack")] = "C4",
    seconds: Annotated[float, typer.Option(help="Longest episode (sim seconds).")] = 20.0,
    seed: Annotated[int, typer.Option(help="Randomises objects and the disturbance.")] = 7,
    target_arm: Annotated[
        str | None, typer.Option(help="C3/C4: left | right (default: by seed).")
    ] = None,
    variant: Annotated[str | None, typer.Option(help="Obstacle variant (hand, box, ...).")] = None,
    monitor: Annotated[str, typer.Option(help="patch, none, or a fitted baseline.")] = "patch",
    ckpt: Annotated[Path | None, typer.Option(help="The monitor's checkpoint.")] = None,
    modes: Annotated[
        str, typer.Option(help="Recovery sources offered: self_recovery,peer_robot_int,human_int")
    ] = "self_recovery,peer_robot_int,human_int",
    approve_after: Annotated[
        float, typer.Option(min=0.0, help="Approve a human intervention after this many s.")
    ] = 1.0,
    belief_fill: Annotated[str, typer.Option(help="PATCH's belief fill: memory | prediction")] = (
        "memory"
    ),
    jpeg_quality: Annotated[int, typer.Option(min=1, max=100, help="Image quality.")] = 90,
    policy: PolicyOpt = "scripted",
    checkpoints: PolicyCkptOpt = None,
    threads: ThreadsOpt = SETTINGS.threads,
    force: ForceOpt = False,
) -> None:
    """Record one closed-loop session of the simulated cell: the monitor, the router and the
    recovery skills acting (frames + /monitor/<arm> + /router/<arm>), for review."""
    from backend.runtime.executor import ExecutorConfig
    from backend.runtime.session import run_sim_session
    from monitor import make_monitor
    from patchmon.contracts import ARMS, DECISION_MODES

    _seconds("--seconds", seconds)
    if target_arm is not None:
        _choice("--target-arm", target_arm, ARMS)
    chosen = tuple(m.strip() for m in modes.split(",") if m.strip())
    for m in chosen:
        _choice("--modes", m, [x for x in DECISION_MODES if x not in ("run", "hold")])
    _choice("--belief-fill", belief_fill, ("memory", "prediction"))
    check_output(out, force=force)
    _threads(threads)
    factory = _policies(policy, checkpoints, threads)
    cfg = _episode_config(
        task=task,
        scenario=scenario,
        seconds=seconds,
        seed=seed,
        target_arm=target_arm,
        variant=variant,
        policy=policy,
    )
    mon = make_monitor(monitor, checkpoint=ckpt)
    if hasattr(mon, "with_config"):
        mon = mon.with_config(belief_fill=belief_fill)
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
    train: Annotated[int, typer.Option(min=0, help="D_train episodes (clean rollouts).")] = 16,
    clean: Annotated[int, typer.Option(min=0, help="D_clean episodes (baseline calibration).")] = 6,
    eval_per_class: Annotated[
        int, typer.Option(min=0, help="Eval episodes per class (and per target arm for C3/C4).")
    ] = 6,
    rack: Annotated[int, typer.Option(min=0, help="Eval rack-knocked-down episodes.")] = 4,
    unseen_per_class: Annotated[
        int, typer.Option(min=0, help="Unseen-appearance episodes per class/arm.")
    ] = 3,
    unseen_rack: Annotated[int, typer.Option(min=0, help="Unseen-appearance rack episodes.")] = 2,
    seconds: Annotated[float, typer.Option(help="Episode length (sim seconds).")] = 13.0,
    stress: Annotated[
        int,
        typer.Option(
            min=0,
            help="Stress-split episodes per case (drifted top camera, near misses, new "
            "obstacle shapes and colours); 0: none.",
        ),
    ] = 0,
    seed: Annotated[int, typer.Option(help="Dataset seed (offsets every episode seed).")] = 0,
    workers: Annotated[
        int, typer.Option(min=1, help="Parallel episode processes (PATCHMON_WORKERS).")
    ] = SETTINGS.workers,
    image_format: Annotated[str, typer.Option(help="jpeg | png")] = "jpeg",
    policy: PolicyOpt = "scripted",
    checkpoints: PolicyCkptOpt = None,
    threads: Annotated[
        int,
        typer.Option(min=1, help="--policy learned: torch threads per episode process."),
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

    _seconds("--seconds", seconds)
    _image_format(image_format)
    check_resumable_dir(out, what="dataset folder", marker=MANIFEST, allowed=SPLITS, force=force)
    sizes = DatasetSizes(
        train, clean, eval_per_class, rack, unseen_per_class, unseen_rack, seconds, stress
    )
    factory = _policies(policy, checkpoints, threads)
    total = len(plan_dataset(sizes, seed, policy))
    if total == 0:
        raise ConfigError("nothing to build: every episode count is 0")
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


# --------------------------------------------------------------------------- recordings


@rec_app.command("info")
def recording_info(path: Annotated[Path, typer.Argument(help="An .mcap recording.")]) -> None:
    """Summarise a recording: cell, episode, frames, labels; reports damage with its offset."""
    from patchmon.recording import RecordingReader

    reader: RecordingReader = _recording(path)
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


# --------------------------------------------------------------------------- bench


@bench_app.command("sim")
def bench_sim(
    episodes: Annotated[
        int, typer.Option(min=1, help="Clean episodes for the policy success rate.")
    ] = 30,
    seconds: Annotated[float, typer.Option(help="Length of the speed-test episode.")] = 10.0,
    seed: Annotated[int, typer.Option(help="First seed.")] = 0,
    policy: Annotated[
        str, typer.Option(help="scripted | learned (the ACT-style policies, beside the experts)")
    ] = "scripted",
    checkpoints: Annotated[
        Path | None,
        typer.Option(help="--policy learned: folder of act_<task>.pt (default: the shipped ones)."),
    ] = None,
    task: Annotated[str, typer.Option(help="towel | cup_rack | both")] = "both",
    replan_every: Annotated[
        int, typer.Option(min=1, max=100, help="--policy learned: ticks between re-plans.")
    ] = 10,
    ensemble: Annotated[
        float | None,
        typer.Option(
            min=0, help="--policy learned: temporal-ensembling weight decay (default ACT's 0.01)."
        ),
    ] = None,
    no_ensemble: Annotated[
        bool, typer.Option("--no-ensemble", help="--policy learned: play each chunk as planned.")
    ] = False,
    threads: Annotated[
        int, typer.Option(min=1, help="--policy learned: torch threads (1 on a busy machine).")
    ] = SETTINGS.threads,
) -> None:
    """Frame-generation speed (all three cameras) and the scripted policies' clean success;
    with ``--policy learned``, the learned policies' clean success beside the scripted experts'
    on the same seeds (rendered episodes; no speed test)."""
    from backend.bench.sim import frame_speed, machine, policy_success

    _seconds("--seconds", seconds)
    _choice("--task", task, ("towel", "cup_rack", "both"))
    if _choice("--policy", policy, ("scripted", "learned")) == "scripted" and checkpoints:
        raise ConfigError("--checkpoints is for --policy learned (the scripted experts have none)")
    if policy == "learned":
        cli_train_policy.bench_sim_learned(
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
    with _progress() as prog:
        tid = prog.add_task("clean episodes", total=episodes)
        rep = policy_success(
            episodes, seed, task=task, progress=lambda k, n: prog.update(tid, completed=k)
        )
    for arm, name in (("left", "cup_rack"), ("right", "towel")):
        if arm not in rep.successes:
            continue
        console.print(
            f"{name} ({arm}) clean success: "
            f"[bold]{rep.successes[arm]}/{rep.n} = {rep.rate(arm):.1%}[/]"
            + (f"  failed seeds {rep.failures[arm]}" if rep.failures[arm] else "")
        )


@bench_app.command("calibration")
def bench_calibration(
    views: Annotated[int, typer.Option(min=6, help="Board views per fit (the tests use 12).")] = 16,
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
    with _progress() as prog:
        res = run(views, progress=_stage_ticker(prog))
    with atomic_output(out, force=force) as tmp:
        tmp.write_text(json.dumps(res, indent=2) + "\n")
    for t in tables(res):
        console.print(t)
    console.print(f"{res['wall_s']:.0f} s on {res['machine']} → {out}")


# --------------------------------------------------------------------------- monitor


def _default_ckpt() -> Path:
    """``monitor.DEFAULT_CHECKPOINT``, found without importing the monitor (and torch)."""
    spec = importlib.util.find_spec("monitor")
    root = Path(next(iter(spec.submodule_search_locations)))
    return root.resolve() / "checkpoints" / "patch_sim_default.pt"


DEFAULT_CKPT = _default_ckpt()


@app.command("train")
def train(
    out: Annotated[Path, typer.Option("--out", "-o", help="PATCH checkpoint to write.")],
    data: Annotated[
        Path, typer.Option("--data", help="Dataset folder from `patchmon sim dataset`.")
    ] = DATA,
    dynamics: Annotated[
        str, typer.Option(help="light | paper (the appendix architecture).")
    ] = "light",
    encoder: Annotated[str, typer.Option(help="effnet | effnet-shallow | dinov3")] = "effnet",
    encoder_weights: Annotated[Path | None, typer.Option(help="DINOv3 weights folder.")] = None,
    epochs: Annotated[int, typer.Option(min=1)] = 8,
    batch_size: Annotated[int, typer.Option(min=1)] = 32,
    lr: Annotated[float, typer.Option(help="Learning rate (> 0).")] = 1e-3,
    stride: Annotated[
        int,
        typer.Option(min=1, help="Monitor every k-th camera frame (PATCHMON_MONITOR_STRIDE)."),
    ] = SETTINGS.monitor_stride,
    seed: Annotated[int, typer.Option()] = 0,
    resume: Annotated[bool, typer.Option(help="Continue an interrupted run.")] = False,
    max_episodes: Annotated[
        int | None, typer.Option(min=1, help="Use at most N training episodes.")
    ] = None,
    log_sigma_min: Annotated[
        float, typer.Option(help="Floor of log σ (sensor-noise level).")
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
            help="Keep this stall / contact gate (N·m) instead of the one fitted from "
            "D_train's largest effort (the checkpoint notes both).",
        ),
    ] = None,
    threads: ThreadsOpt = SETTINGS.threads,
    force: ForceOpt = False,
) -> None:
    """Fit PATCH on D_train (no labels): F_θ per arm, then η (p99.5) and s_η; one checkpoint.

    The wrist views are encoded at the ``PATCHMON_WRIST_SIZE`` setting (256 or 128); the
    checkpoint keeps that size."""
    from monitor.encoders import ENCODERS
    from monitor.fit import DYNAMICS_PRESETS

    if not lr > 0:
        raise ConfigError(f"--lr {lr:g} must be positive (e.g. 1e-3)")
    _choice("--dynamics", dynamics, DYNAMICS_PRESETS)
    _choice("--encoder", encoder, ENCODERS)
    if encoder == "dinov3" and encoder_weights is None:
        raise ConfigError("--encoder dinov3 needs --encoder-weights DIR (a local DINOv3 folder)")
    if encoder_weights is not None and not encoder_weights.is_dir():
        raise ConfigError(f"--encoder-weights {encoder_weights} is not a folder")
    _train_dataset(data)
    check_output(out, force=force)
    _threads(threads)
    from monitor.patch import PatchConfig, fit_patch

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
        cache_dir=cache_dir,
        threads=threads,
        effort_gate=effort_gate,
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
    if ckpt is not None:
        _check_ckpt(ckpt)
    else:
        if not path.exists():
            raise ConfigError(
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
    arm: Annotated[str, typer.Option(help="Arm for the evidence trace: left | right.")] = "right",
    threads: ThreadsOpt = SETTINGS.threads,
    force: ForceOpt = False,
) -> None:
    """Run the PATCH monitor over a recording: a scores CSV (a row per frame and arm) and the
    evidence trace."""
    from monitor.replay import evidence_trace, replay
    from patchmon.contracts import ARMS

    _choice("--arm", arm, ARMS)
    fig = figure or out.with_suffix(".png")
    if fig.absolute() == out.absolute():
        raise ConfigError(f"--figure and --out are the same file ({out}); give two names")
    _recording(recording)
    check_output(out, force=force)
    check_output(fig, force=force)
    _threads(threads)
    mon = _load_monitor(ckpt)
    stride = mon.config.stride
    # both outputs appear together, complete, or not at all
    with atomic_output(out, force=force) as out_tmp, atomic_output(fig, force=force) as fig_tmp:
        with _progress() as prog:
            tid = prog.add_task(f"replay {recording.name}", total=None)
            res = replay(
                recording,
                mon,
                out_tmp,
                snapshot_every=15 * stride,
                snapshot_arm=arm,
                stride=stride,
                progress=lambda k, n: prog.update(tid, completed=k, total=n),
            )
        evidence_trace(
            res, fig_tmp, arm=arm, title=f"{recording.name} — PATCH evidence trace ({arm} arm)"
        )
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
    frames: Annotated[int, typer.Option(min=6, help="Monitor ticks to time (after warm-up).")] = 40,
    ckpt: Annotated[
        Path | None, typer.Option(help="The PATCH checkpoint to time (default: the shipped one).")
    ] = None,
    fiper: Annotated[
        Path | None,
        typer.Option(help="A fitted FIPER-style checkpoint (default: fitted on the bench frames)."),
    ] = None,
    rounds: Annotated[int, typer.Option(min=1, help="Interleaved timing rounds.")] = 3,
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
    import json

    from backend.bench.speed import WARMUP, component_results, speed_results, speed_table
    from drivers.sim.episode import EpisodeConfig, run_episode
    from patchmon.cell import load_cell

    # a bad checkpoint fails now, not after the episode is simulated
    stride = _load_monitor(ckpt).config.stride
    if fiper is not None:
        _check_ckpt(fiper)
    _threads(threads)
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


@bench_app.command("dashboard")
def bench_dashboard(
    out: Annotated[Path, typer.Option(help="Folder for dashboard.json and the server log.")] = Path(
        "out/bench_dashboard"
    ),
    minutes: Annotated[
        float, typer.Option(min=0.1, help="Whole run, split over the phases.")
    ] = 10.0,
    clients: Annotated[str, typer.Option(help="Browser clients per phase, e.g. 1,3.")] = "1,3",
    monitor: Annotated[str, typer.Option(help="The served monitor.")] = "patch",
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
) -> None:
    """Frame-to-browser latency (p50/p95), image rate per client, control-loop and monitor
    rates, backend CPU and memory of a real `patchmon serve` watched by headless Chromium."""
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
        client=_choice("--client", client, ("browser", "wire")),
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


@bench_app.command("offline")
def bench_offline(
    out: Annotated[
        Path,
        typer.Option("--out", "-o", help="Output folder: tables, window CSVs, models, figure."),
    ],
    data: Annotated[
        Path, typer.Option("--data", help="Dataset folder from `patchmon sim dataset`.")
    ] = DATA,
    splits: Annotated[str, typer.Option(help="Comma-separated splits to score.")] = "eval,unseen",
    methods: Annotated[
        str, typer.Option(help="Comma-separated method keys (default: all Table 1 rows).")
    ] = "",
    n_per_subset: Annotated[
        int, typer.Option(min=1, help="Windows per (task, class) subset.")
    ] = 50,
    epochs: Annotated[int, typer.Option(min=1, help="Latent-dynamics training epochs.")] = 2,
    workers: Annotated[
        int,
        typer.Option(min=1, help="Processes for features, fitting, scoring (PATCHMON_WORKERS)."),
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
    from backend.bench.offline import METHODS, OfflineConfig, run_offline

    keys = tuple(m.strip() for m in methods.split(",") if m.strip()) or tuple(METHODS)
    bad = sorted(set(keys) - set(METHODS))
    if bad:
        raise ConfigError(f"unknown methods {bad}; choose from {', '.join(METHODS)}")
    split_names = tuple(s.strip() for s in splits.split(",") if s.strip())
    if not split_names:
        raise ConfigError("--splits is empty; give e.g. eval,unseen")
    _choice("--policy", policy, ("scripted", "learned"))
    _train_dataset(data, split_names, policy)
    check_resumable_dir(
        out,
        what="benchmark folder",
        marker="run.json",
        allowed=("models", "windows", "table1*", "evidence_trace*"),
        force=force,
    )
    _threads(threads)
    cfg = OfflineConfig(
        splits=split_names,
        methods=keys,
        n_per_subset=n_per_subset,
        epochs=epochs,
        workers=workers,
        refit=refit,
        trace=trace,
    )
    with _progress() as prog:
        res = run_offline(data, out, cfg, progress=_stage_ticker(prog))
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


@bench_app.command("closed-loop")
def bench_closed_loop(
    out: Annotated[
        Path, typer.Option("--out", "-o", help="Output folder: table2.md|csv, episodes, models.")
    ],
    episodes: Annotated[
        int, typer.Option(min=1, help="Disturbed episodes per monitor (plus N//4 C3 and C2).")
    ] = 20,
    monitors: Annotated[
        str, typer.Option(help="Comma-separated: patch, fiper, rnd-a, none.")
    ] = "patch,fiper,rnd-a,none",
    data: Annotated[
        Path | None,
        typer.Option("--data", help="Dataset to fit the baselines on (if OUT/models has none)."),
    ] = None,
    seconds: Annotated[float, typer.Option(min=5.0, help="Longest episode (sim seconds).")] = 30.0,
    approve_after: Annotated[
        float, typer.Option(min=0.0, help="Auto-approve a human intervention after (s).")
    ] = 1.0,
    ckpt: Annotated[
        Path | None, typer.Option(help="PATCH checkpoint (default: the shipped one).")
    ] = None,
    workers: Annotated[int, typer.Option(min=1, help="Parallel sessions.")] = SETTINGS.workers,
    record: Annotated[
        bool, typer.Option(help="Record one PATCH session per disturbance kind (MCAP).")
    ] = True,
    belief_fill: Annotated[
        str, typer.Option(help="PATCH's eq. 6 fill: memory | prediction (the paper's).")
    ] = "memory",
    seed: Annotated[
        int,
        typer.Option(
            min=0,
            help="Episode split: 0 = the study split (seeds 500000+, the committed Table 2); "
            "1, 2, ... are development splits (seeds 500000 + 1000*N) to tune on.",
        ),
    ] = 0,
    policy: PolicyOpt = "scripted",
    checkpoints: PolicyCkptOpt = None,
    threads: Annotated[
        int, typer.Option(min=1, help="Torch threads per session process (1 with 2 workers).")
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

    _choice("--belief-fill", belief_fill, ("memory", "prediction"))
    keys = tuple(m.strip() for m in monitors.split(",") if m.strip())
    _choice_all = sorted(set(keys) - set(MONITORS))
    if _choice_all or not keys:
        raise ConfigError(f"--monitors {monitors!r}: choose from {', '.join(MONITORS)}")
    if ckpt is not None:
        _check_ckpt(ckpt)
    factory = _policies(policy, checkpoints, threads)
    if data is not None:
        _train_dataset(data, ("clean",), policy)
    check_resumable_dir(
        out,
        what="closed-loop folder",
        marker="run.json",
        allowed=("models", "recordings", "table2*", "episodes.json"),
        force=force,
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
    with _progress() as prog:
        res = run_closed_loop(out, cfg, progress=_stage_ticker(prog))
    console.print(format_table(res["table"]))
    console.print(f"{len(res['results'])} sessions in {res['wall_s'] / 60:.1f} min → {out}")


# --------------------------------------------------------------------------- demo


# --------------------------------------------------------------------------- serve


@app.command("serve")
def serve_cmd(
    host: Annotated[
        str | None, typer.Option(help="Address to bind (default 127.0.0.1: this machine only).")
    ] = None,
    port: Annotated[int | None, typer.Option(min=1, max=65535, help="HTTP port.")] = None,
    driver: Annotated[
        str,
        typer.Option(
            help="sim (the simulated cell), replay (recordings played back) or piper (a real "
            "rig of two Pipers over CAN: --cell; docs/hardware.md)."
        ),
    ] = "sim",
    recording: Annotated[
        Path | None,
        typer.Option(help="--driver replay: an .mcap recording or a folder of them."),
    ] = None,
    cell: Annotated[
        Path | None,
        typer.Option(
            "--cell",
            help="--driver piper: the rig's CELL.toml (arms, CAN channels, cameras, [piper], "
            "[policy.<arm>]; default: the shipped cell file).",
        ),
    ] = None,
    monitor: Annotated[str, typer.Option(help="patch, none, or a fitted baseline.")] = "patch",
    ckpt: Annotated[
        Path | None, typer.Option(help="The monitor's checkpoint (default: the shipped one).")
    ] = None,
    policy: PolicyOpt = "scripted",
    checkpoints: PolicyCkptOpt = None,
    threads: ThreadsOpt = SETTINGS.threads,
    autostart: Annotated[
        bool, typer.Option(help="Start the live cell's loop at once (sim, replay or rig).")
    ] = True,
) -> None:
    """The operator dashboard: the REST app, the live cell (executor, monitor, router) and the
    live 3D / image view, in one process, until Ctrl-C. Data (database, recordings) go to
    PATCHMON_DATA_DIR (default ./data)."""
    from backend.serve import serve

    _threads(threads)
    if ckpt is not None:
        _check_ckpt(ckpt)
    recordings: tuple[Path, ...] = ()
    if recording is not None:
        if driver != "replay":
            raise ConfigError("--recording is for --driver replay")
        if recording.is_dir():
            recordings = tuple(sorted(recording.glob("*.mcap")))
            if not recordings:
                raise ConfigError(f"{recording} holds no .mcap recording")
        else:
            recordings = (_recording(recording).path,)
    elif driver == "replay":
        raise ConfigError("--driver replay needs --recording FILE.mcap (or a folder of them)")
    if policy != "scripted" and driver != "sim":
        raise ConfigError(
            "--policy is for --driver sim (a replay plays its recorded policy; a rig's policies "
            "are its [policy.<arm>] servers)"
        )
    factory = _policies(policy, checkpoints, threads)
    serve(
        get_settings(),
        host=host,
        port=port,
        driver=_choice("--driver", driver, ("sim", "replay", "piper")),
        cell_path=cell,
        monitor=monitor,
        checkpoint=ckpt,
        autostart=autostart,
        recordings=recordings,
        echo=console.print,
        policy=policy,
        policies=factory,
    )


@app.command("demo")
def demo(
    headless: Annotated[
        bool,
        typer.Option(
            "--headless",
            help="No dashboard: record one episode and score it with PATCH (no browser needed).",
        ),
    ] = False,
    port: Annotated[int | None, typer.Option(min=1, max=65535, help="Dashboard port.")] = None,
    out: Annotated[Path, typer.Option(help="Where the demo recording goes.")] = DEMO_OUT,
    seconds: Annotated[float, typer.Option(help="Episode length.")] = 13.0,
    seed: Annotated[int, typer.Option()] = 7,
    threads: ThreadsOpt = SETTINGS.threads,
    force: Annotated[
        bool, typer.Option("--force", help="Replace existing outputs at a non-default --out.")
    ] = False,
) -> None:
    """The main job on the embedded default: the operator dashboard on the simulated two-Piper
    cell with the shipped PATCH checkpoint (`patchmon serve`; open the printed URL and log in).

    With --headless: run the simulated cell once (both tasks, a persistent obstruction in the
    towel arm's corridor), record it, summarise it, and run the PATCH monitor over it (scores
    CSV + evidence trace beside the recording). It replaces its own default outputs
    (out/demo.*) on every run; at another --out, existing files are replaced only with --force.
    """
    if not headless:
        serve_cmd(
            host=None,
            port=port,
            driver="sim",
            recording=None,
            cell=None,
            monitor="patch",
            ckpt=None,
            threads=threads,
            autostart=True,
        )
        return
    force = force or out.absolute() == DEMO_OUT.absolute()
    scores = out.with_suffix(".scores.csv")
    for path in (out, scores, scores.with_suffix(".png")):  # all refused before any work
        check_output(path, force=force)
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
        force=force,
    )
    recording_info(out)
    console.print("[bold]PATCH monitor[/] over the recording (shipped checkpoint):")
    replay_cmd(
        recording=out,
        out=scores,
        ckpt=None,
        figure=None,
        arm="right",
        threads=threads,
        force=force,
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
        if _SETTINGS_ERROR is not None:
            raise _SETTINGS_ERROR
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


if __name__ == "__main__":
    main()
