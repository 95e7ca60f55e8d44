"""The CLI's trial matrix: a corrupt or unmigrated database, a malformed database URL, a bad
checkpoint for ``serve``, an out-of-range number, a bad seed, a password without a terminal —
each ends in exactly one ``error: ...`` line on stderr that names what is wrong, exit code 2,
no traceback, no warning, and nothing created or changed in the data folder or the working
folder.

Each row runs the real entry point (``backend.cli.main``) in-process, on real SQLite files and
real files on disk; every row fails before any cell starts. One test runs the real process with
a piped stdin (no terminal), where Python's ``getpass`` would warn.
"""

from __future__ import annotations

import getpass
import io
import os
import shutil
import socket
import subprocess
import sys
import typing
import warnings
from pathlib import Path

import pytest
import torch
import typer.main

from backend.cli import app
from backend.data.migrate import upgrade
from tests.backend.cli.test_cli_errors import assert_one_error, cli, snapshot

PW = "bob-pass-123\n"


@pytest.fixture(scope="module")
def migrated(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A database at the newest revision, made once and copied per row."""
    path = tmp_path_factory.mktemp("db") / "migrated.db"
    upgrade(f"sqlite:///{path}")
    return path


@pytest.fixture
def world(tmp_path: Path, migrated: Path, monkeypatch: pytest.MonkeyPatch) -> dict[str, Path]:
    """The files the rows name, a data folder (PATCHMON_DATA_DIR, not created) and a working
    folder to run in."""
    from patchmon.settings import get_settings

    files = tmp_path / "files"
    files.mkdir()
    (files / "noise.db").write_bytes(os.urandom(4096))
    (files / "text.db").write_text("these are notes, not a database\n")
    head = migrated.read_bytes()
    (files / "damaged.db").write_bytes(head[:100])  # SQLite's header, then nothing
    shutil.copyfile(migrated, files / "migrated.db")
    (files / "notes.pt").write_text("not a checkpoint\n")
    torch.save({"format": "something-else", "weights": torch.zeros(3)}, files / "other.pt")
    (files / "policies").mkdir()  # a --checkpoints folder without act_<task>.pt
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    monkeypatch.chdir(cwd)
    monkeypatch.setenv("PATCHMON_DATA_DIR", str(tmp_path / "data"))
    get_settings.cache_clear()
    yield {"root": tmp_path, "files": files, "cwd": cwd}
    get_settings.cache_clear()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _argv(argv: list[str], world: dict[str, Path]) -> list[str]:
    """``F:name`` → a file of the world, ``DB:name`` → its SQLite URL, ``NEW`` → a path that
    does not exist, ``PORT`` → a free port."""
    files = world["files"]
    out = []
    for a in argv:
        if a.startswith("DB:"):
            a = f"sqlite:///{files / a[3:]}"
        elif a.startswith("F:"):
            a = str(files / a[2:])
        elif a == "NEW":
            a = str(files / "sub" / "new")
        elif a == "PORT":
            a = str(_free_port())
        out.append(a)
    return out


ROWS: list[tuple[str, list[str], str, list[str]]] = [
    # (id, argv, stdin, fragments of the error line)
    # a corrupt SQLite file at the database path
    ("upgrade-noise", ["db", "upgrade", "--url", "DB:noise.db"], "", ["noise.db", "not a SQLite"]),
    ("upgrade-text", ["db", "upgrade", "--url", "DB:text.db"], "", ["text.db", "not a SQLite"]),
    ("upgrade-damaged", ["db", "upgrade", "--url", "DB:damaged.db"], "", ["malformed"]),
    ("current-noise", ["db", "current", "--url", "DB:noise.db"], "", ["not a SQLite"]),
    ("users-add-noise", ["users", "add", "bob", "--url", "DB:noise.db"], PW, ["not a SQLite"]),
    ("users-add-damaged", ["users", "add", "bob", "--url", "DB:damaged.db"], PW, ["malformed"]),
    ("users-list-text", ["users", "list", "--url", "DB:text.db"], "", ["not a SQLite"]),
    ("upgrade-folder", ["db", "upgrade", "--url", "DB:policies"], "", ["is a folder"]),
    # malformed URLs, an unsupported dialect, a driver that is not there
    ("url-notaurl", ["db", "upgrade", "--url", "notaurl://x"], "", ["'notaurl'", "not supported"]),
    ("url-mysql", ["db", "upgrade", "--url", "mysql://u@h/db"], "", ["'mysql'", "not supported"]),
    ("url-garbage", ["db", "upgrade", "--url", "foo"], "", ["not a SQLAlchemy URL"]),
    ("url-empty", ["db", "upgrade", "--url", "sqlite:x"], "", ["not a SQLAlchemy URL"]),
    ("url-users", ["users", "list", "--url", "notaurl://x"], "", ["'notaurl'"]),
    (
        "url-postgres",  # no driver here (or, with one, nothing listening): the password masked
        ["db", "current", "--url", "postgresql://u:s3cret@127.0.0.1:1/x"],
        "",
        ["postgresql://u:***@127.0.0.1:1/x"],
    ),
    # nothing to create, or a migration that fails on a new file (which is removed again)
    (
        "upgrade-bad-rev",
        ["db", "upgrade", "--url", "DB:sub/new.db", "--rev", "nope"],
        "",
        ["'nope'"],
    ),
    ("downgrade-missing", ["db", "downgrade", "base", "--url", "DB:new.db"], "", ["no database"]),
    # users add without a terminal, and on an unmigrated database
    ("users-add-no-tty", ["users", "add", "bob", "--url", "DB:migrated.db"], "", ["no password"]),
    (
        "users-add-unmigrated",
        ["users", "add", "bob", "--url", "DB:new.db", "--password-stdin"],
        PW,
        ["revision none", "patchmon db upgrade"],
    ),
    ("users-add-default-db", ["users", "add", "bob"], PW, ["patchmon.db", "patchmon db upgrade"]),
    ("users-list-unmigrated", ["users", "list", "--url", "DB:new.db"], "", ["db upgrade"]),
    # serve's checkpoints, checked before anything is created or bound
    ("serve-ckpt-text", ["serve", "--port", "PORT", "--ckpt", "F:notes.pt"], "", ["notes.pt"]),
    ("serve-ckpt-other", ["serve", "--port", "PORT", "--ckpt", "F:other.pt"], "", ["not a PATCH"]),
    ("serve-ckpt-missing", ["serve", "--port", "PORT", "--ckpt", "NEW"], "", ["not found"]),
    ("serve-baseline-none", ["serve", "--port", "PORT", "--monitor", "fiper"], "", ["fitted"]),
    ("serve-monitor-unknown", ["serve", "--port", "PORT", "--monitor", "x"], "", ["unknown"]),
    (
        "serve-baseline-other",
        ["serve", "--port", "PORT", "--monitor", "rnd-a", "--ckpt", "F:other.pt"],
        "",
        ["other.pt", "something-else"],
    ),
    (
        "serve-learned-none",
        ["serve", "--port", "PORT", "--policy", "learned", "--checkpoints", "F:policies"],
        "",
        ["act_", "not found"],
    ),
    # numbers out of range: huge, negative, zero where meaningless, NaN / inf
    (
        "record-seconds-1e9",
        ["sim", "record", "--out", "NEW", "--seconds", "1e9"],
        "",
        ["--seconds", "600"],
    ),
    (
        "record-seconds-inf",
        ["sim", "record", "--out", "NEW", "--seconds", "inf"],
        "",
        ["--seconds"],
    ),
    ("record-seconds-neg", ["sim", "record", "--out", "NEW", "--seconds", "-1"], "", ["--seconds"]),
    ("record-seconds-zero", ["sim", "record", "--out", "NEW", "--seconds", "0"], "", ["too short"]),
    (
        "session-seconds-nan",
        ["sim", "session", "--out", "NEW", "--seconds", "nan"],
        "",
        ["--seconds"],
    ),
    (
        "dataset-train-1e9",
        ["sim", "dataset", "--out", "NEW", "--train", "1000000000"],
        "",
        ["--train"],
    ),
    ("dataset-workers-0", ["sim", "dataset", "--out", "NEW", "--workers", "0"], "", ["--workers"]),
    ("bench-sim-episodes-0", ["bench", "sim", "--episodes", "0"], "", ["--episodes"]),
    ("bench-sim-seconds-nan", ["bench", "sim", "--seconds", "nan"], "", ["--seconds"]),
    ("speed-frames-1e9", ["bench", "speed", "--frames", "1000000000"], "", ["--frames"]),
    ("dashboard-minutes-inf", ["bench", "dashboard", "--minutes", "inf"], "", ["--minutes"]),
    ("dashboard-minutes-0", ["bench", "dashboard", "--minutes", "0"], "", ["--minutes"]),
    (
        "closed-loop-episodes",
        ["bench", "closed-loop", "--out", "NEW", "--episodes", "1000"],
        "",
        ["--episodes"],
    ),
    (
        "closed-loop-seconds",
        ["bench", "closed-loop", "--out", "NEW", "--seconds", "1e9"],
        "",
        ["--seconds"],
    ),
    ("offline-epochs-0", ["bench", "offline", "--out", "NEW", "--epochs", "0"], "", ["--epochs"]),
    ("train-stride-0", ["train", "--out", "NEW", "--stride", "0"], "", ["--stride"]),
    ("train-lr-nan", ["train", "--out", "NEW", "--lr", "nan"], "", ["--lr"]),
    (
        "train-steps-neg",
        ["train-policy", "--task", "towel", "--data", "NEW", "--out", "NEW", "--steps", "-5"],
        "",
        ["--steps"],
    ),
    ("replay-threads-0", ["replay", "NEW", "--out", "NEW", "--threads", "0"], "", ["--threads"]),
    ("serve-threads-1e6", ["serve", "--threads", "1000000"], "", ["--threads"]),
    ("serve-port-70000", ["serve", "--port", "70000"], "", ["--port", "65535"]),
    ("demo-port-0", ["demo", "--port", "0"], "", ["--port"]),
    ("policy-port", ["policy", "serve", "--port", "-1"], "", ["--port", "65535"]),
    ("policy-latency-inf", ["policy", "serve", "--latency", "inf"], "", ["--latency"]),
    ("board-cols-1e4", ["calibrate", "board", "--out", "NEW", "--cols", "10000"], "", ["--cols"]),
    (
        "board-square-nan",
        ["calibrate", "board", "--out", "NEW", "--square-mm", "nan"],
        "",
        ["--square-mm"],
    ),
    # seeds, checked up front against their real bound
    ("record-seed-neg", ["sim", "record", "--out", "NEW", "--seed", "-1"], "", ["--seed", "0"]),
    (
        "record-seed-2^32",
        ["sim", "record", "--out", "NEW", "--seed", str(2**32)],
        "",
        ["--seed", str(2**32 - 1)],
    ),
    ("session-seed-neg", ["sim", "session", "--out", "NEW", "--seed", "-1"], "", ["--seed"]),
    ("dataset-seed-neg", ["sim", "dataset", "--out", "NEW", "--seed", "-1"], "", ["--seed"]),
    ("dataset-seed-huge", ["sim", "dataset", "--out", "NEW", "--seed", "1000000"], "", ["--seed"]),
    ("bench-sim-seed-neg", ["bench", "sim", "--seed", "-1"], "", ["--seed"]),
    (
        "closed-loop-seed-neg",
        ["bench", "closed-loop", "--out", "NEW", "--seed", "-1"],
        "",
        ["--seed"],
    ),
    ("demo-seed-neg", ["demo", "--headless", "--seed", "-1"], "", ["--seed"]),
    ("train-seed-neg", ["train", "--out", "NEW", "--seed", "-1"], "", ["--seed"]),
    (
        "train-policy-seed",
        ["train-policy", "--task", "towel", "--data", "NEW", "--out", "NEW", "--seed", "-1"],
        "",
        ["--seed"],
    ),
]


@pytest.mark.parametrize(
    ("argv", "stdin", "fragments"), [r[1:] for r in ROWS], ids=[r[0] for r in ROWS]
)
def test_trial_is_one_error_line_and_creates_nothing(
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
    world: dict[str, Path],
    argv: list[str],
    stdin: str,
    fragments: list[str],
) -> None:
    before = snapshot(world["root"])
    monkeypatch.setattr("sys.stdin", io.StringIO(stdin))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        code, out, err = cli(capsys, *_argv(argv, world))
    assert_one_error(code, err, *fragments)
    assert "Password" not in out
    assert not [w for w in caught if issubclass(w.category, getpass.GetPassWarning)]
    assert snapshot(world["root"]) == before  # nothing new in files/, cwd/ or data/ (absent)


# --------------------------------------------------------------------------- every number


def _numeric_options() -> list[tuple[str, str, typing.Any, typing.Any, type]]:
    """(command, --option, min, max, int | float) of every numeric option of the CLI."""
    found = []

    def walk(cmd, path: list[str]) -> None:
        if hasattr(cmd, "commands"):
            for name, sub in cmd.commands.items():
                walk(sub, [*path, name])
            return
        for p in cmd.params:
            d = getattr(p, "type_descriptor", None)
            if d is None or not p.opts[0].startswith("--"):
                continue
            kinds = set(typing.get_args(d.annotation) or (d.annotation,)) - {type(None)}
            if kinds in ({int}, {float}):
                info = d.parameter_info
                found.append((" ".join(path), p.opts[0], info.min, info.max, kinds.pop()))

    walk(typer.main.get_command(app), [])
    return found


NUMERIC = _numeric_options()


def test_the_walk_finds_the_numeric_options() -> None:
    names = {(c, o) for c, o, *_ in NUMERIC}
    assert {("sim record", "--seconds"), ("sim record", "--seed"), ("serve", "--port")} <= names
    assert len(NUMERIC) > 60


@pytest.mark.parametrize(
    ("command", "option", "lo", "hi", "kind"), NUMERIC, ids=[f"{c} {o}" for c, o, *_ in NUMERIC]
)
def test_every_numeric_option_is_bounded_and_refuses_out_of_range_up_front(
    capsys: pytest.CaptureFixture[str],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    command: str,
    option: str,
    lo,
    hi,
    kind: type,
) -> None:
    """Both ends of the range are set (so --help shows it), and a value past either end — or
    NaN for a float — is one error line naming the option, before any work."""
    if (command, option) == ("policy serve", "--port"):  # checked in the command, 0…65535
        lo, hi = 0, 65535
    assert lo is not None and hi is not None, f"{command} {option} has no range"
    monkeypatch.chdir(tmp_path)
    bad = [str(kind(hi) + 1), str(kind(lo) - 1)] + (["nan"] if kind is float else [])
    for value in bad:
        code, _, err = cli(capsys, *command.split(), option, value)
        assert_one_error(code, err, option)
    assert snapshot(tmp_path) == {}


# --------------------------------------------------------------------------- the real process


def test_users_add_without_a_terminal_reads_stdin_and_never_warns(tmp_path: Path) -> None:
    """A real process with a piped stdin (no TTY): the first line is the password, nothing on
    stderr; an empty stdin is one error line and no GetPassWarning."""
    db = tmp_path / "p.db"
    upgrade(f"sqlite:///{db}")
    env = dict(os.environ, MUJOCO_GL="egl", PATCHMON_DATA_DIR=str(tmp_path / "data"))
    cmd = [sys.executable, "-m", "backend.cli", "users", "add"]
    run = dict(capture_output=True, text=True, env=env, timeout=120, cwd=tmp_path)
    r = subprocess.run([*cmd, "bob", "--url", f"sqlite:///{db}"], input=PW, **run)
    assert (r.returncode, r.stderr) == (0, ""), r.stderr
    assert r.stdout.strip() == "added bob (viewer, id 1)"
    before = db.read_bytes()
    r = subprocess.run([*cmd, "eve", "--url", f"sqlite:///{db}"], input="", **run)
    assert "Warning" not in r.stderr
    assert_one_error(r.returncode, r.stderr, "no password on stdin")
    assert db.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p.db"]
