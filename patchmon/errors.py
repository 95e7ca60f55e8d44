"""One error model for patchmon (DESIGN.md, "Folders": the core owns the errors).

Every error patchmon raises on purpose derives from :class:`PatchmonError`. Such an error means
"the input, the configuration or the environment is not what it must be" and its message says
what was wrong and what to do; the CLI prints it as one line and exits with code 2, the API
turns it into a JSON error. Anything else escaping is a bug and keeps its traceback.

Each package keeps its own subclasses beside its code (``CameraError`` in ``camera.py``,
``MonitorError`` in ``monitor``...), each also deriving from the built-in type it has always
been (``ValueError`` for bad values, ``RuntimeError`` for states), so existing ``except
ValueError`` callers keep working. The few errors shared across packages live here.

This module imports nothing of ours: every package may import it.
"""

from __future__ import annotations


class PatchmonError(Exception):
    """Base of every error patchmon raises on purpose (a user-facing, one-line message)."""

    exit_code: int = 2


class ConfigError(PatchmonError, ValueError):
    """A setting, option or configuration value is invalid."""


class OutputExistsError(PatchmonError, FileExistsError):
    """An output file or folder exists and replacing it was not asked for (``--force``)."""


class DatasetError(PatchmonError, ValueError):
    """A dataset folder or its manifest is missing, unreadable or unusable."""


class CheckpointError(PatchmonError, ValueError):
    """A checkpoint file is missing, unreadable, of the wrong kind or unsafe to load."""


class DriverError(PatchmonError, RuntimeError):
    """A cell driver failed (a bus, a camera, the simulator)."""


class NotConnectedError(DriverError):
    """A driver was read from or commanded before :meth:`connect` (or after disconnect)."""


class FrozenError(PatchmonError, RuntimeError):
    """A threshold was about to change after the monitor was frozen for scoring."""


__all__ = [
    "CheckpointError",
    "ConfigError",
    "DatasetError",
    "DriverError",
    "FrozenError",
    "NotConnectedError",
    "OutputExistsError",
    "PatchmonError",
]
