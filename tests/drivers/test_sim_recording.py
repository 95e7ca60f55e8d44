"""Simulated episodes → MCAP → frames again; the dataset builder; the CLI."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from drivers.sim.dataset import (
    DatasetSizes,
    build_dataset,
    load_manifest,
    plan_dataset,
    record_episode,
)
from drivers.sim.episode import EpisodeConfig, episode_path_name, run_episode
from patchmon.errors import DatasetError
from patchmon.recording import RecordingReader


def test_sim_episode_round_trips_through_mcap(tmp_path):
    cfg = EpisodeConfig(scenario="C3", seed=31, target_arm="right", seconds=1.0)
    written = []
    run_episode(cfg, lambda f, t: written.append((f, t)))
    path = tmp_path / "ep.mcap"
    result = record_episode(cfg, path, image_format="png")
    assert result.n_frames == len(written) == 30
    reader = RecordingReader(path)
    assert reader.meta["episode"]["scenario"] == "C3"
    assert reader.cell.to_dict()["name"] == "sim-two-piper"
    back = list(reader.frames(strict=True))
    assert len(back) == len(written)
    for (f, t), rf in zip(written, back, strict=True):
        g = rf.frame
        assert g.seq == f.seq and g.t == pytest.approx(f.t, abs=1e-9)
        np.testing.assert_array_equal(g.top, f.top)  # png: lossless, the same episode re-run
        for arm in ("left", "right"):
            np.testing.assert_array_equal(g.wrist[arm], f.wrist[arm])
            np.testing.assert_array_equal(g.arms[arm].q, f.arms[arm].q)
            np.testing.assert_array_equal(g.arms[arm].tau, f.arms[arm].tau)
            np.testing.assert_array_equal(g.policy[arm].chunk, f.policy[arm].chunk)
            assert g.policy[arm].chunk_step == f.policy[arm].chunk_step
            assert g.policy[arm].policy_id == f.policy[arm].policy_id
            if f.policy[arm].samples is not None:
                np.testing.assert_array_equal(g.policy[arm].samples, f.policy[arm].samples)
        assert rf.truth == t
    assert back[-1].extras["/episode/result"]["n_frames"] == 30


def test_dataset_builder_writes_all_splits_with_a_manifest(tmp_path):
    sizes = DatasetSizes(
        train=1, clean=1, eval_per_class=1, rack=1, unseen_per_class=0, unseen_rack=0, seconds=0.5
    )
    plan = plan_dataset(sizes)
    seen = []
    manifest = build_dataset(tmp_path, sizes, workers=1, progress=lambda e, k, n: seen.append(k))
    assert seen == list(range(1, len(plan) + 1))
    assert manifest["splits"] == {"train": 1, "clean": 1, "eval": 7, "unseen": 0}
    ids = [e["episode_id"] for e in manifest["episodes"]]
    assert len(ids) == len(set(ids)) == len(plan)
    seeds = [e["config"]["seed"] for e in manifest["episodes"]]
    assert len(seeds) == len(set(seeds)), "splits must not share episodes"
    for e in manifest["episodes"]:
        r = RecordingReader(tmp_path / e["path"])
        assert r.n_frames == e["n_frames"] == 15
    eval_classes = sorted(
        (e["config"]["scenario"], e["config"]["target_arm"])
        for e in manifest["episodes"]
        if e["split"] == "eval"
    )
    assert eval_classes == sorted(
        [
            ("C1", None),
            ("C2", None),
            ("C3", "left"),
            ("C3", "right"),
            ("C4", "left"),
            ("C4", "right"),
            ("rack", None),
        ]
    )
    assert load_manifest(tmp_path)["version"] == 1
    # resuming keeps what is on disk: nothing is rebuilt
    mtimes = {p: p.stat().st_mtime_ns for p in tmp_path.rglob("*.mcap")}
    build_dataset(tmp_path, sizes, workers=1)
    assert {p: p.stat().st_mtime_ns for p in tmp_path.rglob("*.mcap")} == mtimes
    assert not list(tmp_path.rglob("*.part"))


def test_an_infeasible_seed_is_replaced_and_the_manifest_says_so(tmp_path):
    """Dataset seed 0's unseen C4 on the towel arm (a foam sheet) draws no entry clear of the
    arm from seed 400005: the build takes the next seed 1000 on, names the planned episode and
    why its seed was passed over, and a resumed build keeps the substitute."""
    sizes = DatasetSizes(
        train=0, clean=0, eval_per_class=0, rack=0, unseen_per_class=1, unseen_rack=0, seconds=0.5
    )
    plan = plan_dataset(sizes, seed=0)
    manifest = build_dataset(tmp_path, sizes, seed=0, workers=1)
    assert len(manifest["episodes"]) == len(plan) == 6
    (sub,) = [e for e in manifest["episodes"] if "planned_path" in e]
    assert sub["config"]["scenario"] == "C4" and sub["config"]["target_arm"] == "right"
    assert sub["config"]["seed"] == 401005 and "-s400005" not in sub["path"]
    assert [i["seed"] for i in sub["infeasible_seeds"]] == [400005]
    assert "infeasible" in sub["infeasible_seeds"][0]["why"]
    planned = {str(Path(split) / episode_path_name(c)) for split, c in plan}
    assert sub["planned_path"] in planned and sub["path"] not in planned
    assert RecordingReader(tmp_path / sub["path"]).n_frames == 15
    mtimes = {p: p.stat().st_mtime_ns for p in tmp_path.rglob("*.mcap")}
    again = build_dataset(tmp_path, sizes, seed=0, workers=1)
    assert {p: p.stat().st_mtime_ns for p in tmp_path.rglob("*.mcap")} == mtimes
    assert len(again["episodes"]) == 6


def test_the_stress_split_is_planned_only_when_asked_for():
    assert not any(split == "stress" for split, _ in plan_dataset(DatasetSizes()))
    plan = plan_dataset(DatasetSizes(stress_per_class=1), seed=3)
    stress = [c for split, c in plan if split == "stress"]
    cases = sorted((c.scenario, c.target_arm or "", c.appearance, c.variant or "") for c in stress)
    assert cases == sorted(
        [
            ("C1", "", "drift", ""),
            ("C2", "", "drift", ""),
            ("C2", "", "train", "near"),
            ("C2", "", "train", "near"),
            ("C3", "left", "drift", ""),
            ("C3", "right", "drift", ""),
            ("C4", "left", "drift", ""),
            ("C4", "right", "drift", ""),
            ("C4", "left", "train", "object"),
            ("C4", "right", "train", "object"),
        ]
    )
    seeds = [c.seed for _, c in plan]
    assert len(seeds) == len(set(seeds)), "the stress split must not share an episode"
    # the other splits are the same plan with or without it
    assert [x for x in plan if x[0] != "stress"] == plan_dataset(DatasetSizes(), seed=3)


def test_missing_manifest_says_how_to_build_one(tmp_path):
    with pytest.raises(DatasetError, match="patchmon sim dataset"):
        load_manifest(tmp_path)


def _cli(*args, cwd=None):
    env = dict(os.environ, MUJOCO_GL="egl")
    return subprocess.run(
        [sys.executable, "-m", "backend.cli", *args],
        capture_output=True,
        text=True,
        env=env,
        cwd=cwd,
        timeout=300,
    )


def test_cli_records_and_inspects_an_episode(tmp_path):
    out = tmp_path / "one.mcap"
    r = _cli(
        "sim", "record", "--scenario", "C2", "--seconds", "0.5", "--seed", "3", "--out", str(out)
    )
    assert r.returncode == 0, r.stderr
    assert out.exists() and "C2" in r.stdout
    r = _cli("recording", "info", str(out))
    assert r.returncode == 0, r.stderr
    assert "15 intact" in r.stdout


def test_cli_bad_input_is_one_clear_line(tmp_path):
    r = _cli("sim", "record", "--scenario", "C9", "--out", str(tmp_path / "x.mcap"))
    assert r.returncode == 2
    assert "scenario must be one of" in r.stderr and "Traceback" not in r.stderr
    bad = tmp_path / "bad.mcap"
    bad.write_text("not an mcap")
    r = _cli("recording", "info", str(bad))
    assert r.returncode == 2 and "not an MCAP file" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "x.mcap").exists()


def test_cli_reports_a_truncated_recording_and_its_intact_frames(tmp_path):
    out = tmp_path / "cut.mcap"
    record_episode(EpisodeConfig(scenario="C1", seed=2, seconds=1.0), out)
    data = out.read_bytes()
    out.write_bytes(data[: int(len(data) * 0.6)])
    r = _cli("recording", "info", str(out))
    assert r.returncode == 1
    assert "intact" in r.stdout and "byte" in r.stdout and "Traceback" not in r.stderr
    n = int(r.stdout.split(" intact")[0].split()[-1])
    assert 0 < n < 30


def test_manifest_is_json_with_outcomes(tmp_path):
    sizes = DatasetSizes(
        train=1, clean=0, eval_per_class=0, rack=0, unseen_per_class=0, unseen_rack=0, seconds=0.4
    )
    build_dataset(tmp_path, sizes, workers=1)
    m = json.loads((tmp_path / "manifest.json").read_text())
    (e,) = m["episodes"]
    assert set(e["success"]) == {"left", "right"} and e["split"] == "train" and e["bytes"] > 0


def test_cli_too_short_or_negative_settings_are_one_clear_line(tmp_path):
    r = _cli("sim", "record", "--seconds", "0.01", "--out", str(tmp_path / "x.mcap"))
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "0.033" in r.stderr and not (tmp_path / "x.mcap").exists()
    r = _cli("sim", "dataset", "--train", "-1", "--out", str(tmp_path / "ds"))
    assert r.returncode == 2 and "Traceback" not in r.stderr and "train" in r.stderr
