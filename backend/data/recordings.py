"""Recordings beyond one disk: finished recordings copied to ``recordings_url``, and the local
file Review reads for a session's recording.

A session's MCAP is always written locally (``data_dir/sessions/``: the writer needs a local
file for crash safety). With the setting ``recordings_url`` (a folder or an fsspec URL such as
``s3://bucket/prefix``), :class:`RecordingUploader` copies each ended session's recording to
``<recordings_url>/<cell>/<file name>``, checks the copy's size, points the session row at the
copy (:meth:`~backend.data.store.Store.move_recording`) and deletes the local file (unless
``keep_local_recordings``). A failed copy keeps the local file and the local path in the row,
logs one line, and is tried again after the next session: each run uploads every ended session
whose recording is still a local file under the data dir.

:func:`review_file` gives Review a local file for a session's recording: the file itself, or,
for a remote one, a copy in ``data_dir/cache/recordings`` (:class:`~patchmon.recording.
location.RecordingCache`, bounded by ``recordings_cache_gb``).
"""

from __future__ import annotations

import logging
import threading
from pathlib import Path
from typing import Any

from patchmon.recording import RecordingError, location

log = logging.getLogger(__name__)

GB = 1_000_000_000


def resolve(recording: str, data_dir: Path | str) -> location.Location:
    """A session row's ``recording`` as a location: a relative path that is not there from
    the working folder is taken from ``data_dir`` (as Review always did); URLs as they are."""
    loc = location.locate(recording)
    if loc.protocol is None and loc.local is not None:
        path = loc.local
        if not path.is_absolute() and not path.exists():
            return location.locate(Path(data_dir) / path)
    return loc


class RecordingUploader:
    """Copies finished recordings from ``data_dir/sessions`` to ``url`` (see the module
    docstring). ``store``: a :class:`~backend.data.store.Store`."""

    def __init__(
        self, store: Any, data_dir: Path | str, url: str, *, keep_local: bool = False
    ) -> None:
        self.store = store
        self.data_dir = Path(data_dir)
        self.target = location.locate(url)
        if self.target.local is not None and self.target.protocol is None:
            self.target = location.locate(self.target.local.absolute())
        self.target.filesystem()  # a protocol without its package fails at start, not later
        self.keep_local = keep_local
        self._lock = threading.Lock()
        self.last_error = ""
        """The newest failed upload, one line ('' when the last run uploaded everything)."""

    @classmethod
    def from_settings(cls, store: Any, settings: Any) -> RecordingUploader | None:
        """The uploader the settings ask for (None: ``recordings_url`` unset)."""
        url = str(getattr(settings, "recordings_url", "") or "").strip()
        if not url or store is None:
            return None
        return cls(
            store,
            settings.data_dir,
            url,
            keep_local=bool(getattr(settings, "keep_local_recordings", False)),
        )

    def destination(self, session: dict[str, Any], local: Path) -> location.Location:
        """Where a session's recording goes: ``<url>/<cell>/<file name>``."""
        return self.target.child(str(session.get("cell") or "cell"), local.name)

    def _pending(self) -> list[tuple[dict[str, Any], Path]]:
        sessions = self.data_dir.absolute() / "sessions"
        out = []
        for s in self.store.retention_candidates():  # ended, with a recording, not pruned
            loc = resolve(s["recording"], self.data_dir)
            if loc.local is None:
                continue
            path = loc.local.absolute()
            if path.parent != sessions or not path.is_file():
                continue  # only the files this cell wrote; anything else is left alone
            out.append((s, path))
        return out

    def run(self) -> list[dict[str, Any]]:
        """Upload every ended session's local recording; ``{session_id, url, bytes}`` of those
        uploaded. A failure is logged (one line), kept in :attr:`last_error` and retried on the
        next run."""
        with self._lock:
            done = []
            errors = []
            try:
                pending = self._pending()
            except Exception as exc:  # housekeeping: the cell goes on, the next run tries again
                self.last_error = f"cannot list the recordings to upload: {exc}"
                log.warning("%s", self.last_error)
                return []
            for s, path in pending:
                try:
                    done.append(self._upload(s, path))
                except Exception as exc:  # noqa: BLE001 (a store's client raises its own types)
                    errors.append(f"session {s['id']}: {exc}")
                    log.warning(
                        "recording of session %s stays at %s (upload to %s failed: %s); "
                        "retried after the next session",
                        s["id"],
                        path,
                        self.target,
                        exc,
                    )
            self.last_error = errors[-1] if errors else ""
            if done:
                log.info("uploaded %d recording(s) to %s", len(done), self.target)
            return done

    def _upload(self, s: dict[str, Any], path: Path) -> dict[str, Any]:
        dst = self.destination(s, path)
        n = location.copy(path, dst)
        if n != path.stat().st_size:
            raise RecordingError(str(dst), f"copied {n} bytes of {path.stat().st_size}")
        self.store.move_recording(int(s["id"]), was=s["recording"], now=str(dst))
        if not self.keep_local:
            path.unlink(missing_ok=True)
        return {"session_id": int(s["id"]), "url": str(dst), "bytes": n}


_caches: dict[tuple[Path, int], location.RecordingCache] = {}
_caches_lock = threading.Lock()


def recording_cache(settings: Any) -> location.RecordingCache:
    """The process's cache of remote recordings for these settings' data dir."""
    folder = Path(settings.data_dir).absolute() / "cache" / "recordings"
    limit = int(float(getattr(settings, "recordings_cache_gb", 2.0)) * GB)
    with _caches_lock:
        cache = _caches.get((folder, limit))
        if cache is None:
            cache = _caches[(folder, limit)] = location.RecordingCache(folder, limit)
        return cache


def review_file(recording: str, settings: Any) -> Path:
    """A local file with the session's recording (see the module docstring); a missing one
    is a :class:`~patchmon.recording.RecordingError`."""
    loc = resolve(recording, settings.data_dir)
    if loc.local is not None:
        if not loc.local.is_file():
            raise RecordingError(loc.local, "the recording is missing")
        return loc.local
    return recording_cache(settings).local(loc)


__all__ = ["RecordingUploader", "recording_cache", "resolve", "review_file"]
