"""What the simulator's ground truth costs, and that a change to it keeps every label: four
render-off episodes (C4 hand on the cup arm, C3 towel transient, the knocked rack, C2 clutter)
run through ``run_episode``; prints the wall time and one digest of every frame's truth and the
episode results (their wall time and the checkout's cell path left out). Run it at two commits
and compare the digests.

    python docs/results/speed/truth_ab.py
"""

from __future__ import annotations

import dataclasses
import hashlib
import time

from drivers.sim.cell import EpisodeConfig, run_episode

EPISODES = (
    EpisodeConfig(scenario="C4", seed=14, target_arm="left", variant="hand", render=False),
    EpisodeConfig(scenario="C3", seed=13, target_arm="right", variant="towel", render=False),
    EpisodeConfig(scenario="rack", seed=16, render=False),
    EpisodeConfig(scenario="C2", seed=12, render=False),
)


def main() -> None:
    digest = hashlib.sha256()
    t0 = time.perf_counter()
    for cfg in EPISODES:
        t = time.perf_counter()
        truths: list = []
        res = run_episode(cfg, lambda frame, truth, into=truths: into.append(truth))
        took = time.perf_counter() - t
        for truth in truths:
            digest.update(repr(truth).encode())
        config = {k: v for k, v in res.config.items() if k != "cell_path"}
        digest.update(repr(dataclasses.replace(res, wall_seconds=0.0, config=config)).encode())
        print(f"{cfg.scenario:5s} seed {cfg.seed}: {len(truths)} frames, {took:.1f} s", flush=True)
    print(f"total {time.perf_counter() - t0:.1f} s; truths digest {digest.hexdigest()[:16]}")


if __name__ == "__main__":
    main()
