"""Development rows for issue #11: Table 1 on a development dataset (its own dataset seed),
PATCH (full) beside candidate monitor changes, each a PatchConfig change on the same fitted
models. Never run on the eval dataset.

    python docs/results/offline_dev2/dev_rows.py --data DEV_DATA --out OUT [--rows a,b]
        [--hidden N] [--wrist-size 128|256]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from dataclasses import replace
from pathlib import Path

from monitor.bench import offline as off
from patchmon.settings import get_settings


def _r12(rise_hold: bool, release_region: bool, latched_keeps: bool) -> dict:
    """A row of rounds 1–2: their three switches, round 3's off (scored before it existed)."""
    return {
        "latch": {"rise_hold": rise_hold, "release_region": release_region},
        "latched_keeps": latched_keeps,
        "settle_rising": False,
        "sigma_hides": 0.0,
    }


ROWS: dict[str, dict] = {
    # what was scored on 2026-12-20 (docs/results/offline_dev2/README.md); the rules are now
    # PATCH's defaults, so each row names every switch
    "dev-none": off.PATCH_ROWS["patch-no-region"][1],
    "dev-risehold": _r12(True, False, False),
    "dev-latched": _r12(False, False, True),
    "dev-hold-latched": _r12(True, False, True),
    "dev-hlr": _r12(True, True, True),
    "dev-lr": _r12(False, True, True),
    # round 3, on dev-hlr: re-settling while a rise is counted (the C3 transients' linger),
    # then rule 11 (F_θ's σ grown 1.5× over the region holds the count); both adopted
    "dev-rising": {**off.PATCH_ROWS["patch"][1], "sigma_hides": 0.0},
    "dev-rising-sigma": dict(off.PATCH_ROWS["patch"][1]),
    # round 7: the stall / contact gate at 1.25 × the largest effort of the development D_clean
    # (7.9 N·m, both arms) instead of the fixed 12 N·m
    "dev-gate-clean": {
        **off.PATCH_ROWS["patch"][1],
        "latch": {**off.PATCH_ROWS["patch"][1]["latch"], "effort_gate": 9.9},
    },
    # round 8: the stall rollback (PatchConfig.stall_rollback_s) off — "patch" has it on
    "dev-no-rollback": {**off.PATCH_ROWS["patch"][1], "stall_rollback_s": 0.0},
    # round 9: rule 12 (the latched region narrowed to where the event showed before contact)
    # off — "patch" has it on
    "dev-no-free-core": {
        **off.PATCH_ROWS["patch"][1],
        "latch": {**off.PATCH_ROWS["patch"][1]["latch"], "rise_core_free": False},
    },
}


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", required=True, type=Path)
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--rows", default=",".join(ROWS))
    ap.add_argument("--splits", default="eval,unseen")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--no-patch", action="store_true", help="score only the rows")
    ap.add_argument(
        "--hidden", type=int, default=None, help="F_θ's width (default: the light preset's)"
    )
    ap.add_argument(
        "--wrist-size",
        type=int,
        choices=(128, 256),
        default=None,
        help="the side the wrist views are encoded at (round 11; default the setting's)",
    )
    a = ap.parse_args()
    if a.wrist_size is not None:  # the scoring and feature processes inherit the environment
        os.environ["PATCHMON_WRIST_SIZE"] = str(a.wrist_size)
        get_settings.cache_clear()
    keys = [k for k in a.rows.split(",") if k]
    for k in keys:
        off.METHODS[k] = (k, False)
        off.PATCH_ROWS[k] = ("effnet", ROWS[k], "model")
    cfg = off.OfflineConfig(
        splits=tuple(a.splits.split(",")),
        methods=tuple(keys) if a.no_patch else ("patch", *keys),
        workers=a.workers,
        trace=False,
    )
    if a.hidden is not None:  # round 10: F_θ's width (the checkpoint is fitted again)
        cfg = replace(cfg, dynamics=replace(cfg.dynamics, hidden=a.hidden))

    def progress(what: str, i: int, n: int) -> None:
        if i == n or i % 10 == 0:
            print(f"  {what} {i}/{n}", file=sys.stderr, flush=True)

    summary = off.run_offline(a.data, a.out, cfg, progress=progress)
    print(json.dumps(summary.get("tables", summary), indent=1, default=str)[:6000])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
