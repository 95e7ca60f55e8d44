"""Replay driver: an MCAP recording played back as a cell (registered as ``replay``)."""

from drivers.replay.config_replay import ReplayConfig
from drivers.replay.replay import ReplayCell, ReplayError, ReplayExhaustedError

__all__ = ["ReplayCell", "ReplayConfig", "ReplayError", "ReplayExhaustedError"]
