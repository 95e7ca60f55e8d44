"""One C4 rollout of the learned ACT-style policy: its chunk and MC-dropout chunk samples drawn
on the top view, and over time FIPER-style's ACE (windowed, against its conformal threshold)
beside PATCH's corridor evidence ρ (against ρ_on).

    python docs/results/offline_learned/c4_figure.py --data DATA --fiper FIPER.pt \
        --patch PATCH.pt [--episode eval/...] [--out docs/results/offline_learned/c4_learned.png]

DATA is a learned-policy dataset (`patchmon sim dataset --policy learned`), FIPER.pt a
FIPER-style monitor fitted on it (`bench closed-loop --policy learned` keeps it in
OUT/models/fiper.pt; without --fiper it is fitted here on DATA's D_train / D_clean) and
PATCH.pt the PATCH checkpoint fitted on it (`bench offline --policy
learned` keeps it in OUT/models/patch_effnet.pt). Default episode: the first eval C4 episode of
the towel arm with a hand.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from monitor.base import load_monitor  # noqa: E402
from monitor.baselines import ACE_QUANTUM, window_sum  # noqa: E402
from monitor.features import FeatureStore  # noqa: E402
from monitor.geometry import CellGeometry  # noqa: E402
from monitor.replay import replay  # noqa: E402
from patchmon.contracts import ARMS  # noqa: E402
from patchmon.dataset import Dataset  # noqa: E402
from patchmon.recording import RecordingReader  # noqa: E402


def pick_episode(ds: Dataset, arm: str) -> str:
    for e in ds.entries("eval"):
        c = e["config"]
        if c["scenario"] == "C4" and c["target_arm"] == arm and e["scenario"]["variant"] == "hand":
            return e["path"]
    raise SystemExit(f"no eval C4 hand episode of the {arm} arm in {ds.root}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--fiper", type=Path, default=None)
    ap.add_argument("--patch", type=Path, required=True)
    ap.add_argument("--episode", default=None, help="path inside DATA (default: see above)")
    ap.add_argument("--arm", default="right")
    ap.add_argument("--out", type=Path, default=Path(__file__).with_name("c4_learned.png"))
    a = ap.parse_args()

    ds = Dataset.open(a.data).require_policy("learned")
    rel = a.episode or pick_episode(ds, a.arm)
    path = ds.root / rel
    k_arm = ARMS.index(a.arm)

    # FIPER-style's ACE leg, from the same cached features the benchmark scores
    if a.fiper is None:
        from monitor.baselines import FIPERStyle

        fiper = FIPERStyle()
        fiper.fit(ds, workers=2)
        fiper.freeze()
    else:
        fiper = load_monitor(a.fiper)
    store = FeatureStore(ds.root / ".bench_cache", ds.cell, tuple(fiper.encoders), stride=2)
    store.ensure([path], workers=1)
    ep = store.load(path)
    _, ace = fiper._tick_raw(ep)
    ace_w = window_sum(ace, fiper.window)[:, k_arm] * ACE_QUANTUM
    ace_tick = ace[:, k_arm] * ACE_QUANTUM
    tau = fiper.tau_ace[a.arm] * ACE_QUANTUM
    t_feat = np.asarray(ep.base.t, dtype=float)

    # PATCH's ρ on every monitor tick of the recording
    patch = load_monitor(a.patch)
    rows = [r for r in replay(path, patch, stride=patch.config.stride).rows if r["arm"] == a.arm]
    t_p = np.array([r["t"] for r in rows])
    rho = np.array([r["rho"] for r in rows], dtype=float)
    y = np.array([r["y"] for r in rows], dtype=bool)
    present = np.array([r.get("gt_present", 0) for r in rows], dtype=bool)
    rho_on = patch.config.latch.rho_on

    # frames with the chunk and its samples on the top view
    reader = RecordingReader(path)
    frames = [rf.frame for rf in reader.frames()]
    geo = CellGeometry(reader.cell)
    kin = geo.kins[a.arm]
    onset = next((t for t, p in zip(t_p, present, strict=True) if p), t_p[len(t_p) // 3])
    trig = next((t for t, v in zip(t_p, y, strict=True) if v), None)
    show = [onset - 1.0, onset + 0.5, (trig if trig is not None else onset + 1.5), t_p[-1] - 1.0]
    fig = plt.figure(figsize=(16, 8.5))
    gs = fig.add_gridspec(2, 4, height_ratios=[1.15, 1])
    for i, ts in enumerate(show):
        f = min(frames, key=lambda fr: abs(fr.t - ts))
        ax = fig.add_subplot(gs[0, i])
        ax.imshow(f.top)
        ctx = f.policy[a.arm]
        for s in [] if ctx.samples is None else ctx.samples:
            uv, _ = geo.top.project(kin.tcp_path(s[::4]))
            ax.plot(uv[:, 0], uv[:, 1], "-", color="tab:orange", lw=1.0, alpha=0.8)
        uv, _ = geo.top.project(kin.tcp_path(ctx.chunk[::4]))
        ax.plot(uv[:, 0], uv[:, 1], "-", color="cyan", lw=2.0)
        h, w = f.top.shape[:2]
        ax.set_xlim(0, w)
        ax.set_ylim(h, 0)  # samples that leave the view are cut at its edge
        ax.set_title(f"t = {f.t:.1f} s", fontsize=10)
        ax.set_axis_off()
    ax = fig.add_subplot(gs[1, :2])
    ax.plot(t_feat, ace_w, color="tab:orange", label=f"ACE summed over w = {fiper.window}")
    ax.plot(t_feat, ace_tick * fiper.window, color="tab:orange", lw=0.6, alpha=0.5,
            label="per-tick ACE × w")  # fmt: skip
    if np.isfinite(tau):
        ax.axhline(tau, color="k", ls="--", lw=1, label="conformal threshold τ_ACE (D_clean)")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("bits")
    ax.set_title("FIPER-style: action-chunk entropy of the learned policy's samples")
    ax.legend(fontsize=8)
    ax2 = fig.add_subplot(gs[1, 2:])
    ax2.plot(t_p, rho, color="tab:blue", label="ρ (corridor evidence)")
    ax2.axhline(rho_on, color="k", ls="--", lw=1, label="ρ_on")
    ax2.fill_between(t_p, 0, 1, where=y, color="tab:red", alpha=0.15, label="y = 1 (PATCH)")
    ax2.fill_between(t_p, 0, 0.05, where=present, color="tab:green", alpha=0.5,
                     label="obstacle present (truth)")  # fmt: skip
    ax2.set_ylim(0, 1)
    ax2.set_xlabel("t (s)")
    ax2.set_title("PATCH")
    ax2.legend(fontsize=8)
    for axx in (ax, ax2):
        axx.axvline(onset, color="tab:green", lw=1)
    fig.suptitle(
        f"learned ACT policy, {rel} ({a.arm} arm): chunk (cyan) and its MC-dropout samples "
        "(orange) on the top view",
        fontsize=11,
    )
    fig.tight_layout()
    a.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(a.out, dpi=90)
    print(f"wrote {a.out}  (episode {rel}; τ_ACE {tau:.2f} bits; ρ_on {rho_on})")


if __name__ == "__main__":
    main()
