"""The labelled-session export (backend/data/export.py): a real dataset folder over real recordings
of the live service, read back by the dataset loader that `patchmon train` uses."""

from __future__ import annotations

import json

import pytest

from backend.data.export import ExportError, export_dataset
from backend.runtime.live import LiveConfig, LiveService
from drivers.sim.session import SimSource
from patchmon.dataset import Dataset
from patchmon.recording import RecordingReader


@pytest.fixture
def store(empty_store):
    return empty_store


def _two_sessions(store, tmp_path):
    svc = LiveService(
        store,
        tmp_path,
        LiveConfig(
            source=SimSource.of(seed=7, seconds=1.0),
            monitor="none",
            realtime=False,
            max_episodes=2,
            pause_s=0,
        ),
    )
    svc.start()
    svc.join(120)
    return sorted(s["id"] for s in store.list_sessions())


def test_labelled_sessions_export_as_a_dataset(store, tmp_path):
    a, b = _two_sessions(store, tmp_path)
    user = store.create_user(username="olga", password="a long password 1", role="operator")
    store.create_label(
        by=user["id"], session_id=a, arm="right", t0=0.2, t1=0.8, cls="C4", note="box on the fold"
    )
    store.create_label(by=user["id"], session_id=b, arm="left", t0=0.0, t1=0.9, cls="C1")
    out = tmp_path / "export"
    res = export_dataset(store, out, None)
    assert res == {
        "path": str(out),
        "n_episodes": 2,
        "n_windows": 2,
        "splits": {"eval": 1, "train": 1},
    }
    ds = Dataset.open(out)
    assert ds.cell.name and len(ds.paths("train", require=True)) == 1
    (ev,) = ds.entries("eval")
    assert ev["config"]["scenario"] == "C4" and ev["config"]["target_arm"] == "right"
    assert ev["labels"][0]["created_by"] == "olga"
    for p in ds.paths(["train", "eval"]):
        assert RecordingReader(p).n_frames == 30
    windows = json.loads((out / "labels.json").read_text())["windows"]
    assert {(w["session_id"], w["cls"], w["note"]) for w in windows} == {
        (a, "C4", "box on the fold"),
        (b, "C1", ""),
    }
    assert not (tmp_path / "export.part").exists()


def test_nothing_to_export_and_a_second_export_are_refused(store, tmp_path):
    with pytest.raises(ExportError, match="nothing to export"):
        export_dataset(store, tmp_path / "e1", None)
    (a, _) = _two_sessions(store, tmp_path)
    res = export_dataset(store, tmp_path / "e2", [a])  # asked for by id: exported unlabelled
    assert res["n_episodes"] == 1 and res["n_windows"] == 0
    with pytest.raises(ExportError, match="exists"):
        export_dataset(store, tmp_path / "e2", [a])
    sid = store.begin_session(
        cell="c", driver="sim", monitor="none", checkpoint=None, recording=None, episode={}, pid=1
    )
    with pytest.raises(ExportError, match="still running"):
        export_dataset(store, tmp_path / "e3", [sid])
    assert not (tmp_path / "e3").exists() and not (tmp_path / "e3.part").exists()
