"""Writing a session to an MCAP file (:class:`RecordingWriter`)."""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import cv2
import numpy as np
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from mcap.exceptions import McapError
from mcap.writer import LIBRARY_IDENTIFIER
from mcap.writer import Writer as McapWriter

from patchmon.cell import CellConfig, CellConfigError
from patchmon.contracts import Frame, FrameTruth, InterventionSignal, PolicyContext
from patchmon.kinematics import KinematicsError
from patchmon.recording import _foxglove as fx
from patchmon.recording._codec import _array_out, _dumps, _float_out, _jsonable, _same, _stamp
from patchmon.recording._errors import RecordingError
from patchmon.recording._schemas import (
    _MAX_SEQ,
    CELL_METADATA,
    EPISODE_METADATA,
    FORMAT_VERSION,
    HEADER_SCHEMA,
    IMAGE_FORMATS,
    IMAGE_SCHEMA,
    JOINT_NAMES,
    JOINT_SCHEMA,
    JSON_SCHEMAS,
    POLICY_SCHEMA,
    TOPIC_FRAME,
    TOPIC_TRUTH,
    TRUTH_SCHEMA,
    _compression,
    _image_schema_data,
    _image_topic,
    _is_builtin,
    _joint_topic,
    _policy_topic,
)

logger = logging.getLogger("patchmon.recording")

FLUSH_EVERY_S = 0.5
"""A live recording's durability bound: a plain writer finishes its chunk and hands the file to
the OS once a frame comes this much session time after the last flush (a ``kill -9`` loses at
most this much plus one frame)."""
_BY_MODE: Any = object()


# --------------------------------------------------------------------------- writer


@dataclass
class _SamplesState:
    seq: int
    chunk: np.ndarray
    samples: np.ndarray | None
    embedding: np.ndarray | None = None
    sample_ends: np.ndarray | None = None


class RecordingWriter:
    """Writes one session to an MCAP file; use as a context manager (or call :meth:`close`).

    ``image_format``: ``"jpeg"`` (``jpeg_quality``) or ``"png"`` (lossless). ``start_time_ns``:
    the wall-clock time of ``t = 0`` (default: now). ``chunk_size``: most bytes per MCAP chunk.
    Frames come in increasing ``seq``; a frame's extras (:meth:`write_json`) after it and before
    the next one (or ahead, for a later seq).

    ``flush_every_s``: before a frame whose ``t`` is this much session time past the last flush,
    the chunk being filled is finished and the file flushed to the OS (``fsync``: and to the
    disk), so a killed process leaves every earlier frame on disk; :func:`recover` then gives the
    file its summary. None: chunks are written when full. Default: :data:`FLUSH_EVERY_S` for a
    plain writer, None for an atomic one.

    ``atomic=True`` (a finished artefact): written to ``<path>.part`` and renamed by
    :meth:`close`; an exception or :meth:`discard` removes the ``.part`` and leaves ``path`` as
    it was. ``atomic=False`` (default, a live session): written in place, and an exception still
    finishes the file, so a crash keeps every frame written so far.

    ``foxglove`` (default True): the file also carries the cell as Foxglove's 3D and Image
    panels show it (:mod:`patchmon.recording._foxglove`): the arms' transforms on every frame,
    the cell's URDF, the cameras' calibration, and with :meth:`write`'s ``signals`` the
    corridor and evidence region on the top image and each arm's chunk path and evidence box
    in 3D. The reader skips these topics.
    """

    def __init__(
        self,
        path: Path | str,
        cell: CellConfig,
        meta: Mapping[str, Any] | None = None,
        *,
        image_format: str = "jpeg",
        jpeg_quality: int = 90,
        start_time_ns: int | None = None,
        chunk_size: int = 1 << 20,
        atomic: bool = False,
        flush_every_s: float | None = _BY_MODE,
        fsync: bool = False,
        foxglove: bool = True,
    ) -> None:
        if image_format not in IMAGE_FORMATS:
            raise ValueError(f"image_format must be one of {IMAGE_FORMATS}, got {image_format!r}")
        if not 1 <= int(jpeg_quality) <= 100:
            raise ValueError(f"jpeg_quality must be in 1..100, got {jpeg_quality}")
        self.path = Path(path)
        self.atomic = bool(atomic)
        self._write_path = (
            self.path.with_name(self.path.name + ".part") if self.atomic else self.path
        )
        self.cell = cell
        self.image_format = image_format
        self.jpeg_quality = int(jpeg_quality)
        self.start_time_ns = time.time_ns() if start_time_ns is None else int(start_time_ns)
        if self.start_time_ns < 0:
            raise ValueError(f"start_time_ns must be >= 0, got {self.start_time_ns}")
        if flush_every_s is _BY_MODE:
            flush_every_s = None if self.atomic else FLUSH_EVERY_S
        if flush_every_s is not None and not (math.isfinite(flush_every_s) and flush_every_s >= 0):
            raise ValueError(f"flush_every_s must be a finite time ≥ 0 s, got {flush_every_s}")
        self.flush_every_s = flush_every_s
        self.fsync = bool(fsync)
        self._flushed_t: float | None = None
        self.frames_written = 0
        self.frames_flushed = 0
        """Frames handed to the OS (all of them once the file is closed)."""
        self._closed = False
        self._last_seq: int | None = None
        self._extra_seq: dict[str, int] = {}
        self._channels: dict[str, tuple[int, str]] = {}
        self._schemas: dict[str, int] = {}
        self._samples: dict[str, _SamplesState] = {}
        self._camera_names = {"top": cell.top.name if "top" in cell.cameras else "top"}
        try:
            self._scene = fx.CellScene(cell) if foxglove else None
        except (KinematicsError, OSError) as exc:
            raise RecordingError(
                self.path, f"cannot build the cell's Foxglove scene: {exc} (or pass foxglove=False)"
            ) from exc
        episode = _dumps(_jsonable(dict(meta or {}), f"{self.path}: episode metadata"))
        try:
            self._file: IO[bytes] = open(self._write_path, "wb")  # noqa: SIM115 (see close())
        except OSError as exc:
            raise RecordingError(self.path, f"cannot create the recording file: {exc}") from exc
        try:
            self._mcap = McapWriter(self._file, chunk_size=chunk_size, compression=_compression())
            self._mcap.start(
                profile="", library=f"patchmon recording v{FORMAT_VERSION}; {LIBRARY_IDENTIFIER}"
            )
            self._mcap.add_metadata(CELL_METADATA, {"json": _dumps(cell.to_dict()).decode()})
            self._mcap.add_metadata(
                EPISODE_METADATA,
                {
                    "json": episode.decode(),
                    "start_time_ns": str(self.start_time_ns),
                    "format_version": str(FORMAT_VERSION),
                    "image_format": image_format,
                },
            )
            if self._scene is not None:
                self._start_scene()
            self._file.flush()
        except (OSError, McapError) as exc:
            self._file.close()
            if self.atomic:
                self._write_path.unlink(missing_ok=True)
            raise RecordingError(self.path, f"cannot start the recording: {exc}") from exc

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, *exc_info: object) -> None:
        if exc_type is not None and self.atomic:
            self.discard()
        else:
            self.close()

    # ------------------------------------------------------------------ public

    def write(
        self,
        frame: Frame,
        truth: FrameTruth | None = None,
        *,
        signals: Mapping[str, InterventionSignal] | None = None,
    ) -> None:
        """Append one frame (and its ground truth, if any). Cameras that are None are skipped.

        ``signals``: the monitor's signals of this tick, if it has new ones; with a Foxglove
        scene they are drawn as the frame's overlays (the signals themselves are recorded by
        the caller, as ``/monitor/<arm>`` extras).
        """
        self._check_open()
        seq = int(frame.seq)
        if self._last_seq is not None and seq <= self._last_seq:
            raise RecordingError(
                self.path,
                f"frame seq {seq} does not follow the previous frame's seq {self._last_seq}; "
                "write frames in increasing seq order",
            )
        self._check_seq(seq)
        t = float(frame.t)
        log_time = self._log_time(t)
        where = f"{self.path}: frame {seq}"
        self._maybe_flush(t)

        messages: list[tuple[str, str, bytes]] = []
        cameras: list[str] = []
        if frame.top is not None:
            cameras.append("top")
            messages.append(self._image("top", frame.top, log_time))
        for arm, img in frame.wrist.items():
            if img is not None:
                cameras.append(f"wrist_{arm}")
                messages.append(self._image(f"wrist_{arm}", img, log_time))
        for arm, state in frame.arms.items():
            messages.append(
                (
                    _joint_topic(arm),
                    JOINT_SCHEMA,
                    _dumps(
                        {
                            **_stamp(seq, t, log_time),
                            "name": list(JOINT_NAMES),
                            "position": _array_out(state.q),
                            "effort": _array_out(state.tau),
                            "gripper_effort": _float_out(state.gripper_effort),
                        }
                    ),
                )
            )
        new_samples: dict[str, _SamplesState] = {}
        for arm, ctx in frame.policy.items():
            payload, state = self._policy(arm, ctx, seq)
            if state is not None:
                new_samples[arm] = state
            messages.append(
                (_policy_topic(arm), POLICY_SCHEMA, _dumps({**_stamp(seq, t, log_time), **payload}))
            )
        if truth is not None:
            try:
                arms_truth = {arm: _jsonable(a, where) for arm, a in truth.arms.items()}
            except TypeError as exc:
                raise RecordingError(self.path, f"ground truth of frame {seq}: {exc}") from exc
            body = {
                "scenario": truth.scenario,
                "target_arm": truth.target_arm,
                "arms": arms_truth,
            }
            messages.append(
                (TOPIC_TRUTH, TRUTH_SCHEMA, _dumps({**_stamp(seq, t, log_time), **body}))
            )
        header = {
            **_stamp(seq, t, log_time),
            "index": self.frames_written,
            "cameras": cameras,
            "wrist": list(frame.wrist),
            "arms": list(frame.arms),
            "policy": list(frame.policy),
            "truth": truth is not None,
            "topics": [topic for topic, _, _ in messages],
        }
        scene = [] if self._scene is None else self._scene_messages(frame, signals, log_time, seq)
        if scene:
            header["scene"] = [topic for topic, _, _ in scene]
        self._emit(TOPIC_FRAME, HEADER_SCHEMA, _dumps(header), log_time, seq)
        for topic, schema, data in messages + scene:
            self._emit(topic, schema, data, log_time, seq)
        self._samples.update(new_samples)
        self._last_seq = seq
        self.frames_written += 1

    def write_json(
        self, topic: str, schema_name: str, obj: Mapping[str, Any], t: float, seq: int
    ) -> None:
        """Append a JSON message for frame ``seq`` (read back as ``RecordedFrame.extras[topic]``).

        numpy arrays/scalars, tuples and dataclasses inside ``obj`` are converted.
        """
        self._check_open()
        if not topic.startswith("/") or _is_builtin(topic):
            raise RecordingError(
                self.path,
                f"topic {topic!r} is not usable for extras: give a topic starting with '/' that is "
                f"not one of the frame topics ({TOPIC_FRAME}, {TOPIC_TRUTH}, /cam/*, /arm/*, "
                "/policy/*)",
            )
        seq = int(seq)
        self._check_seq(seq)
        if self._last_seq is not None and seq < self._last_seq:
            raise RecordingError(
                self.path,
                f"{topic}: extras for frame {seq} come after frame {self._last_seq} was written; "
                "write a frame's extras before the next frame",
            )
        if topic in self._extra_seq and seq <= self._extra_seq[topic]:
            raise RecordingError(
                self.path,
                f"{topic}: already wrote extras for seq {self._extra_seq[topic]}; each topic takes "
                "one message per frame, in seq order",
            )
        if not isinstance(obj, Mapping) and not dataclasses.is_dataclass(obj):
            raise RecordingError(
                self.path, f"{topic}: extras must be a dict, got {type(obj).__name__}"
            )
        try:
            data = _dumps(_jsonable(obj, f"{self.path}: {topic}"))
        except TypeError as exc:
            raise RecordingError(self.path, str(exc)) from exc
        self._emit(topic, schema_name, data, self._log_time(float(t)), seq)
        self._extra_seq[topic] = seq

    def flush(self) -> None:
        """Finish the chunk being filled and hand everything written so far to the OS (and to
        the disk with ``fsync``): a killed process keeps it."""
        self._check_open()
        try:
            self._mcap.flush()
            if self.fsync:
                os.fsync(self._file.fileno())
        except (OSError, McapError) as exc:
            raise RecordingError(self.path, f"cannot flush the recording: {exc}") from exc
        self.frames_flushed = self.frames_written

    def close(self) -> None:
        """Finish the file (summary and index) and close it. Safe to call more than once."""
        if self._closed:
            return
        self._closed = True
        try:
            self._mcap.finish()
        except (OSError, McapError) as exc:
            self._file.close()
            if self.atomic:
                self._write_path.unlink(missing_ok=True)
            raise RecordingError(self.path, f"cannot finish the recording: {exc}") from exc
        self._file.close()
        self.frames_flushed = self.frames_written
        if self.atomic:
            try:
                self._write_path.replace(self.path)
            except OSError as exc:
                self._write_path.unlink(missing_ok=True)
                raise RecordingError(self.path, f"cannot rename the finished file: {exc}") from exc
        logger.debug("closed recording %s (%d frames)", self.path, self.frames_written)

    def discard(self) -> None:
        """Stop writing and drop the file: an atomic writer removes its ``.part`` (``path`` is
        untouched); a plain writer removes ``path``. Safe after :meth:`close` (then a no-op)."""
        if self._closed:
            return
        self._closed = True
        self._file.close()
        self._write_path.unlink(missing_ok=True)
        logger.debug("discarded recording %s (%d frames)", self.path, self.frames_written)

    # ------------------------------------------------------------------ internals

    def _start_scene(self) -> None:
        """The cell's URDF (attachments and ``/robot_description``) and the cameras'
        calibration, at t = 0 (seq 0; the reader skips them)."""
        scene = self._scene
        assert scene is not None
        ns = self.start_time_ns
        for name, media_type, data in scene.attachments():
            self._mcap.add_attachment(
                create_time=ns, log_time=ns, name=name, media_type=media_type, data=data
            )
        self._emit(fx.TOPIC_ROBOT, fx.ROBOT_SCHEMA, _dumps({"data": scene.urdf()}), ns, 0)
        for topic, data in scene.calibrations(ns):
            self._emit(topic, fx.CALIBRATION_SCHEMA, data, ns, 0)

    def _scene_messages(
        self,
        frame: Frame,
        signals: Mapping[str, InterventionSignal] | None,
        ns: int,
        seq: int,
    ) -> list[tuple[str, str, bytes]]:
        """The frame's Foxglove scene messages (``(topic, schema, data)``), written after its
        own and listed in its header's ``scene`` (so recovery knows when they are all there)."""
        scene = self._scene
        assert scene is not None
        out: list[tuple[str, str, bytes]] = []
        try:
            out.append((fx.TOPIC_TF, fx.TF_SCHEMA, scene.transforms(frame.arms, ns)))
            for arm in scene.kins:
                data = scene.scene_update(
                    arm,
                    frame.arms.get(arm),
                    frame.policy.get(arm),
                    None if signals is None else signals.get(arm),
                    ns,
                    with_signal=signals is not None,
                )
                out.append((fx.scene_topic(arm), fx.SCENE_SCHEMA, data))
            size = None
            if frame.top is not None:
                size = frame.top.shape[1], frame.top.shape[0]
            elif "top" in self.cell.cameras:
                size = self.cell.top.intrinsics.width, self.cell.top.intrinsics.height
            if signals is not None and size is not None:
                width, height = size
                corridor, evidence = scene.annotations(signals, int(width), int(height), ns)
                out.append((fx.TOPIC_CORRIDOR, fx.ANNOTATIONS_SCHEMA, corridor))
                out.append((fx.TOPIC_EVIDENCE, fx.ANNOTATIONS_SCHEMA, evidence))
        except (ValueError, TypeError, cv2.error) as exc:
            raise RecordingError(
                self.path, f"frame {seq}: cannot build its Foxglove scene messages: {exc}"
            ) from exc
        return out

    def _check_open(self) -> None:
        if self._closed:
            raise RecordingError(self.path, "the recording is closed; open a new RecordingWriter")

    def _maybe_flush(self, t: float) -> None:
        """Flush before the frame at ``t`` when the last flush is ``flush_every_s`` behind (the
        previous frame and its extras are then complete on disk)."""
        every = self.flush_every_s
        if every is None:
            return
        if self._flushed_t is None or t < self._flushed_t:
            self._flushed_t = t
        elif t - self._flushed_t >= every and self.frames_written:
            self.flush()
            self._flushed_t = t

    def _check_seq(self, seq: int) -> None:
        if not 0 <= seq < _MAX_SEQ:
            raise RecordingError(self.path, f"seq {seq} outside 0..{_MAX_SEQ - 1}")

    def _log_time(self, t: float) -> int:
        if not math.isfinite(t):
            raise RecordingError(self.path, f"message time t={t} is not finite")
        ns = self.start_time_ns + round(t * 1e9)
        if ns < 0:
            raise RecordingError(self.path, f"t={t} s lies before the epoch; raise start_time_ns")
        return ns

    def _image(self, camera: str, img: np.ndarray, log_time: int) -> tuple[str, str, bytes]:
        bgr = cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2BGR)
        if self.image_format == "jpeg":
            ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
        else:
            ok, buf = cv2.imencode(".png", bgr)
        if not ok:
            raise RecordingError(
                self.path,
                f"OpenCV could not encode the {camera} image as "
                f"{self.image_format} (shape {img.shape})",
            )
        msg = CompressedImage(
            frame_id=self._camera_name(camera), data=buf.tobytes(), format=self.image_format
        )
        msg.timestamp.FromNanoseconds(log_time)
        return _image_topic(camera), IMAGE_SCHEMA, msg.SerializeToString()

    def _camera_name(self, camera: str) -> str:
        if camera not in self._camera_names:
            arm = camera.removeprefix("wrist_")
            try:
                self._camera_names[camera] = self.cell.wrist(arm).name
            except CellConfigError:
                self._camera_names[camera] = camera
        return self._camera_names[camera]

    def _policy(
        self, arm: str, ctx: PolicyContext, seq: int
    ) -> tuple[dict[str, Any], _SamplesState | None]:
        """The policy message body and, when samples are stored here, the new carry state."""
        last = self._samples.get(arm)
        fresh = (
            ctx.chunk_step == 0
            or last is None
            or not _same(last.chunk, ctx.chunk)
            or not _same(last.samples, ctx.samples)
            or not _same(last.embedding, ctx.embedding)
            or not _same(last.sample_ends, ctx.sample_ends)
        )
        body: dict[str, Any] = {
            "policy_id": ctx.policy_id,
            "chunk_step": ctx.chunk_step,
            "paused": bool(ctx.paused),
            "chunk": _array_out(ctx.chunk),
        }
        if fresh:
            body["samples"] = None if ctx.samples is None else _array_out(ctx.samples)
            body["samples_seq"] = seq
            if ctx.embedding is not None:
                body["embedding"] = _array_out(ctx.embedding)
            if ctx.sample_ends is not None:
                body["sample_ends"] = _array_out(ctx.sample_ends)
            samples = None if ctx.samples is None else ctx.samples.copy()
            emb = None if ctx.embedding is None else ctx.embedding.copy()
            ends = None if ctx.sample_ends is None else ctx.sample_ends.copy()
            return body, _SamplesState(seq, ctx.chunk.copy(), samples, emb, ends)
        body["samples"] = None
        body["samples_seq"] = last.seq
        return body, None

    def _emit(self, topic: str, schema_name: str, data: bytes, log_time: int, seq: int) -> None:
        try:
            channel = self._channel(topic, schema_name)
            self._mcap.add_message(
                channel, log_time=log_time, data=data, publish_time=log_time, sequence=seq
            )
        except (OSError, McapError) as exc:
            raise RecordingError(self.path, f"cannot write {topic}: {exc}") from exc

    def _channel(self, topic: str, schema_name: str) -> int:
        known = self._channels.get(topic)
        if known is not None:
            if known[1] != schema_name:
                raise RecordingError(
                    self.path,
                    f"topic {topic} carries {known[1]} messages; cannot write {schema_name} to it",
                )
            return known[0]
        protobuf = schema_name == IMAGE_SCHEMA or schema_name in fx.PROTOBUF_SCHEMAS
        if schema_name not in self._schemas:
            if schema_name == IMAGE_SCHEMA:
                encoding, data = "protobuf", _image_schema_data()
            elif protobuf:
                encoding, data = "protobuf", fx.schema_data(schema_name)
            else:
                schema = JSON_SCHEMAS.get(schema_name, {"title": schema_name, "type": "object"})
                encoding, data = "jsonschema", _dumps(schema)
            self._schemas[schema_name] = self._mcap.register_schema(schema_name, encoding, data)
        encoding = "protobuf" if protobuf else "json"
        channel = self._mcap.register_channel(
            topic, encoding, self._schemas[schema_name], fx.channel_metadata(topic)
        )
        self._channels[topic] = (channel, schema_name)
        return channel
