"""The store's write for recordings that move: a session's ``recording`` set to where its file
went (``backend.data.recordings`` copies a finished recording to ``recordings_url``).

A mixin of :class:`backend.data.store.Store` (the same rules: keyword arguments, one
transaction per call, JSON-ready dicts, audited mutations).
"""

from __future__ import annotations

from typing import Any

from backend.data.db import RunSession
from backend.data.store_errors import ConflictError
from patchmon.errors import ConfigError


class RecordingStoreMixin:
    """Moving a session's recording (see the module docstring)."""

    def move_recording(self, session_id: int, *, was: str, now: str) -> dict[str, Any]:
        """Set session ``session_id``'s ``recording`` from ``was`` to ``now`` (its new path or
        URL), audited as ``recording.move`` by the system. :class:`ConflictError` when the
        session is running, its recording was pruned or is no longer ``was`` (someone else
        moved it)."""
        if not now or len(now) > 1024:
            raise ConfigError(f"a recording reference is 1..1024 characters, got {len(now)}")
        with self._tx() as s:  # type: ignore[attr-defined]
            row = self._get(s, RunSession, session_id, "session", lock=True)  # type: ignore[attr-defined]
            if row.status == "running":
                raise ConflictError(f"session {session_id} is running; its recording stays")
            if row.recording_pruned_at is not None:
                raise ConflictError(f"the recording of session {session_id} was pruned")
            if row.recording != was:
                raise ConflictError(
                    f"the recording of session {session_id} is {row.recording!r}, not {was!r}"
                )
            row.recording = now
            self._audit(  # type: ignore[attr-defined]
                s, None, "recording.move", f"session:{session_id}", {"from": was, "to": now}
            )
            s.flush()
            return self._session(row)  # type: ignore[attr-defined]


__all__ = ["RecordingStoreMixin"]
