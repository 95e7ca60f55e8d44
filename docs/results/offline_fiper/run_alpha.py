"""FIPER-style rows of `patchmon bench offline` at another miscoverage α (a diagnostic).

The benchmark builds FIPER-style with its defaults (α = 0.05); this runs the same benchmark
(same features, windows, seeds) with only that row, at the α given:

    nice -n 19 python docs/results/offline_fiper/run_alpha.py --alpha 0.1429 \\
        --data /work/data/bench --out /work/out/fiper_offline/alpha1of7

With n clean rollouts per arm the smallest α whose conformal rank ⌈(n+1)(1−α)⌉ is ≤ n is
1/(n+1) (n = 6: α ≥ 1/7, so 0.1429); there the threshold is the largest per-rollout maximum
over D_clean.
"""

from __future__ import annotations

import argparse
import functools
from pathlib import Path

import torch
from monitor.bench.offline import OfflineConfig, run_offline

import monitor.baselines as baselines


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--alpha", type=float, required=True)
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    torch.set_num_threads(1)
    baselines.BASELINES["fiper"] = functools.partial(baselines.FIPERStyle, alpha=args.alpha)
    res = run_offline(args.data, args.out, OfflineConfig(methods=("fiper",), workers=1))
    for split, table in res["tables"].items():
        print(split, "\n" + table)
    print(res["fitted"]["fiper"])


if __name__ == "__main__":
    main()
