"""Where a recording lives: a local path or any fsspec URL (:func:`locate`).

A recording reference is a plain path (``data/sessions/x.mcap``), a ``file://`` URL, or an
fsspec URL (``s3://bucket/cell/x.mcap``, ``gs://...``, ``memory://...``: any protocol whose
fsspec implementation is installed). Local references stay :class:`~pathlib.Path` objects and
are read exactly as files always were; a remote one is opened through fsspec as a seekable
binary file. Credentials of an object store come from fsspec's usual configuration (its
config files, ``FSSPEC_*`` and the store's own environment variables, e.g. ``AWS_*``).

Errors say what to do: a protocol whose package is not installed is a
:class:`~patchmon.errors.ConfigError` ("s3:// needs the fsspec package s3fs: pip install
s3fs"), a missing object a :class:`~patchmon.recording.RecordingError` naming it.

:class:`RecordingCache` keeps local copies of remote recordings (bounded, least recently used
first out), so what reads one many times (Review's frames) reads a local file.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import os
import shutil
import tempfile
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

from patchmon.errors import ConfigError
from patchmon.recording._errors import RecordingError

log = logging.getLogger("patchmon.recording")

LOCAL_PROTOCOLS = frozenset({"file", "local"})
COPY_BLOCK = 8 * 1024 * 1024


def _split(ref: str) -> tuple[str | None, str]:
    """``(protocol, rest)``; a one-letter 'protocol' is a Windows drive, not a URL."""
    if "://" in ref:
        protocol, rest = ref.split("://", 1)
        if "::" in protocol:
            raise ConfigError(
                f"recording {ref!r}: a chained fsspec URL (a::b://...) is not a recording "
                "reference; give one URL (remote recordings are cached locally where it matters)"
            )
        if len(protocol) > 1 and protocol.replace("+", "").replace("-", "").isalnum():
            return protocol.lower(), rest
    return None, ref


@dataclass(frozen=True)
class Location:
    """A parsed recording reference: ``ref`` as given (the URL or the path), its ``protocol``
    (None: a plain path) and ``local`` (the file, for a path or a ``file://`` URL)."""

    ref: str
    protocol: str | None
    local: Path | None

    @property
    def is_local(self) -> bool:
        return self.local is not None

    @property
    def name(self) -> str:
        """The file name (the last part of the path or URL)."""
        return self.local.name if self.local is not None else self.ref.rstrip("/").rsplit("/")[-1]

    def __str__(self) -> str:
        return str(self.local) if self.protocol is None and self.local is not None else self.ref

    def ref_value(self) -> Path | str:
        """What to hand a reader: the :class:`Path` of a local file, else the URL."""
        return self.local if self.local is not None else self.ref

    def filesystem(self) -> tuple[Any, str]:
        """``(fsspec filesystem, path within it)``; :class:`ConfigError` when the protocol is
        unknown or its package is not installed."""
        import fsspec
        from fsspec.registry import known_implementations

        protocol = self.protocol or "file"
        try:
            fs_cls = fsspec.get_filesystem_class(protocol)
        except ImportError:
            impl = known_implementations.get(protocol, {})
            package = str(impl.get("class", protocol)).split(".")[0]
            raise ConfigError(
                f"{protocol}:// needs the fsspec package {package}: pip install {package} "
                f"(to read {self.ref})"
            ) from None
        except ValueError:
            raise ConfigError(
                f"recording {self.ref!r}: unknown storage protocol {protocol}://; give a path or "
                f"a URL fsspec knows ({', '.join(sorted(known_implementations)[:12])}, ...)"
            ) from None
        path = str(self.local) if self.local is not None else fs_cls._strip_protocol(self.ref)
        try:
            fs = fs_cls(**_options(protocol))
        except Exception as exc:  # noqa: BLE001 (a store's client refuses its configuration)
            raise ConfigError(f"{protocol}:// cannot be opened for {self.ref}: {exc}") from exc
        return fs, path

    def child(self, *parts: str) -> Location:
        """This location as a folder, with ``parts`` below it."""
        clean = [p.strip("/") for p in parts if p.strip("/")]
        for p in clean:
            if p in (".", "..") or "/" in p or "\\" in p:
                raise ConfigError(f"{p!r} is not a file or folder name")
        if self.local is not None and self.protocol is None:
            return locate(self.local.joinpath(*clean))
        return locate("/".join([self.ref.rstrip("/"), *clean]))


def _options(protocol: str) -> dict[str, Any]:
    """Storage options from fsspec's configuration (``fsspec.config.conf``) for ``protocol``."""
    from fsspec.config import conf

    return dict(conf.get(protocol, {}))


def locate(ref: Location | Path | str | os.PathLike[str]) -> Location:
    """Parse a recording reference (a path, ``file://...`` or an fsspec URL)."""
    if isinstance(ref, Location):
        return ref
    if isinstance(ref, os.PathLike):
        return Location(os.fspath(ref), None, Path(ref))
    if not isinstance(ref, str) or not ref.strip():
        raise ConfigError(f"a recording is a path or a URL, got {ref!r}")
    protocol, rest = _split(ref)
    if protocol is None:
        return Location(ref, None, Path(ref))
    if protocol in LOCAL_PROTOCOLS:
        if rest and not rest.startswith("/"):
            raise ConfigError(f"{ref!r}: a file:// URL names an absolute path (file:///srv/x)")
        return Location(ref, protocol, Path(rest))
    if not rest.strip("/"):
        raise ConfigError(f"{ref!r} names no object (give {protocol}://bucket/key)")
    return Location(ref, protocol, None)


def is_remote(ref: Location | Path | str) -> bool:
    """Whether ``ref`` is read through fsspec (not a local file)."""
    return not locate(ref).is_local


def open_recording(ref: Location | Path | str) -> IO[bytes]:
    """``ref`` opened for reading, a seekable binary file (the caller closes it)."""
    loc = locate(ref)
    if loc.local is not None:
        try:
            return open(loc.local, "rb")  # noqa: SIM115 (the caller closes it)
        except FileNotFoundError:
            raise RecordingError(loc.local, "the recording is missing") from None
        except OSError as exc:
            raise RecordingError(loc.local, f"cannot open the recording: {exc}") from exc
    fs, path = loc.filesystem()
    try:
        return fs.open(path, "rb")
    except FileNotFoundError:
        raise RecordingError(loc.ref, "the recording is missing") from None
    except OSError as exc:
        raise RecordingError(loc.ref, f"cannot open the recording: {exc}") from exc


def info(ref: Location | Path | str) -> dict[str, Any]:
    """fsspec's ``info`` of the recording (``size`` at least); :class:`RecordingError` when it
    is missing or not a file."""
    loc = locate(ref)
    fs, path = loc.filesystem()
    try:
        found = fs.info(path)
    except FileNotFoundError:
        raise RecordingError(str(loc), "the recording is missing") from None
    except OSError as exc:
        raise RecordingError(str(loc), f"cannot reach the recording: {exc}") from exc
    if found.get("type", "file") != "file":
        raise RecordingError(str(loc), f"is a {found.get('type')}, not a recording file")
    return found


def exists(ref: Location | Path | str) -> bool:
    """Whether the recording is there (a file). A protocol without its package still raises."""
    loc = locate(ref)
    if loc.local is not None:
        return loc.local.is_file()
    try:
        info(loc)
    except RecordingError:
        return False
    return True


def size(ref: Location | Path | str) -> int:
    """The recording's size in bytes."""
    loc = locate(ref)
    if loc.local is not None:
        try:
            return loc.local.stat().st_size
        except FileNotFoundError:
            raise RecordingError(loc.local, "the recording is missing") from None
    return int(info(loc)["size"])


def delete(ref: Location | Path | str) -> bool:
    """Delete the recording; False when it was not there."""
    loc = locate(ref)
    if loc.local is not None:
        try:
            loc.local.unlink()
        except FileNotFoundError:
            return False
        return True
    fs, path = loc.filesystem()
    try:
        fs.rm_file(path)
    except FileNotFoundError:
        return False
    return True


def copy(src: Location | Path | str, dst: Location | Path | str) -> int:
    """Copy recording ``src`` to ``dst`` (either may be local or remote; the parent folder is
    created); the bytes copied, checked against the size ``dst`` then has."""
    s, d = locate(src), locate(dst)
    if s.local is not None and d.local is not None:
        d.local.parent.mkdir(parents=True, exist_ok=True)
        try:
            shutil.copyfile(s.local, d.local)
        except FileNotFoundError:
            raise RecordingError(s.local, "the recording is missing") from None
        n = s.local.stat().st_size
    elif d.local is not None:
        d.local.parent.mkdir(parents=True, exist_ok=True)
        with open_recording(s) as fin, open(d.local, "wb") as fout:
            n = _pump(fin, fout)
    else:
        fs, path = d.filesystem()
        parent = path.rsplit("/", 1)[0]
        with contextlib.suppress(OSError):
            fs.makedirs(parent, exist_ok=True)  # object stores have no folders: nothing to do
        with open_recording(s) as fin, fs.open(path, "wb") as fout:
            n = _pump(fin, fout)
    got = size(d)
    if got != n:
        raise RecordingError(str(d), f"copy of {s} holds {got} bytes, expected {n}")
    return n


def _pump(fin: IO[bytes], fout: IO[bytes]) -> int:
    n = 0
    while block := fin.read(COPY_BLOCK):
        fout.write(block)
        n += len(block)
    return n


class RecordingCache:
    """Local copies of remote recordings under ``folder``, at most ``max_bytes`` in all (the
    least recently used go first; a copy being read is a plain file, so deleting it leaves an
    open reader working on POSIX). A local reference is returned as it is, uncopied.

    A copy is keyed by the URL and the object's size and modification stamp (from fsspec's
    ``info``, one request per :meth:`local`), so a replaced object is fetched again."""

    def __init__(self, folder: Path | str, max_bytes: int) -> None:
        if max_bytes < 0:
            raise ConfigError(f"the recording cache's size must be >= 0, got {max_bytes}")
        self.folder = Path(folder)
        self.max_bytes = int(max_bytes)
        self._lock = threading.Lock()

    def local(self, ref: Location | Path | str) -> Path:
        """A local file holding recording ``ref``."""
        loc = locate(ref)
        if loc.local is not None:
            return loc.local
        meta = info(loc)
        stamp = next(
            (
                str(meta[k])
                for k in ("ETag", "etag", "mtime", "LastModified", "created")
                if k in meta
            ),
            "",
        )
        key = hashlib.sha256(f"{loc.ref}\0{meta['size']}\0{stamp}".encode()).hexdigest()[:32]
        target = self.folder / f"{key}-{loc.name}"
        if target.is_file() and target.stat().st_size == int(meta["size"]):
            with contextlib.suppress(OSError):
                os.utime(target)
            return target
        self.folder.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=self.folder, prefix=".part-")
        try:
            with os.fdopen(fd, "wb") as fout, open_recording(loc) as fin:
                n = _pump(fin, fout)
            if n != int(meta["size"]):
                raise RecordingError(loc.ref, f"read {n} bytes of {meta['size']}")
            os.replace(tmp, target)
        except BaseException:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
            raise
        self._evict(keep=target)
        return target

    def _evict(self, *, keep: Path) -> None:
        with self._lock:
            files = []
            for p in self.folder.iterdir():
                if p.name.startswith(".part-") or not p.is_file():
                    continue
                with contextlib.suppress(FileNotFoundError):
                    st = p.stat()
                    files.append((st.st_mtime, st.st_size, p))
            total = sum(s for _, s, _ in files)
            for _, s, p in sorted(files):
                if total <= self.max_bytes:
                    break
                if p == keep:
                    continue
                with contextlib.suppress(FileNotFoundError):
                    p.unlink()
                total -= s

    def clear(self) -> None:
        """Delete every cached copy."""
        shutil.rmtree(self.folder, ignore_errors=True)


__all__ = [
    "Location",
    "RecordingCache",
    "copy",
    "delete",
    "exists",
    "info",
    "is_remote",
    "locate",
    "open_recording",
    "size",
]
