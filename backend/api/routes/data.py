"""Past sessions (list, one, events, timeline, frames), labels and the dataset export: the
rows come from the store, the timeline and the frames from the session's recording
(``backend.data.review``), the dataset from ``backend.data.export``."""

from __future__ import annotations

import datetime as dt
import json
import re
from pathlib import Path
from typing import Annotated, Any, Literal

from fastapi import APIRouter, HTTPException, Query, Response, status
from pydantic import AfterValidator, BaseModel, ConfigDict, Field, model_validator

from backend.api.auth import CurrentUser, OperatorUser
from backend.api.models import (
    ExportResult,
    Id,
    LabelPublic,
    Offset,
    RunSession,
    SessionEvent,
    Timeline,
    error_responses,
)
from backend.api.routes.deps import SettingsDep, StoreDep
from backend.data import review
from backend.data.db import FALSE_ALARM_CLASSES, LABEL_CLASSES
from backend.data.export import export_dataset
from backend.data.recordings import review_file
from patchmon.contracts import ARMS
from patchmon.errors import ConfigError
from patchmon.recording import RecordingError
from patchmon.settings import Settings

router = APIRouter(prefix="/api")

Arm = Literal[ARMS]  # type: ignore[valid-type]
LabelClass = Literal[LABEL_CLASSES]  # type: ignore[valid-type]
MAX_SECONDS = 1e9
Seconds = Annotated[
    float, Field(ge=0, le=MAX_SECONDS, allow_inf_nan=False, description="Session time (s).")
]
_LETTERS = "".join(review.LAYERS)
LAYERS_PATTERN = f"^ *([{_LETTERS}] *)?(, *([{_LETTERS}] *)?)*$"
"""``layers`` of a frame: letters of ``review.LAYERS``, comma separated (empty: none)."""


def _layers(layers: str) -> str:
    if re.fullmatch(LAYERS_PATTERN, layers) is None:
        raise ValueError(
            f"layers {layers!r} is not valid; give some of {', '.join(review.LAYERS)}, "
            "comma separated (e.g. P,X), or nothing"
        )
    return layers


FRAME_HEADERS = {
    "X-Frame-T": "The frame's own session time (s).",
    "X-Frame-Wall": "The frame's wall-clock time (s since 1970).",
    "X-Frame-Size": "The image's width x height (px).",
    "X-Evidence": 'JSON: per arm with an evidence box, {"box": [x0, y0, x1, y1] (px), "y": bool}.',
}

READ = error_responses(401, 422)
READ_ONE = error_responses(401, 404, 422)
RECORDED = error_responses(400, 401, 404, 422)
WRITE = error_responses(400, 401, 403, 404, 422)
DELETE = error_responses(401, 403, 404, 422)


def _false_alarm_class(cls: str, false_alarm: bool) -> None:
    if false_alarm and cls not in FALSE_ALARM_CLASSES:
        raise ValueError(
            f"a false alarm is a window where nothing needed a person; class {cls} is not one "
            f"(choose {', '.join(FALSE_ALARM_CLASSES)}, or untick false alarm)"
        )


class NewLabel(BaseModel):
    """A label of ``[t0, t1]`` of one arm; ``t1`` must not be before ``t0`` (else 422)."""

    model_config = ConfigDict(extra="forbid")
    session_id: Id
    arm: Arm
    t0: Seconds
    t1: Seconds = Field(description="Session time (s); not before t0.")
    cls: LabelClass
    note: str = Field("", max_length=2000)
    false_alarm: bool = Field(
        False,
        description="The monitor triggered here and nothing needed a person (C1, C2 or C3 "
        "only; with C4 a 422).",
    )

    @model_validator(mode="after")
    def _span(self) -> NewLabel:
        if self.t1 < self.t0:
            raise ValueError(f"t1 ({self.t1:g}) must not be before t0 ({self.t0:g})")
        _false_alarm_class(self.cls, self.false_alarm)
        return self


class LabelChange(BaseModel):
    """The fields to change; the span after the change must have ``t1 >= t0`` (else 422)."""

    model_config = ConfigDict(extra="forbid")
    arm: Arm | None = None
    t0: Seconds | None = None
    t1: Seconds | None = None
    cls: LabelClass | None = None
    note: str | None = Field(None, max_length=2000)
    false_alarm: bool | None = Field(
        None, description="C1, C2 or C3 only (with the label's class after the change)."
    )

    @model_validator(mode="after")
    def _span(self) -> LabelChange:
        if self.t0 is not None and self.t1 is not None and self.t1 < self.t0:
            raise ValueError(f"t1 ({self.t1:g}) must not be before t0 ({self.t0:g})")
        if self.cls is not None:
            _false_alarm_class(self.cls, bool(self.false_alarm))
        return self


class ExportBody(BaseModel):
    model_config = ConfigDict(extra="forbid")
    session_ids: list[Id] | None = Field(
        None, min_length=1, max_length=10_000, description="None: every ended session."
    )


def _recording(store: Any, settings: Settings, session_id: int) -> Path:
    """The recording file of a session (relative paths: from the working folder, else from
    ``data_dir``; a URL: its local copy, ``backend.data.recordings.review_file``); 404 when it
    has none, retention pruned it or the file is gone."""
    session = store.get_session(session_id)
    if not session["recording"]:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"session {session_id} has no recording")
    if session.get("recording_pruned"):
        raise HTTPException(
            status.HTTP_404_NOT_FOUND,
            f"the recording of session {session_id} was pruned at "
            f"{session['recording_pruned_at']} ({session['recording_pruned']}); its events and "
            "labels are kept",
        )
    try:
        return review_file(session["recording"], settings)
    except RecordingError:
        raise HTTPException(
            status.HTTP_404_NOT_FOUND,
            f"the recording of session {session_id} ({session['recording']}) is missing",
        ) from None


@router.get("/sessions", tags=["sessions"], response_model=list[RunSession], responses=READ)
def list_sessions(
    _: CurrentUser,
    store: StoreDep,
    limit: Annotated[int, Query(ge=1, le=500)] = 50,
    offset: Offset = 0,
) -> list[dict[str, Any]]:
    """Sessions, newest first."""
    return store.list_sessions(limit=limit, offset=offset)


@router.get(
    "/sessions/{session_id}", tags=["sessions"], response_model=RunSession, responses=READ_ONE
)
def get_session(session_id: Id, _: CurrentUser, store: StoreDep) -> dict[str, Any]:
    """One session."""
    return store.get_session(session_id)


@router.get(
    "/sessions/{session_id}/events",
    tags=["sessions"],
    response_model=list[SessionEvent],
    responses=READ_ONE,
)
def session_events(session_id: Id, _: CurrentUser, store: StoreDep) -> list[dict[str, Any]]:
    """A session's events in time order."""
    return store.list_events(session_id)


@router.get(
    "/sessions/{session_id}/timeline",
    tags=["sessions"],
    response_model=Timeline,
    responses=RECORDED,
)
def session_timeline(
    session_id: Id, _: CurrentUser, store: StoreDep, settings: SettingsDep
) -> dict[str, Any]:
    """The session's signals over time, from its recording (``backend.data.review.timeline``)."""
    path = _recording(store, settings, session_id)
    return review.timeline(path)


@router.get(
    "/sessions/{session_id}/frame",
    tags=["sessions"],
    response_class=Response,
    responses={
        200: {
            "content": {"image/jpeg": {}},
            "headers": {
                name: {"description": what, "schema": {"type": "string"}}
                for name, what in FRAME_HEADERS.items()
            },
        },
        **RECORDED,
    },
)
def session_frame(
    session_id: Id,
    _: CurrentUser,
    store: StoreDep,
    settings: SettingsDep,
    t: Annotated[float, Query(ge=0, le=MAX_SECONDS, allow_inf_nan=False)],
    layers: Annotated[
        str,
        Query(
            max_length=64,
            json_schema_extra={"pattern": LAYERS_PATTERN},
            description="Overlays, comma separated, of P (corridor), X (external innovation) "
            "and K (evidence region); empty: none.",
        ),
        AfterValidator(_layers),
    ] = "",
) -> Response:
    """The recorded top view at time ``t`` with the overlays (``review.frame_view``); the
    headers say the frame's own time and wall time and where each arm's evidence box is."""
    path = _recording(store, settings, session_id)
    names = [x.strip() for x in layers.split(",") if x.strip()]
    try:
        jpeg, meta = review.frame_view(path, t, names)
    except ValueError as exc:  # a layer or time review refuses
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, str(exc)) from None
    headers = {
        "X-Frame-T": f"{meta['t']:.6f}",
        "X-Frame-Wall": f"{meta['wall']:.6f}",
        "X-Frame-Size": f"{meta['width']}x{meta['height']}",
        "X-Evidence": json.dumps(meta["evidence"], separators=(",", ":")),
    }
    return Response(jpeg, media_type="image/jpeg", headers=headers)


@router.get("/labels", tags=["labels"], response_model=list[LabelPublic], responses=READ)
def list_labels(
    _: CurrentUser, store: StoreDep, session_id: Id | None = None
) -> list[dict[str, Any]]:
    """Labels (``?session_id=``: of one session)."""
    return store.list_labels(session_id=session_id)


@router.post(
    "/labels",
    tags=["labels"],
    status_code=status.HTTP_201_CREATED,
    response_model=LabelPublic,
    responses=WRITE,
)
def create_label(body: NewLabel, user: OperatorUser, store: StoreDep) -> dict[str, Any]:
    """A new label of a time span of one arm (404 for an unknown session; 422 for a false
    alarm of class C4)."""
    try:
        return store.create_label(by=user["id"], **body.model_dump())
    except ConfigError as exc:  # a rule the store keeps (the class of a false alarm)
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, str(exc)) from None


@router.patch("/labels/{label_id}", tags=["labels"], response_model=LabelPublic, responses=WRITE)
def update_label(
    label_id: Id, body: LabelChange, user: OperatorUser, store: StoreDep
) -> dict[str, Any]:
    """Change some fields of a label (who and when are kept, and the audit log has the
    values before and after); 422 when the changed span would end before it starts, or the
    label would be a false alarm of class C4."""
    try:
        return store.update_label(label_id, by=user["id"], **body.model_dump(exclude_none=True))
    except ConfigError as exc:  # the span with the label's stored t0 or t1
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, str(exc)) from None


@router.delete("/labels/{label_id}", tags=["labels"], response_model=LabelPublic, responses=DELETE)
def delete_label(label_id: Id, user: OperatorUser, store: StoreDep) -> dict[str, Any]:
    """Delete a label; returns what it was."""
    return store.delete_label(label_id, by=user["id"])


@router.post(
    "/export",
    tags=["export"],
    response_model=ExportResult,
    responses=error_responses(400, 401, 403, 404, 422),
)
def export(
    body: ExportBody, user: OperatorUser, store: StoreDep, settings: SettingsDep
) -> dict[str, Any]:
    """Write a dataset folder (manifest, recordings, ``labels.json``) under
    ``<data_dir>/exports/``."""
    stamp = dt.datetime.now(dt.UTC).strftime("%Y%m%dT%H%M%S%fZ")
    out_dir = settings.data_dir / "exports" / stamp
    result = export_dataset(store, out_dir, body.session_ids)
    store.audit(
        user_id=user["id"],
        action="export",
        target=str(out_dir),
        detail={"session_ids": body.session_ids, "path": str(result.get("path", out_dir))},
    )
    return result
