"""patchmon recordings → a LeRobotDataset v3.0 folder (:func:`export_lerobot`).

Per frame of a recording:

- ``observation.state`` (14): the arms' positions, ``left_joint_1.pos`` … ``right_gripper.pos``
  (the layout's names and units; default rad / m);
- ``action`` (14): what the executor sent each arm that tick, reconstructed from the recording
  the way the executor chooses it: the running chunk's row ``chunk[chunk_step]`` while the
  router's decision is ``run`` (or a recovery skill acts), the last target sent while the arm
  is held, and while an approved human intervention acts on the arm the position the human
  moved it to (the next frame's state: the demonstration);
- ``observation.effort`` (14), ``observation.gripper_effort`` (2);
- ``intervention.human`` (2: left, right): 1 while an approved human intervention acts on that
  arm; each episode's segments are also in its metadata row (``interventions``: JSON list of
  ``{arm, from_index, to_index, from_timestamp, to_timestamp}``, frame indices within the
  episode, ``to`` exclusive);
- videos ``observation.images.top``, ``observation.images.wrist_left``, ``…wrist_right``.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from patchmon.contracts import ARMS
from patchmon.errors import DatasetError
from patchmon.joint import JointLayout
from patchmon.lerobot_dataset._writer import LeRobotWriter
from patchmon.outputs import atomic_output
from patchmon.recording import RecordingReader

HUMAN = "intervention.human"
CAMERAS = ("top", "wrist_left", "wrist_right")
VCODECS = {"h264": "libx264", "av1": "libsvtav1"}

Progress = Callable[[str, int, int], None]


@dataclass
class ExportEpisode:
    """One recording's per-frame arrays (LeRobot feature → (T, d)), timestamps (T,), its task,
    human-intervention segments and camera sizes."""

    path: Path
    arrays: dict[str, npt.NDArray[np.float32]]
    timestamps: npt.NDArray[np.float64]
    task: str
    segments: list[dict[str, Any]]
    sizes: dict[str, tuple[int, int]]
    meta: dict[str, Any] = field(default_factory=dict)

    def frames(self) -> Iterator[dict[str, npt.NDArray[np.uint8]]]:
        r = RecordingReader(self.path)
        for rf in r.frames():
            f = rf.frame
            imgs = {"top": f.top, **{f"wrist_{a}": v for a, v in f.wrist.items()}}
            yield {f"observation.images.{c}": imgs[c] for c in self.sizes}
        if r.error is not None:
            raise DatasetError(str(r.error))


def _human(dec: dict[str, Any] | None) -> bool:
    d = (dec or {}).get("decision") or {}
    return d.get("mode") == "human_int" and (d.get("extras") or {}).get("approval") == "approved"


def recording_episode(path: Path | str, layout: JointLayout | None = None) -> ExportEpisode:
    """Read a recording (without decoding its images) into an :class:`ExportEpisode`."""
    layout = layout or JointLayout.bimanual()
    path = Path(path)
    r = RecordingReader(path)
    q: dict[str, list] = {a: [] for a in ARMS}
    tau: dict[str, list] = {a: [] for a in ARMS}
    grip: dict[str, list] = {a: [] for a in ARMS}
    sent: dict[str, list] = {a: [] for a in ARMS}
    human: dict[str, list] = {a: [] for a in ARMS}
    ts: list[float] = []
    sizes: dict[str, tuple[int, int]] = {}
    last: dict[str, npt.NDArray[np.float64]] = {}
    for rf in r.frames(images=False):
        f = rf.frame
        ts.append(float(f.t))
        for a in ARMS:
            st = f.arms[a]
            q[a].append(np.asarray(st.q, np.float64))
            tau[a].append(np.asarray(st.tau, np.float64))
            grip[a].append(float(st.gripper_effort))
            dec = rf.extras.get(f"/router/{a}")
            mode = ((dec or {}).get("decision") or {}).get("mode", "run")
            h = _human(dec)
            human[a].append(h)
            ctx = f.policy.get(a)
            if h:
                row = None  # filled from the next frame's state below
            elif ctx is not None and not ctx.paused and mode != "hold" and mode != "human_int":
                row = np.asarray(ctx.chunk[ctx.chunk_step], np.float64)
                row = row if np.all(np.isfinite(row)) else last.get(a, q[a][-1])
            else:
                row = last.get(a, q[a][-1])
            sent[a].append(row)
            if row is not None:
                last[a] = row
    if r.error is not None:
        raise DatasetError(f"{r.error}; recover it with `patchmon recording recover`")
    if not ts:
        raise DatasetError(f"{path} holds no frame")
    for rf in r.frames():
        f = rf.frame
        if f.top is not None:
            sizes["top"] = f.top.shape[:2]
        for a, img in f.wrist.items():
            if img is not None:
                sizes[f"wrist_{a}"] = img.shape[:2]
        break
    T = len(ts)
    for a in ARMS:
        for i in range(T):
            if sent[a][i] is None:
                sent[a][i] = q[a][min(i + 1, T - 1)]
    Q = {a: np.stack(q[a]) for a in ARMS}
    arrays = {
        "observation.state": layout.to_policy(Q),
        "action": layout.to_policy({a: np.stack(sent[a]) for a in ARMS}),
        "observation.effort": _efforts(layout, {a: np.stack(tau[a]) for a in ARMS}),
        "observation.gripper_effort": np.array([grip[a] for a in ARMS]).T,
        HUMAN: np.array([human[a] for a in ARMS], np.float32).T,
    }
    segments = []
    for j, a in enumerate(ARMS):
        h = arrays[HUMAN][:, j] > 0
        i = 0
        while i < T:
            if h[i]:
                k = i
                while k < T and h[k]:
                    k += 1
                end_t = ts[k] if k < T else ts[-1] + (ts[-1] - ts[0]) / max(T - 1, 1)
                segments.append(
                    {"arm": a, "from_index": i, "to_index": k, "from_timestamp": ts[i] - ts[0],
                     "to_timestamp": end_t - ts[0]}
                )  # fmt: skip
                i = k
            else:
                i += 1
    ep = r.meta.get("episode") or {}
    task = str(ep.get("task") or r.meta.get("task") or "patchmon session")
    return ExportEpisode(
        path, {k: v.astype(np.float32) for k, v in arrays.items()},
        np.asarray(ts) - ts[0], task, segments, sizes, dict(r.meta),
    )  # fmt: skip


def _efforts(layout: JointLayout, tau: dict[str, npt.NDArray]) -> npt.NDArray[np.float64]:
    out = np.zeros((len(next(iter(tau.values()))), layout.dim))
    for a, p in layout.parts.items():
        out[:, list(p.indices)] = tau[a]
    return out


def features(layout: JointLayout, sizes: dict[str, tuple[int, int]]) -> dict[str, dict]:
    """The exported dataset's LeRobot features."""
    names = list(layout.names)
    feats: dict[str, dict[str, Any]] = {
        "observation.state": {"dtype": "float32", "shape": [layout.dim], "names": names},
        "action": {"dtype": "float32", "shape": [layout.dim], "names": names},
        "observation.effort": {
            "dtype": "float32",
            "shape": [layout.dim],
            "names": [n.replace(".pos", ".effort") for n in names],
        },
        "observation.gripper_effort": {
            "dtype": "float32",
            "shape": [len(ARMS)],
            "names": [f"{a}_gripper.effort" for a in ARMS],
        },
        HUMAN: {"dtype": "float32", "shape": [len(ARMS)], "names": list(ARMS)},
    }
    for cam in CAMERAS:
        if cam in sizes:
            key = layout.cameras.get(cam, cam)
            h, w = sizes[cam]
            feats[f"observation.images.{key}"] = {
                "dtype": "video",
                "shape": [h, w, 3],
                "names": ["height", "width", "channels"],
            }
    return feats


def export_lerobot(
    recordings: Sequence[Path | str | tuple[Path | str, dict[str, Any]]],
    out: Path | str,
    *,
    fps: float = 30.0,
    layout: JointLayout | None = None,
    vcodec: str = "h264",
    robot_type: str | None = "patchmon_bi_piper",
    force: bool = False,
    progress: Progress | None = None,
) -> dict[str, Any]:
    """Write the LeRobotDataset v3.0 folder ``out`` from patchmon recordings (each a path, or
    ``(path, extra)`` with more columns for its episode row, e.g. the session id). Returns
    ``{path, n_episodes, n_frames, n_segments}``. Atomic; an existing ``out`` needs ``force``."""
    if vcodec not in VCODECS:
        raise DatasetError(f"vcodec must be one of {', '.join(VCODECS)}, got {vcodec!r}")
    if not recordings:
        raise DatasetError("nothing to export: no recording given")
    layout = layout or JointLayout.bimanual()
    items = [
        (Path(r[0]), dict(r[1])) if isinstance(r, tuple) else (Path(r), {}) for r in recordings
    ]
    first = recording_episode(items[0][0], layout)
    feats = features(layout, first.sizes)
    n_frames = n_seg = 0
    with atomic_output(Path(out), force=force, kind="dir") as tmp:
        w = LeRobotWriter(
            tmp, fps=fps, features=feats, robot_type=robot_type, vcodec=VCODECS[vcodec]
        )
        for k, (path, extra) in enumerate(items):
            ep = first if k == 0 else recording_episode(path, layout)
            if ep.sizes != first.sizes:
                raise DatasetError(
                    f"{path}: cameras {ep.sizes} differ from the first recording's {first.sizes}; "
                    "export recordings of one cell together"
                )
            ren = {f"observation.images.{c}": f"observation.images.{layout.cameras.get(c, c)}"
                   for c in ep.sizes}  # fmt: skip
            frames = ({ren[k2]: v for k2, v in fr.items()} for fr in ep.frames())
            row = {"interventions": json.dumps(ep.segments), "patchmon/recording": path.name}
            row.update({f"patchmon/{k2}": v for k2, v in extra.items()})
            w.add_episode(ep.arrays, ep.task, frames, timestamps=ep.timestamps, extra=row)
            n_frames += len(ep.timestamps)
            n_seg += len(ep.segments)
            if progress is not None:
                progress("episodes", k + 1, len(items))
        w.finalize()
    return {"path": str(out), "n_episodes": len(items), "n_frames": n_frames, "n_segments": n_seg}
