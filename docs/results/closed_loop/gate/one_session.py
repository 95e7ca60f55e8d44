"""One Table 2 session (a C4 hand on the right arm's path, the study's seed) with PATCH from a
checkpoint, optionally with PatchConfig changes — how the fitted stall gate was checked in the
closed loop (README.md here).

    python docs/results/closed_loop/gate/one_session.py SEED [--changes JSON] [--record REC]
        [--checkpoint CKPT]

``--changes`` as the bench rows, e.g. ``'{"latch": {"effort_gate": 9.965}}'``. Prints the
router's transitions and the session's score (the fields Table 2 counts).
"""

from __future__ import annotations

import argparse
import json
from dataclasses import asdict, replace
from pathlib import Path

import torch
from backend.executor import ExecutorConfig
from backend.sim_session import run_sim_session

from backend import closed_loop as cl
from monitor import make_monitor


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("seed", type=int)
    ap.add_argument("--changes", default="{}")
    ap.add_argument("--record", type=Path)
    ap.add_argument("--checkpoint", type=Path)
    a = ap.parse_args()
    torch.set_num_threads(1)
    ep = cl.Episode(
        kind="disturbed",
        scenario="C4",
        variant="hand",
        target_arm="right",
        task="both",
        seed=a.seed,
    )
    cfg = ep.config(seconds=30.0)
    mon = make_monitor("patch", checkpoint=a.checkpoint)
    changes = json.loads(a.changes)
    if "latch" in changes:
        changes["latch"] = replace(mon.config.latch, **changes["latch"])
    mon = mon.with_config(belief_fill="memory", **changes)  # as the study's PATCH
    print(mon.config.latch, flush=True)
    mon.reset()
    res = run_sim_session(cfg, mon, executor=ExecutorConfig(approve_after_s=1.0), record=a.record)
    out = cl.score_session(ep, res)
    for e in res.events:
        print(f"{e.t:6.2f} {e.arm} {e.from_mode} -> {e.to_mode} {e.reason}")
    d = asdict(out)
    keys = ("modes", "why", "t_hit", "t_hold", "t_clear", "t_resume", "completed")
    print(json.dumps({k: d[k] for k in keys}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
