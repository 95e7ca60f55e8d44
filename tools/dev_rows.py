"""Score candidate PATCH changes on a development dataset, beside PATCH (full).

A monitor change is chosen on a development dataset (a dataset seed of its own, e.g.
``patchmon sim dataset --out data/bench_dev --seed 2``) and scored once on a fresh one; this
runs the first step. Each ``--row NAME=JSON`` is PATCH (full) with the JSON's ``PatchConfig``
changes on top (a ``"latch"`` object changes only the ``LatchConfig`` fields it names), scored
by ``patchmon bench offline``'s own pipeline on the same fitted models, windows and seeds, so
its rows differ from PATCH (full) only by the change. Tables, window CSVs and ``run.json`` go to
``--out`` as the benchmark writes them; a second run on the same ``--out`` reuses the cached
features and fitted models. Never point it at the dataset a result is reported on.

    python tools/dev_rows.py --data DEV_DATA --out OUT \
        --row lam-05='{"lam": 0.5}' \
        --row gate-10='{"latch": {"effort_gate": 10.0}}' [--splits eval,unseen,stress]
    python tools/dev_rows.py --data DEV_DATA --out OUT --rules     # the rule audit's rows
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
from pathlib import Path

from backend.bench import offline as off
from monitor.equations import LatchConfig
from monitor.patch import PatchConfig
from patchmon.settings import get_settings

_PATCH_FIELDS = {f.name for f in dataclasses.fields(PatchConfig)}
_LATCH_FIELDS = {f.name for f in dataclasses.fields(LatchConfig)}


RULES: dict[str, dict] = {
    "no-occlusion-keeps": {"occlusion_keeps": False},
    "no-settling": {"settle_kappa": 0.0},
    "no-stall-gate": {"stall_gate": False},
    "no-rise-hold": {"latch": {"rise_hold": False}},
    "no-release-region": {"latch": {"release_region": False}},
    "no-settle-rising": {"settle_rising": False},
    "no-sigma-hides": {"sigma_hides": 0.0},
    "no-fitted-gate": {"effort_gate_margin": 0.0, "latch": {"effort_gate": 12.0}},
}
"""The rule audit (issue 39): every rule beyond the paper's equations that a setting switches off
(docs/benchmark.md, "The monitor's rules beyond the paper"), as the row of PATCH (full) with that
one rule off. κ = 0 (``no-settling``) switches off both re-settling rules, while held and while a
rise is counted (``no-settle-rising`` only the second): re-settling while held has no switch of
its own, and acts only where a policy is held (the closed loop). The fitted effort gate's row
keeps a fixed gate (12 N·m, the one before it): with
no gate at all the stall gate and the contact hold would go too. Two rules have no setting and
no row here: the contact hold and a held arm's body-only S_t."""


def parse_row(spec: str) -> tuple[str, dict]:
    """``NAME=JSON`` → (name, PATCH (full)'s changes with the JSON's on top); ValueError says
    what is wrong with ``spec``."""
    name, sep, text = spec.partition("=")
    name = name.strip()
    if not sep or not name:
        raise ValueError(f"--row {spec!r}: expected NAME=JSON, e.g. gate-10='{{\"lam\": 0.5}}'")
    if name in off.METHODS:
        raise ValueError(f"--row {name!r}: the benchmark already has a row of that name")
    try:
        changes = json.loads(text)
    except json.JSONDecodeError as e:
        raise ValueError(f"--row {name!r}: not JSON ({e})") from None
    if not isinstance(changes, dict):
        raise ValueError(f"--row {name!r}: the JSON must be an object of PatchConfig fields")
    unknown = set(changes) - _PATCH_FIELDS
    latch = changes.get("latch", {})
    if not isinstance(latch, dict):
        raise ValueError(f"--row {name!r}: 'latch' must be an object of LatchConfig fields")
    unknown |= {f"latch.{k}" for k in set(latch) - _LATCH_FIELDS}
    if unknown:
        raise ValueError(f"--row {name!r}: unknown field(s) {sorted(unknown)}")
    base = off.PATCH_ROWS["patch"][1]
    row = {**base, **changes}
    if "latch" in changes:
        row["latch"] = {**base.get("latch", {}), **latch}
    return name, row


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="tools/dev_rows.py",
        description="Score candidate PATCH changes on a development dataset, beside PATCH (full).",
    )
    ap.add_argument("--data", required=True, type=Path, help="a development dataset folder")
    ap.add_argument("--out", required=True, type=Path, help="output folder (reused if present)")
    ap.add_argument(
        "--row",
        action="append",
        default=[],
        metavar="NAME=JSON",
        help="a candidate: PatchConfig changes on top of PATCH (full); repeatable",
    )
    ap.add_argument(
        "--rules",
        action="store_true",
        help="add the rule audit's rows: PATCH (full) with each rule beyond the paper off",
    )
    ap.add_argument("--splits", default="eval,unseen", help="comma-separated splits to score")
    ap.add_argument("--workers", type=int, default=2, help="worker processes")
    ap.add_argument("--no-patch", action="store_true", help="score only the candidate rows")
    ap.add_argument("--hidden", type=int, default=None, help="F_θ's width (refits F_θ)")
    ap.add_argument(
        "--wrist-size",
        type=int,
        choices=(128, 256),
        default=None,
        help="the side the wrist views are encoded at (default: the setting's)",
    )
    a = ap.parse_args(argv)
    try:
        specs = list(a.row)
        if a.rules:
            specs += [f"{name}={json.dumps(changes)}" for name, changes in RULES.items()]
        rows = dict(parse_row(s) for s in specs)
    except ValueError as e:
        ap.error(str(e))
    if a.no_patch and not rows:
        ap.error("--no-patch needs at least one --row (or --rules)")
    if a.wrist_size is not None:  # the scoring and feature processes inherit the environment
        os.environ["PATCHMON_WRIST_SIZE"] = str(a.wrist_size)
        get_settings.cache_clear()
    for name, changes in rows.items():
        off.METHODS[name] = (name, False)
        off.PATCH_ROWS[name] = ("effnet", changes, "model")
    cfg = off.OfflineConfig(
        splits=tuple(s for s in a.splits.split(",") if s),
        methods=tuple(rows) if a.no_patch else ("patch", *rows),
        workers=a.workers,
        trace=False,
    )
    if a.hidden is not None:
        cfg = dataclasses.replace(cfg, dynamics=dataclasses.replace(cfg.dynamics, hidden=a.hidden))

    def progress(what: str, i: int, n: int) -> None:
        if i == n or i % 10 == 0:
            print(f"  {what} {i}/{n}", file=sys.stderr, flush=True)

    summary = off.run_offline(a.data, a.out, cfg, progress=progress)
    print(json.dumps(summary.get("tables", summary), indent=1, default=str)[:6000])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
