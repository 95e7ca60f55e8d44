"""The tick's two lanes, before and after F_θ moved beside the top view's encoder (issue #11),
timed in one process, round after round, so that the machine's speed (which moves 2× within
an hour here) hits both alike.

- ``before``: the schedule up to 52e6f3f — the top view on the worker lane while this thread
  encodes the wrists and draws both arms' maps; then the two arms' F_θ, one per lane.
- ``after``: :meth:`monitor.patch.PatchMonitor._on_lanes` — the maps and each arm's F_θ go to
  whichever lane is free once their inputs exist (F_θ needs the wrist latents only).

Both on the shipped checkpoint (light F_θ) and on an untrained paper-sized F_θ, stride 1, the
first recording of DATA's train split; the same decisions either way (the test suite checks
the schedule against one lane), so only the time is compared.

    python docs/results/speed/lanes_schedule_ab.py DATA [ROUNDS] [TICKS]
"""

from __future__ import annotations

import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

from monitor import DEFAULT_CHECKPOINT
from monitor.dynamics import DynamicsConfig
from monitor.patch import PatchMonitor, _Task, _two_lanes
from monitor.speed import load_average, machine, untrained_patch
from patchmon.dataset import Dataset
from patchmon.recording import RecordingReader


def before(self, frame, ok_arms, k, encode, actions):
    """The schedule before: encoders | wrists + maps, then F_θ one arm per lane (pinned)."""
    n = 1 + len(ok_arms)
    tasks = [
        _Task("first", lambda done: encode(0, k, threads=1), pin="lane"),
        _Task("rest", lambda done: encode(k, n, threads=1), pin="here"),
        _Task("maps", lambda done: self._maps(frame, ok_arms), after=("rest",), pin="here"),
    ]
    for j, arm in enumerate(ok_arms):

        def run(done, arm=arm, i=1 + j):
            z = np.concatenate([p for p in (done["first"], done["rest"]) if p is not None])
            window = self._window(arm, z[0].astype(np.float32), z[i].astype(np.float32),
                                  actions[arm])  # fmt: skip
            return self._predict(arm, window, 1)

        pin = "lane" if j == 0 else "here"
        tasks.append(_Task(f"F:{arm}", run, after=("first", "rest", "maps"), pin=pin))
    done, _ = _two_lanes(tasks)
    z = np.concatenate([p for p in (done["first"], done["rest"]) if p is not None])
    return z, done["maps"], {arm: done[f"F:{arm}"] for arm in ok_arms}


def main() -> int:
    data = Path(sys.argv[1])
    rounds = int(sys.argv[2]) if len(sys.argv) > 2 else 6
    ticks = int(sys.argv[3]) if len(sys.argv) > 3 else 15
    torch.set_num_threads(2)
    rec = data / Dataset.open(data).entries("train")[0]["path"]
    reader = RecordingReader(rec)
    frames = [rf.frame for _, rf in zip(range(5 + ticks), reader.frames(), strict=False)]
    mons = {}
    for name, make in (
        ("shipped (light F_θ)", lambda: PatchMonitor.from_checkpoint(DEFAULT_CHECKPOINT)),
        ("paper-sized F_θ", lambda: untrained_patch(reader.cell, DynamicsConfig.paper())),
    ):
        for sched in ("before", "after"):
            mon = make()
            if sched == "before":
                mon._on_lanes = before.__get__(mon)
            assert mon.lanes() == 2
            mons[(name, sched)] = mon
    ms: dict[tuple[str, str], list[float]] = {key: [] for key in mons}
    print(f"machine: {machine()}, load average {load_average()}")
    for r in range(rounds):
        keys = list(mons)
        for key in keys[r % 2 :] + keys[: r % 2]:  # the order alternates round by round
            mon = mons[key]
            mon.reset()
            for f in frames[:5]:
                mon.step(f)
            t0 = time.perf_counter()
            for f in frames[5:]:
                mon.step(f)
            ms[key].append(1e3 * (time.perf_counter() - t0) / ticks)
    print(f"load average after {load_average()}; ms a tick (stride 1), {rounds} rounds × "
          f"{ticks} ticks: median [each round]")  # fmt: skip
    for name in dict.fromkeys(n for n, _ in mons):
        b, a = ms[(name, "before")], ms[(name, "after")]
        ratio = [x / y for x, y in zip(b, a, strict=True)]
        print(f"{name:<22} before {statistics.median(b):6.1f} {[round(x, 1) for x in b]}")
        print(f"{'':<22} after  {statistics.median(a):6.1f} {[round(x, 1) for x in a]}")
        print(f"{'':<22} before / after per round: median {statistics.median(ratio):.2f} "
              f"(min {min(ratio):.2f}, max {max(ratio):.2f})")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
