"""Scoring a monitor on the operator's labels (backend/bench/score.py): on real simulated
recordings (MuJoCo) in a real SQLite store, labels written from the simulator's truth give the
same per-tick truth, the same candidate windows and the same table as the truth; the real PATCH
monitor scored on them; two scorings compared; ``patchmon score`` end to end."""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest

from backend.bench.metrics import class_rates
from backend.bench.offline import OfflineConfig, dataset_labels, label_truth, run_offline
from backend.bench.score import (
    compare_reports,
    label_windows,
    labels_from_truth,
    score_sessions,
)
from backend.bench.windows import arm_class, candidate_windows, decisions, ticks_from_recording
from backend.data.labelled import LabelError, labelled_sessions, labels_to_ticks
from drivers.sim.dataset import record_episode
from drivers.sim.episode import EpisodeConfig
from monitor import DEFAULT_CHECKPOINT, make_monitor
from monitor.dynamics import DynamicsConfig
from monitor.replay import replay
from patchmon.cell import load_cell
from patchmon.contracts import ARMS, InterventionSignal
from patchmon.errors import DatasetError
from patchmon.recording import RecordingReader
from tests.backend.cli.test_cli_errors import assert_one_error, cli
from tests.stand_in import FrameOnlyMonitor

STRIDE = 2


@pytest.fixture(scope="module")
def recordings(tmp_path_factory) -> dict[str, Path]:
    """A C4 episode (right arm blocked, left arm C2) long enough for C4 windows, and a C1
    episode: both rendered, recorded once for the module."""
    root = tmp_path_factory.mktemp("score")
    out = {
        "C4": (
            root / "c4.mcap",
            EpisodeConfig(scenario="C4", target_arm="right", seed=7, seconds=7.0),
        ),
        "C1": (root / "c1.mcap", EpisodeConfig(scenario="C1", seed=2, seconds=2.5)),
    }
    for path, cfg in out.values():
        record_episode(cfg, path)
    return {k: p for k, (p, _) in out.items()}


class Blinker(FrameOnlyMonitor):
    """A stand-in monitor (not PATCH): both arms' y on for 0.4 s of every 2.3 s of session
    time, so the 1 s windows of every class get both decisions; ρ rises with time."""

    name = "blinker"
    on_s = 0.4

    def _step_frame(self, frame):
        on = (frame.t % 2.3) < self.on_s
        return {
            arm: InterventionSignal(
                arm=arm,
                y=on,
                rho=0.01 * frame.t + (0.5 if on else 0.0),
                policy_id=frame.policy[arm].policy_id,
                q=frame.arms[arm].q,
                tau=frame.arms[arm].tau,
            )
            for arm in ARMS
        }


class Silent(Blinker):
    """A stand-in monitor that never triggers."""

    name = "silent"
    on_s = 0.0


def _store_session(store, path: Path, labels=()) -> int:
    sid = store.begin_session(
        cell="sim_two_piper",
        driver="sim",
        monitor="patch",
        checkpoint=None,
        recording=str(path),
        episode={},
        pid=os.getpid(),
    )
    store.end_session(sid)
    for lab in labels:
        store.create_label(by=None, session_id=sid, **lab)
    return sid


def _meta(path: Path) -> dict:
    ep = RecordingReader(path).meta["episode"]
    return {"scenario": ep["scenario"], "target_arm": ep["target_arm"]}


def _tick_times(path: Path) -> np.ndarray:
    return np.array([rf.frame.t for rf in RecordingReader(path).frames(every=STRIDE, images=False)])


@pytest.mark.parametrize("which", ["C4", "C1"])
def test_labels_from_the_truth_give_the_truth_at_every_tick(recordings, which):
    path = recordings[which]
    truth = ticks_from_recording(path, STRIDE)
    labels = labels_from_truth(path, STRIDE)
    times = _tick_times(path)
    classes = {}
    for arm in ARMS:
        cls, ticks = labels_to_ticks([lab for lab in labels if lab["arm"] == arm], times)
        assert cls == arm_class(_meta(path), arm, truth[arm])
        assert ticks == truth[arm], f"{which} {arm}"
        classes[arm] = cls
    if which == "C4":
        assert classes == {"left": "C2", "right": "C4"}
        assert any(t.hit for t in truth["right"]) and not any(t.hit for t in truth["left"])
        # one C2 run before the obstacle entered the corridor (maybe none), the C4 run
        assert [lab["cls"] for lab in labels if lab["arm"] == "right"][-1] == "C4"
    else:
        assert classes == {"left": "C1", "right": "C1"}
        assert labels == [
            {"arm": a, "t0": times[0], "t1": times[-1], "cls": "C1"} for a in ("left", "right")
        ]


def _truth_windows(recordings):
    truth = {}
    meta = {}
    for path in recordings:
        truth[str(path)] = ticks_from_recording(path, STRIDE)
        meta[str(path)] = _meta(path)
    return candidate_windows(truth, meta)


def test_stored_labels_from_the_truth_give_the_same_windows_and_table(store, recordings):
    paths = [recordings["C4"], recordings["C1"]]
    sid = {str(p): _store_session(store, p, labels_from_truth(p, STRIDE)) for p in paths}
    lset = labelled_sessions(store, stride=STRIDE)
    assert [s.session_id for s in lset.sessions] == sorted(sid.values()) and not lset.skipped
    ours = label_windows(lset)
    assert {w.source for w in ours} == {"label"}
    theirs = [w for ws in _truth_windows(paths).values() for w in ws]
    key_ours = sorted((w.session_id, w.arm, w.cls, w.start_tick, w.n_ticks) for w in ours)
    key_theirs = sorted((sid[w.episode_id], w.arm, w.cls, w.start_tick, w.n_ticks) for w in theirs)
    assert key_ours == key_theirs
    assert {w.cls for w in ours} == {"C1", "C2", "C4"}

    # the same table: a stand-in monitor's decisions on the truth's windows and on the labels'
    report = score_sessions(store, Blinker(), stride=STRIDE)
    ys = {}
    for p in paths:
        rows = replay(p, Blinker(), stride=STRIDE).rows
        for arm in ARMS:
            ys[(str(p), arm)] = np.array([r["y"] for r in rows if r["arm"] == arm], bool)
    pred = decisions(theirs, ys)
    expected = class_rates(pred, [w.cls for w in theirs])
    assert report.rates == pytest.approx(expected, nan_ok=True)
    assert report.counts["by_source"] == {"label": len(theirs), "intervention": 0, "false_alarm": 0}
    assert 0 < pred.sum() < pred.size, "the stand-in must trigger on some windows, not all"
    for c in ("C1", "C2", "C4"):
        mine = report.triggered[[w.cls == c for w in report.windows]]
        assert 0 < mine.sum() < mine.size, f"{c}: both decisions, or the table tests nothing"


def test_a_boundary_one_tick_off_changes_the_truth_and_the_windows(recordings):
    path = recordings["C4"]
    truth = ticks_from_recording(path, STRIDE)["right"]
    times = _tick_times(path)
    labels = [lab for lab in labels_from_truth(path, STRIDE) if lab["arm"] == "right"]
    first_hit = next(k for k, t in enumerate(truth) if t.hit)
    c4 = next(lab for lab in labels if lab["cls"] == "C4")
    # the C4 label starts half a tick later: it now misses the first hit tick (and only it)
    late = {**c4, "t0": float(times[first_hit] + 0.25 * (times[first_hit + 1] - times[first_hit]))}
    moved = [late if lab is c4 else lab for lab in labels]
    _, ticks = labels_to_ticks(moved, times)
    diff = [k for k in range(len(truth)) if ticks[k] != truth[k]]
    assert diff == [first_hit]
    cands = candidate_windows({"e": {"right": truth}}, None)[("towel", "C4")]
    moved_cands = candidate_windows({"e": {"right": ticks}}, None)[("towel", "C4")]
    assert cands and [w.start_tick for w in moved_cands] != [w.start_tick for w in cands]


def test_the_patch_monitor_scored_on_labels(store, recordings):
    path = recordings["C4"]
    sid = _store_session(store, path, labels_from_truth(path, STRIDE))
    report = score_sessions(store, make_monitor("patch"), stride=STRIDE)
    assert report.sessions == [sid] and report.monitor == "patch"
    by_class = report.counts["by_class"]
    assert by_class["C4"] > 0 and by_class["C2"] > 0 and by_class["C1"] == 0
    assert np.isfinite(report.max_rho).all()
    for m, v in report.rates.items():
        assert np.isnan(v) == (m in ("FPR_C1", "FPR_C3")), m
    # the decisions are the monitor's: replayed alone, its y over each window says the same
    rows = replay(path, make_monitor("patch"), stride=STRIDE).rows
    for w, p, r in zip(report.windows, report.triggered, report.max_rho, strict=True):
        mine = [x for x in rows if x["arm"] == w.arm][w.start_tick : w.stop_tick]
        assert bool(p) == any(x["y"] for x in mine)
        assert r == pytest.approx(max(x["rho"] for x in mine))
    d = report.to_dict()
    json.dumps(d, allow_nan=False)
    assert len(d["windows"]) == len(report.windows) and d["counts"]["by_source"]["label"] > 0
    table = report.table()
    assert "TPR_C4 ↑" in table and f"({by_class['C4']})" in table and "from labels" in table


def test_compare_names_the_false_alarms_removed_and_the_detections_lost(store, recordings):
    path = recordings["C4"]
    _store_session(store, path, labels_from_truth(path, STRIDE))
    lset = labelled_sessions(store, stride=STRIDE)
    cur = score_sessions(lset, Blinker(), stride=STRIDE)
    cand = score_sessions(lset, Silent(), stride=STRIDE)
    cmp = compare_reports(cur, cand)
    neg = sum(bool(p) for w, p in zip(cur.windows, cur.triggered, strict=True) if w.cls != "C4")
    pos = sum(bool(p) for w, p in zip(cur.windows, cur.triggered, strict=True) if w.cls == "C4")
    assert neg > 0 and pos > 0
    assert cmp["changes"] == {
        "false_alarm_removed": neg,
        "false_alarm_added": 0,
        "detection_lost": pos,
        "detection_gained": 0,
    }
    assert cmp["n_matched"] == len(cur.windows) and not cmp["current_only"]
    assert len(cmp["changed"]) == neg + pos
    assert cmp["candidate"]["rates"]["TPR_C4"] == 0.0
    assert cmp["delta"]["TPR_C4"] == pytest.approx(-cur.rates["TPR_C4"])
    back = compare_reports(cand, cur)["changes"]
    assert back["false_alarm_added"] == neg and back["detection_gained"] == pos
    json.dumps(cmp, allow_nan=False)


def test_no_labelled_session_is_a_clear_error(store, recordings):
    _store_session(store, recordings["C1"])  # no label
    with pytest.raises(LabelError, match="no labelled session"):
        score_sessions(store, Blinker(), stride=STRIDE)


def test_patchmon_score_end_to_end(capsys, db_url, store, recordings, tmp_path):
    path = recordings["C1"]
    sid = _store_session(store, path, labels_from_truth(path, STRIDE))
    out = tmp_path / "out"
    code, stdout, err = cli(
        capsys,
        "score",
        "--checkpoint",
        DEFAULT_CHECKPOINT,
        "--url",
        db_url,
        "--sessions",
        str(sid),
        "--out",
        out,
    )
    assert code == 0, err
    assert "FPR_C1 ↓" in stdout and "from labels" in stdout
    score = json.loads((out / "score.json").read_text())
    n = score["counts"]["n_windows"]
    assert n > 0 and score["counts"]["by_class"]["C1"] == n and score["sessions"] == [sid]
    lines = (out / "windows.csv").read_text().splitlines()
    assert lines[0].startswith("session_id,arm,task,cls,source") and len(lines) == n + 1
    assert f"{n} windows from 1 sessions" in stdout

    code, _, err = cli(
        capsys,
        "score",
        "--checkpoint",
        DEFAULT_CHECKPOINT,
        "--url",
        db_url,
        "--sessions",
        str(sid),
        "--out",
        out,
    )
    assert_one_error(code, err, "exists")
    code, _, err = cli(
        capsys, "score", "--checkpoint", DEFAULT_CHECKPOINT, "--url", db_url, "--sessions", "999"
    )
    assert_one_error(code, err, "999")
    code, _, err = cli(
        capsys, "score", "--checkpoint", DEFAULT_CHECKPOINT, "--url", db_url, "--sessions", "1,x"
    )
    assert_one_error(code, err, "--sessions")
    bad = tmp_path / "bad.pt"
    bad.write_text("not a checkpoint")
    code, _, err = cli(capsys, "score", "--checkpoint", bad, "--url", db_url)
    assert_one_error(code, err, "bad.pt")


def test_patchmon_score_without_labels(capsys, db_url, store, recordings):
    _store_session(store, recordings["C1"])
    code, _, err = cli(capsys, "score", "--checkpoint", DEFAULT_CHECKPOINT, "--url", db_url)
    assert_one_error(code, err, "no labelled session")


# --------------------------------------------------------------------------- bench offline


@pytest.fixture(scope="module")
def labelled_dataset(tmp_path_factory, recordings) -> Path:
    """A dataset folder like the dashboard's export: two short (1.5 s) C1 train episodes, the
    module's C4 and C1 recordings as eval, and a labels.json written from the eval episodes'
    truth."""
    root = tmp_path_factory.mktemp("offline_labels")
    entries, windows = [], []
    for seed in (11, 12):
        cfg = EpisodeConfig(scenario="C1", seed=seed, seconds=1.5)
        rel = f"train/C1_{seed}.mcap"
        record_episode(cfg, root / rel)
        entries.append({"path": rel, "split": "train", "episode_id": rel, "config": asdict(cfg)})
    for name in ("C4", "C1"):
        rel = f"eval/{name}.mcap"
        (root / "eval").mkdir(exist_ok=True)
        shutil.copyfile(recordings[name], root / rel)
        ep = RecordingReader(root / rel).meta["episode"]
        entries.append({"path": rel, "split": "eval", "episode_id": rel, "config": ep})
        windows += [{"episode_id": rel, **lab} for lab in labels_from_truth(root / rel, STRIDE)]
    manifest = {"version": 1, "created": "test", "seed": 0, "cell": load_cell().to_dict()}
    (root / "manifest.json").write_text(json.dumps({**manifest, "episodes": entries}))
    (root / "labels.json").write_text(json.dumps({"windows": windows}))
    return root


def test_bench_offline_on_labels_written_from_the_truth_gives_the_truth_table(
    labelled_dataset, tmp_path
):
    out = tmp_path / "out"
    base = dict(
        splits=("eval",),
        methods=("patch",),
        seeds=(0, 1),
        n_per_subset=4,
        epochs=1,
        dynamics=DynamicsConfig.light(hidden=16, n_res=1),
        workers=1,
        trace=False,
    )
    sim = run_offline(labelled_dataset, out, OfflineConfig(**base))
    labels = run_offline(labelled_dataset, out, OfflineConfig(**base, truth="labels"))
    a, b = sim["splits"]["eval"], labels["splits"]["eval"]
    assert (a["truth"], b["truth"]) == ("sim", "labels")
    assert b["candidates"] == a["candidates"] and b["n_episodes"] == a["n_episodes"] == 2
    assert b["candidates"]["towel/C4"] > 0 and b["candidates"]["cup_rack/C2"] > 0
    assert json.dumps(b["summary"]) == json.dumps(a["summary"])  # NaN where a class is absent
    table = labels["tables"]["eval"]
    assert table.startswith(sim["tables"]["eval"])
    n = sum(a["candidates"].values())
    assert f"Windows from labels: {n} candidate windows" in table and "2 labelled episodes" in table
    assert "Windows from labels" not in sim["tables"]["eval"]
    assert (out / "windows" / "eval_patch.csv").is_file()


def test_label_files_that_cannot_be_used_are_clear_errors(labelled_dataset, tmp_path):
    manifest = json.loads((labelled_dataset / "manifest.json").read_text())
    with pytest.raises(DatasetError, match="no labels.json"):
        dataset_labels(tmp_path, manifest)
    (tmp_path / "labels.json").write_text(json.dumps({"windows": [{"episode_id": "x"}]}))
    with pytest.raises(DatasetError, match="without episode_id, arm"):
        dataset_labels(tmp_path, manifest)
    lab = {"episode_id": "eval/none", "arm": "left", "t0": 0, "t1": 1, "cls": "C1"}
    (tmp_path / "labels.json").write_text(json.dumps({"windows": [lab]}))
    with pytest.raises(DatasetError, match="manifest lacks"):
        dataset_labels(tmp_path, manifest)
    got = dataset_labels(labelled_dataset, manifest)
    assert set(got) == {"eval/C4.mcap", "eval/C1.mcap"}
    # the truth of the labelled episodes only, read from their labels at the monitor's ticks
    eps = [e for e in manifest["episodes"] if e["split"] == "eval"]
    only_c4 = {"eval/C4.mcap": got["eval/C4.mcap"]}
    truth = label_truth(eps, labelled_dataset, only_c4, STRIDE)
    assert list(truth) == ["eval/C4.mcap"]
    assert truth["eval/C4.mcap"] == ticks_from_recording(labelled_dataset / "eval/C4.mcap", STRIDE)


def test_bench_offline_truth_option_is_checked(capsys, tmp_path):
    code, _, err = cli(capsys, "bench", "offline", "--out", tmp_path / "o", "--truth", "gt")
    assert_one_error(code, err, "--truth")
