"""Write the LeRobot dataset fixtures of tests/fixtures/lerobot/ with the real lerobot.

Run in the Python 3.12 venv that has ``lerobot==0.6.1`` (never part of ``make test``)::

    PYTHONPATH=. /work/data/interop312/bin/python tests/interop/make_dataset_fixtures.py \\
        --source REC1.mcap --source REC2.mcap --out tests/fixtures/lerobot

The sources are two recordings of the simulated cell (``patchmon sim record``; any two train
episodes of ``patchmon sim dataset``). Each fixture is a bimanual ``bi_*`` dataset (14 state and
action values ``left_joint_1.pos`` … ``right_gripper.pos``, cameras ``top``, ``wrist_left``,
``wrist_right``) written by ``LeRobotDataset.create`` + ``add_frame`` + ``save_episode`` +
``finalize``:

- ``v3_av1``: 2 episodes × 30 frames at the cell's resolution, AV1 video (lerobot's default
  ``libsvtav1``);
- ``v3_h264``: 2 episodes × 20 frames at half the cell's resolution, H.264 video;
- ``v3_images``: 1 episode × 8 frames at a quarter of it, images stored in the parquet.

``action`` is the policy's executed target (``chunk[chunk_step]``), ``observation.state`` the
arm positions, both in rad / m; no efforts (a stock lerobot-record dataset has none).

``--dataset DIR --split train,clean --out OUT`` instead writes every episode of those splits of
a patchmon dataset, whole, at the cell's resolution (AV1), with the joint efforts as
``observation.effort`` (14) and ``observation.gripper_effort`` (2): the LeRobot side of the
imported-vs-native benchmark (docs/datasets.md).
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
from lerobot.configs.video import RGBEncoderConfig
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from patchmon.joint import JointLayout
from patchmon.recording import RecordingReader

CAMERAS = ("top", "wrist_left", "wrist_right")


def _frames(path: Path, n: int | None, scale: float, effort: bool = False) -> list[dict]:
    layout = JointLayout.bimanual()
    out = []
    for rf in RecordingReader(path).frames():
        f = rf.frame
        imgs = {"top": f.top, "wrist_left": f.wrist["left"], "wrist_right": f.wrist["right"]}
        if scale != 1.0:
            imgs = {
                k: cv2.resize(v, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
                for k, v in imgs.items()
            }
        state = layout.to_policy({a: f.arms[a].q for a in f.arms})
        action = layout.to_policy({a: p.chunk[p.chunk_step] for a, p in f.policy.items()})
        out.append(
            {
                "observation.state": state.astype(np.float32),
                "action": action.astype(np.float32),
                **{f"observation.images.{k}": v for k, v in imgs.items()},
            }
        )
        if effort:
            out[-1]["observation.effort"] = layout.to_policy(
                {a: f.arms[a].tau for a in f.arms}
            ).astype(np.float32)
            out[-1]["observation.gripper_effort"] = np.array(
                [f.arms[a].gripper_effort for a in ("left", "right")], np.float32
            )
        if len(out) == n:
            break
    return out


def write(
    out: Path,
    sources: list[Path],
    *,
    n: int | None,
    scale: float,
    vcodec: str | None,
    tasks: list[str] | None = None,
    effort: bool = False,
    splits: dict[str, str] | None = None,
) -> None:
    names = list(JointLayout.bimanual().names)
    first = _frames(sources[0], 1, scale)[0]
    features = {
        "observation.state": {"dtype": "float32", "shape": (14,), "names": names},
        "action": {"dtype": "float32", "shape": (14,), "names": names},
    }
    if effort:
        features["observation.effort"] = {
            "dtype": "float32",
            "shape": (14,),
            "names": [x.replace(".pos", ".effort") for x in names],
        }
        features["observation.gripper_effort"] = {
            "dtype": "float32",
            "shape": (2,),
            "names": ["left_gripper.effort", "right_gripper.effort"],
        }
    for cam in CAMERAS:
        h, w, _ = first[f"observation.images.{cam}"].shape
        features[f"observation.images.{cam}"] = {
            "dtype": "video" if vcodec else "image",
            "shape": (h, w, 3),
            "names": ["height", "width", "channels"],
        }
    if out.exists():
        shutil.rmtree(out)
    ds = LeRobotDataset.create(
        repo_id=f"patchmon/{out.name}",
        fps=30,
        features=features,
        root=out,
        robot_type="bi_piper_follower",
        use_videos=vcodec is not None,
        rgb_encoder=RGBEncoderConfig(vcodec=vcodec) if vcodec else None,
    )
    tasks = tasks or ["put the cup on the rack and fold the towel", "fold the towel"]
    for i, src in enumerate(sources):
        for fr in _frames(src, n, scale, effort):
            ds.add_frame({**fr, "task": tasks[i % len(tasks)]})
        ds.save_episode()
        print(f"  episode {i}: {src.name}", flush=True)
    ds.finalize()
    info = json.loads((out / "meta/info.json").read_text())
    if splits:  # LeRobot's own field: split name -> "from:to" episode range
        info["splits"] = splits
        (out / "meta/info.json").write_text(json.dumps(info, indent=4))
    size = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    print(f"{out}: {info['total_episodes']} episodes, {info['total_frames']} frames, {size} B")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--source", type=Path, action="append", default=[])
    ap.add_argument("--out", type=Path, default=Path("tests/fixtures/lerobot"))
    ap.add_argument("--dataset", type=Path, help="a patchmon dataset: export its --split whole")
    ap.add_argument("--split", default="train,clean")
    a = ap.parse_args()
    if a.dataset is not None:
        m = json.loads((a.dataset / "manifest.json").read_text())
        wanted = a.split.split(",")
        eps = sorted(
            (e for e in m["episodes"] if e["split"] in wanted),
            key=lambda e: (wanted.index(e["split"]), e["path"]),
        )
        splits, start = {}, 0
        for sp in wanted:
            k = sum(e["split"] == sp for e in eps)
            splits[sp], start = f"{start}:{start + k}", start + k
        tasks = [str(e.get("config", {}).get("task", "both")) for e in eps]
        write(
            a.out, [a.dataset / e["path"] for e in eps], n=None, scale=1.0,
            vcodec="libsvtav1", tasks=tasks, effort=True, splits=splits,
        )  # fmt: skip
        return
    if len(a.source) < 2:
        ap.error("give two --source recordings")
    write(a.out / "v3_av1", a.source[:2], n=30, scale=1.0, vcodec="libsvtav1")
    write(a.out / "v3_h264", a.source[:2], n=20, scale=0.5, vcodec="h264")
    write(a.out / "v3_images", a.source[:1], n=8, scale=0.25, vcodec=None)


if __name__ == "__main__":
    main()
