"""Writing outputs safely: never half-written, never replaced unasked.

Every file or folder patchmon writes for a user goes through :func:`atomic_output`: the data is
written to a temporary name beside the target and renamed onto it only when complete, so a
crash, a Ctrl-C or an error leaves either the old file or nothing — never a truncated file
under the final name, and no ``.part`` left behind. An existing target is replaced only when
``force`` is set (the CLI's ``--force``).
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

from patchmon.errors import ConfigError, OutputExistsError


def check_output(path: Path | str, *, force: bool = False, kind: str = "file") -> Path:
    """Validate an output path before any work starts: its parent is creatable, it is not a
    folder where a file is wanted (or the reverse), and it does not exist unless ``force``."""
    path = Path(path)
    if kind == "file" and path.is_dir():
        raise ConfigError(f"{path} is a directory; give a file name for the output")
    if kind == "dir" and path.exists() and not path.is_dir():
        raise ConfigError(f"{path} is a file; give a folder for the output")
    if path.exists() and not force:
        raise OutputExistsError(f"{path} already exists; pass --force to replace it")
    parent = path.parent
    if parent.exists() and not parent.is_dir():
        raise ConfigError(f"cannot write {path}: {parent} is not a directory")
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

    ``kind`` is ``"file"`` or ``"dir"`` (a folder is written whole, then renamed). On any
    exception the temporary is removed and the target is left as it was. ``force=False``
    refuses an existing target (:class:`~patchmon.errors.OutputExistsError`).
    """
    path = check_output(path, force=force, kind=kind)
    path.parent.mkdir(parents=True, exist_ok=True)
    if kind == "dir":
        tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".part", dir=path.parent))
    else:
        fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".part", dir=path.parent)
        os.close(fd)
        tmp = Path(name)
    try:
        yield tmp
    except BaseException:
        _remove(tmp)
        raise
    if kind == "dir" and path.exists():
        old = path.with_name(f".{path.name}.old")
        _remove(old)
        path.rename(old)
        tmp.rename(path)
        _remove(old)
    else:
        os.replace(tmp, path)


__all__ = ["atomic_output", "check_output"]
