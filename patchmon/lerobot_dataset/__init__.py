"""LeRobot datasets in and out, without importing lerobot (pyarrow for parquet, PyAV for video).

- :func:`import_lerobot`: a LeRobotDataset folder (v3.0; v2.1) → a patchmon dataset
  (:mod:`patchmon.dataset`: ``manifest.json`` + one MCAP recording per episode) that
  ``patchmon train`` fits PATCH on.
- :func:`export_lerobot`: patchmon recordings (a dataset's splits, a dashboard's sessions) → a
  LeRobotDataset v3.0 folder (videos, ``observation.state``, ``action``, tasks, episodes
  metadata, stats) with each human intervention marked (``intervention.human``).
- :class:`LeRobotReader`: the episodes of a LeRobot dataset, their arrays and frames.

docs/datasets.md is the reference (the mapping, and what an import reconstructs).
"""

from __future__ import annotations

from patchmon.lerobot_dataset._export import ExportEpisode, export_lerobot, recording_episode
from patchmon.lerobot_dataset._format import EpisodeMeta, LeRobotInfo
from patchmon.lerobot_dataset._import import DEFAULT_HORIZON, chunks, import_lerobot
from patchmon.lerobot_dataset._reader import LeRobotEpisode, LeRobotReader

__all__ = [
    "DEFAULT_HORIZON",
    "EpisodeMeta",
    "ExportEpisode",
    "LeRobotEpisode",
    "LeRobotInfo",
    "LeRobotReader",
    "chunks",
    "export_lerobot",
    "import_lerobot",
    "recording_episode",
]
