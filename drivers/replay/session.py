"""The replay driver's session source: recordings played back in turn, one session each.

A recording cannot be steered: its recorded policies play on whatever the router decides, and
its recorded ground truth (if any) rides beside each frame. No recovery skill is offered.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from drivers.replay.config_replay import ReplayConfig
from drivers.replay.replay import RecordedPolicy, ReplayCell
from drivers.session import Session, SessionSource, register_source
from patchmon.cell import CellConfig
from patchmon.contracts import ARMS
from patchmon.errors import ConfigError
from patchmon.recording import RecordingReader


@register_source("replay")
@dataclass
class ReplaySource(SessionSource):
    """Sessions that play ``recordings`` one after another (round robin)."""

    recordings: tuple[Path, ...] = ()

    def __post_init__(self) -> None:
        if not self.recordings:
            raise ConfigError("the replay driver needs recordings (--recording FILE|FOLDER)")
        self.recordings = tuple(Path(p) for p in self.recordings)
        missing = [str(p) for p in self.recordings if not p.is_file()]
        if missing:
            raise ConfigError(f"recordings not found: {', '.join(missing)}")
        self._played = 0

    def cell_config(self) -> CellConfig:
        return RecordingReader(self.recordings[0]).cell

    def open(self) -> Session:
        path = self.recordings[self._played % len(self.recordings)]
        self._played += 1
        cell = ReplayCell(ReplayConfig(path=path))
        cell.connect()
        policies = {a: RecordedPolicy(cell, a) for a in ARMS}
        return Session(
            cell=cell,
            policies=policies,
            name=f"replay-{path.stem}",
            max_ticks=cell.n_frames,
            episode={"recording": str(path), "scenario": None, "source": cell.meta},
            meta={"source": "replay", "recording": str(path)},
            truth=cell.truth,
            done=lambda truth: all(p.done for p in policies.values()),
        )


__all__ = ["ReplaySource"]
