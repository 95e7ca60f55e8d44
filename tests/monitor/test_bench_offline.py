"""The offline benchmark pipeline end to end on two tiny real episodes (plumbing, not figures)."""

from __future__ import annotations

import csv
import json
from dataclasses import asdict

import torch

from drivers.sim.cell import EpisodeConfig
from drivers.sim.dataset import record_episode
from monitor.bench.offline import run_offline
from monitor.dynamics import DynamicsConfig, LatentDynamics
from monitor.encoders import make_encoder
from monitor.patch import Calibration, PatchConfig, PatchMonitor
from patchmon.contracts import ARMS


def test_offline_benchmark_writes_tables_and_window_scores(cell, tmp_path):
    entries = []
    for cfg in (
        EpisodeConfig(scenario="C1", seed=41, seconds=2.5),
        EpisodeConfig(scenario="C2", seed=42, seconds=2.5),
    ):
        rel = f"eval/{cfg.scenario}_{cfg.seed}.mcap"
        record_episode(cfg, tmp_path / rel)
        entries.append(
            {
                "path": rel,
                "split": "eval",
                "episode_id": f"eval/{cfg.scenario}",
                "config": asdict(cfg),
            }
        )
    (tmp_path / "manifest.json").write_text(json.dumps({"version": 1, "episodes": entries}))
    torch.manual_seed(0)
    models = {arm: LatentDynamics(DynamicsConfig.light(hidden=32, n_res=1)) for arm in ARMS}
    mon = PatchMonitor(
        cell,
        PatchConfig(),
        make_encoder("effnet"),
        models,
        {a: Calibration(2.0, 0.5) for a in ARMS},
    )
    out = tmp_path / "bench"
    res = run_offline(tmp_path, out, {"PATCH tiny": mon}, seeds=(0, 1), n_per_subset=3)
    assert mon.frozen  # operating points frozen before scoring
    table = (out / "table_eval.md").read_text()
    assert "| PATCH tiny | No |" in table and "FPR" in table
    # 2.5 s at 15 Hz = 37 ticks: C1 and C2 windows exist for both tasks, C3/C4 subsets are empty
    assert res["candidates"]["towel/C1"] > 0 and res["candidates"]["cup_rack/C1"] > 0
    assert res["candidates"]["towel/C4"] == 0 and "towel/C4" in res["flagged"]
    rows = list(csv.DictReader((out / "windows_eval_patch_tiny.csv").open()))
    assert {r["seed"] for r in rows} == {"0", "1"}
    assert {r["class"] for r in rows} <= {"C1", "C2"}
    assert all(r["trigger"] in ("0", "1") for r in rows)
