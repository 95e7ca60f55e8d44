"""Writing a LeRobotDataset v3.0 folder without lerobot (:class:`LeRobotWriter`).

The layout is LeRobot 0.6's (``meta/info.json``, ``meta/tasks.parquet``, ``meta/stats.json``,
``meta/episodes/chunk-000/file-000.parquet``, ``data/chunk-000/file-000.parquet``) with one mp4
per episode and camera (``videos/<key>/chunk-CCC/file-EEE.mp4``, ``from_timestamp`` 0), which
LeRobot reads like its own multi-episode files. Statistics are LeRobot's: per feature ``min``,
``max``, ``mean``, ``std``, ``count`` and the quantiles ``q01 … q99``; images per channel on
``[0, 1]``, shaped ``(3, 1, 1)``, from every few frames.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from patchmon.errors import DatasetError
from patchmon.lerobot_dataset._format import (
    CHUNKS_SIZE,
    DATA_PATH_V3,
    EPISODES_V3,
    INFO,
    STATS,
    TASKS_V3,
    VIDEO_PATH_V3,
)
from patchmon.lerobot_dataset._video import VideoEncoder, codec_name

QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
IMAGE_STATS_EVERY = 5
"""Image statistics use every 5th frame, subsampled 4× in each direction."""
_INDEX_FEATURES = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}


def stats(x: npt.ArrayLike) -> dict[str, Any]:
    """LeRobot's statistics of ``x`` (n, d) over its rows (lists, for JSON / parquet)."""
    a = np.asarray(x, np.float64)
    a = a.reshape(len(a), -1)
    out = {
        "min": a.min(0),
        "max": a.max(0),
        "mean": a.mean(0),
        "std": a.std(0),
        "count": np.array([len(a)]),
    }
    for q in QUANTILES:
        out[f"q{int(q * 100):02d}"] = np.quantile(a, q, axis=0)
    return {k: v.tolist() for k, v in out.items()}


def image_stats(samples: list[npt.NDArray[np.uint8]], count: int) -> dict[str, Any]:
    """Per-channel statistics of RGB frames on [0, 1], shaped (3, 1, 1) like LeRobot's."""
    px = np.concatenate([s[::4, ::4].reshape(-1, 3) for s in samples]).astype(np.float64) / 255.0
    s = stats(px)
    s = {k: [[[v]] for v in vals] if k != "count" else [count] for k, vals in s.items()}
    return s


def aggregate(parts: list[dict[str, Any]]) -> dict[str, Any]:
    """Statistics of several episodes from theirs (LeRobot's aggregate_stats: count-weighted
    mean and quantiles, pooled variance, overall min / max)."""
    if not parts:
        return {}
    n = np.array([p["count"][0] for p in parts], np.float64)
    w = n / n.sum()

    def arr(k: str) -> npt.NDArray[np.float64]:
        return np.stack([np.asarray(p[k], np.float64) for p in parts])

    wshape = (-1,) + (1,) * (arr("mean").ndim - 1)
    mean = (arr("mean") * w.reshape(wshape)).sum(0)
    var = ((arr("std") ** 2 + (arr("mean") - mean) ** 2) * w.reshape(wshape)).sum(0)
    out = {
        "min": arr("min").min(0).tolist(),
        "max": arr("max").max(0).tolist(),
        "mean": mean.tolist(),
        "std": np.sqrt(var).tolist(),
        "count": [int(n.sum())],
    }
    for q in QUANTILES:
        k = f"q{int(q * 100):02d}"
        out[k] = (arr(k) * w.reshape(wshape)).sum(0).tolist()
    return out


class LeRobotWriter:
    """Builds one LeRobotDataset v3.0 folder at ``root`` (which must be new or empty; the
    caller makes it atomic). ``features``: the non-index features (LeRobot's feature dicts;
    videos with ``dtype`` ``video`` and ``shape`` (h, w, 3)). Add episodes in order with
    :meth:`add_episode`, then :meth:`finalize`."""

    def __init__(
        self,
        root: Path,
        *,
        fps: float,
        features: dict[str, dict[str, Any]],
        robot_type: str | None = None,
        vcodec: str = "libx264",
    ) -> None:
        self.root = Path(root)
        self.fps = int(fps) if float(fps).is_integer() else float(fps)
        self.features = {k: dict(v) for k, v in features.items()}
        self.robot_type = robot_type
        self.vcodec = vcodec
        self.video_keys = [k for k, f in features.items() if f["dtype"] == "video"]
        self.tasks: dict[str, int] = {}
        self._rows: dict[str, list[npt.NDArray[Any]]] = {
            k: [] for k, f in features.items() if f["dtype"] != "video"
        }
        self._rows.update({k: [] for k in _INDEX_FEATURES})
        self._episodes: list[dict[str, Any]] = []
        self._ep_stats: list[dict[str, dict[str, Any]]] = []
        self._n = 0

    def add_episode(
        self,
        arrays: dict[str, npt.ArrayLike],
        task: str,
        frames: Iterable[dict[str, npt.NDArray[np.uint8]]],
        *,
        timestamps: npt.ArrayLike | None = None,
        extra: dict[str, Any] | None = None,
    ) -> int:
        """One episode: ``arrays[key]`` (T, d) per non-video feature, ``frames`` T dicts of
        ``{video key: (h, w, 3) uint8 RGB}``; ``extra``: more columns of its metadata row.
        Returns its episode index."""
        ei = len(self._episodes)
        lengths = {k: len(np.asarray(v)) for k, v in arrays.items()}
        if len(set(lengths.values())) != 1:
            raise DatasetError(f"episode {ei}: features of different lengths {lengths}")
        T = next(iter(lengths.values()))
        if T == 0:
            raise DatasetError(f"episode {ei} has no frame")
        missing = [k for k in self.features if k not in arrays and k not in self.video_keys]
        if missing:
            raise DatasetError(f"episode {ei} lacks features {missing}")
        ti = self.tasks.setdefault(task, len(self.tasks))
        ts = (
            np.arange(T, dtype=np.float64) / self.fps
            if timestamps is None
            else np.asarray(timestamps, np.float64)
        )
        ep_stats: dict[str, dict[str, Any]] = {}
        for k in self.features:
            if k in self.video_keys:
                continue
            a = np.asarray(arrays[k], dtype=self.features[k]["dtype"]).reshape(T, -1)
            self._rows[k].append(a)
            ep_stats[k] = stats(a)
        idx = {
            "timestamp": ts.astype(np.float32),
            "frame_index": np.arange(T, dtype=np.int64),
            "episode_index": np.full(T, ei, np.int64),
            "index": np.arange(self._n, self._n + T, dtype=np.int64),
            "task_index": np.full(T, ti, np.int64),
        }
        for k, v in idx.items():
            self._rows[k].append(v.reshape(T, 1))
            ep_stats[k] = stats(v.reshape(T, 1))
        row: dict[str, Any] = {
            "episode_index": ei,
            "tasks": [task],
            "length": T,
            "data/chunk_index": 0,
            "data/file_index": 0,
            "dataset_from_index": self._n,
            "dataset_to_index": self._n + T,
        }
        encoders = {}
        samples: dict[str, list[npt.NDArray[np.uint8]]] = {k: [] for k in self.video_keys}
        try:
            for k in self.video_keys:
                rel = VIDEO_PATH_V3.format(
                    video_key=k, chunk_index=ei // CHUNKS_SIZE, file_index=ei % CHUNKS_SIZE
                )
                (self.root / rel).parent.mkdir(parents=True, exist_ok=True)
                encoders[k] = VideoEncoder(self.root / rel, self.fps, codec=self.vcodec)
                row[f"videos/{k}/chunk_index"] = ei // CHUNKS_SIZE
                row[f"videos/{k}/file_index"] = ei % CHUNKS_SIZE
                row[f"videos/{k}/from_timestamp"] = 0.0
                row[f"videos/{k}/to_timestamp"] = T / self.fps
            n_frames = 0
            for i, fr in enumerate(frames):
                for k in self.video_keys:
                    img = fr[k]
                    h, w = self.features[k]["shape"][:2]
                    if img.shape != (h, w, 3):
                        raise DatasetError(
                            f"episode {ei}: {k} frame {i} is {img.shape}, the feature {h}x{w}x3"
                        )
                    encoders[k].write(img)
                    if i % IMAGE_STATS_EVERY == 0:
                        samples[k].append(img)
                n_frames += 1
        finally:
            for e in encoders.values():
                e.close()
        if self.video_keys and n_frames != T:
            raise DatasetError(f"episode {ei}: {n_frames} frames of video for {T} rows")
        for k in self.video_keys:
            ep_stats[k] = image_stats(samples[k], T)
        for k, s in ep_stats.items():
            for name, v in s.items():
                row[f"stats/{k}/{name}"] = v
        row.update(extra or {})
        row["meta/episodes/chunk_index"] = 0
        row["meta/episodes/file_index"] = 0
        self._episodes.append(row)
        self._ep_stats.append(ep_stats)
        self._n += T
        return ei

    def finalize(self) -> dict[str, Any]:
        """Write the data, the metadata and the statistics; returns info.json's content."""
        import pyarrow as pa
        import pyarrow.parquet as pq

        if not self._episodes:
            raise DatasetError("nothing to write: no episode was added")
        cols = {}
        for k, parts in self._rows.items():
            a = np.concatenate(parts)
            if k in _INDEX_FEATURES:
                cols[k] = pa.array(a.reshape(-1))
            else:
                d = a.shape[1]
                cols[k] = pa.FixedSizeListArray.from_arrays(pa.array(a.reshape(-1)), d)
        data = self.root / DATA_PATH_V3.format(chunk_index=0, file_index=0)
        data.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.table(cols), data)
        ep_path = self.root / EPISODES_V3 / "chunk-000/file-000.parquet"
        ep_path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.Table.from_pylist(self._episodes), ep_path)
        names = list(self.tasks)
        tasks = pa.table(
            {"task_index": pa.array([self.tasks[n] for n in names], pa.int64()),
             "task": pa.array(names, pa.string())}
        )  # fmt: skip
        tasks = tasks.replace_schema_metadata({b"pandas": _PANDAS_TASKS})
        pq.write_table(tasks, self.root / TASKS_V3)
        keys = list(self._ep_stats[0])
        total = {k: aggregate([s[k] for s in self._ep_stats]) for k in keys}
        (self.root / STATS).write_text(json.dumps(total, indent=4))
        features = {}
        for k, f in self.features.items():
            f = {**f, "shape": list(f["shape"])}
            if f["dtype"] == "video":
                h, w = f["shape"][:2]
                f["info"] = {
                    "video.height": h,
                    "video.width": w,
                    "video.codec": codec_name(self.vcodec),
                    "video.pix_fmt": "yuv420p",
                    "is_depth_map": False,
                    "video.fps": self.fps,
                    "video.channels": 3,
                    "has_audio": False,
                }
            features[k] = f
        features.update(_INDEX_FEATURES)
        info = {
            "codebase_version": "v3.0",
            "robot_type": self.robot_type,
            "total_episodes": len(self._episodes),
            "total_frames": self._n,
            "total_tasks": len(self.tasks),
            "chunks_size": CHUNKS_SIZE,
            "data_files_size_in_mb": 100,
            "video_files_size_in_mb": 200,
            "fps": self.fps,
            "splits": {"train": f"0:{len(self._episodes)}"},
            "data_path": DATA_PATH_V3,
            "video_path": VIDEO_PATH_V3 if self.video_keys else None,
            "features": features,
        }
        (self.root / INFO).write_text(json.dumps(info, indent=4))
        return info


_PANDAS_TASKS = json.dumps(
    {
        "index_columns": ["task"],
        "column_indexes": [
            {
                "name": None,
                "field_name": None,
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": {"encoding": "UTF-8"},
            }
        ],
        "columns": [
            {
                "name": "task_index",
                "field_name": "task_index",
                "pandas_type": "int64",
                "numpy_type": "int64",
                "metadata": None,
            },
            {
                "name": "task",
                "field_name": "task",
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": None,
            },
        ],
        "attributes": {},
        "creator": {"library": "pyarrow", "version": "27.0.0"},
        "pandas_version": "2.3.3",
    }
).encode()
"""pandas' metadata of ``meta/tasks.parquet``: LeRobot reads it with pandas, indexed by task."""
