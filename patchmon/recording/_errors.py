"""The recording's error (public) and the reader's internal damage marker."""

from __future__ import annotations

from pathlib import Path

from patchmon.errors import PatchmonError


class RecordingError(PatchmonError, RuntimeError):
    """A recording could not be written or read. The message names the file (and the byte
    offset where the damage was found, when known); ``frames_read`` counts the intact frames
    read before it. ``path`` is a :class:`Path`, or the URL of a recording read through fsspec."""

    def __init__(
        self,
        path: Path | str,
        problem: str,
        *,
        offset: int | None = None,
        frames_read: int | None = None,
    ) -> None:
        self.path: Path | str = path if isinstance(path, str) and "://" in path else Path(path)
        self.offset = offset
        self.frames_read = frames_read
        where = f"{self.path}" if offset is None else f"{self.path} at byte {offset}"
        message = f"{where}: {problem}"
        if frames_read is not None:
            message += f" ({frames_read} intact frame(s) were read before the damage)"
        super().__init__(message)


class _Damage(Exception):
    """Internal: the data section is unreadable from ``offset`` on."""

    def __init__(self, offset: int, cause: str) -> None:
        super().__init__(cause)
        self.offset = offset
        self.cause = cause
