"""The scripts in tools/: each one's ``--help`` runs in a fresh interpreter (so its imports
match today's modules), and bad input ends with a usage error, not a traceback."""

from __future__ import annotations

import importlib.util
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
TOOLS = sorted((ROOT / "tools").glob("*.py"))


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, *args], cwd=ROOT, capture_output=True, text=True, timeout=300
    )


def _load(name: str):
    spec = importlib.util.spec_from_file_location(f"tools_{name}", ROOT / "tools" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_there_are_tools() -> None:
    assert {p.name for p in TOOLS} >= {"dev_rows.py", "trace_arm.py"}


@pytest.mark.parametrize("tool", TOOLS, ids=lambda p: p.name)
def test_help_runs(tool: Path) -> None:
    r = _run(str(tool.relative_to(ROOT)), "--help")
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith(f"usage: tools/{tool.name}"), r.stdout
    assert "Traceback" not in r.stderr


def test_dev_rows_builds_a_row_on_patch_full() -> None:
    dev_rows = _load("dev_rows")
    full = dev_rows.off.PATCH_ROWS["patch"][1]
    name, row = dev_rows.parse_row('gate-10={"latch": {"effort_gate": 10.0}, "lam": 0.5}')
    assert name == "gate-10"
    assert row["lam"] == 0.5
    # the latch change names one field; PATCH (full)'s other latch switches stay as they are
    assert row["latch"] == {**full["latch"], "effort_gate": 10.0}
    assert {k: v for k, v in row.items() if k not in ("latch", "lam")} == {
        k: v for k, v in full.items() if k not in ("latch", "lam")
    }


def test_the_rule_audit_turns_off_one_rule_per_row() -> None:
    import dataclasses
    import json

    from monitor.patch import PatchConfig

    dev_rows = _load("dev_rows")
    full = dev_rows.off.PATCH_ROWS["patch"][1]
    defaults = dataclasses.asdict(PatchConfig.from_dict(full))  # PATCH (full)'s settings
    for name, changes in dev_rows.RULES.items():
        _, row = dev_rows.parse_row(f"{name}={json.dumps(changes)}")
        # each named setting is off in its row and on (another value) in PATCH (full)
        for key, value in changes.items():
            if key == "latch":
                for k, v in value.items():
                    assert row["latch"][k] == v and defaults["latch"][k] != v, (name, k)
            else:
                assert row[key] == value and defaults[key] != value, (name, key)
        # nothing else changes
        assert {k: v for k, v in row.items() if k not in changes} == {
            k: v for k, v in full.items() if k not in changes
        }, name


@pytest.mark.parametrize(
    ("spec", "says"),
    [
        ("no-equals", "expected NAME=JSON"),
        ('patch={"lam": 0.5}', "already has a row"),
        ("x={lam: 0.5}", "not JSON"),
        ("x=[1]", "must be an object"),
        ('x={"no_such_field": 1}', "unknown field(s) ['no_such_field']"),
        ('x={"latch": {"no_such": 1}}', "latch.no_such"),
    ],
)
def test_dev_rows_refuses_a_bad_row(spec: str, says: str) -> None:
    dev_rows = _load("dev_rows")
    with pytest.raises(ValueError, match="--row") as e:
        dev_rows.parse_row(spec)
    assert says in str(e.value)


def test_dev_rows_bad_row_is_a_usage_error(tmp_path: Path) -> None:
    r = _run(
        "tools/dev_rows.py",
        "--data",
        str(tmp_path),
        "--out",
        str(tmp_path / "o"),
        "--row",
        'x={"no_such_field": 1}',
    )
    assert r.returncode == 2
    assert "unknown field(s) ['no_such_field']" in r.stderr
    assert "Traceback" not in r.stderr
    assert not (tmp_path / "o").exists()


def test_trace_arm_names_a_missing_recording(tmp_path: Path) -> None:
    missing = tmp_path / "none.mcap"
    r = _run("tools/trace_arm.py", str(missing), str(tmp_path / "none.pt"), "right")
    assert r.returncode == 2
    assert f"{missing}: no such file" in r.stderr
    assert "Traceback" not in r.stderr


OWN_DOCS = [
    "README.md",
    "docs/BENCHMARKS.md",
    "docs/dashboard.md",
    "docs/hardware.md",
    "docs/act_policy.md",
    *sorted(str(p.relative_to(ROOT)) for p in (ROOT / "docs" / "results").rglob("README.md")),
]


def test_the_docs_point_at_things_that_exist() -> None:
    check_docs = _load("check_docs")
    problems = [p for f in OWN_DOCS for p in check_docs.check(ROOT / f)]
    assert problems == []


def test_check_docs_names_each_broken_reference(tmp_path: Path) -> None:
    check_docs = _load("check_docs")
    (tmp_path / "here.md").write_text("x")
    md = tmp_path / "doc.md"
    md.write_text(
        "fine: [a](here.md) `backend/runtime/executor.py` `backend.runtime.executor.Executor`\n"
        "skipped: `act_<task>.pt` `OUT/models/` `data/sim` `patchmon.events` `router.py`\n"
        "broken: [b](gone.md) `backend/runtime/gone.py`\n"
        "broken: `backend.runtime.executor.NoSuchThing` `../gone/`\n"
    )
    assert check_docs.check(md) == [
        f"{md}:3: link 'gone.md': no such file or folder",
        f"{md}:3: `backend/runtime/gone.py`: no such file or folder",
        f"{md}:4: `backend.runtime.executor.NoSuchThing`: backend/runtime/executor.py "
        "defines no 'NoSuchThing'",
        f"{md}:4: `../gone/`: no such file or folder",
    ]


def test_sim_contacts_prints_each_episode_and_the_largest_peak() -> None:
    """One short real C4 hand episode on the cup arm (no rendering): its line and the summary."""
    r = _run(
        "tools/sim_contacts.py", "--first", "14", "--count", "1", "--variants", "hand",
        "--arms", "left", "--seconds", "6",
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert re.search(r"^C4 hand\s+left\s+14: peak\s+[\d.]+ N\s+clearance [\d.]+ m", r.stdout, re.M)
    assert re.search(r"^largest peak [\d.]+ N; 0 infeasible seed\(s\)$", r.stdout, re.M)


def test_sim_contacts_names_a_bad_variant() -> None:
    r = _run("tools/sim_contacts.py", "--count", "1", "--variants", "wand", "--arms", "left")
    assert r.returncode == 2 and "wand" in r.stderr and "Traceback" not in r.stderr


def test_sim_transients_refuses_arms_it_does_not_know() -> None:
    r = _run("tools/sim_transients.py", "--arms", "middle")
    assert r.returncode == 2 and "arms among" in r.stderr and "Traceback" not in r.stderr


def test_sim_transients_names_a_bad_variant() -> None:
    r = _run(
        "tools/sim_transients.py", "--count", "1", "--c3", "wand", "--c4", "", "--arms", "left",
        "--seconds", "1",
    )  # fmt: skip
    assert r.returncode == 2 and "wand" in r.stderr and "Traceback" not in r.stderr


def test_rule_loop_writes_a_checkpoint_with_its_rule_off(tmp_path: Path) -> None:
    from backend.bench.closed_loop import DEFAULT_CHECKPOINT
    from monitor.patch import PatchMonitor

    rule_loop = _load("rule_loop")
    rules = rule_loop._rules()
    full = PatchMonitor.from_checkpoint(DEFAULT_CHECKPOINT).config
    path = rule_loop.row_checkpoint(
        DEFAULT_CHECKPOINT, rules["no-fitted-gate"], tmp_path / "r" / "patch.pt"
    )
    row = PatchMonitor.from_checkpoint(path).config
    assert (row.effort_gate_margin, row.latch.effort_gate) == (0.0, 12.0)
    assert full.effort_gate_margin != 0.0
    # every other setting is the shipped checkpoint's
    assert row.latch.rise_hold == full.latch.rise_hold and row.lam == full.lam
    path = rule_loop.row_checkpoint(DEFAULT_CHECKPOINT, rules["no-rise-hold"], tmp_path / "h.pt")
    row = PatchMonitor.from_checkpoint(path).config
    assert (row.latch.rise_hold, row.latch.release_region) == (False, full.latch.release_region)


@pytest.mark.parametrize(
    ("args", "says"),
    [(["--seed", "0"], "study split"), (["--seed", "3", "--rules", "no-such"], "no-such")],
)
def test_rule_loop_refuses_the_study_split_and_unknown_rules(tmp_path, args, says) -> None:
    r = _run("tools/rule_loop.py", "--out", str(tmp_path / "o"), *args)
    assert r.returncode == 2 and says in r.stderr, r.stderr
    assert "Traceback" not in r.stderr and not (tmp_path / "o").exists()
