"""The feedback bench (backend/bench/feedback.py) on real parts, at its smallest: the plan's
halves; two very short sessions of the real MuJoCo cell through the live service into a real
SQLite store, each recording the monitor version that ran it; labels written from their MCAP
truth and false-alarm labels on the recorded triggers; the real recalibrate, 1-epoch retrain
and compare jobs; the promotion and the next session on the promoted version."""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import pytest

from backend.bench.feedback import (
    CYCLE,
    HALVES,
    SEED_BASE,
    FeedbackConfig,
    choose,
    episode_of,
    format_table,
    plan_sessions,
    run_feedback,
    trigger_runs,
)
from backend.bench.score import labels_from_truth
from backend.data.store import Store
from drivers.sim.dataset import DatasetSizes, build_dataset
from monitor import make_monitor
from patchmon.contracts import ARMS
from patchmon.errors import ConfigError

os.environ.setdefault("MUJOCO_GL", "egl")


def test_plan_halves_and_seeds() -> None:
    plan = plan_sessions(12, seed=3)
    assert [p.seed for p in plan] == [SEED_BASE + 3000 + i for i in range(12)]
    assert [p.half for p in plan] == list(HALVES) * 6
    for half in HALVES:  # each half holds every kind of the cycle once
        kinds = sorted(p.kind for p in plan if p.half == half)
        assert kinds == sorted("-".join(x for x in k if x) for k in CYCLE)
    # the two sessions of a pair are the same kind of episode, never the same world
    for a, b in zip(plan[::2], plan[1::2], strict=True):
        assert a.kind == b.kind and a.seed != b.seed
    assert {p.half for p in plan_sessions(2)} == set(HALVES)
    cfg = episode_of(plan[4], 5.0)
    assert (cfg.scenario, cfg.target_arm, cfg.appearance) == ("C4", "left", "unseen")
    assert (plan[2].kind, episode_of(plan[2], 5.0).variant) == ("C2-near", "near")
    with pytest.raises(ConfigError, match="sessions must be ≥ 2"):
        FeedbackConfig(sessions=1)
    with pytest.raises(ConfigError, match="mode"):
        FeedbackConfig(mode="warm")


def test_choose_needs_no_lost_detection_and_fewer_false_alarms() -> None:
    def c(removed: int, added: int, lost: int) -> dict:
        return {
            "changes": {
                "false_alarm_removed": removed,
                "false_alarm_added": added,
                "detection_lost": lost,
                "detection_gained": 0,
            }
        }

    assert choose({"a": c(3, 0, 1), "b": c(2, 0, 0), "c": c(5, 1, 0)}) == "c"
    assert choose({"a": c(0, 0, 0), "b": c(4, 0, 2)}) is None


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> dict:
    """The whole loop at its smallest: two 2 s sessions (a clean pair) and the next one, a
    1-epoch fine-tune on a one-episode (1.5 s) base D_train plus the calibration half's session. The
    first version is the shipped checkpoint made more sensitive (ρ_on lowered, one frame to
    rise), so its clean arms raise triggers an operator marks as false alarms."""
    root = tmp_path_factory.mktemp("feedback")
    mon = make_monitor("patch")
    latch = dataclasses.replace(mon.config.latch, rho_on=1e-6, rho_off=5e-7, n_on=1, patch_on=1e-6)
    sensitive = root / "sensitive.pt"
    mon.with_config(latch=latch).save(sensitive)
    base = root / "base"  # a D_train of one clean 1.5 s episode (a fit needs 2 episodes)
    build_dataset(base, DatasetSizes(1, 0, 0, 0, 0, 0, seconds=1.5), workers=1)
    out = root / "out"
    cfg = FeedbackConfig(sessions=2, seconds=2.0, epochs=1, checkpoint=sensitive, base_data=base)
    res = run_feedback(out, cfg)
    store = Store(f"sqlite:///{out / 'patchmon.db'}")
    yield {"res": res, "out": out, "store": store}
    store.close()


def test_sessions_record_their_version(run) -> None:
    res, store = run["res"], run["store"]
    first = res["versions"]["shipped"]["id"]
    rows = [store.get_session(s["session_id"]) for s in res["sessions"]]
    assert [r["monitor_version_id"] for r in rows] == [first, first]
    assert [r["episode"]["seed"] for r in rows] == [p.seed for p in plan_sessions(2)]
    assert [r["episode"]["scenario"] for r in rows] == ["C1", "C1"]
    assert all(r["status"] == "ended" and Path(r["recording"]).is_file() for r in rows)
    # the session after the promotion runs the version the compare chose (or the first one)
    nxt = res["next_session"]
    want = res["versions"][res["promoted"]]["id"] if res["promoted"] else first
    assert nxt["monitor_version_id"] == want == store.active_version()["id"]
    assert store.get_session(nxt["session_id"])["monitor_version_id"] == want
    assert nxt["episode"]["scenario"] == "C2"


def test_labels_from_truth_and_false_alarms(run) -> None:
    res, store = run["res"], run["store"]
    rows = [store.get_session(s["session_id"]) for s in res["sessions"]]
    halves = [s["half"] for s in res["sessions"]]
    assert halves == list(HALVES)
    runs = {(r["id"], a): trigger_runs(r["recording"], a) for r in rows for a in ARMS}
    assert any(runs.values())  # the sensitive version triggers on clean arms
    labels = [lab for lab in store.list_labels() if lab["session_id"] in {r["id"] for r in rows}]
    truth = [lab for lab in labels if not lab["false_alarm"]]
    assert res["labels"]["labels"] == len(truth)
    assert sorted((lab["session_id"], lab["arm"], lab["cls"]) for lab in truth) == sorted(
        (r["id"], lab["arm"], lab["cls"]) for r in rows for lab in labels_from_truth(r["recording"])
    )
    assert {lab["cls"] for lab in truth} == {"C1"}  # a clean pair: one C1 label per arm
    # false alarms: exactly the calibration half's trigger runs, as C1 labels of their arm
    fa = sorted(
        (lab["session_id"], lab["arm"], lab["t0"], lab["t1"])
        for lab in labels
        if lab["false_alarm"]
    )
    want = sorted(
        (r["id"], a, t0, t1)
        for r, h in zip(rows, halves, strict=True)
        if h == "calibration"
        for a in ARMS
        for t0, t1 in runs[(r["id"], a)]
    )
    assert fa == want and res["labels"]["false_alarms"] == len(want)
    assert all(lab["cls"] == "C1" for lab in labels if lab["false_alarm"])


def test_jobs_versions_and_table(run) -> None:
    res, out, store = run["res"], run["out"], run["store"]
    cal, held = res["halves"]["calibration"], res["halves"]["heldout"]
    v = res["versions"]
    assert v["recalibrated"]["kind"] == "calibrated" and v["retrained"]["kind"] == "trained"
    assert v["recalibrated"]["parent_id"] == v["retrained"]["parent_id"] == v["shipped"]["id"]
    # recalibration and retraining saw the calibration half only
    assert v["recalibrated"]["data"]["session_ids"] == cal
    assert v["retrained"]["data"]["session_ids"] == cal
    assert v["retrained"]["data"]["epochs"] == 1
    assert v["retrained"]["data"]["episodes"] == {"base": 1, "sessions": 1}
    for name in ("recalibrated", "retrained"):
        c = res["compare"][name]
        assert (c["current_id"], c["candidate_id"]) == (v["shipped"]["id"], v[name]["id"])
        assert set(c["current"]["counts"]["by_source"]) >= {"label", "false_alarm"}
        # scored on the held-out half: no false-alarm label there
        assert c["current"]["counts"]["by_source"]["false_alarm"] == 0
        assert {w["session_id"] for w in c["changed"]} <= set(held)
        assert (
            store.get_version(v[name]["id"])["metrics"]["compare"]["candidate_id"] == v[name]["id"]
        )
    rows = {r["version"]: r for r in res["table"]}
    assert set(rows) == {"shipped", "recalibrated", "retrained"}
    assert (
        rows["shipped"]["n_C1"]
        == res["compare"]["retrained"]["current"]["counts"]["by_class"]["C1"]
        > 0
    )
    assert {"record", "label", "calibrate", "train", "compare recalibrated"} <= set(res["wall"])
    saved = json.loads((out / "feedback.json").read_text())
    assert saved["table"] == json.loads(json.dumps(res["table"]))
    md = (out / "feedback.md").read_text()
    assert md == format_table(res) and "FPR C2" in md and "Wall time" in md
