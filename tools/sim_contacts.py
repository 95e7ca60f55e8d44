"""Run simulated disturbance episodes (physics, no rendering) and print each one's contacts.

How the obstacles' planning and force bound are checked on seeds that chose nothing: per
episode the obstacle's peak contact force on each arm and its task objects (the ground truth's
``contact_peak_n``), the planned entry's clearance (C4 ``entry_clearance_m``, C3
``clearance_m``), how many draws the entry took, and the target arm's stalled ticks (a C4 must
still block it); a seed that is infeasible for its scenario says so. The last line: the largest
peak and the count of infeasible seeds.

    python tools/sim_contacts.py --first 700000 --count 5 --scenario C4 --variants hand,foam
"""

from __future__ import annotations

import argparse
import json
import sys

from drivers.sim.episode import EpisodeConfig, make_policies
from drivers.sim.scenarios import InfeasibleSeed
from drivers.sim.sim_cell import SimCell
from patchmon.contracts import ARMS


def run_one(scenario: str, variant: str, arm: str, seed: int, seconds: float) -> dict:
    """One episode's contact figures (or why its seed is infeasible)."""
    cfg = EpisodeConfig(
        scenario=scenario,
        seed=seed,
        target_arm=arm,
        variant=variant,
        render=False,
        seconds=seconds,
    )
    row: dict = {"scenario": scenario, "variant": variant, "arm": arm, "seed": seed}
    try:
        with SimCell(cfg) as sim:
            policies = make_policies(sim)
            for _ in range(int(cfg.seconds * sim.world.cell.rate_hz)):
                obs = sim.read()
                ctx = {a: policies[a].step(obs.arms[a]) for a in ARMS}
                sim.prepare_scenario(policies)
                sim.truth(ctx)
                sim.send({a: c.chunk[c.chunk_step] for a, c in ctx.items()})
            notes = sim.scenario.plan.describe()
            stats = getattr(policies[arm], "stats", None)
    except InfeasibleSeed as exc:
        row["infeasible"] = str(exc)
        return row
    row["peak_n"] = max((notes.get("contact_peak_n") or {}).values(), default=0.0)
    row["clearance_m"] = notes.get("entry_clearance_m", notes.get("clearance_m"))
    row["draws"] = notes.get("entry_draws")
    row["stalled_ticks"] = getattr(stats, "stalled_ticks", None)
    return row


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="tools/sim_contacts.py",
        description="Peak obstacle contact forces of simulated disturbance episodes.",
    )
    ap.add_argument("--first", type=int, default=700000, help="first seed")
    ap.add_argument("--count", type=int, default=5, help="seeds from the first")
    ap.add_argument("--scenario", choices=("C3", "C4"), default="C4")
    ap.add_argument("--variants", default="hand,foam", help="comma-separated variants")
    ap.add_argument("--arms", default="left,right", help="target arms, comma-separated")
    ap.add_argument("--seconds", type=float, default=10.0, help="episode length")
    ap.add_argument("--json", action="store_true", help="one JSON object per episode")
    args = ap.parse_args(argv)
    arms = [a for a in args.arms.split(",") if a]
    variants = [v for v in args.variants.split(",") if v]
    if args.count < 1 or not variants or any(a not in ARMS for a in arms) or not arms:
        ap.error(f"need --count ≥ 1, a variant and arms among {', '.join(ARMS)}")
    peaks, infeasible = [], 0
    for seed in range(args.first, args.first + args.count):
        for arm in arms:
            for variant in variants:
                try:
                    row = run_one(args.scenario, variant, arm, seed, args.seconds)
                except Exception as exc:  # a bad variant name and the like: say which
                    ap.error(f"{args.scenario} {variant} {arm} seed {seed}: {exc}")
                if args.json:
                    print(json.dumps(row), flush=True)
                elif "infeasible" in row:
                    infeasible += 1
                    print(f"{args.scenario} {variant:6} {arm:5} {seed}: {row['infeasible']}")
                else:
                    peaks.append(row["peak_n"])
                    print(
                        f"{args.scenario} {variant:6} {arm:5} {seed}: peak {row['peak_n']:9.1f} N"
                        f"  clearance {row['clearance_m']} m  draws {row['draws']}"
                        f"  stalled {row['stalled_ticks']}",
                        flush=True,
                    )
                if "infeasible" in row and args.json:
                    infeasible += 1
                elif args.json:
                    peaks.append(row["peak_n"])
    print(f"largest peak {max(peaks, default=0.0):.1f} N; {infeasible} infeasible seed(s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
