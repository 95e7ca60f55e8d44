"""``patchmon dataset ...``: LeRobot datasets in and out (docs/datasets.md).

    patchmon dataset import-lerobot DIR --out OUT [--cell CELL.toml] [--split train]
                                        [--horizon 100] [--resize] [--force]
    patchmon dataset export-lerobot --out OUT (--data DIR [--split train,clean] |
                                    --db [--url URL] [--session ID ...]) [--vcodec h264|av1]

An import writes a patchmon dataset (``manifest.json`` + one MCAP recording per episode) that
``patchmon train --data OUT`` fits PATCH on; an export writes a LeRobotDataset v3.0 folder that
``lerobot.datasets.lerobot_dataset.LeRobotDataset(repo_id, root=OUT)`` loads.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from backend.cli._common import ForceOpt, console, with_stage_bars
from patchmon.errors import ConfigError
from patchmon.outputs import check_output

dataset_app = typer.Typer(no_args_is_help=True, help="LeRobot datasets in and out.")


@dataset_app.command("import-lerobot")
def import_lerobot_cmd(
    src: Annotated[Path, typer.Argument(help="A LeRobotDataset folder (v3.0 or v2.1).")],
    out: Annotated[Path, typer.Option("--out", "-o", help="The patchmon dataset to write.")],
    cell: Annotated[
        Path | None,
        typer.Option(help="Cell TOML (cameras, and the layout keys of its [policy.both] if any)."),
    ] = None,
    split: Annotated[
        str | None,
        typer.Option(help="Every episode's split (default: the dataset's own, else train)."),
    ] = None,
    horizon: Annotated[
        int, typer.Option(min=1, max=10_000, help="Rows of each reconstructed chunk.")
    ] = 100,
    resize: Annotated[
        bool, typer.Option(help="Scale frames to the cell cameras' resolution.")
    ] = False,
    policy: Annotated[
        str, typer.Option(help="The kind of policy that acted in the episodes.")
    ] = "lerobot",
    episodes: Annotated[
        str | None, typer.Option(help="Comma-separated episode indices (default: all).")
    ] = None,
    force: ForceOpt = False,
) -> None:
    """Import a LeRobot dataset as a patchmon dataset: one recording per episode, each row's
    policy chunk reconstructed from the episode's next --horizon actions."""
    from patchmon.cell import DEFAULT_CELL, load_cell
    from patchmon.lerobot_dataset import import_lerobot

    check_output(out, force=force, kind="dir")
    eps = None
    if episodes:
        try:
            eps = [int(x) for x in episodes.split(",") if x.strip()]
        except ValueError:
            raise ConfigError(
                f"--episodes must be comma-separated integers, got {episodes!r}"
            ) from None
    cfg = load_cell(cell or DEFAULT_CELL)
    res = with_stage_bars(
        lambda progress: import_lerobot(
            src,
            out,
            cfg,
            cell_file=cell,
            split=split,
            horizon=horizon,
            resize=resize,
            force=force,
            policy_kind=policy,
            episodes=eps,
            progress=progress,
        )  # fmt: skip
    )
    console.print(
        f"{res['path']}: {res['n_episodes']} episodes, {res['n_frames']} frames, "
        f"splits {res['splits']}",
        soft_wrap=True,
    )


@dataset_app.command("export-lerobot")
def export_lerobot_cmd(
    out: Annotated[Path, typer.Option("--out", "-o", help="The LeRobot folder to write.")],
    data: Annotated[Path | None, typer.Option(help="A patchmon dataset folder to export.")] = None,
    split: Annotated[str, typer.Option(help="Its splits, comma-separated.")] = "train,clean",
    db: Annotated[bool, typer.Option("--db", help="Export the dashboard's sessions.")] = False,
    url: Annotated[
        str | None, typer.Option(help="Database URL (default: the setting database_url).")
    ] = None,
    session: Annotated[
        list[int] | None,
        typer.Option(min=1, max=2**53 - 1, help="Session id (repeat; default: every ended one)."),
    ] = None,
    vcodec: Annotated[str, typer.Option(help="h264 | av1")] = "h264",
    force: ForceOpt = False,
) -> None:
    """Export recordings as a LeRobotDataset v3.0 folder: a dataset's splits (--data) or the
    dashboard's sessions (--db), with each approved human intervention marked."""
    from backend.cli._common import one_of

    one_of("--vcodec", vcodec, ("h264", "av1"))
    if (data is None) == (not db):
        raise ConfigError("give one source: --data DIR (a patchmon dataset) or --db (sessions)")
    check_output(out, force=force, kind="dir")
    if data is not None:
        from patchmon.dataset import Dataset
        from patchmon.lerobot_dataset import export_lerobot

        ds = Dataset.open(data)
        splits = [s for s in split.split(",") if s.strip()]
        paths = ds.paths(splits)
        if not paths:
            raise ConfigError(f"{data} has no episode in split(s) {', '.join(splits)}")
        rel = {ds.root / e["path"]: e for e in ds.entries(splits)}
        items = [(p, {"split": rel[p]["split"], "episode_id": rel[p]["episode_id"]}) for p in paths]
        res = with_stage_bars(
            lambda progress: export_lerobot(
                items, out, fps=ds.cell.rate_hz, vcodec=vcodec, force=force, progress=progress
            )
        )
    else:
        from backend.cli.admin import _migrated_store, _url
        from backend.data.export_lerobot import export_sessions_lerobot

        store = _migrated_store(_url(url))
        try:
            res = with_stage_bars(
                lambda progress: export_sessions_lerobot(
                    store, out, session or None, vcodec=vcodec, force=force, progress=progress
                )
            )
        finally:
            store.close()
    console.print(
        f"{res['path']}: {res['n_episodes']} episodes, {res['n_frames']} frames, "
        f"{res['n_segments']} human-intervention segments",
        soft_wrap=True,
    )
