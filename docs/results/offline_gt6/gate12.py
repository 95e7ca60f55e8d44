"""Post-scoring diagnostic (changes nothing in this folder's tables): PATCH (full) beside PATCH
with the fixed 12 N·m stall gate it had before the gate was fitted on D_train, on the same
fitted models, every window of the given splits.

    python docs/results/offline_gt6/gate12.py --data data/bench_gt6 --out OUT2
    # OUT2/models: a copy of the benchmark run's models/ (else they are fitted again)
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from monitor.bench import offline as off

_ROW = {
    **off.PATCH_ROWS["patch"][1],
    "latch": {**off.PATCH_ROWS["patch"][1]["latch"], "effort_gate": 12.0},
}
off.METHODS["gate12"] = ("PATCH, fixed 12 N·m gate", False)
off.PATCH_ROWS["gate12"] = ("effnet", _ROW, "model")


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", required=True, type=Path)
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--splits", default="eval,unseen,stress")
    a = ap.parse_args()
    cfg = off.OfflineConfig(
        splits=tuple(a.splits.split(",")), methods=("patch", "gate12"), workers=2, trace=False
    )
    s = off.run_offline(a.data, a.out, cfg)
    print(json.dumps(s["timings_s"]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
