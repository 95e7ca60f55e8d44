"""Check that the docs point at things that exist.

For each Markdown file given (default: README.md, docs/*.md and every README under
docs/results/), every relative link or image ``[text](path)`` must name an existing file or
folder, and every path in backticks that starts at one of the repository's own top-level
folders (``backend/runtime/live.py``, ``docs/results/offline/``) or, in a file below the root,
with ``../`` must exist; a dotted name of our packages (``backend.runtime.executor.Executor``)
must name a module that exists and, after it, a name that module defines (a bare
``package.name`` may be a key, not a module, and is left alone). Placeholders
(``<arm>``, ``act_<task>.pt``, ``OUT``, globs) are skipped. Prints one line per broken
reference, ``FILE:LINE: what``, and exits 1 if there is any.

    python tools/check_docs.py [FILE.md ...]
"""

from __future__ import annotations

import argparse
import ast
import re
from functools import cache
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("patchmon", "drivers", "monitor", "router", "policies", "backend", "frontend")
TOP = (*PACKAGES, "migrations", "tests", "tools", "docs", ".ci", "Makefile", "pyproject.toml")
LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")
CODE = re.compile(r"`([^`\n]+)`")
PLACEHOLDER = re.compile(r"[<>*{}|\[\]…]|\bOUT\b|\.\.\.")
FILE_SUFFIXES = {"py", "md", "toml", "json", "db", "mcap", "png", "csv", "pt", "proto", "txt"}
DOTTED = re.compile(rf"^(?:{'|'.join(PACKAGES)})(?:\.[A-Za-z_][A-Za-z0-9_]*)+$")


def default_files() -> list[Path]:
    files = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
    return files + sorted((ROOT / "docs" / "results").rglob("README.md"))


@cache
def _defined(module: Path) -> frozenset[str]:
    """Top-level names a module defines: functions, classes, assignments, imports."""
    names: set[str] = set()
    for node in ast.parse(module.read_text()).body:
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef):
            names.add(node.name)
        elif isinstance(node, ast.Assign):
            names.update(t.id for t in node.targets if isinstance(t, ast.Name))
        elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            names.add(node.target.id)
        elif isinstance(node, ast.Import | ast.ImportFrom):
            names.update((a.asname or a.name).split(".")[0] for a in node.names)
    return frozenset(names)


def dotted_problem(name: str) -> str | None:
    """Why ``name`` (``pkg.mod.Attr``) names nothing, or None. A file name (``router.py``) and
    a two-part name that is not a module (``patchmon.events``, a key) are not checked."""
    parts = name.split(".")
    if parts[-1] in FILE_SUFFIXES:
        return None
    module: Path | None = None
    i = 0
    for i in range(len(parts), 0, -1):
        base = ROOT.joinpath(*parts[:i])
        if base.with_suffix(".py").is_file():
            module = base.with_suffix(".py")
            break
        if (base / "__init__.py").is_file():
            module = base / "__init__.py"
            break
    if module is None:
        return f"`{name}`: no module {parts[0]}"
    rest = parts[i:]
    if i == 1 and len(parts) == 2:
        return None
    if rest and rest[0] not in _defined(module):
        return f"`{name}`: {module.relative_to(ROOT)} defines no {rest[0]!r}"
    return None


def path_problem(token: str, md: Path) -> str | None:
    """Why the path ``token`` written in ``md`` names nothing, or None (not a checked path)."""
    token = token.split("#", 1)[0].split("::", 1)[0].rstrip(".,;:")
    if not token or PLACEHOLDER.search(token) or "://" in token or " " in token:
        return None
    if token.startswith("../") and md.parent != ROOT:
        target = (md.parent / token).resolve()
    elif token.split("/", 1)[0] in TOP:
        target = ROOT / token
    else:
        return None
    return None if target.exists() else f"`{token}`: no such file or folder"


def check(md: Path) -> list[str]:
    out = []
    for n, line in enumerate(md.read_text().splitlines(), 1):
        for m in LINK.finditer(line):
            target = m.group(1).split("#", 1)[0]
            external = "://" in target or target.startswith("mailto:")
            if target and not external and not (md.parent / target).exists():
                out.append(f"{md}:{n}: link {target!r}: no such file or folder")
        for m in CODE.finditer(line):
            token = m.group(1).strip()
            why = dotted_problem(token) if DOTTED.match(token) else path_problem(token, md)
            if why:
                out.append(f"{md}:{n}: {why}")
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="tools/check_docs.py",
        description="Check that the docs' links, paths and module names exist.",
    )
    ap.add_argument("files", nargs="*", type=Path, help="Markdown files (default: the docs)")
    a = ap.parse_args(argv)
    files = [f.resolve() for f in a.files] or default_files()
    missing = [f for f in files if not f.is_file()]
    if missing:
        ap.error(f"{missing[0]}: no such file")
    problems = [p for f in files for p in check(f)]
    for p in problems:
        print(p)
    return 1 if problems else 0


if __name__ == "__main__":
    raise SystemExit(main())
