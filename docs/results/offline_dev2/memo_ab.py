"""The F_θ memo's saving, measured in one process (issue #11): the four Table 1 rows of one
checkpoint (``ld``, ``patch``, ``patch-memory``, ``patch-no-region``) scored by the benchmark's
own scoring job (lockstep, :class:`~monitor.patch.PredictionMemo`) on N development eval
episodes, memo on and off interleaved, and every decision and score compared between the two.
Never run on the eval dataset.

    python docs/results/offline_dev2/memo_ab.py DEV_DATA CHECKPOINT [N_EPISODES]

(CHECKPOINT: the ``models/patch_effnet.pt`` a ``dev_rows.py`` run fitted on DEV_DATA; the
features must be cached there, at the ``wrist_size`` setting the checkpoint was fitted with.)
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

from monitor.bench import offline as off
from monitor.features import BENCH_ENCODERS
from patchmon.contracts import ARMS
from patchmon.dataset import Dataset

ROWS = ("ld", "patch", "patch-memory", "patch-no-region")


def main() -> int:
    data, ckpt = Path(sys.argv[1]), sys.argv[2]
    n = int(sys.argv[3]) if len(sys.argv) > 3 else 4
    ds = Dataset.open(data)
    eps = [str(data / e["path"]) for e in ds.entries("eval")][::5][:n]
    recipes = [off.PatchRecipe(k, ckpt, off.PATCH_ROWS[k][1]) for k in ROWS]
    off._scorer_init(
        (str(data / ".bench_cache"), ds.cell.to_dict(), BENCH_ENCODERS, 2), recipes, b""
    )
    memo = off._SCORER["memo"]

    def run() -> tuple[float, list]:
        t = time.perf_counter()
        res = [off._score_job(p)[1] for p in eps]
        return time.perf_counter() - t, res

    run()  # the one-time ONNX exports
    out: dict[str, list] = {}
    for mode in ("on", "off", "on", "off"):
        for m in off._SCORER["methods"].values():
            m.memo = memo if mode == "on" else None
        memo.calls = memo.hits = 0
        dt, out[mode] = run()
        print(f"memo {mode:3s} {dt:6.1f} s  hits {memo.hits} / {memo.calls}", flush=True)
    for a, b in zip(out["on"], out["off"], strict=True):
        for k in ROWS:
            for arm in ARMS:
                assert np.array_equal(a[k][arm][0], b[k][arm][0])
                assert np.array_equal(a[k][arm][1], b[k][arm][1])
    print(f"every decision and score the same ({len(eps)} episodes, {len(ROWS)} rows)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
