"""Writing outputs safely: never half-written, never replaced unasked.

Every file or folder patchmon writes for a user goes through :func:`atomic_output`: the data is
written to a temporary name beside the target and renamed onto it only when complete, so a
crash, a Ctrl-C or an error leaves either the old file or nothing — never a truncated file
under the final name, and no ``.part`` left behind. An existing target is replaced only when
``force`` is set (the CLI's ``--force``).

:func:`check_output` validates a target before any work starts (so a user does not wait
minutes to learn that the output exists); :func:`check_resumable_dir` does the same for the
folders a long job writes into and can continue (a dataset, a benchmark run): such a folder may
be continued without ``force`` when it is of the same kind.
"""

from __future__ import annotations

import contextlib
import fnmatch
import os
import shutil
import tempfile
from collections.abc import Iterable, Iterator
from pathlib import Path

from patchmon.errors import ConfigError, OutputExistsError

KINDS = ("file", "dir")


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


_UMASK = _umask()
"""The process's umask (read once): temporaries get the mode a plain ``open`` would give."""


def _check_parent(path: Path) -> None:
    """The nearest existing ancestor of ``path`` must be a folder (else nothing can be made)."""
    for parent in path.parents:
        if parent.exists():
            if not parent.is_dir():
                raise ConfigError(f"cannot write {path}: {parent} is not a directory")
            return


def check_output(path: Path | str, *, force: bool = False, kind: str = "file") -> Path:
    """Validate an output path before any work starts: its parent is creatable, it is not a
    folder where a file is wanted (or the reverse), and it does not exist unless ``force``."""
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
    path = Path(path)
    if kind == "file" and path.is_dir():
        raise ConfigError(f"{path} is a directory; give a file name for the output")
    if kind == "dir" and path.exists() and not path.is_dir():
        raise ConfigError(f"{path} is a file; give a folder for the output")
    _check_parent(path)
    if path.exists() and not force:
        raise OutputExistsError(f"{path} already exists; pass --force to replace it")
    return path


def check_resumable_dir(
    path: Path | str,
    *,
    what: str,
    marker: str,
    allowed: Iterable[str] = (),
    force: bool = False,
) -> Path:
    """Validate the folder a resumable job writes into, before it starts.

    Accepted without ``force``: a folder that does not exist yet, an empty one, or one of the
    same kind — it holds ``marker`` (e.g. ``manifest.json``) or only names matching ``allowed``
    (glob patterns: what an interrupted run leaves before it writes the marker) and hidden
    names. Anything else is refused (:class:`~patchmon.errors.OutputExistsError`) unless
    ``force``; a file where the folder should be is always refused.
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise ConfigError(f"{path} is a file; give a folder for the {what}")
    _check_parent(path)
    if not path.exists() or force or (path / marker).exists():
        return path
    patterns = tuple(allowed)
    strangers = sorted(
        p.name
        for p in path.iterdir()
        if not p.name.startswith(".") and not any(fnmatch.fnmatch(p.name, pat) for pat in patterns)
    )
    if strangers:
        shown = ", ".join(strangers[:3]) + (", ..." if len(strangers) > 3 else "")
        raise OutputExistsError(
            f"{path} exists and is not a {what} (no {marker}; it holds {shown}); "
            "choose another folder, or pass --force to write into it anyway"
        )
    return path


def _remove(p: Path) -> None:
    if p.is_dir() and not p.is_symlink():
        shutil.rmtree(p, ignore_errors=True)
    else:
        with contextlib.suppress(FileNotFoundError):
            p.unlink()


@contextlib.contextmanager
def atomic_output(path: Path | str, *, force: bool = True, kind: str = "file") -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success rename it onto ``path``.

    ``kind`` is ``"file"`` or ``"dir"`` (a folder is written whole, then renamed). A temporary
    file keeps the target's suffix (``.out.x1y2.part.png`` for ``out.png``), so writers that
    pick the format from the name (matplotlib, OpenCV) still work. On any exception, Ctrl-C
    included, the temporary is removed and the target is left as it was. ``force=False``
    refuses an existing target (:class:`~patchmon.errors.OutputExistsError`).
    """
    path = check_output(path, force=force, kind=kind)
    path.parent.mkdir(parents=True, exist_ok=True)
    if kind == "dir":
        tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".part", dir=path.parent))
        tmp.chmod(0o777 & ~_UMASK)
    else:
        fd, name = tempfile.mkstemp(
            prefix=f".{path.stem}.", suffix=f".part{path.suffix}", dir=path.parent
        )
        os.close(fd)
        tmp = Path(name)
        tmp.chmod(0o666 & ~_UMASK)
    try:
        yield tmp
        if kind == "dir" and path.exists():
            old = path.with_name(f".{path.name}.old")
            _remove(old)
            path.rename(old)
            tmp.rename(path)
            _remove(old)
        else:
            os.replace(tmp, path)
    except BaseException:
        _remove(tmp)
        raise


__all__ = ["atomic_output", "check_output", "check_resumable_dir"]
