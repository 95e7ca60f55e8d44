"""Datasets of recordings, for any source: the simulated cell, a rig, a dashboard export.

A dataset is a folder of MCAP recordings with a ``manifest.json``::

    {"version": 1, "seed": ..., "cell": {...CellConfig...},
     "splits": {"train": n, ...},
     "episodes": [{"path": "train/x.mcap", "split": "train", "episode_id": "...", ...}, ...]}

The splits patchmon knows (:data:`SPLITS`): ``train`` (D_train, normal rollouts that fit every
model; no labels used), ``clean`` (D_clean, more normal rollouts for baselines' operating
points), ``eval`` and ``unseen`` (labelled evaluation episodes), ``stress`` (labelled episodes of
cases no other split shows: a drifted camera, near misses, new obstacles), and ``dev`` (a
development split to tune on). Other split names are allowed. The simulated cell's builder is
``drivers.sim.dataset.build_dataset``; anything that writes this manifest over MCAP files from
:mod:`patchmon.recording` makes a dataset the monitor can be trained and scored on, with no
simulator installed.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from patchmon.cell import CellConfig
from patchmon.errors import DatasetError
from patchmon.outputs import atomic_output

MANIFEST = "manifest.json"
MANIFEST_VERSION = 1
SPLITS: tuple[str, ...] = ("train", "clean", "eval", "unseen", "stress")


def load_manifest(root: Path | str) -> dict[str, Any]:
    """The manifest of the dataset at ``root`` (a clear :class:`DatasetError` if absent/broken)."""
    root = Path(root)
    if root.exists() and not root.is_dir():
        raise DatasetError(f"{root} is a file; a dataset is a folder with a {MANIFEST}")
    p = root / MANIFEST
    try:
        m = json.loads(p.read_text())
    except FileNotFoundError:
        raise DatasetError(
            f"{p} not found: build a dataset first with `patchmon sim dataset --out {root}`"
        ) from None
    except (OSError, ValueError) as exc:
        raise DatasetError(f"{p} is not valid JSON ({exc}); rebuild the dataset") from exc
    if not isinstance(m, dict) or not isinstance(m.get("episodes"), list):
        raise DatasetError(f"{p} has no 'episodes' list; it is not a patchmon dataset manifest")
    for i, e in enumerate(m["episodes"]):
        if not isinstance(e, dict) or "path" not in e or "split" not in e:
            raise DatasetError(f"{p}: episode #{i} lacks 'path' or 'split'")
    return m


def write_manifest(root: Path | str, manifest: dict[str, Any]) -> Path:
    """Write ``root/manifest.json`` whole (temporary name, then rename): a crash or Ctrl-C
    leaves the previous manifest or none, never a truncated one. Returns its path."""
    if not isinstance(manifest.get("episodes"), list):
        raise DatasetError("a manifest needs an 'episodes' list")
    path = Path(root) / MANIFEST
    with atomic_output(path, force=True) as tmp:
        tmp.write_text(json.dumps(manifest, indent=1))
    return path


def episodes(manifest: dict[str, Any], split: str | Iterable[str]) -> list[dict[str, Any]]:
    """The manifest entries of one split (or several)."""
    splits = {split} if isinstance(split, str) else set(split)
    return [e for e in manifest["episodes"] if e["split"] in splits]


@dataclass(frozen=True)
class Dataset:
    """An opened dataset: its root, manifest and cell."""

    root: Path
    manifest: dict[str, Any]

    @classmethod
    def open(cls, root: Path | str) -> Dataset:
        return cls(Path(root), load_manifest(root))

    @property
    def cell(self) -> CellConfig:
        if "cell" not in self.manifest:
            raise DatasetError(f"{self.root / MANIFEST} has no 'cell' description")
        return CellConfig.from_dict(self.manifest["cell"])

    @property
    def seed(self) -> int | None:
        return self.manifest.get("seed")

    @property
    def policy(self) -> str:
        """Which kind of policy acted in its episodes (``scripted`` where the manifest does not
        say)."""
        return str((self.manifest.get("policy") or {}).get("kind", "scripted"))

    def require_policy(self, kind: str) -> Dataset:
        """Refuse a dataset of another policy kind (a recording is never scored as the wrong
        kind)."""
        if self.policy != kind:
            raise DatasetError(
                f"{self.root} holds episodes of the {self.policy} policy, not of the {kind} "
                f"policy: build one with `patchmon sim dataset --policy {kind} --out DIR`, or "
                f"give --policy {self.policy}"
            )
        return self

    def entries(self, split: str | Iterable[str]) -> list[dict[str, Any]]:
        return episodes(self.manifest, split)

    def paths(self, split: str | Iterable[str], *, require: bool = False) -> list[Path]:
        """Absolute paths of a split's recordings, sorted; ``require``: at least one."""
        ps = sorted(self.root / e["path"] for e in self.entries(split))
        if require and not ps:
            raise DatasetError(
                f"{self.root} has no episode in split {split!r}; "
                f"build one with `patchmon sim dataset --out {self.root}`"
            )
        return ps

    def relpaths(self, split: str | Iterable[str]) -> list[str]:
        return sorted(e["path"] for e in self.entries(split))

    def splits(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for e in self.manifest["episodes"]:
            out[e["split"]] = out.get(e["split"], 0) + 1
        return out


def as_dataset(data: Dataset | Path | str) -> Dataset:
    """A :class:`Dataset` from a dataset or its folder."""
    return data if isinstance(data, Dataset) else Dataset.open(data)


__all__ = [
    "MANIFEST",
    "MANIFEST_VERSION",
    "SPLITS",
    "Dataset",
    "as_dataset",
    "episodes",
    "load_manifest",
    "write_manifest",
]
