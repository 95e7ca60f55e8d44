"""LeRobot datasets both ways against the real lerobot 0.6.1 (skips without it):

- lerobot's ``LeRobotDataset(repo_id, root=OUT)`` loads patchmon's export of recordings of the
  simulated cell, iterates every frame, decodes its videos (H.264 and AV1) and gives back the
  exported values (state, action, efforts, intervention marks, images);
- patchmon imports a dataset lerobot itself wrote (``LeRobotDataset.create`` + ``add_frame`` +
  ``save_episode`` + ``finalize``) with the same values.

Run: ``PYTHONPATH=. /path/to/py312-venv/bin/python -m pytest tests/interop/test_datasets.py``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from patchmon.cell import load_cell
from patchmon.contracts import ARMS
from patchmon.dataset import Dataset
from patchmon.joint import JointLayout
from patchmon.lerobot_dataset import export_lerobot, import_lerobot, recording_episode
from patchmon.recording import RecordingReader

lerobot_dataset = pytest.importorskip("lerobot.datasets.lerobot_dataset")

FIX = Path(__file__).resolve().parents[1] / "fixtures" / "lerobot"


@pytest.fixture(scope="module")
def sim_recordings(tmp_path_factory) -> list[Path]:
    """Two short recordings of the simulated cell (the fixtures' sim frames, as recordings)."""
    out = tmp_path_factory.mktemp("sim") / "ds"
    import_lerobot(FIX / "v3_av1", out, load_cell(), horizon=10)
    return Dataset.open(out).paths("train")


@pytest.mark.parametrize("vcodec", ["h264", "av1"])
def test_lerobot_loads_patchmons_export(sim_recordings, tmp_path, vcodec, interop_figure):
    out = tmp_path / "lr"
    res = export_lerobot(sim_recordings, out, vcodec=vcodec)
    ds = lerobot_dataset.LeRobotDataset("patchmon/export", root=out, video_backend="pyav")
    assert len(ds) == res["n_frames"] == 60 and ds.num_episodes == 2
    assert ds.meta.video_keys == [
        "observation.images.top",
        "observation.images.wrist_left",
        "observation.images.wrist_right",
    ]
    eps = [recording_episode(p) for p in sim_recordings]
    frames = [[rf.frame for rf in RecordingReader(p).frames()] for p in sim_recordings]
    k = 0
    for e, ep in enumerate(eps):
        for i in range(len(ep.timestamps)):
            item = ds[k]
            assert int(item["episode_index"]) == e and int(item["frame_index"]) == i
            for key in ("observation.state", "action", "observation.effort", "intervention.human"):
                np.testing.assert_allclose(item[key].numpy(), ep.arrays[key][i], atol=1e-6)
            top = item["observation.images.top"].numpy()  # (3, h, w) float in [0, 1]
            assert top.shape == (3, 480, 640)
            mae = np.abs(top.transpose(1, 2, 0) * 255.0 - frames[e][i].top).mean()
            assert mae < 4.0, (e, i, mae)
            k += 1
    assert ds.meta.episodes[0]["interventions"] == "[]"
    interop_figure(f"LeRobot loads patchmon's {vcodec} export: frames", len(ds), "frames")


def test_patchmon_imports_what_lerobot_wrote(sim_recordings, tmp_path, interop_figure):
    layout = JointLayout.bimanual()
    features = {
        "observation.state": {"dtype": "float32", "shape": (14,), "names": list(layout.names)},
        "action": {"dtype": "float32", "shape": (14,), "names": list(layout.names)},
        "observation.images.top": {
            "dtype": "video", "shape": (480, 640, 3), "names": ["height", "width", "channels"],
        },
        "observation.images.wrist_left": {
            "dtype": "video", "shape": (240, 320, 3), "names": ["height", "width", "channels"],
        },
        "observation.images.wrist_right": {
            "dtype": "video", "shape": (240, 320, 3), "names": ["height", "width", "channels"],
        },
    }  # fmt: skip
    root = tmp_path / "lr"
    ds = lerobot_dataset.LeRobotDataset.create(
        repo_id="patchmon/written", fps=30, features=features, root=root,
        robot_type="bi_piper_follower",
    )  # fmt: skip
    src = []
    for p in sim_recordings:
        frames = [rf.frame for rf in RecordingReader(p).frames()]
        src.append(frames)
        for f in frames:
            ds.add_frame(
                {
                    "observation.state": layout.to_policy({a: f.arms[a].q for a in ARMS}).astype(
                        np.float32
                    ),
                    "action": layout.to_policy(
                        {a: f.policy[a].chunk[f.policy[a].chunk_step] for a in ARMS}
                    ).astype(np.float32),
                    "observation.images.top": f.top,
                    "observation.images.wrist_left": f.wrist["left"],
                    "observation.images.wrist_right": f.wrist["right"],
                    "task": "both",
                }
            )
        ds.save_episode()
    ds.finalize()
    out = tmp_path / "imported"
    res = import_lerobot(root, out, load_cell(), horizon=10)
    assert res["n_episodes"] == 2 and res["n_frames"] == 60
    for frames, p in zip(src, Dataset.open(out).paths("train"), strict=True):
        got = [rf.frame for rf in RecordingReader(p).frames()]
        assert len(got) == len(frames)
        for a, b in zip(frames, got, strict=True):
            for arm in ARMS:
                np.testing.assert_allclose(b.arms[arm].q, a.arms[arm].q, atol=1e-6)
                np.testing.assert_allclose(
                    b.policy[arm].chunk[0], a.policy[arm].chunk[a.policy[arm].chunk_step], atol=1e-6
                )
            assert np.abs(b.top.astype(float) - a.top).mean() < 4.0
            assert np.abs(b.wrist["left"].astype(float) - a.wrist["left"]).mean() < 4.0
    interop_figure("patchmon imports lerobot's own dataset: episodes", res["n_episodes"], "")
