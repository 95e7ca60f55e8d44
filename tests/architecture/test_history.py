"""History stays in git and docs/benchmark.md, not in the code (DESIGN.md, STYLE.md).

Every ``.py`` file of our packages (generated gRPC stubs aside) is read as text:

- issue numbers (``issue 11``, ``issue #12``, a bare ``#11``) and numbered rule names
  (``Rule 7``, ``rule_11``) anywhere — code, strings, comments, docstrings: a rule is named for
  what it does (and its equation, where the paper has one);
- episode ids used as anecdotes (six-digit seeds such as ``503008``) in comments and
  docstrings. Seed constants in code (``SEED_BASE = 500_000``) are out of reach: only comments
  and docstrings are searched, and an underscored literal is not six digits in a row.

A failure names each ``file:line`` and what it found there.
"""

from __future__ import annotations

import ast
import io
import re
import tokenize
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("patchmon", "drivers", "monitor", "router", "policies", "backend", "frontend")
GENERATED = re.compile(r"_pb2(_grpc)?\.py$")

ISSUE = re.compile(r"\bissues? ?#?\d+\b|(?:^|(?<=[\s(\[,;]))#\d+\b(?!\w|\.\d)", re.IGNORECASE)
RULE = re.compile(r"\brules?[ _]\d+\b", re.IGNORECASE)
EPISODE_ID = re.compile(r"(?<![\d.])\d{6}(?!\d)")


def _files() -> list[Path]:
    return [
        p
        for pkg in PACKAGES
        for p in sorted((ROOT / pkg).rglob("*.py"))
        if not GENERATED.search(p.name) and ".venv" not in p.parts
    ]


def _prose_lines(source: str) -> dict[int, str]:
    """Line number → the comment or docstring text on that line (whole lines of a docstring)."""
    out: dict[int, str] = {}
    for tok in tokenize.generate_tokens(io.StringIO(source).readline):
        if tok.type == tokenize.COMMENT:
            out[tok.start[0]] = out.get(tok.start[0], "") + tok.string
    lines = source.splitlines()
    for node in ast.walk(ast.parse(source)):
        # a string standing alone as a statement: a docstring (of a module, class, function or
        # attribute)
        if (
            isinstance(node, ast.Expr)
            and isinstance(node.value, ast.Constant)
            and isinstance(node.value.value, str)
        ):
            for i in range(node.lineno, (node.end_lineno or node.lineno) + 1):
                out[i] = out.get(i, "") + lines[i - 1]
    return out


def _findings(pattern: re.Pattern[str], *, prose_only: bool) -> list[str]:
    found = []
    for path in _files():
        source = path.read_text()
        lines = (
            _prose_lines(source) if prose_only else dict(enumerate(source.splitlines(), start=1))
        )
        for n, text in sorted(lines.items()):
            for hit in pattern.finditer(text):
                found.append(f"{path.relative_to(ROOT)}:{n}: {hit.group(0)!r} in {text.strip()!r}")
    return found


def test_the_search_reads_the_code() -> None:
    files = _files()
    assert len(files) > 100
    assert not any(GENERATED.search(p.name) for p in files)
    assert ROOT / "monitor" / "equations.py" in files


def test_the_patterns_catch_history_and_leave_constants_alone() -> None:
    for text in ("(issue #11, cause 1)", "issue 13", "see #12.", "Issues 11"):
        assert ISSUE.search(text), text
    for text in ('color="#333"', "a #-sign", "issue tracker", "#ff0000", "x#1"):
        assert not ISSUE.search(text), text
    for text in ("Rule 11 (0 turns it off)", "rule 7", "def rule_12():", "rules 9 and 10"):
        assert RULE.search(text), text
    for text in ("the rule of eq. 8", "ruler 3", "rules"):
        assert not RULE.search(text), text
    for text in ("rack 503008, count 23", "seeds 700000–700015", "(C4 hand 500003)"):
        assert EPISODE_ID.search(text), text
    for text in ("SEED_BASE = 500_000", "0.1 → 0.100006", "1000000 frames", "12345"):
        assert not EPISODE_ID.search(text), text


def test_no_issue_numbers_in_the_code() -> None:
    found = _findings(ISSUE, prose_only=False)
    assert not found, "issue numbers belong in git and the docs:\n" + "\n".join(found)


def test_no_numbered_rule_names_in_the_code() -> None:
    found = _findings(RULE, prose_only=False)
    assert not found, (
        "name a rule for what it does (and its equation), not its number:\n" + "\n".join(found)
    )


def test_no_episode_ids_as_anecdotes_in_comments_or_docstrings() -> None:
    found = _findings(EPISODE_ID, prose_only=True)
    assert not found, (
        "episode ids and the runs they come from belong in docs/benchmark.md:\n" + "\n".join(found)
    )
