"""The rule audit's closed-loop half: Table 2 on a development split for PATCH (full) and for
PATCH with each rule beyond the paper off (``tools/dev_rows.py``'s ``RULES``), one row each.

Each row is the checkpoint (the shipped one by default) with its rule's setting changed, run by
``patchmon bench closed-loop``'s own pipeline (``backend.bench.closed_loop.run_closed_loop``) on
the same episodes: its figures differ from PATCH (full)'s only by the rule. Every row's folder
(``OUT/<row>``: its checkpoint, ``table2.md``, ``episodes.json``) is kept, and a row whose
``table2.md`` is there is not run again (a rerun continues). Use development splits only
(``--seed`` ≥ 1): the study split (seed 0) is Table 2's.

    python tools/rule_loop.py --out OUT --seed 7 --episodes 20 [--rules no-rise-hold,...]
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import sys
from dataclasses import replace
from pathlib import Path

from backend.bench.closed_loop import DEFAULT_CHECKPOINT, ClosedLoopConfig, run_closed_loop
from monitor.patch import PatchMonitor


def _rules() -> dict[str, dict]:
    spec = importlib.util.spec_from_file_location(
        "dev_rows", Path(__file__).with_name("dev_rows.py")
    )
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.RULES


def row_checkpoint(base: Path, changes: dict, out: Path) -> Path:
    """``base`` with ``changes`` (PatchConfig fields; ``latch`` a partial LatchConfig) saved as
    ``out``; the stored settings say what the row is."""
    mon = PatchMonitor.from_checkpoint(base, **changes)
    out.parent.mkdir(parents=True, exist_ok=True)
    mon.save(out)
    return out


def main(argv: list[str] | None = None) -> int:
    rules = _rules()
    ap = argparse.ArgumentParser(prog="tools/rule_loop.py", description=__doc__.split("\n")[0])
    ap.add_argument("--out", required=True, type=Path, help="output folder (a rerun continues)")
    ap.add_argument("--seed", required=True, type=int, help="development split (>= 1)")
    ap.add_argument("--episodes", type=int, default=20, help="disturbed episodes per row")
    ap.add_argument("--rules", default=",".join(rules), help="comma-separated rows (default: all)")
    ap.add_argument(
        "--ckpt", type=Path, default=DEFAULT_CHECKPOINT, help="PATCH (full)'s checkpoint"
    )
    ap.add_argument("--workers", type=int, default=2, help="parallel sessions")
    a = ap.parse_args(argv)
    if a.seed < 1:
        ap.error("--seed must be a development split (>= 1); seed 0 is Table 2's study split")
    chosen = [r for r in a.rules.split(",") if r]
    unknown = sorted(set(chosen) - set(rules))
    if unknown:
        ap.error(f"unknown rule row(s) {unknown}; known: {', '.join(rules)}")

    def acts(changes: dict):  # the settings that act on a fitted monitor (the margin is the fit's)
        return replace(PatchMonitor.from_checkpoint(a.ckpt, **changes).config, effort_gate_margin=0)

    full = acts({})
    summary = {}
    for name in ("patch", *chosen):
        folder = a.out / name
        done = folder / "rows.json"
        if name != "patch" and acts(rules[name]) == full:
            # e.g. the fitted effort gate on a checkpoint whose gate is the fixed 12 N·m
            print(f"| {name} | the same settings as PATCH (full) on {a.ckpt.name}: not run |")
            summary[name] = None
            continue
        if not done.exists():
            ckpt = row_checkpoint(a.ckpt, rules.get(name, {}), folder / "patch.pt")
            cfg = ClosedLoopConfig(
                episodes=a.episodes,
                monitors=("patch",),
                workers=a.workers,
                seed=a.seed,
                checkpoint=ckpt,
                record=False,
            )

            def progress(what: str, i: int, n: int, name=name) -> None:
                if i == n or i % 5 == 0:
                    print(f"  {name}: {what} {i}/{n}", file=sys.stderr, flush=True)

            res = run_closed_loop(folder, cfg, progress=progress)
            done.write_text(json.dumps(res["table"], indent=1, default=str))
        row = json.loads(done.read_text())[0]
        summary[name] = row
        print(
            f"| {name} | {row['signal']}/{row['n']} | {row['resume']}/{row['n']} | "
            f"{row['complete']}/{row['n']} | {row['false_holds']}/{row['n_distractors']} |",
            flush=True,
        )
    (a.out / "summary.json").write_text(json.dumps(summary, indent=1, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
