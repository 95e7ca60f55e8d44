"""Per-monitor-tick diagnosis of one closed-loop PATCH session (issue #9, development splits).

    python docs/results/closed_loop/dev/diag.py SCENARIO VARIANT ARM SEED OUT.json [k=v ...]

Dumps, per monitor tick of the target arm: the router mode, rho, y, the latch counters, and —
inside the latched evidence region K (else the corridor) — mean psi, X, S, P, the latent
distances (mean squared over channels) of the observation z, the belief b_{t-1}, the
prediction mu and the pre-event observation z_pre (the last tick before the disturbance
appeared); plus the sim's object poses (obstacle, towel vertex displacement since the pre-event
tick, the arm's joints vs the held pose). ``k=v`` are PatchConfig changes (belief_fill=...).
"""

from __future__ import annotations

import contextlib
import json
import sys

import numpy as np
import torch
from backend.executor import ExecutorConfig
from backend.sim_session import run_sim_session

from drivers.sim.episode import EpisodeConfig
from drivers.sim.skills import present_obstacles
from monitor import make_monitor


def d2(a, b):
    return ((np.asarray(a) - np.asarray(b)) ** 2).mean(axis=0)


def main() -> None:
    sc, var, arm, seed, out = sys.argv[1:6]
    changes = {}
    for kv in sys.argv[6:]:
        k, v = kv.split("=", 1)
        with contextlib.suppress(json.JSONDecodeError):
            v = json.loads(v)
        changes[k] = v
    torch.set_num_threads(1)
    var = None if var in ("-", "none") else var
    cfg = EpisodeConfig(
        task="both", scenario=sc, variant=var, target_arm=arm, seed=int(seed), seconds=30.0
    )
    mon = make_monitor("patch").with_config(belief_fill="memory", **changes)
    grab = {}
    orig_encode = mon.encoder.encode

    mon.lanes = lambda: 1  # one encoder call a tick, so z[0] is always the top view

    def enc(images, **kw):
        z = orig_encode(images, **kw)
        grab["z"] = np.asarray(z[0], np.float32)
        return z

    mon.encoder.encode = enc
    orig_predict = mon._predict

    def pred(a, st, threads=None):
        grab[f"b_prev_{a}"] = np.asarray(st.b_hist[-1]).copy()
        mu, ls = orig_predict(a, st, threads)
        grab[f"mu_{a}"], grab[f"ls_{a}"] = mu, ls
        return mu, ls

    mon._predict = pred
    cells = {}

    def factory(cell, policies):
        cells["cell"] = cell
        return mon

    rows = []
    state = {"z_pre": None, "towel_pre": None, "q_hold": None, "present_seen": False,
             "z_rise": None, "z_hist": []}  # fmt: skip

    def on_tick(res):
        if not res.signals:
            return
        cell = cells["cell"]
        w = cell.world
        sig = res.signals[arm]
        tr = res.truth.arms[arm] if res.truth else None
        present = bool(tr and tr.event_present)
        z = grab["z"]
        if not present and not state["present_seen"]:
            state["z_pre"] = z.copy()
            state["towel_pre"] = w.towel_vertices().copy()
        state["present_seen"] |= present
        mode = res.decisions[arm].mode
        if mode != "run" and state["q_hold"] is None:
            state["q_hold"] = w.arm_q(arm).copy()
        st = mon._arm[arm]
        state["z_hist"] = (state["z_hist"] + [z.copy()])[-16:]
        if st.latch.y and state["z_rise"] is None:
            state["z_rise"] = z.copy()
        if not st.latch.y:
            state["z_rise"] = None
        K = st.latch.region_rise if st.latch.y and st.latch.region_rise is not None else None
        P = sig.P
        mask = K if K is not None and K.any() else (P > 0.5)
        psi_map = np.clip((sig.e - mon.calibration[arm].eta) / mon.calibration[arm].s_eta, 0, 1)
        b_prev, mu = grab[f"b_prev_{arm}"], grab[f"mu_{arm}"]
        b_now = np.asarray(st.b_hist[-1])
        m = lambda x: float(np.mean(x[mask])) if mask.any() else float("nan")  # noqa: E731
        row = dict(
            t=round(float(res.frame.t), 3),
            mode=mode,
            present=present,
            in_corr=bool(tr and tr.in_corridor),
            rho=float(sig.rho),
            y=bool(sig.y),
            cnt_on=sig.latch.count_on if sig.latch else None,
            cnt_off=sig.latch.count_off if sig.latch else None,
            gated=sig.latch.gated if sig.latch else "",
            nK=int(mask.sum()),
            nP=int((P > 0.5).sum()),
            K_psi=m(psi_map),
            K_X=m(sig.X),
            K_S=m(sig.S),
            K_P=m(P),
            K_e=m(sig.e),
            Pm_X=float((sig.X * P).sum() / (P * P).sum()) if P.sum() else 0.0,
            d_z_bprev=m(d2(z, b_prev)),
            d_z_mu=m(d2(z, mu)),
            d_bprev_mu=m(d2(b_prev, mu)),
            sig_mean=m(np.exp(grab[f"ls_{arm}"]).mean(0)),
        )
        if state["z_pre"] is not None:
            zp = state["z_pre"]
            row.update(
                d_z_zpre=m(d2(z, zp)),
                d_b_zpre=m(d2(b_now, zp)),
                d_mu_zpre=m(d2(mu, zp)),
            )
            tv = w.towel_vertices()
            dv = np.linalg.norm(tv - state["towel_pre"], axis=1)
            row.update(towel_dmax=float(dv.max()), towel_dmean=float(dv.mean()))
        obs = present_obstacles(cell)
        row["obstacles"] = [(o.name, o.kind, [round(float(x), 3) for x in o.pos]) for o in obs]
        q = w.arm_q(arm)
        if state["q_hold"] is not None:
            row["dq_hold"] = float(np.abs(q[:6] - state["q_hold"][:6]).max())
        pol = res.frame.policy[arm]
        row["q_vs_chunk"] = float(np.abs(q[:6] - pol.chunk[pol.chunk_step][:6]).max())
        row["tau"] = float(np.abs(np.asarray(sig.tau)[:6]).max())
        # where is the residual evidence: the top patches of X in the corridor
        XP = sig.X * (P > 0.5)
        top = np.argsort(XP.ravel())[::-1][:6]
        hw = XP.shape[1]
        row["top_X"] = [(int(i // hw), int(i % hw), round(float(XP.ravel()[i]), 3)) for i in top]
        if st.change_event is not None and st.bg is not None:
            ce, nb = st.change_event, d2(z, st.bg)
            peak = float(ce.max())
            row["ev_peak"] = round(peak, 4)
            row["topP"] = [
                dict(ij=(int(i // hw), int(i % hw)), X=round(float(XP.ravel()[i]), 3),
                     now=round(float(nb.ravel()[i]), 4), ev=round(float(ce.ravel()[i]), 4))
                for i in top if XP.ravel()[i] > 0.05
            ]  # fmt: skip
        if K is not None:
            row["K"] = [(int(i), int(j)) for i, j in zip(*np.nonzero(K), strict=True)]
            # per patch of K: psi, S, and the latent distances
            dzb, dzm = d2(z, b_prev), d2(z, mu)
            zp = state["z_pre"] if state["z_pre"] is not None else z
            dzp, dbp = d2(z, zp), d2(b_prev, zp)
            sg = np.exp(grab[f"ls_{arm}"]).mean(0)
            ce = st.change_event if st.change_event is not None else np.zeros_like(dzb)
            zr = state["z_rise"] if state["z_rise"] is not None else z
            now_bg = d2(z, st.bg) if st.bg is not None else np.zeros_like(dzb)
            row["Kp"] = [
                dict(
                    ij=(int(i), int(j)),
                    psi=round(float(psi_map[i, j]), 3),
                    S=round(float(sig.S[i, j]), 3),
                    e=round(float(sig.e[i, j]), 2),
                    z_b=round(float(dzb[i, j]), 4),
                    z_mu=round(float(dzm[i, j]), 4),
                    z_pre=round(float(dzp[i, j]), 4),
                    b_pre=round(float(dbp[i, j]), 4),
                    sig=round(float(sg[i, j]), 4),
                    ratio=round(float(now_bg[i, j] / max(ce[i, j], 1e-9)), 3),
                    # away from the view at the rise, relative to the rise's own change
                    gone=round(float(d2(z, zr)[i, j] / max(float(d2(zr, st.bg)[i, j]), 1e-9)), 3),
                    gone_ev=round(float(d2(z, zr)[i, j] / max(ce[i, j], 1e-9)), 3),
                    still=round(float(d2(z, state["z_hist"][0])[i, j]), 4),
                )
                for i, j in zip(*np.nonzero(K), strict=True)
            ]
        rows.append(row)

    res = run_sim_session(
        cfg,
        None,
        monitor_factory=factory,
        executor=ExecutorConfig(approve_after_s=1.0),
        on_tick=on_tick,
    )
    events = [
        dict(t=e.t, arm=e.arm, frm=e.from_mode, to=e.to_mode, rho=e.rho, reason=e.reason)
        for e in res.events
    ]
    with open(out, "w") as fh:
        json.dump({"success": res.success, "events": events, "rows": rows}, fh, indent=0)
    print("success", res.success)
    for e in events:
        print(f"{e['t']:.2f} {e['arm']} {e['frm']}->{e['to']} rho={e['rho']:.3f}")


if __name__ == "__main__":
    main()
