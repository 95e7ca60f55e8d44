"""Run C3 passer-by (and C4) episodes under the shipped PATCH in the closed loop and print, per
target arm, when the latch rose against when the obstacle was in the corridor.

How "presence, not afterglow" is measured (docs/benchmark.md, "Re-settling while a rise is
counted"): with ``--longest`` every C3 passer-by stays the longest its event definition allows
(``C3_MAX_IN_CORRIDOR``, shorter than n_on), the case where a latch that counts what an event
leaves behind rises after it has gone. Nobody approves, so a rise holds the arm to the end.
The last line: the C3 target arms that latched (and how many of them after the passer-by had
left), the other arms that latched, and the C4 target arms that latched with their mean time
from entry to rise.

    python tools/sim_transients.py --first 800001 --count 6 --longest
"""

from __future__ import annotations

import argparse
import json
import os
import sys

os.environ.setdefault("MUJOCO_GL", "egl")

from drivers.sim.episode import EpisodeConfig  # noqa: E402
from patchmon.contracts import ARMS  # noqa: E402


def run_one(scenario: str, variant: str, arm: str, seed: int, seconds: float) -> list[dict]:
    """One closed-loop episode: a row per arm (its first rise, its time in the corridor)."""
    from backend.runtime.executor import ExecutorConfig
    from backend.runtime.session import run_sim_session
    from monitor import make_monitor

    cfg = EpisodeConfig(
        task="both", scenario=scenario, variant=variant, target_arm=arm, seed=seed, seconds=seconds
    )
    ticks = []
    run_sim_session(
        cfg, make_monitor("patch"), executor=ExecutorConfig(approve_after_s=None),
        on_tick=ticks.append,
    )  # fmt: skip
    rows = []
    for a in ARMS:
        rise = next((t.frame.t for t in ticks if t.signals and t.signals[a].y), None)
        inside = [t.frame.t for t in ticks if t.truth and t.truth.arms[a].in_corridor]
        rows.append(
            {
                "scenario": scenario,
                "variant": variant,
                "target_arm": arm,
                "arm": a,
                "seed": seed,
                "rise_s": rise,
                "first_in_s": inside[0] if inside else None,
                "last_in_s": inside[-1] if inside else None,
                "in_corridor_s": round(len(inside) / 30.0, 3),
            }
        )
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="tools/sim_transients.py",
        description="When PATCH latches on C3 passers-by and C4 obstacles (closed loop).",
    )
    ap.add_argument("--first", type=int, default=800001, help="first seed")
    ap.add_argument("--count", type=int, default=6, help="seeds from the first")
    ap.add_argument("--c3", default="hand,towel", help="C3 variants, comma-separated ('' none)")
    ap.add_argument("--c4", default="hand,foam", help="C4 variants, comma-separated ('' none)")
    ap.add_argument("--c4-count", type=int, default=2, help="seeds of the C4 episodes")
    ap.add_argument("--arms", default="left,right", help="target arms, comma-separated")
    ap.add_argument("--seconds", type=float, default=10.0, help="episode length")
    ap.add_argument(
        "--longest", action="store_true", help="every C3 passer-by stays the longest allowed"
    )
    ap.add_argument("--json", action="store_true", help="one JSON object per arm and episode")
    args = ap.parse_args(argv)
    arms = [a for a in args.arms.split(",") if a]
    c3 = [v for v in args.c3.split(",") if v]
    c4 = [v for v in args.c4.split(",") if v]
    if args.count < 1 or args.c4_count < 0 or not arms or any(a not in ARMS for a in arms):
        ap.error(f"need --count ≥ 1, --c4-count ≥ 0 and arms among {', '.join(ARMS)}")
    if args.longest:
        import drivers.sim.scenarios as scenarios

        plan = scenarios.Scenario._clear_transient

        def longest(self, place, hits, lead, enter, dwell, exit_, policies):
            dwell = scenarios.C3_MAX_IN_CORRIDOR - scenarios.C3_PASSAGE
            return plan(self, place, hits, lead, enter, dwell, exit_, policies)

        scenarios.Scenario._clear_transient = longest
    jobs = [("C3", v, a, s) for s in range(args.first, args.first + args.count)
            for a in arms for v in c3]  # fmt: skip
    jobs += [("C4", v, a, s) for s in range(args.first, args.first + args.c4_count)
             for a in arms for v in c4]  # fmt: skip
    rows = []
    for scenario, variant, arm, seed in jobs:
        try:
            got = run_one(scenario, variant, arm, seed, args.seconds)
        except Exception as exc:  # a bad variant name and the like: say which
            ap.error(f"{scenario} {variant} {arm} seed {seed}: {exc}")
        for r in got:
            rows.append(r)
            if args.json:
                print(json.dumps(r), flush=True)
            elif r["arm"] == arm:
                rise = "-" if r["rise_s"] is None else f"{r['rise_s']:.2f} s"
                span = "never" if r["first_in_s"] is None else (
                    f"{r['first_in_s']:.2f}–{r['last_in_s']:.2f} s")  # fmt: skip
                print(f"{scenario} {variant:6} {arm:5} {seed}: rise {rise:8} in corridor {span}",
                      flush=True)  # fmt: skip
    target = [r for r in rows if r["arm"] == r["target_arm"]]
    c3_rose = [r for r in target if r["scenario"] == "C3" and r["rise_s"] is not None]
    after = [r for r in c3_rose if r["last_in_s"] is not None and r["rise_s"] > r["last_in_s"]]
    other = [r for r in rows if r["arm"] != r["target_arm"] and r["scenario"] == "C3"]
    c4_t = [r for r in target if r["scenario"] == "C4"]
    c4_rose = [r for r in c4_t if r["rise_s"] is not None and r["first_in_s"] is not None]
    lat = [r["rise_s"] - r["first_in_s"] for r in c4_rose]
    n_c3 = sum(r["scenario"] == "C3" for r in target)
    print(
        f"C3 target arms latched {len(c3_rose)} of {n_c3} ({len(after)} after it left); "
        f"other arms {sum(r['rise_s'] is not None for r in other)} of {len(other)}; "
        f"C4 latched {len(c4_rose)} of {len(c4_t)}"
        + (f", {sum(lat) / len(lat):.2f} s after entry on average" if lat else "")
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
