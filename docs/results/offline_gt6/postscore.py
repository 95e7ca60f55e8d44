"""Post-scoring diagnostics (they change nothing in this folder's tables): PATCH (full) beside
PATCH with one of its rules changed, on the same fitted models, every window of the given
splits. Rows:

- ``gate12``: the fixed 12 N·m stall gate PATCH had before the gate was fitted on D_train.
- ``no-rollback``: without the stall rollback (``PatchConfig.stall_rollback_s`` = 0) — the
  PATCH these tables scored, which predates the rule; ``patch`` then has it.

    python docs/results/offline_gt6/postscore.py --data data/bench_gt6 --out OUT2 --rows gate12
    # OUT2/models: a copy of the benchmark run's models/ (else they are fitted again)
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from monitor.bench import offline as off

_FULL = off.PATCH_ROWS["patch"][1]
ROWS = {
    "gate12": (
        "PATCH, fixed 12 N·m gate",
        {**_FULL, "latch": {**_FULL["latch"], "effort_gate": 12.0}},
    ),
    "no-rollback": ("PATCH, no stall rollback", {**_FULL, "stall_rollback_s": 0.0}),
}


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", required=True, type=Path)
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--splits", default="eval,unseen,stress")
    ap.add_argument("--rows", default="gate12", help=f"comma-separated: {', '.join(ROWS)}")
    a = ap.parse_args()
    rows = [r for r in a.rows.split(",") if r]
    for r in rows:
        title, changes = ROWS[r]
        off.METHODS[r] = (title, False)
        off.PATCH_ROWS[r] = ("effnet", changes, "model")
    cfg = off.OfflineConfig(
        splits=tuple(a.splits.split(",")), methods=("patch", *rows), workers=2, trace=False
    )
    s = off.run_offline(a.data, a.out, cfg)
    print(json.dumps(s["timings_s"]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
