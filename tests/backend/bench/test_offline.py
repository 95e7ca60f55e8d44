"""The offline benchmark end to end on a tiny real dataset (plumbing, not figures): every
Table 1 row is fitted, frozen, scored on the same windows, written out; a second run reuses the
cached features and fitted models; an operating point that moves while scoring is caught."""

from __future__ import annotations

import csv
import json
from dataclasses import asdict

import numpy as np
import pytest

from backend.bench.metrics import ThresholdsChanged
from backend.bench.offline import (
    METHODS,
    PATCH_ROWS,
    OfflineConfig,
    persistence_calibration,
    run_offline,
)
from drivers.sim.dataset import record_episode
from drivers.sim.episode import EpisodeConfig
from monitor.baselines import PCAKMeans
from monitor.dynamics import DynamicsConfig
from monitor.equations import effort_measure
from monitor.patch import PatchMonitor
from patchmon.cell import load_cell
from patchmon.contracts import ARMS
from patchmon.recording import RecordingReader
from patchmon.settings import DEFAULTS


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("bench")
    entries = []
    for split, scenario, seed in (
        ("train", "C1", 11),
        ("train", "C1", 12),
        ("clean", "C1", 21),
        ("eval", "C1", 41),
        ("eval", "C2", 42),
    ):
        cfg = EpisodeConfig(scenario=scenario, seed=seed, seconds=2.5)
        rel = f"{split}/{scenario}_{seed}.mcap"
        record_episode(cfg, root / rel)
        entries.append(
            {
                "path": rel,
                "split": split,
                "episode_id": f"{split}/{scenario}_{seed}",
                "config": asdict(cfg),
            }
        )
    manifest = {
        "version": 1,
        "created": "test",
        "seed": 0,
        "cell": load_cell().to_dict(),
        "episodes": entries,
    }
    (root / "manifest.json").write_text(json.dumps(manifest))
    return root


def _cfg(**kw) -> OfflineConfig:
    base = dict(
        splits=("eval",),
        seeds=(0, 1),
        n_per_subset=3,
        epochs=1,
        dynamics=DynamicsConfig.light(hidden=16, n_res=1),
        workers=1,
        baseline_epochs=1,
        trace=False,
    )
    base.update(kw)
    return OfflineConfig(**base)


def test_offline_benchmark_all_rows(dataset, tmp_path):
    out = tmp_path / "out"
    res = run_offline(dataset, out, _cfg())
    table = (out / "table1.md").read_text()
    for name, clean in METHODS.values():
        assert f"| {name} | {'Yes' if clean else 'No'} |" in table
    assert "Component ablations" in table
    rows = list(csv.DictReader((out / "table1.csv").open()))
    assert {r["method"] for r in rows} == {n for n, _ in METHODS.values()}
    # 2.5 s at 15 Hz = 38 ticks: C1 windows for both tasks; C3/C4 subsets are empty
    cands = res["splits"]["eval"]["candidates"]
    assert cands["towel/C1"] > 0 and cands["cup_rack/C1"] > 0
    assert cands["towel/C4"] == 0 and "towel/C4" in res["splits"]["eval"]["flagged"]
    # the same windows for every method within a seed, with the source episode id
    seen = None
    for key in METHODS:
        w = list(csv.DictReader((out / "windows" / f"eval_{key}.csv").open()))
        assert {r["seed"] for r in w} == {"0", "1"}
        assert all(r["trigger"] in ("0", "1") and r["episode_id"].startswith("eval/") for r in w)
        ids = [(r["seed"], r["episode_id"], r["arm"], r["start_tick"]) for r in w]
        assert seen is None or ids == seen
        seen = ids
    # the per-variant table: every method's trigger rate per (class, task, variant), the
    # rates those windows give (PATCH's column checked against its window file)
    variants = (out / "table1_variants.md").read_text()
    assert all(f" {name} " in variants.splitlines()[0] for name, _ in METHODS.values())
    w = list(csv.DictReader((out / "windows" / "eval_patch.csv").open()))
    for task in ("towel", "cup_rack"):
        rates = [
            np.mean([int(r["trigger"]) for r in w if r["task"] == task and r["seed"] == sd])
            for sd in ("0", "1")
        ]
        row = next(x for x in variants.splitlines() if x.startswith(f"| C1 | {task} | none |"))
        col = variants.splitlines()[0].split(" | ").index("PATCH (full)")
        assert row.split(" | ")[col] == f"{np.mean(rates):.2f} ± {np.std(rates):.2f}"
    run = json.loads((out / "run.json").read_text())
    assert run["fitted"]["pca-kmeans"]["threshold"] > 0
    assert set(run["fitted"]["patch"]["calibration"]) == {"left", "right"}
    assert run["features_computed"] == 5
    # the machine reference, timed at the start and at the end of the run
    ref = run["machine_reference_ms"]
    assert set(ref) == {"before", "after"} and all(v > 0 for v in ref.values())
    # the fitted stall gate: 1.25 × the largest effort either arm shows on D_train's ticks
    # (recomputed from the recordings); the row without the stall refinements keeps 12 N·m
    peak = max(
        effort_measure(rf.frame.arms[arm].tau)
        for rel in ("train/C1_11.mcap", "train/C1_12.mcap")
        for k, rf in enumerate(RecordingReader(dataset / rel).frames())
        if k % DEFAULTS.monitor_stride == 0
        for arm in ARMS
    )
    patch = PatchMonitor.from_checkpoint(out / "models" / "patch_effnet.pt")
    assert 3.0 < peak < 12.0 / 1.25
    assert patch.config.latch.effort_gate == pytest.approx(1.25 * peak, abs=2e-3)
    before = PatchMonitor.from_checkpoint(
        out / "models" / "patch_effnet.pt", **PATCH_ROWS["patch-no-region"][1]
    )
    assert before.config.latch.effort_gate == 12.0
    # a second run: nothing re-encoded, models reused
    res2 = run_offline(dataset, out, _cfg())
    assert res2["features_computed"] == 0
    assert res2["tables"]["eval"] == res["tables"]["eval"]


def test_operating_point_moving_during_scoring_is_caught(dataset, tmp_path, monkeypatch):
    original = PCAKMeans.run_features

    def drifting(self, ep):
        self.threshold = self.threshold * 1.5  # "re-tuning" while scoring
        return original(self, ep)

    monkeypatch.setattr(PCAKMeans, "run_features", drifting)
    with pytest.raises(ThresholdsChanged):
        run_offline(dataset, tmp_path / "o", _cfg(methods=("pca-kmeans",)))


def test_persistence_calibration_is_from_train_residuals(dataset, cell):
    from monitor.features import FeatureStore

    store = FeatureStore(dataset / ".bench_cache", cell, stride=2)
    eps = [store.get(dataset / "train" / f"C1_{s}.mcap") for s in (11, 12)]
    eta, s_eta = persistence_calibration(eps)
    assert np.isfinite(eta) and s_eta > 0
    assert eta > 0.5 * np.log(2 * np.pi)  # the residual floor of a σ = 1 Gaussian


def test_fits_in_a_pool_equal_the_fits_in_one_process(dataset, tmp_path):
    """The baselines and the unlatched rows' ρ_on are fitted in one pool of processes (the
    baselines one job each, ρ_t one job per D_train episode): the same operating points and
    tables as fitted in this process."""
    import shutil

    methods = ("pca-kmeans", "rnd-a", "li")
    one = run_offline(dataset, tmp_path / "one", _cfg(methods=methods))
    shutil.copytree(tmp_path / "one" / "models", tmp_path / "two" / "models")  # same F_θ
    two = run_offline(dataset, tmp_path / "two", _cfg(methods=methods, workers=2))
    f1 = json.loads((tmp_path / "one" / "run.json").read_text())["fitted"]
    f2 = json.loads((tmp_path / "two" / "run.json").read_text())["fitted"]
    assert f1["li"]["rho_on_from_train"] > 0
    for f in (f1, f2):
        del f["li"]["checkpoint"]  # each run's own folder
    assert f1 == f2
    assert one["tables"]["eval"] == two["tables"]["eval"]
    assert "fit_baselines_rho_on" in two["timings_s"]


def test_rows_of_one_checkpoint_share_f_theta_bit_for_bit(dataset, tmp_path, monkeypatch):
    """The scoring processes hand F_θ's outputs between the rows of one checkpoint where their
    inputs are the same bytes (:class:`~monitor.patch.PredictionMemo`): every row's decisions
    and scores equal those of rows that each run F_θ themselves, bit for bit — including the
    ticks where the rows' beliefs differ and the memo must miss. A row of neither block (as
    tools/dev_rows.py adds) is in the table under "Other rows", beside PATCH (full)."""
    import torch

    from backend.bench import offline as off
    from monitor.features import BENCH_ENCODERS

    rows = ("ld", "patch", "patch-memory", "patch-no-region")
    monkeypatch.setitem(off.METHODS, "dev-x", ("dev-x", False))
    monkeypatch.setitem(
        off.PATCH_ROWS, "dev-x", ("effnet", {**PATCH_ROWS["patch"][1], "lam": 0.5}, "model")
    )
    run_offline(dataset, tmp_path / "o", _cfg(methods=(*rows, "dev-x")))
    other = (tmp_path / "o" / "table1.md").read_text().split("**Other rows**")
    assert len(other) == 2 and "**Component ablations**" in other[0]
    assert [ln.split(" | ")[0] for ln in other[1].strip().splitlines()[2:]] == [
        "| PATCH (full)",
        "| dev-x",
    ]
    ckpt = str(tmp_path / "o" / "models" / "patch_effnet.pt")
    recipes = [off.PatchRecipe(k, ckpt, PATCH_ROWS[k][1]) for k in rows]
    store_args = (str(dataset / ".bench_cache"), load_cell().to_dict(), BENCH_ENCODERS, 2)
    threads = torch.get_num_threads()
    try:
        off._scorer_init(store_args, recipes, b"")
        memo = off._SCORER["memo"]
        path = str(dataset / "eval" / "C2_42.mcap")
        _, shared, _, _ = off._score_job(path)
        per_row = memo.calls // len(rows)
        assert memo.hits > 0
        assert memo.calls - memo.hits > per_row  # some ticks' inputs differed between rows
        for m in off._SCORER["methods"].values():
            m.memo = None
        _, alone, _, _ = off._score_job(path)
        # in lockstep or one row after the other (each its own run_features): the same
        ep = off._SCORER["store"].load(path)
        one_by_one = {k: m.run_features(ep) for k, m in off._SCORER["methods"].items()}
    finally:
        torch.set_num_threads(threads)
    for key in rows:
        for arm in ARMS:
            for other in (alone, one_by_one):
                np.testing.assert_array_equal(shared[key][arm][0], other[key][arm][0])
                np.testing.assert_array_equal(shared[key][arm][1], other[key][arm][1])


def test_monitors_together_equal_each_alone(dataset, tmp_path):
    """run_features_together: a batch-path baseline (its own run_features) and stepping PATCH
    rows in lockstep give what each gives alone, in the order asked for."""
    from backend.bench import offline as off
    from monitor.base import run_features_together
    from monitor.features import BENCH_ENCODERS, FeatureStore

    rows = ("patch", "ld")
    run_offline(dataset, tmp_path / "o", _cfg(methods=("pca-kmeans", *rows)))
    ckpt = str(tmp_path / "o" / "models" / "patch_effnet.pt")
    store = FeatureStore(dataset / ".bench_cache", load_cell(), BENCH_ENCODERS, stride=2)
    train = [store.load(dataset / "train" / f"C1_{s}.mcap") for s in (11, 12)]
    pca = PCAKMeans()
    pca.fit_features(train, [store.load(dataset / "clean" / "C1_21.mcap")], store.cell)
    mons = [off.PatchRecipe("patch", ckpt, PATCH_ROWS["patch"][1]).build(), pca]
    mons.append(off.PatchRecipe("ld", ckpt, PATCH_ROWS["ld"][1]).build())
    assert [m.steps_features for m in mons] == [True, False, True]
    ep = store.load(dataset / "eval" / "C2_42.mcap")
    together = run_features_together(mons, ep)
    for m, got in zip(mons, together, strict=True):
        want = m.run_features(ep)
        for arm in ARMS:
            np.testing.assert_array_equal(got[arm][0], want[arm][0])
            np.testing.assert_array_equal(got[arm][1], want[arm][1])
    # each result is its own monitor's: PCA-kmeans' scores are not PATCH's
    assert not np.array_equal(together[1]["left"][1], together[0]["left"][1])


def test_the_machine_reference_is_none_where_it_cannot_be_timed(tmp_path):
    """The reference is an auxiliary figure: a recording it cannot read gives None and says
    why (also logged as a warning), never an error that stops the benchmark."""
    from backend.bench.offline import _MachineReference

    bad = tmp_path / "broken.mcap"
    bad.write_bytes(b"not an mcap file")
    ref = _MachineReference(bad)
    assert ref.both() == {"before": None, "after": None}
    assert ref.error.startswith("machine reference not timed") and "broken.mcap" in ref.error
