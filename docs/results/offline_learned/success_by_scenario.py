"""Task success of each arm per scenario, variant and target arm in a dataset's manifest —
here: how the learned policies fare when the scene changes anywhere in their views, with no
monitor and no intervention (the dataset's episodes run open loop).

    python docs/results/offline_learned/success_by_scenario.py DATA/manifest.json [--split eval]
"""

from __future__ import annotations

import argparse
import collections
import json


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("manifest")
    ap.add_argument("--split", default="eval")
    a = ap.parse_args()
    with open(a.manifest) as fh:
        m = json.load(fh)
    count: dict[tuple, list[int]] = collections.defaultdict(lambda: [0, 0, 0, 0])
    for e in m["episodes"]:
        if e["split"] != a.split:
            continue
        cfg = e["config"]
        variant = e["scenario"].get("variant") or "none"
        key = (cfg["scenario"], variant, cfg.get("target_arm") or "–")
        c = count[key]
        c[0] += 1
        c[1] += bool(e["success"]["left"])
        c[2] += 1
        c[3] += bool(e["success"]["right"])
    print(f"split {a.split}, policy {m.get('policy', {}).get('kind', 'scripted')}")
    print("| scenario | variant | target arm | left (cup_rack) success | right (towel) success |")
    print("| --- | --- | --- | ---: | ---: |")
    for (sc, var, tgt), c in sorted(count.items()):
        print(f"| {sc} | {var} | {tgt} | {c[1]}/{c[0]} | {c[3]}/{c[2]} |")


if __name__ == "__main__":
    main()
