"""Export of the dashboard's sessions as a LeRobotDataset v3.0 folder.

Each ended session with a readable recording becomes one episode of
:func:`patchmon.lerobot_dataset.export_lerobot` (frames, state, the actions the executor sent,
each approved human intervention marked per frame in ``intervention.human`` and as segments in
the episode's metadata row). The episode row also carries the session's id, monitor, start
time and its stored interventions (``patchmon/interventions``: id, arm, t, status, who decided),
so a corrective demonstration can be traced to the operator who approved it. A recording at
a URL (``recordings_url``) is fetched into a temporary folder beside ``out`` first.
"""

from __future__ import annotations

import contextlib
import json
import tempfile
from pathlib import Path
from typing import Any

from backend.data.export import ExportError, session_recording
from patchmon.lerobot_dataset import export_lerobot
from patchmon.lerobot_dataset._export import Progress
from patchmon.recording import location


def _extra(store, s: dict[str, Any]) -> dict[str, Any]:
    ivs = [
        {k: iv.get(k) for k in ("id", "arm", "t", "mode", "status", "decided_by_name")}
        for iv in store.list_interventions()
        if iv["session_id"] == s["id"]
    ]
    return {
        "session_id": int(s["id"]),
        "monitor": str(s.get("monitor") or ""),
        "started_at": str(s.get("started_at") or ""),
        "interventions": json.dumps(ivs),
    }


def export_sessions_lerobot(
    store,
    out: Path | str,
    session_ids: list[int] | None = None,
    *,
    vcodec: str = "h264",
    force: bool = False,
    progress: Progress | None = None,
) -> dict[str, Any]:
    """Write the LeRobot folder ``out`` from sessions (``session_ids`` None: every ended session
    with a readable recording). A session still running, or without a readable recording, is
    refused (:class:`ExportError`) when asked for by id and skipped otherwise."""
    explicit = session_ids is not None
    sessions = (
        [store.get_session(int(i)) for i in dict.fromkeys(session_ids or [])]
        if explicit
        else list(reversed(store.list_sessions(limit=100_000)))
    )
    chosen = []
    fps = None
    for s in sessions:
        reader = session_recording(s, explicit=explicit, nonempty=True)
        if reader is None:
            continue
        fps = fps or reader.cell.rate_hz
        chosen.append((s, reader))
    if not chosen:
        raise ExportError(
            "nothing to export: no ended session with a recording"
            if not explicit
            else "nothing to export: no session given"
        )
    out = Path(out)
    with contextlib.ExitStack() as stack:
        fetched: Path | None = None
        items = []
        for s, reader in chosen:
            path = reader.path
            if not isinstance(path, Path):  # a URL: a local copy under its own name
                if fetched is None:
                    out.parent.mkdir(parents=True, exist_ok=True)
                    fetched = Path(
                        stack.enter_context(
                            tempfile.TemporaryDirectory(prefix=f".{out.name}.", dir=out.parent)
                        )
                    )
                path = fetched / str(s["id"]) / location.locate(path).name
                location.copy(reader.path, path)
            items.append((path, _extra(store, s)))
        return export_lerobot(
            items, out, fps=fps or 30.0, vcodec=vcodec, force=force, progress=progress
        )


__all__ = ["export_sessions_lerobot"]
