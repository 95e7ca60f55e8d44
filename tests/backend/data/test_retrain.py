"""Retraining on the base D_train plus new recordings (backend/data/retrain.py): the training
set by reference, the measured estimate against the data and the fit it estimates, and the fit
itself (fine-tune and from scratch) over real MuJoCo recordings and the real encoder."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import json  # noqa: E402
from pathlib import Path  # noqa: E402

import pytest  # noqa: E402
import torch  # noqa: E402

from backend.data.retrain import estimate, retrain, train_set  # noqa: E402
from drivers.sim.dataset import DatasetSizes, build_dataset  # noqa: E402
from monitor.dynamics import DynamicsConfig  # noqa: E402
from monitor.patch import PatchMonitor, fit_patch  # noqa: E402
from monitor.training import LatentCache, TrainingConfig  # noqa: E402
from patchmon.dataset import Dataset  # noqa: E402
from patchmon.errors import ConfigError, DatasetError  # noqa: E402
from patchmon.recording import RecordingReader  # noqa: E402

torch.set_num_threads(1)

STRIDE = 2
TINY = TrainingConfig(
    dynamics=DynamicsConfig.light(hidden=32, n_res=1), batch_size=8, lr=3e-3, stride=STRIDE
)


def _sizes(train: int) -> DatasetSizes:
    return DatasetSizes(
        train=train,
        clean=0,
        eval_per_class=0,
        rack=0,
        unseen_per_class=0,
        unseen_rack=0,
        seconds=1.5,
    )


@pytest.fixture(scope="module")
def base(tmp_path_factory) -> Path:
    """The base D_train: two real 1.5 s C1 recordings."""
    root = tmp_path_factory.mktemp("base")
    build_dataset(root, _sizes(2), workers=1)
    return root


@pytest.fixture(scope="module")
def sessions(tmp_path_factory) -> list[Path]:
    """Two more recordings of the cell (another seed): the 'sessions labelled clean'."""
    root = tmp_path_factory.mktemp("sessions")
    build_dataset(root, _sizes(2), workers=1, seed=7)
    return Dataset.open(root).paths("train")


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("cache")


@pytest.fixture(scope="module")
def parent(base, cache_dir, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("parent") / "parent.pt"
    fit_patch(
        base,
        out,
        training=TINY.with_changes(epochs=1),
        cache_dir=cache_dir,
        progress=False,
        threads=1,
    )
    return out


def test_train_set_references_the_base_and_the_new_recordings(base, sessions, tmp_path):
    out = tmp_path / "set"
    info = train_set(base, [(11, sessions[0]), sessions[1]], out)
    assert (info["n_base"], info["n_new"], info["episodes"]) == (2, 2, 4)
    assert sorted(p.name for p in out.iterdir()) == ["manifest.json"]  # nothing copied
    ds = Dataset.open(out)
    paths = ds.paths("train", require=True)
    base_paths = [p.resolve() for p in Dataset.open(base).paths("train")]
    assert sorted(paths) == sorted(base_paths + [p.resolve() for p in sessions])
    assert all(p.is_absolute() and p.is_file() for p in paths)
    new = [e for e in ds.entries("train") if e["from"] == "session"]
    assert [e["session_id"] for e in new] == [11, None]
    assert new[0]["episode_id"] == "session-11"
    assert new[0]["n_frames"] == RecordingReader(sessions[0]).n_frames
    assert ds.cell.to_dict() == Dataset.open(base).cell.to_dict()
    # the same inputs give the same manifest (a resumed fit finds its episodes)
    first = (out / "manifest.json").read_text()
    train_set(base, [(11, sessions[0]), sessions[1]], out)
    assert (out / "manifest.json").read_text() == first
    # without a base: the new recordings alone, the cell from the recording
    alone = train_set(None, [sessions[0]], tmp_path / "alone")
    assert (alone["n_base"], alone["n_new"]) == (0, 1)
    assert json.loads((tmp_path / "alone" / "manifest.json").read_text())["cell"]


def test_train_set_refuses_bad_input_clearly(base, sessions, tmp_path):
    with pytest.raises(DatasetError, match="session 3's recording .*missing.mcap"):
        train_set(base, [(3, tmp_path / "missing.mcap")], tmp_path / "a")
    with pytest.raises(DatasetError, match="given twice"):
        train_set(base, [sessions[0], sessions[0]], tmp_path / "b")
    with pytest.raises(DatasetError, match="nothing to train on"):
        train_set(None, [], tmp_path / "c")
    with pytest.raises(DatasetError, match="not found"):
        train_set(tmp_path / "no-dataset", [sessions[0]], tmp_path / "d")


def test_estimate_counts_the_data_and_measures_the_time(
    base, sessions, parent, cache_dir, tmp_path
):
    """The counts are the data's (ticks, cache hits, the windows the fit then trains on); the
    seconds are positive and come from timing here; the fine-tune then starts from the parent
    and encodes exactly the ticks the estimate said."""
    d = tmp_path / "set"
    train_set(base, [(1, sessions[0]), (2, sessions[1])], d)
    est = estimate(d, parent=parent, mode="finetune", epochs=1, cache_dir=cache_dir)
    n = {p: RecordingReader(p).n_frames for p in Dataset.open(d).paths("train")}
    ticks = {p: -(-f // STRIDE) for p, f in n.items()}
    new_ticks = sum(ticks[p.resolve()] for p in sessions)
    assert est["frames"] == sum(n.values()) and est["ticks"] == sum(ticks.values())
    assert est["episodes"] == 4 and est["episodes_cached"] == 2  # the parent's fit cached the base
    assert est["ticks_to_encode"] == new_ticks
    assert est["cache_bytes_new"] > new_ticks * 3 * 128 * 16 * 16 * 2
    assert est["cache_bytes_total"] > est["cache_bytes_new"]
    assert est["epochs"] == 1 and est["lr"] == 3e-4 and est["stride"] == STRIDE
    s = est["seconds_by_stage"]
    assert s["encode"] > 0 and s["train"] > 0
    assert est["seconds"] == pytest.approx(s["encode"] + s["train"], abs=0.02)
    assert est["measured"]["encode_s_per_tick"] > 0 and est["measured"]["train_s_per_window"] > 0
    assert "timed on this machine" in est["measured"]["how"]

    seen: list[tuple] = []
    mon, summary = retrain(
        parent,
        d,
        tmp_path / "child.pt",
        epochs=1,
        cache_dir=cache_dir,
        progress=lambda *a: seen.append(a),
    )
    frames = {arm: a["frames_encoded"] for arm, a in summary["arms"].items()}
    assert frames["left"] == new_ticks and frames["right"] == 0  # the second arm reads the cache
    for a in summary["arms"].values():
        assert a["n_train_windows"] == est["train_windows_per_arm"]
        assert a["n_val_windows"] == est["val_windows_per_arm"]
    assert summary["mode"] == "finetune" and summary["parent"] == str(parent)
    assert summary["init_from"] == str(parent) and summary["lr"] == 3e-4
    assert {st for st, *_ in seen} == {"encode", "train left", "train right"}
    # the cache now holds every episode: nothing left to encode
    again = estimate(d, parent=parent, epochs=1, cache_dir=cache_dir)
    assert again["ticks_to_encode"] == 0 and again["seconds_by_stage"]["encode"] == 0
    # the checkpoint keeps the parent's settings and gate, and says how it was made
    saved = PatchMonitor.from_checkpoint(tmp_path / "child.pt")
    p = PatchMonitor.from_checkpoint(parent)
    assert saved.config.latch.effort_gate == p.config.latch.effort_gate
    assert saved.config.stride == p.config.stride
    assert saved.extra["train_summary"]["mode"] == "finetune"
    enc = LatentCache(cache_dir, saved.encoder, stride=STRIDE)
    assert all((enc.entry_dir(x) / "meta.json").is_file() for x in ticks)


def test_retrain_from_scratch_and_bad_modes(base, parent, cache_dir, tmp_path):
    mon, summary = retrain(
        parent, base, tmp_path / "s.pt", mode="scratch", epochs=1, cache_dir=cache_dir
    )
    assert summary["mode"] == "scratch" and "init_from" not in summary
    assert summary["lr"] == 1e-3
    with pytest.raises(ConfigError, match="mode 'warm' is not one of finetune, scratch"):
        retrain(parent, base, tmp_path / "w.pt", mode="warm")
    with pytest.raises(ConfigError, match="mode"):
        estimate(base, parent=parent, mode="warm")
