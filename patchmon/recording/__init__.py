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
- The cell as Foxglove shows it (``foxglove=True``, the default; ``_foxglove``): ``/tf``
  (``foxglove.FrameTransforms``: every link of both arms and the cameras, every frame),
  ``/robot_description`` (the whole cell's URDF, once; also attached as ``urdf/cell.urdf``
  beside each arm's own URDF file), ``/calibration/<camera>`` (``foxglove.CameraCalibration``),
  and from the monitor's signals ``/top/corridor`` and ``/top/evidence_region``
  (``foxglove.ImageAnnotations``) and ``/scene/<arm>`` (``foxglove.SceneUpdate``: the chunk
  path and the evidence box). Derived data: the reader skips these topics.

Message times are ``start_time_ns + round(t * 1e9)``. JSON cannot hold non-finite floats, so
NaN/±inf are written as the strings ``"NaN"``, ``"Infinity"`` and ``"-Infinity"`` and restored
on reading. Policy ``samples`` are stored only when they (or the chunk) change or a chunk
starts (``chunk_step == 0``); the reader carries them forward.

Reading streams the file record by record (:class:`RecordingReader`). A truncated or corrupt
file yields every frame that lies intact before the damage and then reports a
:class:`RecordingError` naming the file and the byte offset; a frame whose messages are not all
there is dropped, never yielded half-filled.

A live recording (a plain writer) finishes its chunk and flushes the file to the OS every
:data:`FLUSH_EVERY_S` of session time, so a killed process loses at most that much; the file it
leaves has no summary, and :func:`recover` rewrites it as a complete file (every intact chunk
kept, the torn tail and a half-written last frame dropped), reporting what it kept.

The implementation lives in private modules by concern — ``_schemas`` (format constants,
topics, schemas), ``_codec`` (JSON encoding), ``_messages`` (signals and decisions as JSON),
``_errors``, ``_writer``, ``_reader``, ``_recover``, ``_foxglove`` (the Foxglove scene) — and
the public names are re-exported here;
import them from ``patchmon.recording``. Where a recording lives — a path or an fsspec URL
(``s3://...``), opened, sized, copied, deleted, cached locally — is the public submodule
``patchmon.recording.location``; the reader takes either (or an open binary file).
"""

from __future__ import annotations

from patchmon.recording._errors import RecordingError
from patchmon.recording._messages import decision_json, signal_from_json, signal_json
from patchmon.recording._reader import RecordedFrame, RecordingReader
from patchmon.recording._recover import RecoveryReport, check_mcap, recover
from patchmon.recording._schemas import (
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
)
from patchmon.recording._writer import FLUSH_EVERY_S, RecordingWriter

__all__ = [
    "CELL_METADATA",
    "EPISODE_METADATA",
    "FLUSH_EVERY_S",
    "FORMAT_VERSION",
    "HEADER_SCHEMA",
    "IMAGE_FORMATS",
    "IMAGE_SCHEMA",
    "JOINT_NAMES",
    "JOINT_SCHEMA",
    "JSON_SCHEMAS",
    "POLICY_SCHEMA",
    "RecordedFrame",
    "RecordingError",
    "RecordingReader",
    "RecordingWriter",
    "RecoveryReport",
    "TOPIC_FRAME",
    "TOPIC_TRUTH",
    "TRUTH_SCHEMA",
    "check_mcap",
    "decision_json",
    "recover",
    "signal_from_json",
    "signal_json",
]
