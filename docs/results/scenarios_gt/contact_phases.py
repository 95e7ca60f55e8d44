"""When do obstacles touch the arms? Per disturbed episode of a dataset, the peak contact force
(``ArmTruth.contact_force``: the obstacle on an arm's links and its task objects) while the
obstacle is still moving in (the first ``ENTER_S`` after onset: a mocap body moving into an arm
is the one force nothing bounds) and afterwards (an obstacle at rest, pushed against by the arm:
bounded by the arm's own actuator force ranges). Issue #11.

    python docs/results/scenarios_gt/contact_phases.py --data DATA [--splits eval,unseen]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from patchmon.contracts import ARMS
from patchmon.recording import RecordingReader

ENTER_S = 0.7
"""The longest entry a hand or foam sheet takes (``_plan_mocap``: enter ~ U(0.45, 0.7) s)."""


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", required=True)
    ap.add_argument("--splits", default="eval,unseen")
    a = ap.parse_args()
    data = Path(a.data)
    man = json.loads((data / "manifest.json").read_text())
    print("| split | scenario | variant | target | peak N entering | peak N after | success |")
    print("| --- | --- | --- | --- | ---: | ---: | --- |")
    worst = {"entering": 0.0, "after": 0.0}
    for ep in man["episodes"]:
        sc = ep["scenario"]
        if ep["split"] not in a.splits.split(",") or sc["scenario"] in ("C1", "C2"):
            continue
        onset = sc.get("t_onset")
        if onset is None:
            continue
        peak = {"entering": 0.0, "after": 0.0}
        for rf in RecordingReader(data / ep["path"]).frames(images=False):
            if rf.truth is None:
                continue
            phase = "entering" if rf.frame.t < onset + ENTER_S else "after"
            f = max(rf.truth.arms[arm].contact_force for arm in ARMS)
            peak[phase] = max(peak[phase], f)
        for k in worst:
            worst[k] = max(worst[k], peak[k])
        ok = "/".join(str(int(v)) for v in ep["success"].values())
        print(
            f"| {ep['split']} | {sc['scenario']} | {sc['variant']} | {sc.get('target_arm')} | "
            f"{peak['entering']:.1f} | {peak['after']:.1f} | {ok} |",
            flush=True,
        )
    print(f"largest: entering {worst['entering']:.1f} N, after {worst['after']:.1f} N")


if __name__ == "__main__":
    main()
