"""``patchmon db ...`` and ``patchmon users ...`` in-process through ``backend.cli.main`` (the
real entry point), on real SQLite files: what they print, what they store, and that a mistake
is one ``error:`` line with exit code 2 that changes nothing."""

from __future__ import annotations

import io
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from backend.data.migrate import current, head, upgrade
from backend.data.store import Store
from tests.backend.cli.test_cli_errors import assert_one_error as one_error
from tests.backend.cli.test_cli_errors import cli as run_cli


def cli(capsys, monkeypatch, *args: object, stdin: str = "") -> tuple[int, str, str]:
    """Run ``patchmon ARGS`` in-process with ``stdin``; (exit code, stdout, stderr)."""
    monkeypatch.setattr("sys.stdin", io.StringIO(stdin))
    return run_cli(capsys, *args)


@pytest.fixture
def url(tmp_path: Path) -> str:
    return f"sqlite:///{tmp_path / 'cli.db'}"


@pytest.fixture(scope="module")
def with_admin(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A migrated database whose one user is the admin olga (made once: argon2 is slow)."""
    path = tmp_path_factory.mktemp("cli") / "admin.db"
    upgrade(f"sqlite:///{path}")
    store = Store(f"sqlite:///{path}")
    store.create_user(username="olga", password="olga-pass-1", role="admin")
    store.close()
    return path


def test_db_upgrade_current_downgrade(capsys, monkeypatch, url: str) -> None:
    code, out, _ = cli(capsys, monkeypatch, "db", "current", "--url", url)
    assert code == 0 and out.startswith(f"none (newest: {head()}")
    assert not Path(url.removeprefix("sqlite:///")).exists()  # a look creates no database
    code, out, _ = cli(capsys, monkeypatch, "db", "upgrade", "--url", url)
    assert code == 0 and f"at revision {head()}" in out and current(url) == head()
    code, out, _ = cli(capsys, monkeypatch, "db", "current", "--url", url)
    assert (code, out.strip()) == (0, head())
    code, out, _ = cli(capsys, monkeypatch, "db", "downgrade", "base", "--url", url)
    assert code == 0 and "at revision base" in out and current(url) is None


def test_db_url_defaults_to_the_setting(capsys, monkeypatch, tmp_path: Path) -> None:
    from patchmon.settings import get_settings

    monkeypatch.setenv("PATCHMON_DATA_DIR", str(tmp_path / "data"))
    get_settings.cache_clear()
    try:
        code, out, err = cli(capsys, monkeypatch, "db", "upgrade")
    finally:
        get_settings.cache_clear()
    assert code == 0, err
    assert (tmp_path / "data" / "patchmon.db").is_file()


def test_users_add_list_set_role(capsys, monkeypatch, url: str) -> None:
    cli(capsys, monkeypatch, "db", "upgrade", "--url", url)
    add = ["users", "add", "olga", "--role", "operator", "--password-stdin", "--url", url]
    code, out, err = cli(capsys, monkeypatch, *add, stdin="olga-pass-1\n")
    assert code == 0, err
    assert out.strip() == "added olga (operator, id 1)"
    code, out, _ = cli(capsys, monkeypatch, "users", "list", "--url", url)
    assert code == 0 and out.split()[:3] == ["1", "olga", "operator"]
    code, out, _ = cli(capsys, monkeypatch, "users", "set-role", "olga", "admin", "--url", url)
    assert (code, out.strip()) == (0, "olga is now admin")
    store = Store(url)
    try:
        user = store.authenticate(username="olga", password="olga-pass-1")
        assert user is not None and user["role"] == "admin"
        actions = [(a["action"], a["user_id"]) for a in store.list_audit()]
        assert actions == [("user.update", None), ("user.create", None)]
    finally:
        store.close()


@pytest.mark.filterwarnings("error")  # no GetPassWarning: a pipe is read, not prompted on
def test_users_add_reads_a_piped_password_without_a_prompt(capsys, monkeypatch, url: str) -> None:
    cli(capsys, monkeypatch, "db", "upgrade", "--url", url)
    code, out, err = cli(
        capsys, monkeypatch, "users", "add", "vera", "--url", url, stdin="vera-pass-1\n"
    )
    assert code == 0, err
    assert "Password" not in out + err and err == ""
    store = Store(url)
    try:
        assert store.authenticate(username="vera", password="vera-pass-1")["role"] == "viewer"
    finally:
        store.close()


def _read_until(fd: int, token: bytes, seen: bytearray) -> bool:
    """Read the terminal's output into ``seen`` until ``token`` shows (or it closes; a two-
    minute guard against a hang, not a timing rule)."""
    import select

    for _ in range(120):
        if token in seen:
            return True
        if select.select([fd], [], [], 1.0)[0]:
            try:
                seen += os.read(fd, 4096)
            except OSError:  # the process closed its end
                return token in seen
    return token in seen


def test_users_add_on_a_terminal_prompts_for_the_password_twice(tmp_path: Path) -> None:
    """The real process on a pseudo-terminal: both prompts, no echo of the password."""
    import pty

    db = tmp_path / "tty.db"
    upgrade(f"sqlite:///{db}")
    master, slave = pty.openpty()
    cmd = [sys.executable, "-m", "backend.cli", "users", "add", "vera", "--url", f"sqlite:///{db}"]
    env = dict(os.environ, MUJOCO_GL="egl")
    proc = subprocess.Popen(
        cmd, stdin=slave, stdout=slave, stderr=slave, start_new_session=True, env=env
    )
    os.close(slave)
    seen = bytearray()
    try:
        # getpass writes the prompt's last space once echo is off (input before it is flushed)
        assert _read_until(master, b"Password: ", seen), bytes(seen)
        os.write(master, b"vera-pass-1\n")
        assert _read_until(master, b"Repeat for confirmation: ", seen), bytes(seen)
        os.write(master, b"vera-pass-1\n")
        assert _read_until(master, b"added vera", seen), bytes(seen)
        assert proc.wait(timeout=120) == 0
    finally:
        proc.kill()
        proc.wait()
        os.close(master)
    assert b"vera-pass-1" not in seen and b"Warning" not in seen
    store = Store(f"sqlite:///{db}")
    try:
        assert store.authenticate(username="vera", password="vera-pass-1")["role"] == "viewer"
    finally:
        store.close()


@pytest.mark.parametrize(
    ("args", "stdin", "needles"),
    [
        (["users", "add", "olga", "--password-stdin"], "olga-pass-2\n", ["exists"]),
        (["users", "add", "nina", "--password-stdin"], "short\n", ["at least 8"]),
        (["users", "add", "nina", "--password-stdin"], "\n", ["empty line"]),
        (
            ["users", "add", "nina", "--role", "boss", "--password-stdin"],
            "nina-pass-1\n",
            ["--role", "viewer, operator, admin"],
        ),
        (["users", "set-role", "bob", "admin"], "", ["'bob' not found", "users list"]),
        (["users", "set-role", "olga", "root"], "", ["role 'root'", "viewer, operator"]),
        (["users", "set-role", "olga", "viewer"], "", ["last admin"]),
        (["db", "downgrade", "nope"], "", ["cannot downgrade", "'nope'"]),
    ],
)
def test_mistakes_are_one_error_line_and_change_nothing(
    capsys, monkeypatch, tmp_path, with_admin, args, stdin, needles
) -> None:
    path = tmp_path / "admin.db"
    shutil.copyfile(with_admin, path)
    url = f"sqlite:///{path}"
    store = Store(url)
    users_before, audit_before = store.list_users(), store.list_audit()
    code, _, err = cli(capsys, monkeypatch, *args, "--url", url, stdin=stdin)
    one_error(code, err, *needles)
    assert (store.list_users(), store.list_audit()) == (users_before, audit_before)
    store.close()
    assert path.is_file() and current(url) == head()


def test_users_commands_on_an_unmigrated_database_say_what_to_run(
    capsys, monkeypatch, url: str
) -> None:
    code, _, err = cli(capsys, monkeypatch, "users", "list", "--url", url)
    one_error(code, err, "revision none", "patchmon db upgrade")


def test_admin_cell_add_prints_the_token_once_and_rotate_revoke_end_it(
    capsys, monkeypatch, url: str
) -> None:
    upgrade(url)
    code, out, _ = cli(capsys, monkeypatch, "admin", "cell", "add", "bench-2", "--url", url)
    assert code == 0 and "--token-file" in out
    token = next(line for line in out.splitlines() if line.startswith("pmcell_"))
    store = Store(url)
    try:
        assert store.cell_by_token(token)["name"] == "bench-2"
        code, out, _ = cli(capsys, monkeypatch, "admin", "cell", "list", "--url", url)
        assert code == 0 and "bench-2" in out and "never" in out and token not in out
        code, out, _ = cli(capsys, monkeypatch, "admin", "cell", "rotate", "bench-2", "--url", url)
        new = next(line for line in out.splitlines() if line.startswith("pmcell_"))
        assert new != token and store.cell_by_token(token) is None
        code, out, _ = cli(capsys, monkeypatch, "admin", "cell", "revoke", "bench-2", "--url", url)
        assert code == 0 and store.cell_by_token(new) is None
        code, out, _ = cli(capsys, monkeypatch, "admin", "cell", "list", "--url", url)
        assert "revoked" in out
    finally:
        store.close()
    code, _, err = cli(capsys, monkeypatch, "admin", "cell", "add", "bench-2", "--url", url)
    one_error(code, err, "exists; rotate its token")
    code, _, err = cli(capsys, monkeypatch, "admin", "cell", "add", "Bench 2", "--url", url)
    one_error(code, err, "is not valid")
