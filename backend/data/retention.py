"""Storage limits of the data dir: retention of session recordings and the free space the live
cell needs before and while it records.

:class:`Retention` deletes the MCAP recordings of ended sessions when the recordings under
``data_dir/sessions/`` use more than ``keep_gb``, when a recording is older than ``keep_days``,
or when the data dir's disk has less than ``min_free_mb`` free. Oldest first, and sessions
without a trigger or an approval event before those with one; labelled sessions and sessions
with interventions are never deleted (when only those remain over a limit, :attr:`warning`
says so). A deleted recording's session row stays, marked pruned with the reason
(:meth:`~backend.data.store.Store.mark_recording_pruned`, audited). A running session's file,
and any file outside the data dir, is never touched. A recording uploaded to ``recordings_url``
(:mod:`backend.data.recordings`) uses no local disk: only the age limit deletes it, through
fsspec; a URL elsewhere is never touched.

Each run is one query and a ``stat`` per candidate file (the live service runs it at start,
after each session and when the disk is low). Time (the age limit) comes from ``clock`` and free
space from ``disk_usage`` (:func:`shutil.disk_usage` by default), so tests inject both.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import errno
import logging
import math
import os
import shutil
import sqlite3
import threading
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from patchmon.clock import SYSTEM_CLOCK, Clock
from patchmon.errors import PatchmonError
from patchmon.recording import RecordingError, location

log = logging.getLogger(__name__)

MB = 1_000_000
GB = 1_000_000_000
DiskUsage = Callable[[Path], Any]
"""``shutil.disk_usage``'s shape: a path → an object with ``total``, ``used`` and ``free`` bytes."""
DISK_FULL_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT})


@dataclass(frozen=True)
class StorageLimits:
    """The settings ``keep_gb``, ``keep_days`` and ``min_free_mb`` (0: no such limit)."""

    keep_gb: float = 20.0
    keep_days: float = 30.0
    min_free_mb: float = 500.0

    def __post_init__(self) -> None:
        for name in ("keep_gb", "keep_days", "min_free_mb"):
            value = getattr(self, name)
            if not (value >= 0 and value < float("inf")):
                raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")

    @classmethod
    def from_settings(cls, settings: Any) -> StorageLimits:
        return cls(settings.keep_gb, settings.keep_days, settings.min_free_mb)

    @property
    def keep_bytes(self) -> int | None:
        return int(self.keep_gb * GB) if self.keep_gb > 0 else None

    @property
    def min_free_bytes(self) -> int:
        return int(self.min_free_mb * MB)


def is_disk_full(exc: BaseException | None) -> bool:
    """Whether ``exc`` (or an exception it was raised from or during) is a full disk: an
    ``OSError`` with ENOSPC / EDQUOT, or SQLite's 'database or disk is full'."""
    seen: set[int] = set()
    while exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        if isinstance(exc, OSError) and exc.errno in DISK_FULL_ERRNOS:
            return True
        if isinstance(exc, sqlite3.OperationalError) and "full" in str(exc):
            return True
        exc = exc.__cause__ or exc.__context__
    return False


def _mb(n: float) -> str:
    """Megabytes to one decimal, rounded down (so 'free' never reads as enough when it is not)."""
    return f"{math.floor(n / MB * 10) / 10:.1f} MB"


def _gb(n: float) -> str:
    return f"{n / GB:.2f} GB"


@dataclass
class _Item:
    session_id: int
    path: Path | location.Location
    size: int
    age_days: float
    flagged: bool

    @property
    def remote(self) -> bool:
        """A recording at ``recordings_url``: the age limit applies, the disk limits do not."""
        return isinstance(self.path, location.Location)


class Retention:
    """The data dir's storage limits (see the module docstring). ``store``: a
    :class:`~backend.data.store.Store`; ``clock``: its ``time()`` is now for the age limit."""

    def __init__(
        self,
        store: Any,
        data_dir: Path | str,
        limits: StorageLimits | None = None,
        *,
        clock: Clock = SYSTEM_CLOCK,
        disk_usage: DiskUsage = shutil.disk_usage,
        recordings_url: str = "",
    ) -> None:
        self.store = store
        self.remote_prefix = ""
        """Remote recordings under this URL (the setting ``recordings_url``, when a URL) are
        this dashboard's to delete by age; any other URL is never touched."""
        if recordings_url and location.is_remote(recordings_url):
            self.remote_prefix = recordings_url.rstrip("/") + "/"
        self.data_dir = Path(data_dir)
        self.limits = limits or StorageLimits()
        self.clock = clock
        self.disk_usage = disk_usage
        self._lock = threading.Lock()
        self.last_pruned: dict[str, Any] | None = None
        """The newest run that deleted something: ``at`` (ISO UTC), ``session_ids``,
        ``freed_mb``, ``why``."""
        self.warning = ""
        """Why a limit is still exceeded after the last run (only kept sessions remain)."""
        self.free_bytes: int | None = None
        self.used_bytes: int | None = None

    @property
    def recordings_dir(self) -> Path:
        return self.data_dir / "sessions"

    # ------------------------------------------------------------------ measuring
    def free(self) -> int:
        """Free bytes on the data dir's disk now (the data dir is created if missing)."""
        self.data_dir.mkdir(parents=True, exist_ok=True)
        self.free_bytes = int(self.disk_usage(self.data_dir).free)
        return self.free_bytes

    def used(self) -> int:
        """Bytes of the recordings under ``data_dir/sessions/`` now."""
        total = 0
        try:
            with os.scandir(self.recordings_dir) as it:
                for entry in it:
                    if entry.name.endswith(".mcap") and entry.is_file(follow_symlinks=False):
                        with contextlib.suppress(FileNotFoundError):
                            total += entry.stat(follow_symlinks=False).st_size
        except FileNotFoundError:
            pass
        self.used_bytes = total
        return total

    def low_space(self) -> str | None:
        """None when the disk has ``min_free_mb`` free, else what is wrong ('12 MB free under
        data/, need 500 MB')."""
        need = self.limits.min_free_bytes
        free = self.free()
        if free >= need:
            return None
        return f"{_mb(free)} free under {self.data_dir}, need {_mb(need)}"

    def status(self) -> dict[str, Any]:
        """What ``GET /api/live`` shows under ``storage`` (the last measured values)."""
        lim = self.limits
        return {
            "data_dir": str(self.data_dir),
            "free_mb": None if self.free_bytes is None else round(self.free_bytes / MB, 1),
            "recordings_mb": None if self.used_bytes is None else round(self.used_bytes / MB, 1),
            "keep_gb": lim.keep_gb,
            "keep_days": lim.keep_days,
            "min_free_mb": lim.min_free_mb,
            "last_pruned": dict(self.last_pruned) if self.last_pruned else None,
            "warning": self.warning,
        }

    # ------------------------------------------------------------------ pruning
    def _resolve(self, recording: str) -> Path | location.Location | None:
        """The file of a session's ``recording`` if it lies under the data dir (or, a URL,
        under ``recordings_url``)."""
        if not recording:
            return None
        if location.is_remote(recording):
            if self.remote_prefix and recording.startswith(self.remote_prefix):
                return location.locate(recording)
            return None
        path = Path(recording)
        if not path.is_absolute() and not path.exists():
            path = self.data_dir / path
        try:
            real = path.resolve()
            if not real.is_relative_to(self.data_dir.resolve()):
                return None
        except OSError:
            return None
        return real if real.is_file() else None

    def _items(self) -> tuple[list[_Item], int]:
        """The deletable recordings (oldest first) and how many kept ones there are."""
        now = self.clock.time()
        items: list[_Item] = []
        kept = 0
        for c in self.store.retention_candidates():
            path = self._resolve(c["recording"])
            if path is None:
                continue
            if c["labels"] or c["interventions"]:
                kept += 1
                continue
            when = dt.datetime.fromisoformat(c["ended_at"] or c["started_at"])
            age = (now - when.timestamp()) / 86400.0
            try:  # a remote one's size is asked for only when it is deleted (one request)
                size = 0 if isinstance(path, location.Location) else path.stat().st_size
            except FileNotFoundError:
                continue
            items.append(_Item(c["id"], path, size, age, bool(c["flagged"])))
        return items, kept

    def run(self, *, why: str = "scheduled", spare: Iterable[int] = ()) -> list[dict[str, Any]]:
        """Delete what the limits ask for, never the sessions in ``spare``; the deleted
        ``{session_id, bytes, reason}``."""
        with self._lock:
            return self._run(why, set(spare))

    def _run(self, why: str, spare: set[int]) -> list[dict[str, Any]]:
        lim = self.limits
        items, kept = self._items()
        kept += sum(it.session_id in spare for it in items)
        items = [it for it in items if it.session_id not in spare]
        used = self.used()
        free = self.free()
        doomed: dict[int, str] = {}
        if lim.keep_days > 0:
            for it in items:
                if it.age_days > lim.keep_days:
                    doomed[it.session_id] = f"older than {lim.keep_days:g} days"
        # what the age limit frees counts towards the size and free-space limits
        gone = sum(it.size for it in items if it.session_id in doomed)
        used, free = used - gone, free + gone
        keep_bytes, need = lim.keep_bytes, lim.min_free_bytes
        # uneventful sessions first, then those with a trigger or an approval; oldest first
        for it in sorted(items, key=lambda i: i.flagged):
            over = keep_bytes is not None and used > keep_bytes
            low = free < need
            if not (over or low):
                break
            if it.session_id in doomed or it.remote:
                continue
            doomed[it.session_id] = (
                f"recordings over the {lim.keep_gb:g} GB limit"
                if over
                else f"disk low ({_mb(free)} free, need {_mb(need)})"
            )
            used, free = used - it.size, free + it.size
        pruned = []
        for it in items:
            reason = doomed.get(it.session_id)
            if reason is None:
                continue
            try:
                if isinstance(it.path, location.Location):
                    with contextlib.suppress(RecordingError):
                        it.size = location.size(it.path)
                    location.delete(it.path)
                else:
                    it.path.unlink()
            except FileNotFoundError:
                pass
            except (OSError, PatchmonError) as exc:
                log.warning("retention could not delete %s: %s", it.path, exc)
                continue
            detail = {"bytes": it.size, "age_days": round(it.age_days, 3), "run": why}
            try:
                self.store.mark_recording_pruned(it.session_id, reason=reason, detail=detail)
            except Exception:  # the file is gone either way; the review then says "missing"
                log.exception(
                    "retention deleted %s but could not mark session %s", it.path, it.session_id
                )
            pruned.append({"session_id": it.session_id, "bytes": it.size, "reason": reason})
        self.used()
        self.free()
        if pruned:
            self.last_pruned = {
                "at": dt.datetime.fromtimestamp(self.clock.time(), dt.UTC).isoformat(),
                "session_ids": [p["session_id"] for p in pruned],
                "freed_mb": round(sum(p["bytes"] for p in pruned) / MB, 1),
                "why": why,
            }
            log.info(
                "retention deleted %d recording(s), %s (%s)",
                len(pruned),
                _mb(sum(p["bytes"] for p in pruned)),
                why,
            )
        self.warning = self._still_over(kept)
        if self.warning:
            log.warning("%s", self.warning)
        return pruned

    def _still_over(self, kept: int) -> str:
        lim = self.limits
        used, free = self.used_bytes or 0, self.free_bytes or 0
        parts = []
        if lim.keep_bytes is not None and used > lim.keep_bytes:
            parts.append(f"recordings use {_gb(used)}, over the {lim.keep_gb:g} GB limit")
        if free < lim.min_free_bytes:
            parts.append(f"{_mb(free)} free under {self.data_dir}, need {_mb(lim.min_free_bytes)}")
        if not parts:
            return ""
        return (
            "; ".join(parts)
            + f": nothing left to delete ({kept} labelled, intervened or disk-full session(s) are "
            "kept; "
            "free space or raise the limit)"
        )


__all__ = ["DISK_FULL_ERRNOS", "GB", "MB", "Retention", "StorageLimits", "is_disk_full"]
