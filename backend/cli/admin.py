"""``patchmon db ...``, ``patchmon users ...`` and ``patchmon admin cell ...``: the dashboard
database from the shell.

    patchmon db upgrade [--url URL] [--rev REV]   apply the migrations (default: the newest)
    patchmon db downgrade REV [--url URL]         go back to REV (``base``: no tables)
    patchmon db current [--url URL]               the database's revision
    patchmon users add NAME --role operator       a new account (password prompted on a
                                                  terminal; else, or with ``--password-stdin``,
                                                  the first line of stdin)
    patchmon users list                           every account
    patchmon users set-role NAME ROLE             change a role
    patchmon admin cell add NAME                  register a cell agent; prints its token once
    patchmon admin cell list                      the cell agents, last seen, revoked or not
    patchmon admin cell rotate NAME               a new token (the old one stops working)
    patchmon admin cell revoke NAME               revoke the token (the agent gets 401)

``--url`` defaults to the setting ``database_url`` (``PATCHMON_DATABASE_URL``; unset:
``sqlite:///<data_dir>/patchmon.db``). Errors are :class:`~patchmon.errors.PatchmonError`\\ s
that ``backend.cli.main`` prints as one ``error:`` line (exit code 2). Changes made here are
audited without a user (``user_id`` NULL: the local shell). The database layers are imported
when a command runs, so ``patchmon --help`` stays fast.
"""

from __future__ import annotations

import sys
from typing import Annotated

import typer

from backend.cli._common import one_of
from patchmon.errors import ConfigError
from patchmon.settings import get_settings

db_app = typer.Typer(no_args_is_help=True, help="The dashboard database (Alembic migrations).")
users_app = typer.Typer(no_args_is_help=True, help="Dashboard accounts.")
admin_app = typer.Typer(no_args_is_help=True, help="Dashboard administration.")
cell_app = typer.Typer(no_args_is_help=True, help="Cell agents (patchmon agent) and their tokens.")
admin_app.add_typer(cell_app, name="cell")

UrlOpt = Annotated[
    str | None,
    typer.Option("--url", help="SQLAlchemy database URL (default: the setting database_url)."),
]


def _url(url: str | None) -> str:
    return url or get_settings().database_url


def _migrated_store(url: str):
    """A store on a database that is at the newest revision (else a clear error, and nothing
    created)."""
    from backend.data.db import sqlite_file
    from backend.data.migrate import current, head
    from backend.data.store import Store

    path = sqlite_file(url)
    if path is not None and not path.exists():
        raise ConfigError(
            f"no database at {path} (revision none); run `patchmon db upgrade` first, or give "
            "the database's --url"
        )
    have, want = current(url), head()
    if have != want:
        raise ConfigError(
            f"the database {url} is at revision {have or 'none'}, not {want}; "
            "run `patchmon db upgrade` first"
        )
    return Store(url)


@db_app.command("upgrade")
def db_upgrade(
    url: UrlOpt = None,
    rev: Annotated[str, typer.Option(help="Target revision.")] = "head",
) -> None:
    """Apply the migrations up to REV (default: the newest)."""
    from backend.data.migrate import current, upgrade

    target = _url(url)
    upgrade(target, rev)
    typer.echo(f"{target}: at revision {current(target)}")


@db_app.command("downgrade")
def db_downgrade(
    rev: Annotated[str, typer.Argument(help="Target revision (base: no tables).")],
    url: UrlOpt = None,
) -> None:
    """Undo the migrations down to REV."""
    from backend.data.migrate import current, downgrade

    target = _url(url)
    downgrade(target, rev)
    typer.echo(f"{target}: at revision {current(target) or 'base'}")


@db_app.command("current")
def db_current(url: UrlOpt = None) -> None:
    """Print the database's revision ('none': not migrated) and the newest one."""
    from backend.data.migrate import current, head

    target = _url(url)
    have = current(target)
    note = "" if have == head() else f" (newest: {head()}; run `patchmon db upgrade`)"
    typer.echo(f"{have or 'none'}{note}")


def _read_password(from_stdin: bool) -> str:
    """Prompted for twice on a terminal; otherwise (a pipe, a script) the first stdin line."""
    if not from_stdin and sys.stdin is not None and sys.stdin.isatty():
        return typer.prompt("Password", hide_input=True, confirmation_prompt=True)
    line = sys.stdin.readline() if sys.stdin is not None else ""
    if not line:
        raise ConfigError(
            "no password on stdin (read from it when it is no terminal); pipe it in, e.g. "
            "`printf '%s\\n' \"$PASSWORD\" | patchmon users add NAME --password-stdin`"
        )
    password = line.rstrip("\r\n")
    if not password:
        raise ConfigError("the password on stdin is an empty line; pipe the password in")
    return password


@users_app.command("add")
def users_add(
    name: Annotated[str, typer.Argument(help="The login name.")],
    role: Annotated[str, typer.Option(help="viewer, operator or admin.")] = "viewer",
    password_stdin: Annotated[
        bool,
        typer.Option(
            "--password-stdin",
            help="Read the password from the first stdin line (also when stdin is no terminal).",
        ),
    ] = False,
    url: UrlOpt = None,
) -> None:
    """Add an account (the password is prompted for twice on a terminal; from a pipe, or with
    --password-stdin, it is the first line of stdin)."""
    from backend.data.db import ROLES

    one_of("--role", role, ROLES)
    store = _migrated_store(_url(url))
    try:
        user = store.create_user(username=name, password=_read_password(password_stdin), role=role)
    finally:
        store.close()
    typer.echo(f"added {user['username']} ({user['role']}, id {user['id']})")


@users_app.command("list")
def users_list(url: UrlOpt = None) -> None:
    """List the accounts: id, name, role, created, disabled."""
    store = _migrated_store(_url(url))
    try:
        users = store.list_users()
    finally:
        store.close()
    for u in users:
        state = "  disabled" if u["disabled"] else ""
        typer.echo(f"{u['id']:>4}  {u['username']:<24} {u['role']:<9} {u['created_at']}{state}")


@users_app.command("set-role")
def users_set_role(
    name: Annotated[str, typer.Argument(help="The login name.")],
    role: Annotated[str, typer.Argument(help="viewer, operator or admin.")],
    url: UrlOpt = None,
) -> None:
    """Change an account's role."""
    store = _migrated_store(_url(url))
    try:
        user = store.set_role(username=name, role=role)
    finally:
        store.close()
    typer.echo(f"{user['username']} is now {user['role']}")


CellName = Annotated[str, typer.Argument(help="The cell's name (the agent's --name).")]


def _print_token(name: str, token: str) -> None:
    typer.echo(f"cell {name}: its token (shown this once; only its hash is stored):")
    typer.echo(token)
    typer.echo(
        "Give it to the agent in a file only its user can read, e.g.\n"
        f"  install -m 600 /dev/null {name}.token && echo TOKEN > {name}.token\n"
        f"  patchmon agent --name {name} --token-file {name}.token --dashboard URL\n"
        "(or in the environment variable PATCHMON_AGENT_TOKEN)."
    )


@cell_app.command("add")
def cell_add(name: CellName, url: UrlOpt = None) -> None:
    """Register a cell agent and print its bearer token once."""
    from backend.runtime.fleet import add_cell

    store = _migrated_store(_url(url))
    try:
        made = add_cell(store, name, by=None)
    finally:
        store.close()
    _print_token(name, made["token"])


@cell_app.command("list")
def cell_list(url: UrlOpt = None) -> None:
    """List the cell agents: name, last seen, the agent's host, revoked or not."""
    store = _migrated_store(_url(url))
    try:
        cells = store.list_cells()
    finally:
        store.close()
    for c in cells:
        state = "  revoked" if c["revoked"] else ""
        host = (c["agent"] or {}).get("host") or "-"
        seen = c["last_seen_at"] or "never"
        typer.echo(
            f"{c['name']:<24} last seen {seen:<34} host {host}  pending {c['pending']}{state}"
        )


@cell_app.command("rotate")
def cell_rotate(name: CellName, url: UrlOpt = None) -> None:
    """Give a cell a new token (printed once); the old one stops working."""
    from backend.runtime.fleet import rotate_cell

    store = _migrated_store(_url(url))
    try:
        made = rotate_cell(store, name, by=None)
    finally:
        store.close()
    _print_token(name, made["token"])


@cell_app.command("revoke")
def cell_revoke(name: CellName, url: UrlOpt = None) -> None:
    """Revoke a cell's token: its agent is refused (401) until `patchmon admin cell rotate`."""
    store = _migrated_store(_url(url))
    try:
        store.revoke_cell(name, by=None)
    finally:
        store.close()
    typer.echo(f"cell {name}: token revoked (its rows stay; `patchmon admin cell rotate {name}`)")


__all__ = ["admin_app", "db_app", "users_app"]
