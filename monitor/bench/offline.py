"""``patchmon bench offline``: the action-corridor trigger benchmark (docs/benchmark.md).

Every method runs causally over every evaluation episode (its operating point frozen before the
first episode is scored, and checked unchanged after the last); windows are drawn from the
per-tick ground truth by the protocol's rules, balanced 8 × ``n_per_subset``, for each of the
window-sampling seeds — the same windows for every method within a seed — and scored with the
paper's metrics (mean ± std over the seeds).

Methods so far: PATCH (the shipped or a given checkpoint). The baselines and ablation rows of
Table 1 plug in here through the same ``reset``/``step`` interface.
"""

from __future__ import annotations

import csv
import logging
import time
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path

import numpy as np

from monitor.bench.metrics import FrozenThresholds, class_rates, format_table, summarize, write_csv
from monitor.bench.windows import SEEDS, TickTruth, candidate_windows, decisions, sample_balanced
from patchmon.contracts import ARMS

log = logging.getLogger(__name__)


def _operating_point(mon) -> dict:
    return {
        "config": mon.config.to_dict(),
        "calibration": {a: asdict(c) for a, c in mon.calibration.items()},
    }


def score_split(
    data_dir: Path,
    split: str,
    monitors: dict[str, object],
    *,
    progress: Callable[[str, int, int], None] | None = None,
) -> tuple[dict, dict, dict]:
    """Run every monitor over every episode of ``split``. Returns (ticks truth, per-tick y per
    method, episode meta)."""
    from drivers.sim.dataset import episodes, load_manifest
    from monitor.replay import replay

    manifest = load_manifest(data_dir)
    eps = episodes(manifest, split)
    if not eps:
        raise ValueError(f"{data_dir} has no episode in split {split!r}")
    meta = {
        e["episode_id"]: {
            "scenario": e["config"]["scenario"],
            "target_arm": e["config"]["target_arm"],
        }
        for e in eps
    }
    truth: dict[str, dict[str, list[TickTruth]]] = {}
    ys: dict[str, dict[tuple[str, str], np.ndarray]] = {m: {} for m in monitors}
    rhos: dict[str, dict[tuple[str, str], np.ndarray]] = {m: {} for m in monitors}
    for name, mon in monitors.items():
        mon.freeze()
        guard = FrozenThresholds.capture(_operating_point(mon))
        for k, e in enumerate(eps):
            res = replay(Path(data_dir) / e["path"], mon, None, stride=mon.config.stride)
            if res.error:
                log.warning("%s: %s (scored the intact part)", e["episode_id"], res.error)
            for arm in ARMS:
                rows = [r for r in res.rows if r["arm"] == arm]
                ys[name][(e["episode_id"], arm)] = np.array([r["y"] for r in rows], dtype=bool)
                rhos[name][(e["episode_id"], arm)] = np.array([r["rho"] for r in rows], dtype=float)
                if e["episode_id"] not in truth or arm not in truth[e["episode_id"]]:
                    truth.setdefault(e["episode_id"], {})[arm] = [
                        TickTruth(
                            r.get("gt_class") or None,
                            bool(int(r["gt_present"])),
                            bool(int(r["gt_in_corridor"])),
                        )
                        for r in rows
                    ]
            if progress:
                progress(name, k + 1, len(eps))
        guard.check(_operating_point(mon))  # no threshold moved while scoring
    return truth, {"y": ys, "rho": rhos}, meta


def run_offline(
    data_dir: Path,
    out_dir: Path,
    monitors: dict[str, object],
    *,
    split: str = "eval",
    seeds: tuple[int, ...] = SEEDS,
    n_per_subset: int = 50,
    clean_calib: dict[str, bool] | None = None,
    progress: Callable[[str, int, int], None] | None = None,
) -> dict:
    t0 = time.perf_counter()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    truth, scored, meta = score_split(data_dir, split, monitors, progress=progress)
    cands = candidate_windows(truth, meta)
    rows, report_all = [], {}
    for name in monitors:
        per_seed = []
        with (out_dir / f"windows_{split}_{_slug(name)}.csv").open("w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(
                [
                    "seed",
                    "episode_id",
                    "arm",
                    "task",
                    "class",
                    "start_tick",
                    "n_ticks",
                    "trigger",
                    "max_rho",
                ]
            )
            for seed in seeds:
                wins, report = sample_balanced(cands, n_per_subset, seed)
                report_all[seed] = report
                pred = decisions(wins, scored["y"][name])
                per_seed.append(class_rates(pred, [x.cls for x in wins]))
                for x, p in zip(wins, pred, strict=True):
                    rho = scored["rho"][name][(x.episode_id, x.arm)][x.start_tick : x.stop_tick]
                    w.writerow(
                        [
                            seed,
                            x.episode_id,
                            x.arm,
                            x.task,
                            x.cls,
                            x.start_tick,
                            x.n_ticks,
                            int(p),
                            f"{np.nanmax(rho):.4f}",
                        ]
                    )
        rows.append((name, bool((clean_calib or {}).get(name, False)), summarize(per_seed)))
    table = format_table(rows)
    (out_dir / f"table_{split}.md").write_text(table)
    write_csv(rows, out_dir / f"table_{split}.csv")
    candidates = {f"{t}/{c}": len(v) for (t, c), v in cands.items()}
    flagged = {
        f"{t}/{c}": r
        for (t, c), r in report_all.get(seeds[0], {}).items()
        if r["with_replacement"] or r["empty"]
    }
    return {
        "table": table,
        "candidates": candidates,
        "flagged": flagged,
        "n_episodes": len(meta),
        "wall_seconds": time.perf_counter() - t0,
    }


def _slug(name: str) -> str:
    return "".join(c if c.isalnum() else "_" for c in name).strip("_").lower()
