"""How much of F_θ the Table 1 rows of one checkpoint could share (issue #11, round 11): each
row's scoring time per tick on a few development eval episodes, and how many of its F_θ calls
repeat one another row already made at the same tick with the same belief history — what
:class:`~monitor.patch.PredictionMemo` saves. Never run on the eval dataset.

    python docs/results/offline_dev2/memo_repeats.py DEV_DATA CHECKPOINT [N_EPISODES]

(CHECKPOINT: the ``models/patch_effnet.pt`` a ``dev_rows.py`` run fitted on DEV_DATA; the
features must be cached there, at the ``wrist_size`` setting the checkpoint was fitted with.)
"""

from __future__ import annotations

import collections
import sys
import time
from pathlib import Path

import numpy as np
import torch

import monitor.patch as mp
from monitor.bench import offline as off
from monitor.features import BENCH_ENCODERS, FeatureStore
from patchmon.dataset import Dataset

ROWS = ("ld", "patch", "patch-memory", "patch-no-region", "li", "li-corridor")


def main() -> int:
    torch.set_num_threads(1)
    data, ckpt = Path(sys.argv[1]), sys.argv[2]
    n = int(sys.argv[3]) if len(sys.argv) > 3 else 4
    ds = Dataset.open(data)
    store = FeatureStore(data / ".bench_cache", ds.cell, BENCH_ENCODERS, stride=2)
    eps = [data / e["path"] for e in ds.entries("eval")][::7][:n]
    seen: set = set()
    repeats: collections.Counter = collections.Counter()
    calls: collections.Counter = collections.Counter()
    predict, step = mp.PatchMonitor._predict, mp.PatchMonitor._step_features

    def spy_predict(self, arm, st, threads=None):
        key = (arm, self._tick_seq, hash(np.stack(st.b_hist).tobytes()))
        calls[self.name] += 1
        repeats[self.name] += key in seen
        seen.add(key)
        return predict(self, arm, st, threads)

    def spy_step(self, tf):
        self._tick_seq = int(tf.seq)
        return step(self, tf)

    mp.PatchMonitor._predict, mp.PatchMonitor._step_features = spy_predict, spy_step
    calib = {a: (1.0, 0.5) for a in ("left", "right")}
    mons = {}
    for k in ROWS:
        _enc, changes, cal = off.PATCH_ROWS[k]
        mons[k] = off.PatchRecipe(k, ckpt, changes, calib if cal == "persist" else None).build()
    secs: collections.Counter = collections.Counter()
    ticks = 0
    for p in eps:
        ep = store.load(p)
        ticks += ep.n_ticks
        seen.clear()
        for k, m in mons.items():
            t0 = time.perf_counter()
            m.run_features(ep)
            secs[k] += time.perf_counter() - t0
    print(f"{len(eps)} episodes, {ticks} ticks")
    for k in ROWS:
        print(f"{k:16s} {1000 * secs[k] / ticks:6.2f} ms/tick  F_θ calls {calls[k]:5d}  "
              f"repeats {repeats[k]:5d}")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
