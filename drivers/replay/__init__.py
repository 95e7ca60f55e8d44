"""Replay driver: an MCAP recording played back as a cell (registered as ``replay``)."""

from drivers.replay.config_replay import ReplayConfig
from drivers.replay.replay import (
    RecordedPolicy,
    ReplayCell,
    ReplayError,
    ReplayExhaustedError,
)

__all__ = ["RecordedPolicy", "ReplayCell", "ReplayConfig", "ReplayError", "ReplayExhaustedError"]
