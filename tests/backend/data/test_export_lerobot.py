"""The dashboard's sessions as a LeRobot v3.0 folder (backend/data/export_lerobot.py) and
``patchmon dataset import-lerobot / export-lerobot``: real sessions of the live service on the
simulated cell, a real SQLite database, read back by patchmon's LeRobot reader."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from backend.data.export import ExportError
from backend.data.export_lerobot import export_sessions_lerobot
from backend.runtime.live import LiveConfig, LiveService
from drivers.sim.session import SimSource
from patchmon.dataset import Dataset
from patchmon.errors import OutputExistsError
from patchmon.joint import JointLayout
from patchmon.lerobot_dataset import LeRobotReader
from patchmon.recording import RecordingReader
from tests.backend.cli.test_cli_errors import assert_one_error, cli

FIX = Path(__file__).resolve().parents[2] / "fixtures" / "lerobot"


def _sessions(store, tmp_path: Path, n: int = 2) -> list[int]:
    svc = LiveService(
        store,
        tmp_path / "rec",
        LiveConfig(
            source=SimSource.of(seed=7, seconds=1.0),
            monitor="none",
            realtime=False,
            max_episodes=n,
            pause_s=0,
        ),
    )
    svc.start()
    svc.join(120)
    return sorted(s["id"] for s in store.list_sessions())


def test_sessions_export_as_a_lerobot_dataset(empty_store, tmp_path):
    a, b = _sessions(empty_store, tmp_path)
    out = tmp_path / "lr"
    res = export_sessions_lerobot(empty_store, out, [b, a])
    assert res == {"path": str(out), "n_episodes": 2, "n_frames": 60, "n_segments": 0}
    rows = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [r["patchmon/session_id"] for r in rows] == [b, a]
    assert all(json.loads(r["patchmon/interventions"]) == [] for r in rows)
    reader = LeRobotReader(out)
    ep = reader.episode(reader.episodes_meta[1])
    rec = [rf.frame for rf in RecordingReader(empty_store.get_session(a)["recording"]).frames()]
    layout = JointLayout.bimanual()
    q = layout.from_policy(ep.arrays["observation.state"])
    act = layout.from_policy(ep.arrays["action"])
    for i, f in enumerate(rec):
        for arm in ("left", "right"):
            np.testing.assert_allclose(q[arm][i], f.arms[arm].q, atol=1e-6)
            p = f.policy[arm]  # monitor none: every arm runs its chunk
            np.testing.assert_allclose(act[arm][i], p.chunk[p.chunk_step], atol=1e-6)
    top = next(reader.frames(ep, "observation.images.top"))
    assert top.shape == rec[0].top.shape and np.abs(top.astype(float) - rec[0].top).mean() < 4

    with pytest.raises(OutputExistsError, match="--force"):
        export_sessions_lerobot(empty_store, out, [a])
    sid = empty_store.begin_session(
        cell="c", driver="sim", monitor="none", checkpoint=None, recording=None, episode={}, pid=1
    )
    with pytest.raises(ExportError, match="still running"):
        export_sessions_lerobot(empty_store, tmp_path / "e2", [sid])
    assert not (tmp_path / "e2").exists()


def test_the_cli_imports_and_exports(capsys, empty_store, db_url, tmp_path):
    imp = tmp_path / "imp"
    code, out, err = cli(capsys, "dataset", "import-lerobot", FIX / "v3_h264", "--out", imp)
    assert_one_error(code, err, "320x240", "--resize")
    assert not imp.exists()
    code, out, err = cli(
        capsys, "dataset", "import-lerobot", FIX / "v3_h264", "--out", imp, "--resize",
        "--split", "clean",
    )  # fmt: skip
    assert code == 0, err
    assert "2 episodes, 40 frames" in out and Dataset.open(imp).splits() == {"clean": 2}
    code, out, err = cli(capsys, "dataset", "import-lerobot", FIX / "v3_h264", "--out", imp)
    assert_one_error(code, err, "already exists", "--force")
    lr = tmp_path / "lr"
    code, out, err = cli(
        capsys, "dataset", "export-lerobot", "--data", imp, "--split", "clean", "--out", lr
    )
    assert code == 0, err
    assert "2 episodes, 40 frames, 0 human-intervention segments" in out
    assert len(LeRobotReader(lr)) == 2
    code, out, err = cli(capsys, "dataset", "export-lerobot", "--out", tmp_path / "x")
    assert_one_error(code, err, "give one source")
    code, out, err = cli(
        capsys, "dataset", "export-lerobot", "--db", "--url", db_url, "--out", tmp_path / "y"
    )
    assert_one_error(code, err, "nothing to export")
    code, out, err = cli(capsys, "dataset", "import-lerobot", tmp_path, "--out", tmp_path / "z")
    assert_one_error(code, err, "not a LeRobot dataset")


def _wait(pred, timeout: float = 120.0):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        v = pred()
        if v:
            return v
        time.sleep(0.02)
    raise AssertionError("timed out waiting")


def test_an_approved_human_intervention_of_a_live_session_is_exported_and_reimported(
    capsys, empty_store, tmp_path
):
    """A live C4 session whose box blocks the right arm: the router asks for a human, an
    operator approves through the desk (the dashboard's path), the simulated human clears the
    box and the arm resumes. Exported with ``patchmon dataset export-lerobot --db``, exactly the
    frames the approved human acted on are marked for the right arm (and none of the left's),
    the episode row lists that one segment and the intervention, and patchmon's import reads the
    folder back. The monitor is the executor tests' ground-truth stand-in, as the live tests'."""
    from tests.backend.runtime.test_executor import TruthMonitor

    olga = empty_store.create_user(username="olga", password="a long password 1", role="operator")
    # the resume comes at 8.8 s of sim time; 11 s leaves room for a late approval
    source = SimSource.of(seed=4, seconds=11.0, scenario="C4")
    source.modes = ("human_int",)
    svc = LiveService(
        empty_store,
        tmp_path / "rec",
        LiveConfig(source=source, realtime=False, max_episodes=1, pause_s=0),
        monitor_factory=TruthMonitor,
    )
    source.plan_next("C4", "right", "box")
    svc.start()
    try:
        iid = _wait(lambda: svc.status()["pending"])[0]["id"]
        assert svc.approve(iid, user=olga)["status"] == "approved"
    finally:
        assert svc.join(300)
    (s,) = empty_store.list_sessions()
    assert s["status"] == "ended" and s["outcome"]["interventions"] == 1
    iv = empty_store.get_intervention(iid)
    assert (iv["status"], iv["arm"]) == ("done", "right")
    events = empty_store.list_events(s["id"])
    t_approved = next(e["t"] for e in events if e["kind"] == "approval")
    resume = next(e for e in events if e["kind"] == "resume" and e["arm"] == "right")

    # the frames the approved human acted on, as the executor recorded them
    rec = list(RecordingReader(s["recording"]).frames(images=False))
    assert [rf.frame.seq for rf in rec] == list(range(len(rec)))

    def approved(rf, arm):
        d = (rf.extras.get(f"/router/{arm}") or {}).get("decision") or {}
        return d.get("mode") == "human_int" and d.get("extras", {}).get("approval") == "approved"

    acted = [i for i, rf in enumerate(rec) if approved(rf, "right")]
    assert acted and not any(approved(rf, "left") for rf in rec)
    start, end = acted[0], acted[-1] + 1
    assert acted == list(range(start, end))  # one segment
    assert end == resume["data"]["seq"]  # it ends where the arm resumed its task
    assert abs(start - t_approved * 30) <= 3  # it starts with the operator's approval

    out = tmp_path / "lr"
    code, text, err = cli(
        capsys, "dataset", "export-lerobot", "--db", "--url", empty_store.url, "--out", out
    )
    assert code == 0, err
    assert f"1 episodes, {len(rec)} frames, 1 human-intervention segments" in text
    reader = LeRobotReader(out)
    ep = reader.episode(reader.episodes_meta[0])
    human = ep.arrays["intervention.human"]
    assert human.shape == (len(rec), 2)
    expect = np.zeros(len(rec))
    expect[start:end] = 1
    np.testing.assert_array_equal(human[:, 1], expect)  # right
    np.testing.assert_array_equal(human[:, 0], 0)  # left
    row = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet").to_pylist()[0]
    (seg,) = json.loads(row["interventions"])
    assert (seg["arm"], seg["from_index"], seg["to_index"]) == ("right", start, end)
    assert seg["from_timestamp"] == pytest.approx(rec[start].frame.t - rec[0].frame.t, abs=1e-6)
    assert seg["to_timestamp"] == pytest.approx(rec[end].frame.t - rec[0].frame.t, abs=1e-6)
    (stored,) = json.loads(row["patchmon/interventions"])
    assert (stored["id"], stored["status"], stored["decided_by_name"]) == (iid, "done", "olga")
    assert row["patchmon/session_id"] == s["id"]
    # while the human acts, the action is where the human moved the arm: the next state
    lay = JointLayout.bimanual()
    q = lay.from_policy(ep.arrays["observation.state"])["right"]
    act = lay.from_policy(ep.arrays["action"])["right"]
    np.testing.assert_allclose(act[start:end], q[start + 1 : end + 1], atol=1e-6)

    imp = tmp_path / "imp"
    code, text, err = cli(capsys, "dataset", "import-lerobot", out, "--out", imp)
    assert code == 0, err
    ds = Dataset.open(imp)
    (entry,) = ds.entries("train")
    assert json.loads(entry["interventions"]) == [seg] and entry["n_frames"] == len(rec)
    back = [rf.frame for rf in RecordingReader(ds.paths("train")[0]).frames(images=False)]
    np.testing.assert_allclose(
        np.stack([f.arms["right"].q for f in back]),
        np.stack([rf.frame.arms["right"].q for rf in rec]),
        atol=1e-6,
    )
