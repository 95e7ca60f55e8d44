"""How many Table 1 candidate windows change class between the physical 3-D ground truth
(``ArmTruth.in_corridor``: the obstacle's collision geometry against the volume the arm's
links and held object sweep along the rest of the chunk) and the older TCP-corridor measure
(``in_corridor_tcp``: within the corridor tolerance of the TCP sweep — the monitor's own
corridor model). Reads a dataset built with both recorded (issue #11).

    python docs/results/scenarios_gt/compare_gt.py --data DIR [--splits eval unseen]
"""

from __future__ import annotations

import argparse
from dataclasses import replace

from monitor.bench.windows import MONITOR_STRIDE, TickTruth, candidate_windows

from patchmon.contracts import ARMS
from patchmon.dataset import Dataset
from patchmon.recording import RecordingReader


def ticks(path) -> tuple[dict, dict]:
    phys: dict[str, list] = {a: [] for a in ARMS}
    tcp: dict[str, list] = {a: [] for a in ARMS}
    for k, rf in enumerate(RecordingReader(path).frames(strict=True)):
        if k % MONITOR_STRIDE:
            continue
        for a in ARMS:
            at = rf.truth.arms[a]
            if at.in_corridor_tcp is None:
                raise SystemExit(f"{path}: recorded before the physical ground truth")
            t = TickTruth.of(at)
            phys[a].append(t)
            tcp[a].append(replace(t, in_corridor=bool(at.in_corridor_tcp)))
    return phys, tcp


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", required=True)
    ap.add_argument("--splits", nargs="+", default=["eval", "unseen"])
    a = ap.parse_args()
    ds = Dataset.open(a.data)
    print("| split | task | class | windows, TCP measure | windows, 3-D | only TCP | only 3-D |")
    print("| --- | --- | --- | ---: | ---: | ---: | ---: |")
    for split in a.splits:
        entries = {e["episode_id"]: e for e in ds.entries(split)}
        phys, tcp = {}, {}
        for eid, e in entries.items():
            phys[eid], tcp[eid] = ticks(ds.root / e["path"])
        cp, ct = candidate_windows(phys, entries), candidate_windows(tcp, entries)
        changed = 0
        by_variant: dict[tuple, list[int]] = {}
        for key in sorted(cp):
            sp = {(w.episode_id, w.arm, w.start_tick) for w in cp[key]}
            st = {(w.episode_id, w.arm, w.start_tick) for w in ct[key]}
            changed += len(sp ^ st)
            print(
                f"| {split} | {key[0]} | {key[1]} | {len(st)} | {len(sp)} | {len(st - sp)} | "
                f"{len(sp - st)} |"
            )
            for col, diff in ((0, st - sp), (1, sp - st)):
                for eid, _, _ in diff:
                    var = entries[eid]["scenario"].get("variant") or "none"
                    by_variant.setdefault((*key, var), [0, 0])[col] += 1
        for (task, cls, var), (only_tcp, only_3d) in sorted(by_variant.items()):
            print(f"  {split} {task} {cls} {var}: only TCP {only_tcp}, only 3-D {only_3d}")
        total = sum(len(v) for v in ct.values())
        print(
            f"{split}: {changed} window starts differ between the two measures "
            f"({total} candidates under the TCP measure)"
        )


if __name__ == "__main__":
    main()
