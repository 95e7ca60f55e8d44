"""One arm's latch inputs per monitor tick of a recording: ρ_t, ρ of ψ without the self-motion
discount, mean S_t over the corridor and over the region, the region, ψ over the region being
counted, the rise count and its gating, the effort measure, and the ground truth.

    python docs/results/offline_dev2/trace_arm.py REC CKPT ARM [T0 T1] [--changes JSON]

``--changes`` overrides PATCH settings as the bench's rows do, e.g.
``'{"latch": {"rise_hold": false}}'``. Used to diagnose the development misses
(docs/results/offline_dev2/README.md).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from monitor.equations import effort_measure, psi
from monitor.patch import PatchMonitor
from patchmon.recording import RecordingReader


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("recording", type=Path)
    ap.add_argument("ckpt", type=Path)
    ap.add_argument("arm")
    ap.add_argument("t0", type=float, nargs="?", default=0.0)
    ap.add_argument("t1", type=float, nargs="?", default=1e9)
    ap.add_argument("--changes", default="{}")
    a = ap.parse_args()
    mon = PatchMonitor.from_checkpoint(a.ckpt, **json.loads(a.changes))
    cal = mon.calibration[a.arm]
    reader = RecordingReader(a.recording)
    mon.reset()
    for k, rf in enumerate(reader.frames()):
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
        mem = mon._arm[a.arm].region_mem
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
