"""Per monitor tick of a recorded session: one arm's latch state, the latched region K_rise,
the external evidence X and ψ over it, its mean S_t, how many patches re-settled, and per K
patch ``ψ / change-now ÷ its event change / change-now ÷ the core's largest change`` — why a
held arm does or does not release (README.md here).

    python docs/results/closed_loop/gate/trace_release.py REC CKPT ARM T0 T1 [JSON]

``JSON``: PatchConfig changes, e.g. ``'{"belief_fill": "memory", "latch": {"effort_gate":
9.965}}'`` (the study runs PATCH with the memory fill).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from monitor import patch as patch_mod
from monitor.equations import effort_measure, latent_change, psi
from monitor.patch import PatchMonitor
from patchmon.recording import RecordingReader


def main() -> int:
    rec, ckpt, arm = sys.argv[1], sys.argv[2], sys.argv[3]
    t0, t1 = float(sys.argv[4]), float(sys.argv[5])
    changes = json.loads(sys.argv[6]) if len(sys.argv) > 6 else {}
    mon = PatchMonitor.from_checkpoint(Path(ckpt), **changes)
    cal = mon.calibration[arm]
    settled_of = patch_mod.PatchMonitor._settled
    last: dict = {}

    def settled(self, st, z, paused):  # what re-settling returned for this arm this tick
        r = settled_of(self, st, z, paused)
        if st is self._arm[arm]:
            last["s"], last["paused"] = r, paused
        return r

    patch_mod.PatchMonitor._settled = settled
    mon.reset()
    for k, rf in enumerate(RecordingReader(Path(rec)).frames()):
        if k % mon.config.stride:
            continue
        f = rf.frame
        s = mon.step(f)[arm]
        if not t0 <= f.t <= t1:
            continue
        st = mon._arm[arm]
        ps = psi(s.e, cal.eta, cal.s_eta)
        K = st.latch.region_rise
        reg = int((s.R_bar >= mon.config.latch.patch_on).sum())
        sm = last.get("s")
        n_set = 0 if sm is None else int(np.sum(sm))
        head = (
            f"{f.t:5.2f} y{int(s.y)} rho {s.rho:.3f} reg {reg} "
            f"settled {n_set} paused {int(bool(last.get('paused')))} "
            f"cnt {s.latch.count_on}/{s.latch.count_off} {s.latch.gated or '-'} "
            f"eff {effort_measure(s.tau):.1f}"
        )
        if K is None:
            print(head)
            continue
        ch = latent_change(st.recent[-1], st.bg)
        ev = st.change_event
        peak = float(ev[K].max())
        per = " ".join(
            f"{v:.2f}/{c / max(e, 1e-9):.2f}/{c / peak:.2f}"
            for v, c, e in zip(ps[K], ch[K], ev[K], strict=True)
        )
        print(
            f"{head} | K {int(K.sum())} X_K {float(s.X[K].mean()):.2f} "
            f"psi_K {float(ps[K].mean()):.2f} S_K {float(s.S[K].mean()):.2f} | {per}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
