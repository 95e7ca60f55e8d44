"""The LeRobotDataset folder format (v3.0, and v2.1 for reading): paths, metadata, episodes.

v3.0 (LeRobot ≥ 0.4)::

    meta/info.json                      codebase_version, fps, features, paths, totals
    meta/tasks.parquet                  task_index, task
    meta/stats.json                     per-feature min/max/mean/std/count/q01…q99
    meta/episodes/chunk-*/file-*.parquet  one row per episode: length, tasks, data file,
                                          dataset_from/to_index, per video key its file and
                                          from/to_timestamp, per-episode stats/<key>/<stat>
    data/chunk-*/file-*.parquet         frames of several episodes per file
    videos/<key>/chunk-*/file-*.mp4     several episodes per file, one after the other

v2.1: ``meta/episodes.jsonl``, ``meta/tasks.jsonl``, one parquet and one mp4 per episode.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from patchmon.errors import DatasetError

INFO = "meta/info.json"
STATS = "meta/stats.json"
TASKS_V3 = "meta/tasks.parquet"
EPISODES_V3 = "meta/episodes"
EPISODES_V21 = "meta/episodes.jsonl"
TASKS_V21 = "meta/tasks.jsonl"
DATA_PATH_V3 = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH_V3 = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
CHUNKS_SIZE = 1000
IMAGE_PREFIX = "observation.images."
DEFAULT_FEATURES = ("timestamp", "frame_index", "episode_index", "index", "task_index")
VERSIONS = ("v3.0", "v2.1")


def _pq():
    try:
        import pyarrow.parquet as pq
    except ImportError as exc:  # pragma: no cover - a dependency of patchmon
        raise DatasetError(
            "reading LeRobot datasets needs pyarrow (pip install 'pyarrow>=21,<30')"
        ) from exc
    return pq


def read_parquet(path: Path, columns: list[str] | None = None):
    """A parquet file as a pyarrow Table (a clear error for a missing or corrupt file)."""
    pq = _pq()
    if not path.is_file():
        raise DatasetError(f"{path} is missing: the LeRobot dataset is incomplete")
    try:
        return pq.read_table(path, columns=columns)
    except Exception as exc:  # pyarrow raises ArrowInvalid, OSError, ...
        raise DatasetError(f"{path} is not a readable parquet file ({exc})") from exc


@dataclass(frozen=True)
class EpisodeMeta:
    """One episode of a LeRobot dataset: where its frames and videos are."""

    index: int
    length: int
    tasks: tuple[str, ...]
    data_file: str
    """The parquet file holding its frames (relative to the root)."""
    rows: tuple[int, int] | None
    """``dataset_from_index``, ``dataset_to_index`` (v3); None: the whole file (v2.1)."""
    videos: dict[str, tuple[str, float, float | None]] = field(default_factory=dict)
    """video key → (mp4 file, from_timestamp, to_timestamp or None for the whole file)."""
    extra: dict[str, Any] = field(default_factory=dict)
    """Other columns of the episode's metadata row (non-stats): e.g. patchmon's
    ``interventions``."""


@dataclass(frozen=True)
class LeRobotInfo:
    """``meta/info.json`` of a dataset at ``root``, checked."""

    root: Path
    info: dict[str, Any]

    @classmethod
    def open(cls, root: Path | str) -> LeRobotInfo:
        root = Path(root)
        if not root.is_dir():
            raise DatasetError(f"{root} is not a folder; give a LeRobot dataset folder")
        p = root / INFO
        try:
            info = json.loads(p.read_text())
        except FileNotFoundError:
            raise DatasetError(
                f"{p} not found: {root} is not a LeRobot dataset (a LeRobotDataset folder has "
                "meta/info.json, data/ and videos/)"
            ) from None
        except (OSError, ValueError) as exc:
            raise DatasetError(f"{p} is not valid JSON ({exc})") from exc
        if not isinstance(info, dict) or not isinstance(info.get("features"), dict):
            raise DatasetError(f"{p} has no 'features' table; it is not a LeRobot info.json")
        version = str(info.get("codebase_version", ""))
        if version not in VERSIONS:
            raise DatasetError(
                f"{p}: codebase_version {version!r} is not one patchmon reads "
                f"({', '.join(VERSIONS)}); convert it with LeRobot's "
                "convert_dataset_v21_to_v30 script"
            )
        try:
            fps = float(info["fps"])
        except (KeyError, TypeError, ValueError):
            raise DatasetError(f"{p} has no valid 'fps'") from None
        if not fps > 0:
            raise DatasetError(f"{p}: fps must be > 0, got {fps}")
        return cls(root, info)

    @property
    def version(self) -> str:
        return str(self.info["codebase_version"])

    @property
    def fps(self) -> float:
        return float(self.info["fps"])

    @property
    def features(self) -> dict[str, dict[str, Any]]:
        return self.info["features"]

    def camera_keys(self) -> list[str]:
        """Image/video features (``observation.images.<key>`` and any other image feature)."""
        return [k for k, f in self.features.items() if f.get("dtype") in ("video", "image")]

    def is_video(self, key: str) -> bool:
        return self.features[key].get("dtype") == "video"

    def names(self, key: str) -> list[str] | None:
        f = self.features.get(key)
        if f is None:
            return None
        n = f.get("names")
        if isinstance(n, dict):  # older datasets: {"motors": [...]}
            n = next(iter(n.values()), None)
        return [str(x) for x in n] if isinstance(n, list) else None

    def shape(self, key: str) -> tuple[int, ...]:
        return tuple(int(x) for x in self.features[key].get("shape", ()))

    # ------------------------------------------------------------------ episodes
    def tasks(self) -> dict[int, str]:
        if self.version == "v3.0":
            t = read_parquet(self.root / TASKS_V3).to_pylist()
            out = {}
            for row in t:
                # pandas writes the task as the index column; both spellings are read
                out[int(row["task_index"])] = str(row.get("task", row.get("__index_level_0__")))
            return out
        return {int(r["task_index"]): str(r["task"]) for r in self._jsonl(TASKS_V21)}

    def episodes(self) -> list[EpisodeMeta]:
        eps = self._episodes_v3() if self.version == "v3.0" else self._episodes_v21()
        if not eps:
            raise DatasetError(f"{self.root} holds no episode")
        return sorted(eps, key=lambda e: e.index)

    def _jsonl(self, rel: str) -> list[dict[str, Any]]:
        p = self.root / rel
        try:
            lines = p.read_text().splitlines()
        except FileNotFoundError:
            raise DatasetError(f"{p} is missing: the LeRobot dataset is incomplete") from None
        try:
            return [json.loads(x) for x in lines if x.strip()]
        except ValueError as exc:
            raise DatasetError(f"{p} is not valid JSON lines ({exc})") from exc

    def _episodes_v21(self) -> list[EpisodeMeta]:
        chunks = int(self.info.get("chunks_size", CHUNKS_SIZE))
        data_path = str(self.info.get("data_path"))
        video_path = self.info.get("video_path")
        out = []
        for r in self._jsonl(EPISODES_V21):
            i = int(r["episode_index"])
            fmt = {"episode_chunk": i // chunks, "episode_index": i}
            videos = {}
            for key in self.camera_keys():
                if self.is_video(key) and video_path:
                    videos[key] = (str(video_path).format(video_key=key, **fmt), 0.0, None)
            out.append(
                EpisodeMeta(
                    i,
                    int(r["length"]),
                    tuple(r.get("tasks") or ()),
                    data_path.format(**fmt),
                    None,
                    videos,
                )  # fmt: skip
            )
        return out

    def _episodes_v3(self) -> list[EpisodeMeta]:
        folder = self.root / EPISODES_V3
        files = sorted(folder.glob("chunk-*/file-*.parquet"))
        if not files:
            raise DatasetError(
                f"{folder} holds no chunk-*/file-*.parquet: the dataset's episode metadata is "
                "missing (was it finalized? LeRobotDataset.finalize() writes it)"
            )
        data_path = str(self.info.get("data_path") or DATA_PATH_V3)
        video_path = str(self.info.get("video_path") or VIDEO_PATH_V3)
        out = []
        for f in files:
            for r in read_parquet(f).to_pylist():
                try:
                    i = int(r["episode_index"])
                    data = data_path.format(
                        chunk_index=int(r["data/chunk_index"]),
                        file_index=int(r["data/file_index"]),
                    )
                    videos = {}
                    for key in self.camera_keys():
                        if not self.is_video(key):
                            continue
                        v = f"videos/{key}/"
                        videos[key] = (
                            video_path.format(
                                video_key=key,
                                chunk_index=int(r[v + "chunk_index"]),
                                file_index=int(r[v + "file_index"]),
                            ),
                            float(r[v + "from_timestamp"]),
                            float(r[v + "to_timestamp"]),
                        )
                    rows = (int(r["dataset_from_index"]), int(r["dataset_to_index"]))
                    extra = {
                        k: v
                        for k, v in r.items()
                        if not k.startswith(("stats/", "videos/", "data/", "meta/"))
                        and k not in ("episode_index", "tasks", "length")
                    }
                    out.append(
                        EpisodeMeta(
                            i,
                            int(r["length"]),
                            tuple(r.get("tasks") or ()),
                            data,
                            rows,
                            videos,
                            extra,
                        )  # fmt: skip
                    )
                except (KeyError, TypeError, ValueError) as exc:
                    raise DatasetError(
                        f"{f}: an episode row lacks or mangles {exc}; the episode metadata is not "
                        "LeRobot v3.0's"
                    ) from None
        return out


def split_ranges(info: dict[str, Any], n_episodes: int) -> dict[int, str]:
    """Episode index → split name from info.json's ``splits`` (``{"train": "0:16", ...}``)."""
    out: dict[int, str] = {}
    for name, rng in (info.get("splits") or {}).items():
        try:
            a, b = (int(x) for x in str(rng).split(":"))
        except ValueError:
            raise DatasetError(f"info.json: split {name!r} = {rng!r} is not 'from:to'") from None
        for i in range(a, min(b, n_episodes) if n_episodes else b):
            out.setdefault(i, str(name))
    return out
