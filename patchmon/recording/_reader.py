"""Reading a recording back, streaming, with damage reported (:class:`RecordingReader`)."""

from __future__ import annotations

import json
import logging
import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import cv2
import numpy as np
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, DataEnd, Footer, McapRecord, Message, Metadata
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.summary import Summary

from patchmon.cell import CellConfig, CellConfigError
from patchmon.contracts import ArmState, ArmTruth, ContractError, Frame, FrameTruth, PolicyContext
from patchmon.recording._codec import _array_in, _restore
from patchmon.recording._errors import RecordingError, _Damage
from patchmon.recording._schemas import (
    _FOOTER_LEN,
    _MAGIC,
    _MAX_RECORD,
    CELL_METADATA,
    EPISODE_METADATA,
    FORMAT_VERSION,
    TOPIC_FRAME,
    TOPIC_TRUTH,
    _image_topic,
    _is_builtin,
    _is_scene,
    _joint_topic,
    _policy_topic,
)
from patchmon.recording.location import Location, locate, open_recording, size

logger = logging.getLogger("patchmon.recording")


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

    ``path``: a local path (read as a plain file), a URL (``file://``, ``s3://``, ...; read
    through fsspec, :mod:`patchmon.recording.location`) or an open, seekable binary file (read
    from its start, one iteration at a time; the caller closes it).
    """

    def __init__(self, path: Path | str | IO[bytes]) -> None:
        self._file: IO[bytes] | None = None
        self._location: Location | None = None
        self.error: RecordingError | None = None
        if hasattr(path, "read"):
            self._file = path  # type: ignore[assignment]
            name = getattr(path, "name", None)
            self.path: Path | str = Path(name) if isinstance(name, str) else "<open file>"
            try:
                self._size = self._file.seek(0, 2)
            except (OSError, ValueError) as exc:
                raise RecordingError(self.path, f"the file is not seekable: {exc}") from exc
        else:
            loc = locate(path)  # type: ignore[arg-type]
            if loc.local is not None:
                self.path = Path(path) if loc.protocol is None else loc.local  # type: ignore[arg-type]
                try:
                    self._size = self.path.stat().st_size
                except OSError as exc:
                    raise RecordingError(self.path, f"cannot open the recording: {exc}") from exc
            else:
                self._location = loc
                self.path = loc.ref
                self._size = size(loc)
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

    def frames(
        self, *, strict: bool = False, every: int = 1, images: bool = True
    ) -> Iterator[RecordedFrame]:
        """Yield the frames in seq order; ``every`` = k yields frames 0, k, 2k, ... only (the
        others are still read and checked, but their images are not decoded); ``images=False``
        decodes no image at all (``top`` and the wrist views are None: timelines).

        On damage (a truncated or corrupt file) the frames intact before it are yielded, then
        ``error`` is set and, with ``strict``, raised; without, a warning is logged and the
        iteration ends.
        """
        if every < 1:
            raise ValueError(f"every must be ≥ 1, got {every}")
        self.error = None
        count = 0
        carried: dict[str, tuple] = {}
        try:
            with self._open() as f:
                for i, group in enumerate(self._groups(f)):
                    wanted = i % every == 0
                    recorded = self._decode(group, carried, images=wanted and images)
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
        if self._file is not None:
            self._file.seek(0)
            return _Borrowed(self._file)  # type: ignore[return-value]
        if self._location is not None:
            return open_recording(self._location)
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
                elif channel.message_encoding == "json" and not _is_scene(topic):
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
        carried: dict[str, tuple],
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


class _Borrowed:
    """A caller's open file, lent to one ``with`` block: closing it leaves it open."""

    def __init__(self, f: IO[bytes]) -> None:
        self._f = f

    def __getattr__(self, name: str) -> Any:
        return getattr(self._f, name)

    def __enter__(self) -> _Borrowed:
        return self

    def __exit__(self, *exc: object) -> None:
        return None

    def close(self) -> None:
        return None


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
    msg: dict[str, Any],
    arm: str,
    seq: int,
    carried: dict[str, tuple],
) -> PolicyContext:
    chunk = _array_in(msg["chunk"], (None, 7), "chunk")
    samples_seq = int(msg["samples_seq"])
    if samples_seq == seq:
        raw = msg["samples"]
        samples = None if raw is None else _array_in(raw, (None, chunk.shape[0], 7), "samples")
        raw_emb = msg.get("embedding")  # absent in recordings of policies without one
        emb = None if raw_emb is None else _array_in(raw_emb, (None,), "embedding")
        raw_ends = msg.get("sample_ends")  # likewise
        ends = None if raw_ends is None else _array_in(raw_ends, (None, 7), "sample_ends")
        carried[arm] = (seq, samples, emb, ends)
    else:
        origin = carried.get(arm)
        if origin is None or origin[0] != samples_seq:
            raise ValueError(f"samples refer to frame {samples_seq}, which was not read")
        samples, emb, ends = origin[1], origin[2], origin[3]
    return PolicyContext(
        policy_id=str(msg["policy_id"]),
        chunk=chunk,
        chunk_step=int(msg["chunk_step"]),
        samples=samples,
        paused=bool(msg["paused"]),
        embedding=emb,
        sample_ends=ends,
    )


def _truth(msg: dict[str, Any]) -> FrameTruth:
    arms = {}
    for arm, a in msg["arms"].items():
        box = a.get("obstacle_box")
        tcp = a.get("in_corridor_tcp")  # optional: not every recording has it
        arms[arm] = ArmTruth(
            event_class=a["event_class"],
            event_present=bool(a["event_present"]),
            in_corridor=bool(a["in_corridor"]),
            obstacle=a.get("obstacle"),
            obstacle_box=None if box is None else tuple(float(v) for v in box),
            phase=str(a.get("phase", "")),
            task_success=bool(a.get("task_success", False)),
            in_corridor_tcp=None if tcp is None else bool(tcp),
            contact_force=float(a.get("contact_force", 0.0)),
        )
    return FrameTruth(scenario=msg["scenario"], target_arm=msg["target_arm"], arms=arms)
