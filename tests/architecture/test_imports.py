"""DESIGN.md's folder rules, checked over the real import graph of the tree.

Every ``import`` / ``from ... import`` in every module (at any depth: a function-level import
counts like a top-level one) is collected with :mod:`ast`; the rules are the table "Folders"
of DESIGN.md. Also: no import cycle between our modules, no call-time import of our own
modules in the layers below the backend (a cycle dodged at call time is still a cycle), and
importing the monitor, the router, the remote-policy client and the backend does not load the
simulator.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("patchmon", "drivers", "monitor", "router", "policies", "backend", "frontend")
MAY_IMPORT: dict[str, set[str]] = {
    "patchmon": {"patchmon"},
    "drivers": {"patchmon", "drivers"},
    "monitor": {"patchmon", "monitor"},
    "router": {"patchmon", "router"},
    "policies": {"patchmon", "drivers", "policies"},
    "backend": {"patchmon", "drivers", "monitor", "router", "policies", "backend"},
    "frontend": {"patchmon", "frontend"},
}
ROUTER_CORE = {"patchmon", "patchmon.contracts", "patchmon.errors", "patchmon.skills"}
"""The router imports the contracts only (with the error base and the skill interface)."""
COMPOSITION_ROOTS: dict[str, set[str]] = {"backend.serve": {"frontend"}}
"""Named exceptions: ``patchmon serve`` assembles the app and the viser view in one process, so
its module (and only it) may import the frontend (docs/dashboard.md)."""
ROOMS: dict[str, set[str]] = {
    "backend.data": {"backend.data"},
    "backend.runtime": {"backend.runtime", "backend.data"},
    "backend.api": {"backend.api", "backend.data", "backend.runtime"},
    "backend.bench": {"backend.bench", "backend.runtime", "backend.data"},
    "backend.cli": {"backend"},
    "backend.serve": {"backend.api", "backend.data", "backend.runtime"},
}
"""The backend's rooms (DESIGN.md): storage below the runtime, the runtime below the web app and
the benchmarks, the CLI over all of them; ``backend.serve`` is the one composition root."""
LAZY_ALLOWED = {"backend", "frontend"}
"""The CLI and app may import heavy layers at call time (start-up speed), nobody else."""


def _module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _resolve(mod: str, node: ast.ImportFrom) -> str:
    if node.level == 0:
        return node.module or ""
    base = mod.split(".")
    # a module's package is itself for __init__, its parent otherwise; level 1 = that package
    pkg = base[: len(base) - node.level + (1 if _is_pkg(mod) else 0)]
    return ".".join(pkg + ([node.module] if node.module else []))


def _is_pkg(mod: str) -> bool:
    return (ROOT / Path(*mod.split(".")) / "__init__.py").exists()


def _imports() -> dict[str, list[tuple[str, int, bool]]]:
    """module → [(imported module, line, at call time)] for our own modules."""
    out: dict[str, list[tuple[str, int, bool]]] = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            mod = _module_name(path)
            tree = ast.parse(path.read_text(), str(path))
            found: list[tuple[str, int, bool]] = []

            def visit(node: ast.AST, in_func: bool, mod=mod, found=found) -> None:
                for child in ast.iter_child_nodes(node):
                    f = in_func or isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef)
                    if isinstance(child, ast.Import):
                        for a in child.names:
                            found.append((a.name, child.lineno, in_func))
                    elif isinstance(child, ast.ImportFrom):
                        target = _resolve(mod, child)
                        found.append((target, child.lineno, in_func))
                        for a in child.names:  # `from pkg import module`
                            sub = f"{target}.{a.name}"
                            if (ROOT / Path(*sub.split("."))).with_suffix(".py").exists() or (
                                _is_pkg(sub)
                            ):
                                found.append((sub, child.lineno, in_func))
                    visit(child, f, mod, found)

            visit(tree, False)
            out[mod] = [(m, ln, lazy) for m, ln, lazy in found if m.split(".")[0] in PACKAGES]
    return out


GRAPH = _imports()


def test_the_graph_is_not_empty():
    assert len(GRAPH) > 40
    assert any(m.startswith("monitor.") for m in GRAPH)
    assert ("patchmon.contracts",) != ()


@pytest.mark.parametrize("pkg", PACKAGES)
def test_folder_rules_of_design_md(pkg):
    bad = []
    for mod, imps in GRAPH.items():
        if mod.split(".")[0] != pkg:
            continue
        for target, line, _ in imps:
            top = target.split(".")[0]
            if top not in MAY_IMPORT[pkg] | COMPOSITION_ROOTS.get(mod, set()):
                bad.append(f"{mod}:{line} imports {target}")
            elif pkg == "router" and top == "patchmon" and target not in ROUTER_CORE:
                bad.append(f"{mod}:{line} imports {target} (the router may use the contracts only)")
    assert not bad, f"{pkg} may import only {sorted(MAY_IMPORT[pkg])}:\n" + "\n".join(bad)


def _room(mod: str) -> str | None:
    return next((r for r in ROOMS if mod == r or mod.startswith(r + ".")), None)


def test_the_backend_lives_in_rooms():
    loose = sorted(
        m for m in GRAPH if m.startswith("backend.") and _room(m) is None and m != "backend"
    )
    assert not loose, f"backend modules outside a room ({', '.join(ROOMS)}): {loose}"


def test_room_rules_of_the_backend():
    bad = []
    for mod, imps in GRAPH.items():
        room = _room(mod)
        if room is None:
            continue
        for target, line, _ in imps:
            if not target.startswith("backend") or target == "backend":
                continue
            if not any(target == r or target.startswith(r + ".") for r in ROOMS[room]):
                bad.append(f"{mod}:{line} imports {target} (room {room} may use {ROOMS[room]})")
    assert not bad, "\n".join(bad)


def test_no_import_cycles():
    """Tarjan's strongly connected components over module → module edges."""
    nodes = set(GRAPH)
    edges = {m: {t for t, _, _ in imps if t in nodes and t != m} for m, imps in GRAPH.items()}
    # a package's __init__ re-exporting its own modules is not a cycle with them
    for m in list(edges):
        if _is_pkg(m):
            edges[m] = {t for t in edges[m] if not t.startswith(m + ".")}
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    cycles: list[list[str]] = []
    counter = [0]

    def strong(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in edges[v]:
            if w not in index:
                strong(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                cycles.append(sorted(comp))

    sys.setrecursionlimit(10_000)
    for v in sorted(nodes):
        if v not in index:
            strong(v)
    assert not cycles, f"import cycles: {cycles}"


def test_no_call_time_imports_of_our_modules_below_the_backend():
    bad = [
        f"{mod}:{line} imports {target} inside a function"
        for mod, imps in GRAPH.items()
        if mod.split(".")[0] not in LAZY_ALLOWED
        for target, line, lazy in imps
        if lazy and not _lazy_registry(mod, target)
    ]
    assert not bad, "\n".join(bad)


def _lazy_registry(mod: str, target: str) -> bool:
    """The driver registry imports a built-in driver's module when it is first named (so the
    replay driver never loads MuJoCo): the one sanctioned call-time import."""
    return mod == "drivers.base" and target.startswith("drivers.")


def test_monitor_router_and_backend_do_not_load_the_simulator():
    code = (
        "import sys, patchmon, monitor, backend.bench.offline, router, backend, drivers.base\n"
        "import drivers.replay, policies, policies.lerobot, backend.cli.policy\n"
        "import backend.runtime.live, backend.serve, drivers.session, drivers.replay.session\n"
        "import drivers.piper.session\n"
        "bad = [m for m in ('mujoco', 'drivers.sim') if m in sys.modules]\n"
        "assert not bad, bad\n"
    )
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]
