"""C3 transients before/after planning them against the arms' links (issue #11): per fresh
seed, the planned clearance, the peak contact force of the obstacle on either arm's links or
task objects, and how long it lies in the target arm's corridor (physical 3-D truth and the
older TCP-corridor measure). Modes: "before" replays the old plan (the drawn timing,
unchecked); "after" is the current planner; "dwell15" the current planner with the dwell drawn
up to 1.5 s as before ``C3_MAX_IN_CORRIDOR`` (same seeds, same draws, scaled).

    python docs/results/scenarios_gt/measure_c3.py --seeds 700000-700015 [--json OUT.json]
    python docs/results/scenarios_gt/measure_c3.py --seeds 710000-710015 --modes dwell15,after
"""

from __future__ import annotations

import argparse
import json
import os
import statistics

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
from drivers.sim.cell import EpisodeConfig, run_episode  # noqa: E402

import drivers.sim.scenarios as sc  # noqa: E402
from patchmon.contracts import ARMS, peer_of  # noqa: E402


def one(seed: int, mode: str) -> dict:
    old, old_passage = sc.C3_CLEARANCE, sc.C3_PASSAGE
    if mode == "before":
        sc.C3_CLEARANCE = -np.inf  # the first candidate: the drawn timing, as before
    if mode in ("before", "dwell15"):
        sc.C3_PASSAGE = 0.0  # the dwell drawn up to 1.5 s
    try:
        rows = []

        def sink(frame, truth) -> None:
            rows.append(truth)

        res = run_episode(EpisodeConfig(scenario="C3", seed=seed, render=False), sink)
    finally:
        sc.C3_CLEARANCE, sc.C3_PASSAGE = old, old_passage
    target = res.scenario["target_arm"]
    force = {a: max(t.arms[a].contact_force for t in rows) for a in ARMS}
    phys = sum(t.arms[target].in_corridor for t in rows) / 30.0
    tcp = sum(bool(t.arms[target].in_corridor_tcp) for t in rows) / 30.0
    return {
        "seed": seed,
        "mode": mode,
        "variant": res.scenario["variant"],
        "target": target,
        "dwell_s": round(res.scenario["dwell"], 2),
        "clearance_m": res.scenario["clearance_m"],
        "peak_n_target": round(force[target], 1),
        "peak_n_peer": round(force[peer_of(target)], 1),
        "in_corridor_s": round(phys, 2),
        "in_corridor_tcp_s": round(tcp, 2),
        "success": res.success,
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", default="700000-700015")
    ap.add_argument("--json")
    ap.add_argument("--modes", default="before,after")
    a = ap.parse_args()
    lo, hi = (int(x) for x in a.seeds.split("-"))
    out = []
    print(
        "| seed | mode | variant | target | dwell s | clearance m | peak N target | peak N peer "
        "| in corridor s (3-D) | (TCP) | success |"
    )
    print("| --- | --- | --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | --- |")
    for seed in range(lo, hi + 1):
        for mode in a.modes.split(","):
            r = one(seed, mode)
            out.append(r)
            print(
                f"| {r['seed']} | {mode} | {r['variant']} | {r['target']} | {r['dwell_s']} | "
                f"{r['clearance_m']} | {r['peak_n_target']} | {r['peak_n_peer']} | "
                f"{r['in_corridor_s']} | {r['in_corridor_tcp_s']} | "
                f"{'/'.join(str(int(v)) for v in r['success'].values())} |",
                flush=True,
            )
    for mode in a.modes.split(","):
        rs = [r for r in out if r["mode"] == mode]
        longer = sum(r["in_corridor_s"] > sc.C3_MAX_IN_CORRIDOR for r in rs)
        touched = sum(r["peak_n_target"] > 0 or r["peak_n_peer"] > 0 for r in rs)
        print(
            f"{mode}: {touched}/{len(rs)} transients touched an arm or a task object; "
            f"median time in the corridor {statistics.median(r['in_corridor_s'] for r in rs)} s "
            f"(TCP measure {statistics.median(r['in_corridor_tcp_s'] for r in rs)} s); "
            f"max peak force {max(max(r['peak_n_target'], r['peak_n_peer']) for r in rs)} N; "
            f"max time in the corridor {max(r['in_corridor_s'] for r in rs)} s, "
            f"{longer}/{len(rs)} longer than {sc.C3_MAX_IN_CORRIDOR} s"
        )
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(out, fh, indent=1)


if __name__ == "__main__":
    main()
