"""What the command modules share: the consoles, the settings behind the options' defaults, the
options written once as ``Annotated`` aliases, the checks run before any work starts, and the
progress bars (on stderr, so stdout holds the results)."""

from __future__ import annotations

import dataclasses
import functools
import importlib.util
import inspect
import math
import typing
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Annotated, Any, TypeVar

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

from patchmon.errors import CheckpointError, ConfigError
from patchmon.settings import DEFAULTS, Settings, get_settings

T = TypeVar("T")
console = Console(stderr=False)
err = Console(stderr=True)


def _settings() -> tuple[Settings, ConfigError | None]:
    """The settings for the options' defaults; a bad value is reported by ``main``."""
    try:
        return get_settings(), None
    except ConfigError as exc:
        return DEFAULTS, exc


SETTINGS, SETTINGS_ERROR = _settings()
DATA = SETTINGS.data_dir / "sim"
"""The simulated dataset's default folder (``<data_dir>/sim``)."""


def _default_ckpt() -> Path:
    """``monitor.DEFAULT_CHECKPOINT``, found without importing the monitor (and torch)."""
    spec = importlib.util.find_spec("monitor")
    root = Path(next(iter(spec.submodule_search_locations)))
    return root.resolve() / "checkpoints" / "patch_sim_default.pt"


DEFAULT_CKPT = _default_ckpt()
TASKS = ("towel", "cup_rack")
"""The simulated tasks, each with a learned policy (``drivers.sim.tasks.TASK_ARM``)."""

# Bounds of the numeric options, shown in --help: a typo (a negative count, 1e9 seconds, NaN)
# is refused before any work starts.
SEED_MAX = 2**32 - 1
"""Seeds are 0 … 2³²−1: numpy's generators refuse a negative seed, and 32 bits is what every
seeded library here takes."""
MAX_SECONDS = 600.0
"""The longest simulated episode (sim seconds; the study's episodes are 13–30 s)."""
MAX_EPISODES = 10_000
"""The most episodes one benchmark runs."""
MAX_COUNT = 1_000
"""The most episodes of one kind in a dataset (each split's seeds stay in their own block)."""
MAX_THREADS = 256
MAX_WORKERS = 256
MAX_WAIT_S = 3600.0
"""The longest wait an option sets (an approval, an answer's latency)."""

# --------------------------------------------------------------------------- options

OutMcapOpt = Annotated[Path, typer.Option("--out", "-o", help="Output .mcap file.")]
DataOpt = Annotated[
    Path, typer.Option("--data", help="Dataset folder from `patchmon sim dataset`.")
]
ForceOpt = Annotated[bool, typer.Option("--force", help="Replace an existing output.")]
TaskOpt = Annotated[str, typer.Option(help="towel | cup_rack | both")]
ScenarioOpt = Annotated[str, typer.Option(help="C1 | C2 | C3 | C4 | rack")]
SecondsOpt = Annotated[
    float, typer.Option(min=0.0, max=MAX_SECONDS, help="Episode length (sim seconds).")
]
LongestOpt = Annotated[
    float, typer.Option(min=0.0, max=MAX_SECONDS, help="Longest episode (sim seconds).")
]
SeedOpt = Annotated[
    int,
    typer.Option(min=0, max=SEED_MAX, help="Randomises objects, appearance and the disturbance."),
]
TargetArmOpt = Annotated[str | None, typer.Option(help="C3/C4: left | right (default: by seed).")]
VariantOpt = Annotated[
    str | None, typer.Option(help="Obstacle variant (hand, towel, box, foam, clutter...).")
]
ImageFormatOpt = Annotated[str, typer.Option(help="jpeg | png (lossless)")]
PolicyOpt = Annotated[
    str,
    typer.Option(
        help="Who acts: scripted (the tasks' experts) | learned (the ACT-style policies)."
    ),
]
CheckpointsOpt = Annotated[
    Path | None,
    typer.Option(
        "--checkpoints",
        help="--policy learned: folder of act_<task>.pt (default: the shipped ones).",
    ),
]
ThreadsOpt = Annotated[
    int,
    typer.Option(
        min=1, max=MAX_THREADS, help="Torch threads (PATCHMON_THREADS; 1 on a busy machine)."
    ),
]
MonitorOpt = Annotated[str, typer.Option(help="patch, none, or a fitted baseline.")]
MonitorCkptOpt = Annotated[
    Path | None, typer.Option(help="The monitor's checkpoint (default: the shipped one).")
]
PatchCkptOpt = Annotated[
    Path | None, typer.Option(help="PATCH checkpoint (default: the shipped one).")
]
ApproveAfterOpt = Annotated[
    float,
    typer.Option(
        min=0.0, max=MAX_WAIT_S, help="Auto-approve a human intervention after this many seconds."
    ),
]
BeliefFillOpt = Annotated[
    str, typer.Option(help="PATCH's belief fill (eq. 6): memory | prediction (the paper's).")
]
PortOpt = Annotated[int | None, typer.Option(min=1, max=65535, help="The dashboard's HTTP port.")]


def option_groups(command: Callable[..., Any]) -> Callable[..., Any]:
    """Expand each parameter of ``command`` whose default is a dataclass (an option group: its
    fields annotated with options) into those options, in place, the default's values theirs.
    Typer then calls the command with the group rebuilt, so an option block shared by several
    commands is written once, and each command gives it its own defaults."""
    sig = inspect.signature(command, eval_str=True)
    params: list[inspect.Parameter] = []
    groups: dict[str, Any] = {}
    for p in sig.parameters.values():
        if not dataclasses.is_dataclass(p.default):
            params.append(p.replace(kind=inspect.Parameter.KEYWORD_ONLY))
            continue
        groups[p.name] = p.default
        hints = typing.get_type_hints(type(p.default), include_extras=True)
        params += [
            inspect.Parameter(
                f.name,
                inspect.Parameter.KEYWORD_ONLY,
                default=getattr(p.default, f.name),
                annotation=hints[f.name],
            )
            for f in dataclasses.fields(p.default)
        ]

    @functools.wraps(command)
    def run(**kw: Any) -> Any:
        for name, default in groups.items():
            if name not in kw:  # typer's call (or Python's): the group's options one by one
                fields = [f.name for f in dataclasses.fields(default) if f.name in kw]
                kw[name] = dataclasses.replace(default, **{f: kw.pop(f) for f in fields})
        return command(**kw)

    run.__signature__ = sig.replace(parameters=params)  # type: ignore[attr-defined]
    return run


# --------------------------------------------------------------------------- checks


def one_of(option: str, value: str, allowed: Iterable[str]) -> str:
    """``value`` if it is one of ``allowed`` (else a clear error naming them)."""
    allowed = list(allowed)
    if value not in allowed:
        raise ConfigError(f"{option} {value!r} is not allowed; choose one of: {', '.join(allowed)}")
    return value


def names(text: str) -> tuple[str, ...]:
    """The non-empty items of a comma-separated option (``"a, b,"`` → ``("a", "b")``)."""
    return tuple(s.strip() for s in text.split(",") if s.strip())


def episode_seconds(option: str, value: float, rate_hz: float = 30.0) -> float:
    """An episode length that holds at least one frame at ``rate_hz``."""
    if not (math.isfinite(value) and value > 0 and round(value * rate_hz) >= 1):
        raise ConfigError(
            f"{option} {value:g} is too short for one frame at {rate_hz:g} Hz; "
            f"give at least {1 / rate_hz:.3f} s"
        )
    return value


def check_image_format(value: str) -> str:
    from patchmon.recording import IMAGE_FORMATS

    return one_of("--image-format", value, IMAGE_FORMATS)


def existing_file(option: str, path: Path, what: str) -> Path:
    if not path.exists():
        raise ConfigError(f"{option} {path} not found; give the path of {what}")
    if not path.is_file():
        raise ConfigError(f"{option} {path} is not a file; give the path of {what}")
    return path


def open_recording(path: Path):
    """Open a recording that holds at least one frame (a clear error otherwise)."""
    from patchmon.recording import RecordingError, RecordingReader

    existing_file("recording", path, "an .mcap recording")
    reader = RecordingReader(path)
    if reader.n_frames == 0:
        raise RecordingError(path, "holds no frames; record an episode with `patchmon sim record`")
    return reader


def train_dataset(data: Path, splits: Iterable[str] = (), policy: str | None = None):
    """Open a dataset that has D_train episodes (and every one of ``splits``), of the
    ``policy`` kind where given."""
    from patchmon.dataset import Dataset

    ds = Dataset.open(data)
    if policy is not None:
        ds.require_policy(policy)
    for split in ("train", *splits):
        ds.paths(split, require=True)
    return ds


def check_ckpt(path: Path) -> Path:
    """A cheap look at a checkpoint before a long job: a file in torch's (zip) format. Its kind
    is checked by the loader."""
    import zipfile

    existing_file("--ckpt", path, "a PATCH checkpoint (.pt from `patchmon train`)")
    if not zipfile.is_zipfile(path):
        raise CheckpointError(
            f"{path} is not a torch checkpoint file; give a .pt written by `patchmon train`"
        )
    return path


def load_monitor(ckpt: Path | None):
    """The PATCH monitor of ``--ckpt`` (default: the shipped checkpoint, said on stderr)."""
    from monitor.patch import PatchMonitor

    path = ckpt or DEFAULT_CKPT
    if ckpt is not None:
        check_ckpt(ckpt)
    else:
        if not path.exists():
            raise ConfigError(
                f"no --ckpt given and the shipped checkpoint {path} is missing; train one with "
                "`patchmon sim dataset --out data/sim` and "
                "`patchmon train --data data/sim --out CKPT`"
            )
        err.print(f"using the shipped checkpoint for the simulated cell: {path}")
    return PatchMonitor.from_checkpoint(path)


def set_threads(n: int) -> None:
    import torch

    torch.set_num_threads(n)


def acting_policies(policy: str, checkpoints: Path | None, threads: int = 1):
    """The policy factory of ``--policy`` (None: the scripted experts), checked now."""
    from backend.runtime.policy_kinds import policy_factory

    return policy_factory(policy, checkpoints=checkpoints, threads=threads)


def episode_config(**kw):
    """A simulated episode's config from the options (a bad combination is a clear error)."""
    from drivers.sim.episode import EpisodeConfig

    try:
        return EpisodeConfig(**kw)
    except ValueError as exc:
        raise ConfigError(str(exc)) from exc


# --------------------------------------------------------------------------- progress


def progress(*, figures: bool = False, transient: bool = False) -> Progress:
    """Bars on stderr: description, bar, k/n, time left (and a bar's ``figures`` field)."""
    extra = (TextColumn("{task.fields[figures]}"),) if figures else ()
    return Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeRemainingColumn(),
        *extra,
        console=err,
        transient=transient,
    )


def bar(prog: Progress, name: str, total: int | None = None) -> Callable[[int, int], None]:
    """A new bar on ``prog`` and its ``progress(k, n)`` callback."""
    tid = prog.add_task(name, total=total, figures="")
    return lambda k, n: prog.update(tid, completed=k, total=n)


def with_stage_bars(job: Callable[..., T], *args: Any) -> T:
    """``job(*args, progress=tick)`` drawing a bar for each stage that ``tick(stage, k, n)``
    names."""
    tasks: dict[str, int] = {}
    with progress() as prog:

        def tick(stage: str, k: int, n: int) -> None:
            if stage not in tasks:
                tasks[stage] = prog.add_task(stage, total=n)
            prog.update(tasks[stage], completed=k, total=n)

        return job(*args, progress=tick)
