"""Reading a LeRobot dataset's episodes without lerobot: pyarrow for the parquet, PyAV for the
videos (:class:`LeRobotReader`)."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from patchmon.errors import DatasetError
from patchmon.lerobot_dataset._format import EpisodeMeta, LeRobotInfo, read_parquet
from patchmon.lerobot_dataset._video import decode_span


def _column(table, name: str, path: Path) -> npt.NDArray[Any]:
    """A numeric column as an array: ``(n,)`` for scalars, ``(n, d)`` for fixed-size lists."""
    import pyarrow as pa

    if name not in table.column_names:
        raise DatasetError(f"{path} has no column {name!r}")
    col = table.column(name).combine_chunks()
    if pa.types.is_fixed_size_list(col.type) or pa.types.is_list(col.type):
        flat = np.asarray(col.flatten().to_numpy(zero_copy_only=False))
        n = len(col)
        return flat.reshape(n, -1) if n else flat.reshape(0, 0)
    return np.asarray(col.to_numpy(zero_copy_only=False))


@dataclass
class LeRobotEpisode:
    """One episode: its metadata, its per-frame arrays (``arrays[key]``: ``(T,)`` or
    ``(T, d)``; ``timestamp`` ``(T,)`` s from the episode's start) and, for image features
    stored in the parquet, the encoded images (``images[key]``: T PNG/JPEG byte strings)."""

    meta: EpisodeMeta
    arrays: dict[str, npt.NDArray[Any]]
    images: dict[str, list[bytes]]
    task: str

    @property
    def length(self) -> int:
        return len(self.arrays["timestamp"])


class LeRobotReader:
    """A LeRobot dataset folder (v3.0 or v2.1), read episode by episode."""

    def __init__(self, root: Path | str) -> None:
        self.info = LeRobotInfo.open(root)
        self.root = self.info.root
        self.episodes_meta = self.info.episodes()
        self._tasks = self.info.tasks()
        self._file: tuple[str, Any] | None = None

    @property
    def fps(self) -> float:
        return self.info.fps

    def __len__(self) -> int:
        return len(self.episodes_meta)

    def _table(self, rel: str):
        if self._file is None or self._file[0] != rel:
            self._file = (rel, read_parquet(self.root / rel))
        return self._file[1]

    def episode(self, em: EpisodeMeta) -> LeRobotEpisode:
        """The episode's rows (sorted by frame_index), checked against its metadata."""
        import pyarrow.compute as pc

        path = self.root / em.data_file
        t = self._table(em.data_file)
        if "episode_index" in t.column_names:
            t = t.filter(pc.equal(t.column("episode_index"), em.index))
        if t.num_rows == 0:
            raise DatasetError(f"{path} holds no frame of episode {em.index}")
        if t.num_rows != em.length:
            raise DatasetError(
                f"{path}: episode {em.index} has {t.num_rows} frames, its metadata says "
                f"{em.length}; the dataset is inconsistent"
            )
        if "frame_index" in t.column_names:
            t = t.sort_by("frame_index")
        arrays: dict[str, npt.NDArray[Any]] = {}
        images: dict[str, list[bytes]] = {}
        for key, feat in self.info.features.items():
            if key not in t.column_names:
                continue
            if feat.get("dtype") == "image":
                images[key] = [_image_bytes(v, key, path) for v in t.column(key).to_pylist()]
            elif feat.get("dtype") in ("video", "string"):
                continue
            else:
                arrays[key] = _column(t, key, path)
        if "timestamp" not in arrays:
            raise DatasetError(f"{path} has no 'timestamp' column")
        arrays["timestamp"] = np.asarray(arrays["timestamp"], np.float64).reshape(-1)
        ti = arrays.get("task_index")
        task = em.tasks[0] if em.tasks else ""
        if ti is not None and len(ti):
            task = self._tasks.get(int(np.asarray(ti).reshape(-1)[0]), task)
        return LeRobotEpisode(em, arrays, images, task)

    def frames(self, ep: LeRobotEpisode, key: str) -> Iterator[npt.NDArray[np.uint8]]:
        """Camera ``key``'s RGB image ``(h, w, 3)`` of each row of ``ep``, in order: decoded
        from its video (the frame at the row's timestamp, within half a frame), or from the
        image stored in the parquet."""
        if key in ep.images:
            for i, data in enumerate(ep.images[key]):
                img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
                if img is None:
                    raise DatasetError(
                        f"episode {ep.meta.index}: {key} frame {i} is not a decodable image"
                    )
                yield cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
            return
        if key not in ep.meta.videos:
            raise DatasetError(f"episode {ep.meta.index} has no video for {key!r}")
        rel, t0, t1 = ep.meta.videos[key]
        path = self.root / rel
        half = 0.5 / self.fps
        it = decode_span(path, t0, t1, fps=self.fps)
        cur: tuple[float, npt.NDArray[np.uint8]] | None = None
        for i, ts in enumerate(ep.arrays["timestamp"]):
            while cur is None or cur[0] < ts - half:
                cur = next(it, None)
                if cur is None:
                    raise DatasetError(
                        f"{path}: no frame at {t0 + ts:.3f} s for frame {i} of episode "
                        f"{ep.meta.index} ({key}); the video is shorter than its episode"
                    )
            if cur[0] > ts + half:
                raise DatasetError(
                    f"{path}: no frame within half a frame of {t0 + ts:.3f} s (frame {i} of "
                    f"episode {ep.meta.index}, {key}); the video and the timestamps disagree"
                )
            yield cur[1]
        it.close()


def _image_bytes(v: Any, key: str, path: Path) -> bytes:
    if isinstance(v, dict) and v.get("bytes"):
        return bytes(v["bytes"])
    if isinstance(v, dict) and v.get("path"):
        p = Path(v["path"])
        p = p if p.is_absolute() else path.parent / p
        try:
            return p.read_bytes()
        except OSError as exc:
            raise DatasetError(f"{path}: {key}'s image {p} cannot be read ({exc})") from exc
    if isinstance(v, bytes | bytearray):
        return bytes(v)
    raise DatasetError(f"{path}: a {key} value holds no image bytes")
