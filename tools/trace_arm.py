"""Print one arm's latch inputs, tick by tick, as PATCH scores a recording.

How a miss or a false alarm is diagnosed: one line per monitor tick between T0 and T1 with ρ_t,
ρ of ψ without the self-motion discount, the mean S_t over the corridor and over the evidence
region, the region's size, the region being counted for a rise and ψ over it, the rise count
and why a frame was not counted (``gated``), the effort measure, the corridor's size and the
ground truth's ``in_corridor`` (simulated recordings). ``--changes`` overrides PatchConfig
fields as ``tools/dev_rows.py`` rows do, so a candidate change can be traced on the episode it
is meant for before it is scored.

    python tools/trace_arm.py REC.mcap CKPT.pt right [T0 T1] [--changes '{"lam": 0.5}']
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from monitor.equations import effort_measure, psi
from monitor.patch import PatchMonitor
from patchmon.contracts import ARMS
from patchmon.recording import RecordingReader


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="tools/trace_arm.py",
        description="One arm's latch inputs per monitor tick of a recording, scored by PATCH.",
    )
    ap.add_argument("recording", type=Path, help="an .mcap recording")
    ap.add_argument("ckpt", type=Path, help="a PATCH checkpoint")
    ap.add_argument("arm", choices=ARMS, help="the arm to trace")
    ap.add_argument("t0", type=float, nargs="?", default=0.0, help="first time printed (s)")
    ap.add_argument("t1", type=float, nargs="?", default=1e9, help="last time printed (s)")
    ap.add_argument("--changes", default="{}", help="PatchConfig changes as a JSON object")
    a = ap.parse_args(argv)
    for p in (a.recording, a.ckpt):
        if not p.is_file():
            ap.error(f"{p}: no such file")
    try:
        changes = json.loads(a.changes)
    except json.JSONDecodeError as e:
        ap.error(f"--changes: not JSON ({e})")
    if not isinstance(changes, dict):
        ap.error("--changes: expected a JSON object of PatchConfig fields")
    mon = PatchMonitor.from_checkpoint(a.ckpt, **changes)
    cal = mon.calibration[a.arm]
    mon.reset()
    for k, rf in enumerate(RecordingReader(a.recording).frames()):
        if k % mon.config.stride:
            continue
        f = rf.frame
        s = mon.step(f)[a.arm]
        if not a.t0 <= f.t <= a.t1:
            continue
        P = s.P
        ps = psi(s.e, cal.eta, cal.s_eta)
        cor = P > 0.5
        reg = s.R_bar >= mon.config.latch.patch_on
        mem = mon._arm[a.arm].region_mem  # the region counted toward a rise
        mem = mem if mem is not None and mem.any() else None
        truth = rf.truth.arms[a.arm] if rf.truth else None
        print(
            f"{f.t:5.2f} y{int(s.y)} rho {s.rho:.3f} "
            f"rhoPsi {(ps * P).sum() / ((P * P).sum() + 1e-9):.3f} "
            f"Scor {s.S[cor].mean() if cor.any() else 0:.2f} reg {int(reg.sum())} "
            f"Sreg {s.S[reg].mean() if reg.any() else 0:.2f} "
            f"mem {0 if mem is None else int(mem.sum())} "
            f"psiMem {ps[mem].mean() if mem is not None else 0:.2f} "
            f"cnt {s.latch.count_on} {s.latch.gated or '-'} eff {effort_measure(s.tau):.1f} "
            f"cor {int(cor.sum())} gt {int(truth.in_corridor) if truth else '-'}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
