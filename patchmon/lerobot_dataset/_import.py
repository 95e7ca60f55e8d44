"""A LeRobot dataset → a patchmon dataset (:func:`import_lerobot`).

Each LeRobot episode becomes one MCAP recording (:mod:`patchmon.recording`) of the manifest of
:mod:`patchmon.dataset`. Per row:

- the arms' states from ``observation.state`` through a :class:`~patchmon.joint.JointLayout`
  (the layout keys of the cell file's ``[policy.both]`` table, else the ``bi_*`` names by
  prefix), in rad / m;
- the efforts from ``observation.effort`` (the state's layout, ``.effort`` for ``.pos``) and
  the grippers' squeeze from ``observation.gripper_effort`` (``<arm>_gripper.effort``) where
  the dataset has them, else zeros (the recording's metadata says which);
- the policy context, **reconstructed**: a LeRobot dataset keeps the executed action per row,
  not the chunk the policy planned, so each row's chunk is the episode's next ``horizon``
  actions (the last one repeated past the episode's end) with ``chunk_step`` 0;
- the cameras: the layout's camera map (cell camera → dataset camera key), each frame at the
  cell camera's resolution (a different size is refused, or resized with ``resize``).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from patchmon.cell import CellConfig
from patchmon.contracts import ARMS, ArmState, Frame, PolicyContext
from patchmon.dataset import MANIFEST_VERSION, write_manifest
from patchmon.errors import ConfigError, DatasetError
from patchmon.joint import JointLayout, layout_from_cell
from patchmon.lerobot_dataset._format import IMAGE_PREFIX, split_ranges
from patchmon.lerobot_dataset._reader import LeRobotEpisode, LeRobotReader
from patchmon.outputs import atomic_output
from patchmon.recording import RecordingWriter

log = logging.getLogger("patchmon.lerobot_dataset")

DEFAULT_HORIZON = 100
"""Rows of each reconstructed chunk (the simulated cell's policies plan 100)."""
STATE = "observation.state"
ACTION = "action"
EFFORT = "observation.effort"
GRIPPER_EFFORT = "observation.gripper_effort"
CHUNK_NOTE = (
    "reconstructed: each row's chunk is the episode's next {h} actions (the last repeated past "
    "the end), chunk_step 0; LeRobot datasets keep the executed action, not the planned chunk"
)

Progress = Callable[[str, int, int], None]


def _dataset_layout(path: Path | str | None, names: list[str] | None) -> JointLayout:
    """The layout of a dataset's state vector: the layout keys of the cell file's
    ``[policy.both]`` table (:func:`~patchmon.joint.layout_from_cell`; ``state_names`` default
    to the dataset's) if it has one, else the dataset's names (``bi_*`` by prefix)."""
    if path is not None:
        layout = layout_from_cell(path, names=names)
        if layout is not None:
            return layout
    table = {"state_names": list(names)} if names is not None else {}
    return JointLayout.from_mapping(table, where="the dataset")


def _parts(layout: JointLayout, names: list[str] | None, key: str, suffix: str) -> dict:
    """Each arm's 7 indices into feature ``key`` (named ``<arm>_<motor><suffix>``, or in the
    state's order when unnamed)."""
    if names is None:
        return {a: list(p.indices) for a, p in layout.parts.items()}
    pos = [n.replace(suffix, ".pos") for n in names]
    try:
        return {a: [pos.index(layout.names[i]) for i in p.indices] for a, p in layout.parts.items()}
    except ValueError:
        raise DatasetError(
            f"{key}'s names {names[:3]}… do not follow the state's ({layout.names[:3]}…) with "
            f"{suffix!r} for '.pos'"
        ) from None


def _arm_arrays(
    ep: LeRobotEpisode, layout: JointLayout, info, where: str
) -> tuple[dict[str, npt.NDArray], dict[str, npt.NDArray], dict[str, npt.NDArray], dict]:
    """Per arm: q (T, 7), action (T, 7) in rad / m, tau (T, 7), gripper effort (T,)."""
    if STATE not in ep.arrays:
        raise DatasetError(f"{where}: the dataset has no {STATE!r} feature")
    if ACTION not in ep.arrays:
        raise DatasetError(f"{where}: the dataset has no {ACTION!r} feature")
    state = np.asarray(ep.arrays[STATE], np.float64)
    action = np.asarray(ep.arrays[ACTION], np.float64)
    if state.shape[1] != layout.dim:
        raise DatasetError(
            f"{where}: {STATE} has {state.shape[1]} values; the layout has {layout.dim}"
        )
    q = layout.from_policy(state)
    a_names = info.names(ACTION)
    if action.shape[1] != layout.dim:
        raise DatasetError(f"{where}: {ACTION} has {action.shape[1]} values, not {layout.dim}")
    if a_names is not None and a_names != list(layout.names):
        idx = _parts(layout, a_names, ACTION, ".pos")
        scale = layout._scale()
        act = {a: action[:, i] / scale for a, i in idx.items()}
    else:
        act = layout.from_policy(action)
    T = len(state)
    notes = {}
    if EFFORT in ep.arrays:
        eff = np.asarray(ep.arrays[EFFORT], np.float64)
        idx = _parts(layout, info.names(EFFORT), EFFORT, ".effort")
        tau = {a: eff[:, i] for a, i in idx.items()}
        notes["effort"] = f"from {EFFORT}"
    else:
        tau = {a: np.zeros((T, 7)) for a in layout.parts}
        notes["effort"] = f"zeros: the dataset has no {EFFORT}"
    if GRIPPER_EFFORT in ep.arrays:
        g = np.asarray(ep.arrays[GRIPPER_EFFORT], np.float64).reshape(T, -1)
        gn = info.names(GRIPPER_EFFORT) or [f"{a}_gripper.effort" for a in ARMS]
        grip = {}
        for a in layout.parts:
            if f"{a}_gripper.effort" not in gn:
                raise DatasetError(f"{where}: {GRIPPER_EFFORT} names no {a}_gripper.effort")
            grip[a] = g[:, gn.index(f"{a}_gripper.effort")]
        notes["gripper_effort"] = f"from {GRIPPER_EFFORT}"
    else:
        grip = {a: np.zeros(T) for a in layout.parts}
        notes["gripper_effort"] = f"zeros: the dataset has no {GRIPPER_EFFORT}"
    return q, act, tau, grip | {"_notes": notes}


def chunks(actions: npt.NDArray[np.float64], horizon: int) -> npt.NDArray[np.float64]:
    """Each row's reconstructed chunk: rows ``i .. i + horizon - 1`` of ``actions`` (T, 7), the
    last row repeated past the end → (T, horizon, 7)."""
    T = len(actions)
    idx = np.minimum(np.arange(T)[:, None] + np.arange(horizon)[None, :], T - 1)
    return actions[idx]


def import_lerobot(
    src: Path | str,
    out: Path | str,
    cell: CellConfig,
    *,
    cell_file: Path | str | None = None,
    split: str | None = None,
    horizon: int = DEFAULT_HORIZON,
    resize: bool = False,
    force: bool = False,
    policy_kind: str = "lerobot",
    policy_id: str | None = None,
    image_format: str = "jpeg",
    episodes: list[int] | None = None,
    progress: Progress | None = None,
) -> dict[str, Any]:
    """Write the patchmon dataset ``out`` from the LeRobot dataset ``src``; returns
    ``{path, n_episodes, n_frames, splits}``.

    ``split``: every episode's split (default: the dataset's own ``splits`` of info.json,
    ``train`` where it names none). The folder is written whole under a temporary name
    (nothing half-written); an existing ``out`` is replaced only with ``force``."""
    if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1:
        raise ConfigError(f"horizon must be a whole number ≥ 1, got {horizon!r}")
    reader = LeRobotReader(src)
    info = reader.info
    layout = _dataset_layout(cell_file, info.names(STATE))
    if set(layout.parts) != set(ARMS):
        raise DatasetError(
            f"the dataset's state drives the {', '.join(layout.parts)} arm(s); the cell has "
            f"{', '.join(ARMS)}: a patchmon recording holds every arm (name each arm's values "
            "in the cell file's [policy.both] table)"
        )
    if abs(info.fps - cell.rate_hz) > 1e-6:
        log.warning("the dataset runs at %s fps, the cell at %s Hz", info.fps, cell.rate_hz)
    cams = {}
    keys = info.camera_keys()
    for ours, key in layout.cameras.items():
        if ours not in cell.cameras:
            raise ConfigError(f"the layout maps camera {ours!r}, which the cell does not have")
        full = key if key in info.features else IMAGE_PREFIX + key
        if full not in keys:
            raise DatasetError(
                f"the dataset has no camera {full!r} for the cell's {ours!r}; it has "
                f"{', '.join(keys) or 'none'} — map them in the cell file's [policy.both] table: "
                'cameras = { top = "<key>", wrist_left = "<key>", ... }'
            )
        cams[ours] = full
    for ours, full in cams.items():
        shape = info.shape(full)
        c = cell.cameras[ours].intrinsics
        if len(shape) == 3 and not resize:
            hw = (shape[0], shape[1]) if shape[2] in (1, 3, 4) else (shape[1], shape[2])
            if hw != (c.height, c.width):
                raise DatasetError(
                    f"{full} is {hw[1]}x{hw[0]}, the cell's {ours} camera {c.width}x{c.height}: "
                    "give a cell file with the dataset's resolution, or --resize to scale the "
                    "frames"
                )
    metas = reader.episodes_meta
    if episodes is not None:
        want = set(episodes)
        metas = [m for m in metas if m.index in want]
        if not metas:
            raise DatasetError(f"none of episodes {sorted(want)} is in the dataset")
    by_range = split_ranges(info.info, len(reader.episodes_meta))
    pid = policy_id or f"lerobot:{Path(src).resolve().name}"
    out = Path(out)
    entries: list[dict[str, Any]] = []
    n_frames = 0
    with atomic_output(out, force=force, kind="dir") as tmp:
        for k, em in enumerate(metas):
            ep = reader.episode(em)
            sp = split or by_range.get(em.index, "train")
            where = f"{src}: episode {em.index}"
            q, act, tau, grip = _arm_arrays(ep, layout, info, where)
            notes = grip.pop("_notes")
            eid = f"lerobot_{em.index:06d}"
            rel = f"{sp}/{eid}.mcap"
            (tmp / sp).mkdir(exist_ok=True)
            meta = {
                "source": "lerobot",
                "split": sp,
                "episode": {
                    "task": ep.task,
                    "scenario": "C1" if sp in ("train", "clean") else None,
                    "lerobot_episode_index": em.index,
                    "lerobot_dataset": str(Path(src).resolve()),
                    "policy": policy_kind,
                },
                "policy": {"kind": policy_kind, "ids": {a: pid for a in layout.parts}},
                "reconstructed": {"chunk": CHUNK_NOTE.format(h=horizon), **notes},
                "layout": layout.describe(),
            }
            n = _write_episode(
                reader, ep, tmp / rel, cell, meta, q, act, tau, grip, cams, layout,
                horizon=horizon, resize=resize, pid=pid, image_format=image_format,
            )  # fmt: skip
            n_frames += n
            entries.append(
                {
                    "path": rel,
                    "split": sp,
                    "episode_id": f"{sp}/{eid}",
                    "config": {"task": ep.task, "scenario": meta["episode"]["scenario"],
                               "seconds": n / info.fps, "policy": policy_kind},
                    "n_frames": n,
                    "lerobot_episode_index": em.index,
                    "interventions": em.extra.get("interventions"),
                    "policy": meta["policy"],
                }
            )  # fmt: skip
            if progress is not None:
                progress("episodes", k + 1, len(metas))
        splits: dict[str, int] = {}
        for e in entries:
            splits[e["split"]] = splits.get(e["split"], 0) + 1
        write_manifest(
            tmp,
            {
                "version": MANIFEST_VERSION,
                "source": "lerobot",
                "lerobot": {
                    "root": str(Path(src).resolve()),
                    "codebase_version": info.version,
                    "fps": info.fps,
                    "robot_type": info.info.get("robot_type"),
                    "horizon": horizon,
                },
                "seed": None,
                "cell": cell.to_dict(),
                "policy": {"kind": policy_kind},
                "image_format": image_format,
                "splits": splits,
                "episodes": entries,
            },
        )
    return {"path": str(out), "n_episodes": len(entries), "n_frames": n_frames, "splits": splits}


def _write_episode(
    reader: LeRobotReader,
    ep: LeRobotEpisode,
    path: Path,
    cell: CellConfig,
    meta: dict[str, Any],
    q: dict,
    act: dict,
    tau: dict,
    grip: dict,
    cams: dict[str, str],
    layout: JointLayout,
    *,
    horizon: int,
    resize: bool,
    pid: str,
    image_format: str,
) -> int:
    ch = {a: chunks(act[a], horizon) for a in layout.parts}
    streams = {ours: reader.frames(ep, key) for ours, key in cams.items()}
    ts = ep.arrays["timestamp"]
    fi = ep.arrays.get("frame_index")
    seqs = np.asarray(fi, np.int64).reshape(-1) if fi is not None else np.arange(len(ts))
    if np.any(np.diff(seqs) <= 0):
        raise DatasetError(f"episode {ep.meta.index}: frame_index does not increase")
    n = 0
    with RecordingWriter(path, cell, meta, image_format=image_format, atomic=True) as w:
        for i in range(len(ts)):
            imgs = {
                ours: _fit(next(s), cell, ours, resize, cams[ours]) for ours, s in streams.items()
            }
            arms = {
                a: ArmState(q[a][i], tau[a][i], float(grip[a][i])) for a in layout.parts
            }  # fmt: skip
            pol = {a: PolicyContext(pid, ch[a][i], 0) for a in layout.parts}
            t = float(ts[i])
            if not math.isfinite(t):
                raise DatasetError(f"episode {ep.meta.index}: frame {i} has timestamp {t}")
            wrist = {a: imgs.get(f"wrist_{a}") for a in ARMS if f"wrist_{a}" in imgs}
            w.write(Frame(int(seqs[i]), t, imgs.get("top"), wrist, arms, pol))
            n += 1
    return n


def _fit(img: npt.NDArray[np.uint8], cell: CellConfig, ours: str, resize: bool, key: str):
    c = cell.cameras[ours].intrinsics
    if img.shape[:2] == (c.height, c.width):
        return img
    if not resize:
        raise DatasetError(
            f"{key}'s frames are {img.shape[1]}x{img.shape[0]}, the cell's {ours} camera "
            f"{c.width}x{c.height}: give a cell file with the dataset's resolution, or --resize"
        )
    return cv2.resize(img, (c.width, c.height), interpolation=cv2.INTER_AREA)
