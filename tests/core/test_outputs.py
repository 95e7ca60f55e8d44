"""Outputs are written whole or not at all, and never replaced unasked."""

from __future__ import annotations

import os
import stat
from pathlib import Path

import pytest

from patchmon.errors import ConfigError, OutputExistsError
from patchmon.outputs import atomic_output, check_output, check_resumable_dir


def listing(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


def test_success_renames_onto_the_target(tmp_path: Path) -> None:
    target = tmp_path / "sub" / "scores.csv"
    with atomic_output(target) as tmp:
        assert tmp.parent == target.parent and tmp != target and tmp.suffix == ".csv"
        tmp.write_text("a,b\n")
        assert not target.exists()
    assert target.read_text() == "a,b\n"
    assert listing(target.parent) == ["scores.csv"]


def test_mode_follows_the_umask(tmp_path: Path) -> None:
    mask = os.umask(0o022)
    os.umask(mask)
    with atomic_output(tmp_path / "f.txt") as tmp:
        tmp.write_text("x")
    assert stat.S_IMODE((tmp_path / "f.txt").stat().st_mode) == 0o666 & ~mask


def test_failure_mid_write_leaves_nothing(tmp_path: Path) -> None:
    target = tmp_path / "out.csv"
    with pytest.raises(RuntimeError, match="disk on fire"), atomic_output(target) as tmp:
        tmp.write_text("half a fi")
        raise RuntimeError("disk on fire")
    assert listing(tmp_path) == []


def test_ctrl_c_mid_write_leaves_the_old_file(tmp_path: Path) -> None:
    target = tmp_path / "out.csv"
    target.write_text("old")
    with pytest.raises(KeyboardInterrupt), atomic_output(target, force=True) as tmp:
        tmp.write_text("new, half")
        raise KeyboardInterrupt
    assert target.read_text() == "old"
    assert listing(tmp_path) == ["out.csv"]


def test_existing_target_is_refused_without_force(tmp_path: Path) -> None:
    target = tmp_path / "out.csv"
    target.write_text("old")
    with pytest.raises(OutputExistsError, match="--force"), atomic_output(target, force=False):
        pytest.fail("the body must not run")
    assert target.read_text() == "old" and listing(tmp_path) == ["out.csv"]
    with atomic_output(target, force=True) as tmp:
        tmp.write_text("new")
    assert target.read_text() == "new"


def test_matplotlib_picks_the_format_from_the_temporary(tmp_path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(1, 1))
    with atomic_output(tmp_path / "trace.png") as tmp:
        fig.savefig(tmp)
    plt.close(fig)
    assert (tmp_path / "trace.png").read_bytes()[:4] == b"\x89PNG"


def test_folder_is_written_whole(tmp_path: Path) -> None:
    target = tmp_path / "run"
    target.mkdir()
    (target / "old.txt").write_text("old")
    with pytest.raises(ValueError), atomic_output(target, kind="dir") as tmp:
        (tmp / "a.txt").write_text("a")
        raise ValueError
    assert listing(target) == ["old.txt"] and listing(tmp_path) == ["run"]
    with atomic_output(target, kind="dir") as tmp:
        (tmp / "a.txt").write_text("a")
    assert listing(target) == ["a.txt"] and listing(tmp_path) == ["run"]


def test_check_output_names_the_problem(tmp_path: Path) -> None:
    (tmp_path / "d").mkdir()
    (tmp_path / "f").write_text("x")
    with pytest.raises(ConfigError, match="is a directory"):
        check_output(tmp_path / "d")
    with pytest.raises(ConfigError, match="is a file"):
        check_output(tmp_path / "f", kind="dir", force=True)
    with pytest.raises(ConfigError, match="not a directory"):
        check_output(tmp_path / "f" / "deeper" / "x.csv")
    with pytest.raises(OutputExistsError, match="already exists"):
        check_output(tmp_path / "f")
    assert check_output(tmp_path / "f", force=True) == tmp_path / "f"
    assert check_output(tmp_path / "new" / "x.csv") == tmp_path / "new" / "x.csv"
    with pytest.raises(ValueError, match="kind"):
        check_output(tmp_path / "x", kind="link")


def test_resumable_folder(tmp_path: Path) -> None:
    kw = {"what": "dataset folder", "marker": "manifest.json", "allowed": ("train", "eval")}
    assert check_resumable_dir(tmp_path / "absent", **kw)
    (tmp_path / "empty").mkdir()
    assert check_resumable_dir(tmp_path / "empty", **kw)
    started = tmp_path / "started"
    (started / "train").mkdir(parents=True)
    (started / ".cache").mkdir()
    assert check_resumable_dir(started, **kw)  # interrupted before the first manifest
    (started / "manifest.json").write_text("{}")
    (started / "notes.txt").write_text("x")
    assert check_resumable_dir(started, **kw)  # the marker says it is one
    stranger = tmp_path / "stranger"
    stranger.mkdir()
    (stranger / "thesis.tex").write_text("x")
    with pytest.raises(OutputExistsError, match=r"not a dataset folder .*thesis\.tex.*--force"):
        check_resumable_dir(stranger, **kw)
    assert check_resumable_dir(stranger, force=True, **kw)
    with pytest.raises(ConfigError, match="is a file"):
        check_resumable_dir(stranger / "thesis.tex", force=True, **kw)
