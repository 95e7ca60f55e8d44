"""Export of reviewed sessions as a patchmon dataset (``POST /api/export``).

The folder is a dataset of :mod:`patchmon.dataset` — ``manifest.json`` over the sessions'
MCAP recordings (copied into ``recordings/``) — plus ``labels.json``, every operator label of
those sessions with who and when; ``patchmon train --data DIR`` fits on its ``train`` split and
``patchmon bench offline --data DIR`` scores its ``eval`` split.

A session nobody labelled C2–C4 whose episode was clean (C1) is ``train``; every other one is
``eval``. Where an arm's labels name one disturbance class, that class is the entry's
``config`` (scenario and target arm), so the benchmark classes the episode by the operator's
label, not by what the simulator was told to inject; the per-tick presence its windows need
comes from the recording's ground truth, which only simulated sessions carry. The folder is
built under a temporary name and renamed when complete. A session's recording may be a local
file or a URL (``recordings_url``): both are read and copied through
:mod:`patchmon.recording.location`.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

from patchmon.dataset import MANIFEST_VERSION, write_manifest
from patchmon.errors import DatasetError
from patchmon.recording import RecordingError, RecordingReader, location

DISTURBED = ("C2", "C3", "C4")


class ExportError(DatasetError):
    """The sessions asked for cannot be exported (none labelled, still running, no recording)."""


def _config(session: dict[str, Any], labels: list[dict[str, Any]]) -> dict[str, Any]:
    """The entry's scenario from its labels (one disturbance class per arm), else its episode."""
    episode = dict(session.get("episode") or {})
    by_arm: dict[str, set[str]] = {}
    for lab in labels:
        if lab["cls"] in DISTURBED:
            by_arm.setdefault(lab["arm"], set()).add(lab["cls"])
    targeted = {a: next(iter(c)) for a, c in by_arm.items() if len(c) == 1 and c & {"C3", "C4"}}
    if len(targeted) == 1:
        arm, cls = next(iter(targeted.items()))
        return {**episode, "scenario": cls, "target_arm": arm, "from_labels": True}
    if by_arm and all(c == {"C2"} for c in by_arm.values()):
        return {**episode, "scenario": "C2", "target_arm": None, "from_labels": True}
    if not labels:
        return {**episode, "from_labels": False}
    if all(lab["cls"] == "C1" for lab in labels):
        return {**episode, "scenario": "C1", "target_arm": None, "from_labels": True}
    return {**episode, "from_labels": False, "mixed_labels": True}


def session_recording(
    s: dict[str, Any], *, explicit: bool, nonempty: bool = False
) -> RecordingReader | None:
    """The recording of session ``s`` (a store row) to export, or None to skip it: a running
    session, one without a (readable, unpruned; with ``nonempty``, non-empty) recording. A
    session the user named (``explicit``) that cannot be exported is an :class:`ExportError`
    saying why."""
    if s["status"] == "running":
        if explicit:
            raise ExportError(f"session {s['id']} is still running; stop it first")
        return None
    rec = s.get("recording")
    try:
        if not rec:
            raise RecordingError(str(rec), "the session has no recording")
        if s.get("recording_pruned"):
            raise RecordingError(str(rec), f"recording pruned ({s['recording_pruned']})")
        reader = RecordingReader(rec)
        if nonempty and reader.n_frames == 0:
            raise RecordingError(str(rec), "holds no frame")
    except RecordingError as exc:
        if explicit:
            raise ExportError(f"session {s['id']}: {exc}") from exc
        return None
    return reader


def export_dataset(store, out_dir: Path | str, session_ids: list[int] | None = None) -> dict:
    """Write the dataset folder ``out_dir``; ``{path, n_episodes, n_windows, splits}``.

    ``session_ids`` None: every ended session that has at least one label. A session still
    running, or one without a readable recording, is refused (:class:`ExportError`) when asked
    for by id and skipped otherwise."""
    out_dir = Path(out_dir)
    if out_dir.exists():
        raise ExportError(f"{out_dir} exists already; export into a new folder")
    explicit = session_ids is not None
    if explicit:
        sessions = [store.get_session(int(i)) for i in dict.fromkeys(session_ids)]
    else:
        sessions = [
            s
            for s in store.list_sessions(limit=100_000)
            if s["status"] != "running" and store.list_labels(session_id=s["id"])
        ]
    chosen: list[tuple[dict, list[dict], RecordingReader]] = []
    for s in sessions:
        reader = session_recording(s, explicit=explicit)
        if reader is None:
            continue
        chosen.append((s, store.list_labels(session_id=s["id"]), reader))
    if not chosen:
        raise ExportError(
            "nothing to export: no ended session with labels"
            if not explicit
            else "nothing to export: no session given"
        )

    tmp = out_dir.with_name(out_dir.name + ".part")
    if tmp.exists():
        shutil.rmtree(tmp)
    (tmp / "recordings").mkdir(parents=True)
    try:
        entries = []
        windows = []
        cell = None
        for s, labels, reader in chosen:
            eid = f"session-{s['id']}"
            rel = f"recordings/{eid}.mcap"
            location.copy(reader.path, tmp / rel)  # a local file or a URL, through fsspec
            cfg = _config(s, labels)
            disturbed = any(lab["cls"] in DISTURBED for lab in labels)
            split = "train" if not disturbed and cfg.get("scenario", "C1") == "C1" else "eval"
            entries.append(
                {
                    "path": rel,
                    "split": split,
                    "episode_id": eid,
                    "session_id": s["id"],
                    "config": cfg,
                    "scenario_name": cfg.get("scenario"),
                    "labels": [_window(lab, eid) for lab in labels],
                    "n_frames": reader.n_frames,
                    "monitor": s.get("monitor"),
                    "started_at": s.get("started_at"),
                }
            )
            windows += [_window(lab, eid) for lab in labels]
            cell = cell or reader.cell
        splits: dict[str, int] = {}
        for e in entries:
            splits[e["split"]] = splits.get(e["split"], 0) + 1
        manifest = {
            "version": MANIFEST_VERSION,
            "source": "dashboard-export",
            "seed": None,
            "cell": cell.to_dict(),
            "splits": splits,
            "episodes": entries,
        }
        write_manifest(tmp, manifest)
        (tmp / "labels.json").write_text(json.dumps({"windows": windows}, indent=1))
        tmp.rename(out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return {
        "path": str(out_dir),
        "n_episodes": len(entries),
        "n_windows": len(windows),
        "splits": splits,
    }


def _window(lab: dict[str, Any], eid: str) -> dict[str, Any]:
    return {
        "id": lab["id"],
        "episode_id": eid,
        "session_id": lab["session_id"],
        "arm": lab["arm"],
        "t0": lab["t0"],
        "t1": lab["t1"],
        "cls": lab["cls"],
        "false_alarm": bool(lab.get("false_alarm", False)),
        "note": lab.get("note") or "",
        "created_by": lab.get("created_by_name"),
        "created_at": lab.get("created_at"),
        "updated_by": lab.get("updated_by_name"),
        "updated_at": lab.get("updated_at"),
    }


__all__ = ["ExportError", "export_dataset"]
