"""Session recordings as MCAP files: one file per episode/session (DESIGN.md, "MCAP recorder").

The files are standard chunked, compressed MCAP written through ``mcap.writer.Writer``, so the
``mcap`` CLI and Foxglove open them. Layout:

- Metadata ``patchmon.cell`` (``json``: :meth:`CellConfig.to_dict`) and ``patchmon.episode``
  (``json``: the caller's episode dict; ``start_time_ns``; ``format_version``), written first.
- Per frame, in this order: ``/frame`` (``patchmon.FrameHeader``: seq, t, the cameras present
  and the topics that follow), then ``/cam/top``, ``/cam/wrist_<arm>`` (``foxglove.
  CompressedImage``, protobuf, JPEG or PNG), ``/arm/<arm>/joint_state`` (``patchmon.JointState``),
  ``/policy/<arm>`` (``patchmon.PolicyContext``) and optionally ``/truth``
  (``patchmon.FrameTruth``). Everything but the images is JSON with a JSON schema.
- Extras (monitor outputs, router decisions) on any other topic via
  :meth:`RecordingWriter.write_json`, tied to a frame by ``seq`` (the MCAP message sequence).

Message times are ``start_time_ns + round(t * 1e9)``. JSON cannot hold non-finite floats, so
NaN/±inf are written as the strings ``"NaN"``, ``"Infinity"`` and ``"-Infinity"`` and restored
on reading. Policy ``samples`` are stored only when they (or the chunk) change or a chunk
starts (``chunk_step == 0``); the reader carries them forward.

Reading streams the file record by record (:class:`RecordingReader`). A truncated or corrupt
file yields every frame that lies intact before the damage and then reports a
:class:`RecordingError` naming the file and the byte offset; a frame whose messages are not all
there is dropped, never yielded half-filled.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import logging
import math
import struct
import time
import zlib
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import cv2
import numpy as np
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, DataEnd, Footer, McapRecord, Message, Metadata
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.summary import Summary
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType
from mcap.writer import Writer as McapWriter
from mcap_protobuf.schema import build_file_descriptor_set

from patchmon.cell import CellConfig, CellConfigError
from patchmon.contracts import ArmState, ArmTruth, ContractError, Frame, FrameTruth, PolicyContext
from patchmon.errors import PatchmonError

logger = logging.getLogger(__name__)

FORMAT_VERSION = 1
CELL_METADATA = "patchmon.cell"
EPISODE_METADATA = "patchmon.episode"

TOPIC_FRAME = "/frame"
TOPIC_TRUTH = "/truth"
IMAGE_SCHEMA = "foxglove.CompressedImage"
HEADER_SCHEMA = "patchmon.FrameHeader"
JOINT_SCHEMA = "patchmon.JointState"
POLICY_SCHEMA = "patchmon.PolicyContext"
TRUTH_SCHEMA = "patchmon.FrameTruth"
JOINT_NAMES: tuple[str, ...] = (
    "joint1",
    "joint2",
    "joint3",
    "joint4",
    "joint5",
    "joint6",
    "gripper",
)
IMAGE_FORMATS = ("jpeg", "png")

_MAGIC = struct.pack("<8B", 137, 77, 67, 65, 80, 48, 13, 10)
_FOOTER_LEN = 1 + 8 + 8 + 8 + 4
"""Footer record: opcode, length, summary_start, summary_offset_start, summary_crc."""
_MAX_RECORD = 1 << 30
"""Largest record the reader loads (a corrupt length field must not exhaust memory)."""
_MAX_SEQ = 2**32
"""``seq`` travels in the MCAP message sequence field (uint32)."""

_NONFINITE_OUT = {"nan": "NaN", "inf": "Infinity", "-inf": "-Infinity"}
_NONFINITE_IN = {"NaN": math.nan, "Infinity": math.inf, "-Infinity": -math.inf}

_NUMBER = {"type": ["number", "string"], "description": "non-finite values as 'NaN'/'Infinity'"}
_TIME = {
    "type": "object",
    "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}},
}
_STAMP = {"seq": {"type": "integer"}, "t": _NUMBER, "timestamp": _TIME}
_ARRAY7 = {"type": "array", "items": _NUMBER, "minItems": 7, "maxItems": 7}
JSON_SCHEMAS: dict[str, dict[str, Any]] = {
    HEADER_SCHEMA: {
        "title": HEADER_SCHEMA,
        "type": "object",
        "properties": {
            **_STAMP,
            "index": {"type": "integer", "description": "frames written before this one"},
            "cameras": {"type": "array", "items": {"type": "string"}},
            "wrist": {"type": "array", "items": {"type": "string"}},
            "arms": {"type": "array", "items": {"type": "string"}},
            "policy": {"type": "array", "items": {"type": "string"}},
            "truth": {"type": "boolean"},
            "topics": {"type": "array", "items": {"type": "string"}},
        },
    },
    JOINT_SCHEMA: {
        "title": JOINT_SCHEMA,
        "type": "object",
        "properties": {
            **_STAMP,
            "name": {"type": "array", "items": {"type": "string"}},
            "position": _ARRAY7,
            "effort": _ARRAY7,
            "gripper_effort": _NUMBER,
        },
    },
    POLICY_SCHEMA: {
        "title": POLICY_SCHEMA,
        "type": "object",
        "properties": {
            **_STAMP,
            "policy_id": {"type": "string"},
            "chunk_step": {"type": "integer"},
            "paused": {"type": "boolean"},
            "chunk": {"type": "array", "items": _ARRAY7},
            "samples": {"type": ["array", "null"], "items": {"type": "array", "items": _ARRAY7}},
            "samples_seq": {
                "type": "integer",
                "description": "seq of the frame whose message holds these samples",
            },
        },
    },
    TRUTH_SCHEMA: {
        "title": TRUTH_SCHEMA,
        "type": "object",
        "properties": {
            **_STAMP,
            "scenario": {"type": "string"},
            "target_arm": {"type": ["string", "null"]},
            "arms": {"type": "object", "additionalProperties": {"type": "object"}},
        },
    },
}


class RecordingError(PatchmonError, RuntimeError):
    """A recording could not be written or read. The message names the file (and the byte
    offset where the damage was found, when known); ``frames_read`` counts the intact frames
    read before it."""

    def __init__(
        self,
        path: Path | str,
        problem: str,
        *,
        offset: int | None = None,
        frames_read: int | None = None,
    ) -> None:
        self.path = Path(path)
        self.offset = offset
        self.frames_read = frames_read
        where = f"{self.path}" if offset is None else f"{self.path} at byte {offset}"
        message = f"{where}: {problem}"
        if frames_read is not None:
            message += f" ({frames_read} intact frame(s) were read before the damage)"
        super().__init__(message)


class _Damage(Exception):
    """Internal: the data section is unreadable from ``offset`` on."""

    def __init__(self, offset: int, cause: str) -> None:
        super().__init__(cause)
        self.offset = offset
        self.cause = cause


# --------------------------------------------------------------------------- JSON helpers


def _float_out(x: float) -> float | str:
    return x if math.isfinite(x) else _NONFINITE_OUT[repr(x)]


def _array_out(value: Any) -> list:
    """A float array as nested lists, non-finite entries as strings."""
    arr = np.asarray(value, dtype=np.float64)
    finite = np.isfinite(arr)
    if finite.all():
        return arr.tolist()
    out = arr.astype(object)
    out[~finite] = [_NONFINITE_OUT[repr(float(v))] for v in arr[~finite]]
    return out.tolist()


def _array_in(value: Any, shape: tuple[int | None, ...], what: str) -> np.ndarray:
    """Inverse of :func:`_array_out`; ``None`` in ``shape`` matches any length."""
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim != len(shape) or any(
        n is not None and n != m for n, m in zip(shape, arr.shape, strict=True)
    ):
        raise ValueError(f"{what} has shape {arr.shape}, expected {shape}")
    return arr


def _jsonable(obj: Any, where: str) -> Any:
    """``obj`` as plain JSON values: numpy arrays and scalars, tuples, dataclasses and paths
    converted; non-finite floats as strings."""
    if obj is None or isinstance(obj, (str, bool)):
        return obj
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        return _float_out(float(obj))
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind in "fc":
            return _array_out(obj.real if obj.dtype.kind == "c" else obj)
        if obj.dtype.kind in "biu":
            return obj.tolist()
        return [_jsonable(v, where) for v in obj.tolist()]
    if isinstance(obj, Mapping):
        out = {}
        for k, v in obj.items():
            if not isinstance(k, (str, int, np.integer)):
                raise TypeError(f"{where}: dict key {k!r} is not a string")
            out[str(k)] = _jsonable(v, where)
        return out
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v, where) for v in obj]
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: _jsonable(getattr(obj, f.name), where) for f in dataclasses.fields(obj)}
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(
        f"{where}: cannot store a {type(obj).__name__} as JSON; convert it to numbers, "
        "strings, lists, dicts or numpy arrays first"
    )


def _restore(obj: Any) -> Any:
    """Inverse of :func:`_jsonable`'s non-finite encoding."""
    if isinstance(obj, str):
        return _NONFINITE_IN.get(obj, obj)
    if isinstance(obj, list):
        return [_restore(v) for v in obj]
    if isinstance(obj, dict):
        return {k: _restore(v) for k, v in obj.items()}
    return obj


def _dumps(obj: Any) -> bytes:
    return json.dumps(obj, allow_nan=False, separators=(",", ":")).encode()


def _stamp(seq: int, t: float, log_time: int) -> dict[str, Any]:
    return {
        "seq": seq,
        "t": _float_out(t),
        "timestamp": {"sec": log_time // 1_000_000_000, "nsec": log_time % 1_000_000_000},
    }


def _image_topic(camera: str) -> str:
    return f"/cam/{camera}"


def _joint_topic(arm: str) -> str:
    return f"/arm/{arm}/joint_state"


def _policy_topic(arm: str) -> str:
    return f"/policy/{arm}"


def _is_builtin(topic: str) -> bool:
    return topic in (TOPIC_FRAME, TOPIC_TRUTH) or topic.startswith(("/cam/", "/arm/", "/policy/"))


def _same(a: np.ndarray | None, b: np.ndarray | None) -> bool:
    if a is None or b is None:
        return a is None and b is None
    return a.shape == b.shape and bool(np.array_equal(a, b, equal_nan=True))


def _compression() -> CompressionType:
    if importlib.util.find_spec("zstandard") is not None:
        return CompressionType.ZSTD
    if importlib.util.find_spec("lz4") is not None:
        return CompressionType.LZ4
    return CompressionType.NONE


_IMAGE_SCHEMA_DATA: bytes | None = None


def _image_schema_data() -> bytes:
    global _IMAGE_SCHEMA_DATA
    if _IMAGE_SCHEMA_DATA is None:
        _IMAGE_SCHEMA_DATA = build_file_descriptor_set(CompressedImage).SerializeToString()
    return _IMAGE_SCHEMA_DATA


# --------------------------------------------------------------------------- writer


@dataclass
class _SamplesState:
    seq: int
    chunk: np.ndarray
    samples: np.ndarray | None


class RecordingWriter:
    """Writes one session to an MCAP file; use as a context manager (or call :meth:`close`).

    ``image_format``: ``"jpeg"`` (default, ``jpeg_quality``) or ``"png"`` (lossless).
    ``start_time_ns``: the wall-clock time of ``t = 0`` (default: now); message times are
    ``start_time_ns + round(t * 1e9)``. ``chunk_size``: bytes per MCAP chunk (a crash loses at
    most the chunk being filled).

    Frames must be written in increasing ``seq`` order, and extras (:meth:`write_json`) for a
    frame after that frame and before the next one (or ahead of it, for a later seq).

    ``atomic=True`` (a finished artefact, e.g. a dataset episode): the file is written to
    ``<path>.part`` and renamed onto ``path`` by :meth:`close`; when the ``with`` block ends in
    an exception (Ctrl-C included) or :meth:`discard` is called, the ``.part`` is removed and
    ``path`` is left as it was. ``atomic=False`` (default, a live session): the file is written
    in place and an exception still finishes it, so a crash keeps every frame written so far.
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
        self.frames_written = 0
        self._closed = False
        self._last_seq: int | None = None
        self._extra_seq: dict[str, int] = {}
        self._channels: dict[str, tuple[int, str]] = {}
        self._schemas: dict[str, int] = {}
        self._samples: dict[str, _SamplesState] = {}
        self._camera_names = {"top": cell.top.name if "top" in cell.cameras else "top"}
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

    def write(self, frame: Frame, truth: FrameTruth | None = None) -> None:
        """Append one frame (and its ground truth, if any). Cameras that are None are skipped."""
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
        self._emit(TOPIC_FRAME, HEADER_SCHEMA, _dumps(header), log_time, seq)
        for topic, schema, data in messages:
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

    def _check_open(self) -> None:
        if self._closed:
            raise RecordingError(self.path, "the recording is closed; open a new RecordingWriter")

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
            samples = None if ctx.samples is None else ctx.samples.copy()
            return body, _SamplesState(seq, ctx.chunk.copy(), samples)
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
        if schema_name not in self._schemas:
            if schema_name == IMAGE_SCHEMA:
                encoding, data = "protobuf", _image_schema_data()
            else:
                schema = JSON_SCHEMAS.get(schema_name, {"title": schema_name, "type": "object"})
                encoding, data = "jsonschema", _dumps(schema)
            self._schemas[schema_name] = self._mcap.register_schema(schema_name, encoding, data)
        encoding = "protobuf" if schema_name == IMAGE_SCHEMA else "json"
        channel = self._mcap.register_channel(topic, encoding, self._schemas[schema_name])
        self._channels[topic] = (channel, schema_name)
        return channel


# --------------------------------------------------------------------------- reader


@dataclass
class RecordedFrame:
    """One frame read back: the frame, its ground truth (if recorded) and its extras by topic."""

    frame: Frame
    truth: FrameTruth | None
    extras: dict[str, dict] = field(default_factory=dict)


@dataclass
class _Group:
    """The raw messages of one frame, as found in the file."""

    header: dict[str, Any]
    offset: int
    messages: dict[str, tuple[Message, int]] = field(default_factory=dict)
    extras: dict[str, tuple[Message, int]] = field(default_factory=dict)

    @property
    def seq(self) -> int:
        return int(self.header["seq"])


class RecordingReader:
    """Reads a recording written by :class:`RecordingWriter`, streaming (one chunk in memory).

    The constructor reads the metadata (``cell``, ``meta``, ``start_time_ns``) and raises
    :class:`RecordingError` if the file is not a readable patchmon MCAP. :meth:`frames` yields
    the frames in seq order; after it hit damage, ``error`` holds the :class:`RecordingError`.
    """

    def __init__(self, path: Path | str) -> None:
        self.path = Path(path)
        self.error: RecordingError | None = None
        try:
            self._size = self.path.stat().st_size
        except OSError as exc:
            raise RecordingError(self.path, f"cannot open the recording: {exc}") from exc
        self._record_limit = max(1, min(self._size, _MAX_RECORD))
        metadata = self._read_metadata()
        if CELL_METADATA not in metadata:
            raise RecordingError(
                self.path,
                f"has no {CELL_METADATA!r} metadata: it is an MCAP file but not a patchmon "
                "recording (write it with patchmon.recording.RecordingWriter)",
            )
        try:
            self.cell: CellConfig = CellConfig.from_dict(
                json.loads(metadata[CELL_METADATA]["json"])
            )
            episode = metadata.get(EPISODE_METADATA, {})
            self.meta: dict[str, Any] = _restore(json.loads(episode.get("json", "{}")))
            self.start_time_ns: int = int(episode.get("start_time_ns", 0))
            self.format_version: int = int(episode.get("format_version", FORMAT_VERSION))
        except (KeyError, ValueError, TypeError, CellConfigError) as exc:
            raise RecordingError(self.path, f"its metadata does not decode: {exc}") from exc
        if self.format_version > FORMAT_VERSION:
            raise RecordingError(
                self.path,
                f"was written in recording format v{self.format_version}; this patchmon reads up "
                f"to v{FORMAT_VERSION}: upgrade patchmon",
            )
        self._summary = self._read_summary()
        self._n_frames: int | None = None

    # ------------------------------------------------------------------ public

    @property
    def n_frames(self) -> int:
        """Frames in the file: from the summary when it is intact, else by streaming through."""
        if self._n_frames is None:
            self._n_frames = self._count_from_summary()
        if self._n_frames is None:
            count = 0
            try:
                with self._open() as f:
                    for _ in self._groups(f):
                        count += 1
            except _Damage:
                pass
            self._n_frames = count
        return self._n_frames

    def __len__(self) -> int:
        return self.n_frames

    def __iter__(self) -> Iterator[RecordedFrame]:
        return self.frames()

    def frames(self, *, strict: bool = False, every: int = 1) -> Iterator[RecordedFrame]:
        """Yield the frames in seq order; ``every`` = k yields frames 0, k, 2k, ... only (the
        others are still read and checked, but their images are not decoded).

        On damage (a truncated or corrupt file) the frames intact before it are yielded, then
        ``error`` is set and, with ``strict``, raised; without, a warning is logged and the
        iteration ends.
        """
        if every < 1:
            raise ValueError(f"every must be ≥ 1, got {every}")
        self.error = None
        count = 0
        carried: dict[str, tuple[int, np.ndarray | None]] = {}
        try:
            with self._open() as f:
                for i, group in enumerate(self._groups(f)):
                    wanted = i % every == 0
                    recorded = self._decode(group, carried, images=wanted)
                    count += 1
                    if wanted:
                        yield recorded
        except _Damage as damage:
            self.error = RecordingError(
                self.path,
                f"the recording is damaged: {damage.cause}",
                offset=damage.offset,
                frames_read=count,
            )
            if strict:
                raise self.error from None
            logger.warning("%s; stopped reading there", self.error)

    # ------------------------------------------------------------------ file access

    def _open(self) -> IO[bytes]:
        try:
            return open(self.path, "rb")  # noqa: SIM115 (the caller closes it)
        except OSError as exc:
            raise RecordingError(self.path, f"cannot open the recording: {exc}") from exc

    def _read_metadata(self) -> dict[str, dict[str, str]]:
        """The Metadata records at the head of the file (before the first chunk)."""
        found: dict[str, dict[str, str]] = {}
        with self._open() as f:
            if f.read(len(_MAGIC)) != _MAGIC:
                raise RecordingError(
                    self.path,
                    "is not an MCAP file (it does not start with the MCAP magic bytes); give the "
                    "path of a .mcap recording written by patchmon",
                )
            f.seek(0)
            try:
                for _, record in self._records(f):
                    if isinstance(record, Metadata):
                        found[record.name] = dict(record.metadata)
                        if CELL_METADATA in found and EPISODE_METADATA in found:
                            break
                    elif isinstance(record, (Message, DataEnd, Footer)):
                        break
            except _Damage as damage:
                if CELL_METADATA not in found:
                    raise RecordingError(
                        self.path,
                        f"unreadable before its metadata: {damage.cause}",
                        offset=damage.offset,
                    ) from None
        return found

    def _read_summary(self) -> Summary | None:
        """The summary section if it is present and passes its CRC, else None."""
        try:
            with self._open() as f:
                if self._size < 2 * len(_MAGIC) + _FOOTER_LEN:
                    raise ValueError("file too short for a footer")
                f.seek(self._size - len(_MAGIC) - _FOOTER_LEN)
                tail = f.read(_FOOTER_LEN + len(_MAGIC))
                if tail[-len(_MAGIC) :] != _MAGIC:
                    raise ValueError("no MCAP magic at the end (the file was cut short)")
                opcode, length, summary_start, _, crc = struct.unpack("<BQQQI", tail[:_FOOTER_LEN])
                if opcode != 0x02 or length != _FOOTER_LEN - 9:
                    raise ValueError("no footer record before the closing magic")
                if summary_start == 0:
                    return None
                if crc:
                    f.seek(summary_start)
                    body = f.read(self._size - len(_MAGIC) - 4 - summary_start)
                    if zlib.crc32(body) != crc:
                        raise ValueError("summary CRC mismatch")
                f.seek(0)
                return make_reader(f).get_summary()
        except Exception as exc:  # noqa: BLE001 (any failure here means: no usable summary)
            logger.warning(
                "%s: summary section unreadable (%s); counting frames by streaming the file",
                self.path,
                exc,
            )
            return None

    def _count_from_summary(self) -> int | None:
        summary = self._summary
        if summary is None or summary.statistics is None:
            return None
        for channel in summary.channels.values():
            if channel.topic == TOPIC_FRAME:
                return int(summary.statistics.channel_message_counts.get(channel.id, 0))
        return 0

    def _records(self, f: IO[bytes]) -> Iterator[tuple[int, McapRecord]]:
        """``(offset, record)`` of the data section, chunks expanded (their records carry the
        chunk's offset). Ends at DataEnd; raises :class:`_Damage` where the file is damaged."""
        reader = StreamReader(
            f, emit_chunks=True, validate_crcs=True, record_size_limit=self._record_limit
        )
        records = iter(reader.records)
        while True:
            offset = f.tell()
            try:
                record = next(records)
            except StopIteration:
                raise _Damage(f.tell(), "the file ends without a data-end record") from None
            except Exception as exc:  # noqa: BLE001 (corrupt bytes surface as any error type)
                if f.tell() >= self._size:
                    raise _Damage(
                        offset,
                        f"the record starting here runs past the end of the file "
                        f"({self._size} bytes): the file was cut short (or the record is corrupt)",
                    ) from None
                raise _Damage(offset, f"corrupt record ({type(exc).__name__}: {exc})") from None
            if isinstance(record, Chunk):
                try:
                    inner = breakup_chunk(record, validate_crc=True)
                except Exception as exc:  # noqa: BLE001
                    raise _Damage(
                        offset, f"chunk does not decode ({type(exc).__name__}: {exc})"
                    ) from None
                for r in inner:
                    yield offset, r
            else:
                yield offset, record
            if isinstance(record, (DataEnd, Footer)):
                return

    def _groups(self, f: IO[bytes]) -> Iterator[_Group]:
        """Complete frames' raw messages, in file order; raises :class:`_Damage`."""
        channels: dict[int, Channel] = {}
        pending: _Group | None = None
        ahead: dict[int, dict[str, tuple[Message, int]]] = {}
        index = 0
        for offset, record in self._records(f):
            if isinstance(record, Channel):
                channels[record.id] = record
            elif isinstance(record, Message):
                channel = channels.get(record.channel_id)
                if channel is None:
                    raise _Damage(offset, f"message on unknown channel {record.channel_id}")
                topic, seq = channel.topic, record.sequence
                if topic == TOPIC_FRAME:
                    header = _header(record, offset, index)
                    if pending is not None:
                        yield _complete(pending, offset)
                    pending = _Group(header, offset)
                    pending.extras.update(ahead.pop(pending.seq, {}))
                    index += 1
                elif _is_builtin(topic):
                    if pending is None or seq != pending.seq:
                        raise _Damage(offset, f"{topic} message of frame {seq} outside that frame")
                    if topic in pending.messages or topic not in pending.header["topics"]:
                        raise _Damage(offset, f"unexpected {topic} message in frame {seq}")
                    pending.messages[topic] = (record, offset)
                elif channel.message_encoding == "json":
                    if pending is not None and seq == pending.seq:
                        pending.extras[topic] = (record, offset)
                    elif pending is None or seq > pending.seq:
                        ahead.setdefault(seq, {})[topic] = (record, offset)
                    else:
                        logger.warning(
                            "%s: %s message for frame %d arrived after that frame; dropped",
                            self.path,
                            topic,
                            seq,
                        )
            elif isinstance(record, (DataEnd, Footer)):
                if pending is not None:
                    yield _complete(pending, offset)
                if ahead:
                    logger.warning(
                        "%s: extras for frames %s that were never recorded; dropped",
                        self.path,
                        sorted(ahead),
                    )
                return

    # ------------------------------------------------------------------ decoding

    def _decode(
        self,
        group: _Group,
        carried: dict[str, tuple[int, np.ndarray | None]],
        *,
        images: bool = True,
    ) -> RecordedFrame:
        """Turn one frame's raw messages into contract objects; raises :class:`_Damage`."""
        h = group.header
        seq = group.seq
        topic = TOPIC_FRAME
        try:
            t = float(_restore(h["t"]))
            topic = _image_topic("top")
            top = self._image(group, "top") if images and "top" in h["cameras"] else None
            wrist: dict[str, np.ndarray | None] = {}
            for arm in h["wrist"]:
                camera = f"wrist_{arm}"
                topic = _image_topic(camera)
                wrist[arm] = (
                    self._image(group, camera) if images and camera in h["cameras"] else None
                )
            arms = {}
            for arm in h["arms"]:
                topic = _joint_topic(arm)
                msg = _json(group, topic)
                arms[arm] = ArmState(
                    q=_array_in(msg["position"], (7,), "position"),
                    tau=_array_in(msg["effort"], (7,), "effort"),
                    gripper_effort=float(_restore(msg["gripper_effort"])),
                )
            policy = {}
            for arm in h["policy"]:
                topic = _policy_topic(arm)
                policy[arm] = _policy(_json(group, topic), arm, seq, carried)
            truth = None
            if h["truth"]:
                topic = TOPIC_TRUTH
                truth = _truth(_restore(_json(group, topic)))
            topic = TOPIC_FRAME
            frame = Frame(seq=seq, t=t, top=top, wrist=wrist, arms=arms, policy=policy)
        except (KeyError, ValueError, TypeError, IndexError, ContractError) as exc:
            offset = group.messages[topic][1] if topic in group.messages else group.offset
            raise _Damage(
                offset,
                f"{topic} message of frame {seq} does not decode ({type(exc).__name__}: {exc})",
            ) from None
        extras: dict[str, dict] = {}
        for name, (record, offset) in group.extras.items():
            try:
                value = _restore(json.loads(record.data))
            except ValueError as exc:
                raise _Damage(
                    offset, f"{name} message of frame {seq} is not JSON ({exc})"
                ) from None
            if not isinstance(value, dict):
                raise _Damage(offset, f"{name} message of frame {seq} is not a JSON object")
            extras[name] = value
        return RecordedFrame(frame=frame, truth=truth, extras=extras)

    def _image(self, group: _Group, camera: str) -> np.ndarray:
        topic = _image_topic(camera)
        record, offset = group.messages[topic]
        try:
            msg = CompressedImage.FromString(record.data)
        except Exception as exc:  # noqa: BLE001 (protobuf's DecodeError and friends)
            raise _Damage(
                offset, f"{topic} message of frame {group.seq} is not a CompressedImage ({exc})"
            ) from None
        flag = getattr(cv2, "IMREAD_COLOR_RGB", None)
        buf = np.frombuffer(msg.data, dtype=np.uint8)
        img = (
            cv2.imdecode(buf, flag if flag is not None else cv2.IMREAD_COLOR) if buf.size else None
        )
        if img is None:
            raise _Damage(
                offset, f"{topic} image of frame {group.seq} ({msg.format}) does not decode"
            )
        if flag is None:
            img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
        return img


def _header(record: Message, offset: int, index: int) -> dict[str, Any]:
    try:
        header = json.loads(record.data)
        seq = int(header["seq"])
        for key in ("cameras", "wrist", "arms", "policy", "topics"):
            if not isinstance(header[key], list):
                raise TypeError(f"{key} is not a list")
        got_index = int(header["index"])
    except (ValueError, KeyError, TypeError) as exc:
        raise _Damage(offset, f"frame header does not decode ({exc})") from None
    if seq != record.sequence:
        raise _Damage(
            offset, f"frame header seq {seq} disagrees with its message ({record.sequence})"
        )
    if got_index != index:
        raise _Damage(
            offset,
            f"frame {seq} is frame #{got_index} of the session but only {index} "
            "frames precede it in the file: frames are missing",
        )
    return header


def _complete(group: _Group, found_at: int) -> _Group:
    """``group`` if all the messages its header announced arrived (checked at ``found_at``)."""
    missing = [t for t in group.header["topics"] if t not in group.messages]
    if missing:
        raise _Damage(
            found_at,
            f"frame {group.seq} (header at byte {group.offset}) lacks its "
            f"{', '.join(missing)} message(s)",
        )
    return group


def _json(group: _Group, topic: str) -> dict[str, Any]:
    value = json.loads(group.messages[topic][0].data)
    if not isinstance(value, dict):
        raise TypeError("message is not a JSON object")
    return value


def _policy(
    msg: dict[str, Any], arm: str, seq: int, carried: dict[str, tuple[int, np.ndarray | None]]
) -> PolicyContext:
    chunk = _array_in(msg["chunk"], (None, 7), "chunk")
    samples_seq = int(msg["samples_seq"])
    if samples_seq == seq:
        raw = msg["samples"]
        samples = None if raw is None else _array_in(raw, (None, chunk.shape[0], 7), "samples")
        carried[arm] = (seq, samples)
    else:
        origin = carried.get(arm)
        if origin is None or origin[0] != samples_seq:
            raise ValueError(f"samples refer to frame {samples_seq}, which was not read")
        samples = origin[1]
    return PolicyContext(
        policy_id=str(msg["policy_id"]),
        chunk=chunk,
        chunk_step=int(msg["chunk_step"]),
        samples=samples,
        paused=bool(msg["paused"]),
    )


def _truth(msg: dict[str, Any]) -> FrameTruth:
    arms = {}
    for arm, a in msg["arms"].items():
        box = a.get("obstacle_box")
        arms[arm] = ArmTruth(
            event_class=a["event_class"],
            event_present=bool(a["event_present"]),
            in_corridor=bool(a["in_corridor"]),
            obstacle=a.get("obstacle"),
            obstacle_box=None if box is None else tuple(float(v) for v in box),
            phase=str(a.get("phase", "")),
            task_success=bool(a.get("task_success", False)),
        )
    return FrameTruth(scenario=msg["scenario"], target_arm=msg["target_arm"], arms=arms)
