"""The replay driver's settings (registered as driver ``replay`` with :class:`ReplayCell`)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from drivers.base import DriverConfig
from patchmon.errors import ConfigError


@dataclass
class ReplayConfig(DriverConfig):
    """Which recording to play back."""

    path: str | Path = ""
    """The ``.mcap`` recording (written by ``patchmon.recording.RecordingWriter``)."""

    def __post_init__(self) -> None:
        if not str(self.path):
            raise ConfigError("the replay driver needs path= an .mcap recording to play back")
        self.path = Path(self.path)


__all__ = ["ReplayConfig"]
