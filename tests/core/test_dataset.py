"""Datasets in the core: a folder of recordings with a manifest; clear errors when it is not."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from patchmon.cell import CellConfig
from patchmon.dataset import (
    MANIFEST,
    Dataset,
    as_dataset,
    episodes,
    load_manifest,
    write_manifest,
)
from patchmon.errors import DatasetError


def write(root: Path, manifest: object) -> Path:
    root.mkdir(parents=True, exist_ok=True)
    (root / MANIFEST).write_text(manifest if isinstance(manifest, str) else json.dumps(manifest))
    return root


@pytest.fixture
def ds_root(tmp_path: Path, cell: CellConfig) -> Path:
    eps = [
        {"path": "train/b.mcap", "split": "train"},
        {"path": "train/a.mcap", "split": "train"},
        {"path": "eval/c.mcap", "split": "eval"},
        {"path": "dev/d.mcap", "split": "dev"},
    ]
    return write(
        tmp_path / "ds", {"version": 1, "seed": 3, "cell": cell.to_dict(), "episodes": eps}
    )


def test_open_and_query(ds_root: Path, cell: CellConfig) -> None:
    ds = Dataset.open(ds_root)
    assert ds.seed == 3 and ds.cell.to_dict() == cell.to_dict()
    assert ds.splits() == {"train": 2, "eval": 1, "dev": 1}
    assert ds.paths("train") == [ds_root / "train/a.mcap", ds_root / "train/b.mcap"]
    assert ds.relpaths(["eval", "dev"]) == ["dev/d.mcap", "eval/c.mcap"]
    assert [e["path"] for e in episodes(ds.manifest, "eval")] == ["eval/c.mcap"]
    assert as_dataset(ds) is ds and as_dataset(ds_root).manifest == ds.manifest


def test_a_missing_split(ds_root: Path) -> None:
    ds = Dataset.open(ds_root)
    assert ds.paths("unseen") == []
    with pytest.raises(DatasetError, match="no episode in split 'unseen'.*patchmon sim dataset"):
        ds.paths("unseen", require=True)


@pytest.mark.parametrize(
    ("content", "match"),
    [
        (None, "not found.*patchmon sim dataset"),
        ("{broken", "not valid JSON"),
        ("[1, 2]", "no 'episodes' list"),
        ({"episodes": [{"path": "x.mcap"}]}, "episode #0 lacks"),
    ],
)
def test_broken_manifests(tmp_path: Path, content: object, match: str) -> None:
    root = tmp_path / "ds"
    if content is None:
        root.mkdir()
    else:
        write(root, content)
    with pytest.raises(DatasetError, match=match):
        load_manifest(root)


def test_a_file_is_not_a_dataset(tmp_path: Path) -> None:
    (tmp_path / "f").write_text("x")
    with pytest.raises(DatasetError, match="is a file"):
        Dataset.open(tmp_path / "f")


def test_no_cell(tmp_path: Path) -> None:
    ds = Dataset.open(write(tmp_path / "ds", {"episodes": []}))
    with pytest.raises(DatasetError, match="no 'cell'"):
        _ = ds.cell


def test_write_manifest_is_whole_or_nothing(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    m = {"version": 1, "episodes": [{"path": "train/a.mcap", "split": "train"}]}
    path = write_manifest(tmp_path, m)
    assert path == tmp_path / MANIFEST and load_manifest(tmp_path) == m

    def fail(*args: object, **kwargs: object) -> str:
        raise KeyboardInterrupt

    monkeypatch.setattr(json, "dumps", fail)
    with pytest.raises(KeyboardInterrupt):
        write_manifest(tmp_path, {"episodes": []})
    monkeypatch.undo()
    assert load_manifest(tmp_path) == m and sorted(p.name for p in tmp_path.iterdir()) == [MANIFEST]
    with pytest.raises(DatasetError, match="episodes"):
        write_manifest(tmp_path, {"splits": {}})
