"""The dashboard's sessions as a LeRobot v3.0 folder (backend/data/export_lerobot.py) and
``patchmon dataset import-lerobot / export-lerobot``: real sessions of the live service on the
simulated cell, a real SQLite database, read back by patchmon's LeRobot reader."""

from __future__ import annotations

import json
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
