"""Giving a killed writer's MCAP file its summary back (:func:`recover`).

A process killed while recording leaves a file without its data-end record, summary and footer,
and maybe a torn last chunk. :func:`recover` keeps every intact record up to the first damage
(the same checks as the reader: record lengths, chunk CRCs), drops the torn tail — and, in a
patchmon recording, a last frame whose messages are not all there — and rewrites what it kept
as a complete MCAP file through ``mcap``'s writer (the same compression, a summary and index),
like ``mcap recover``. The rewrite goes to a temporary file beside the original and replaces it
only once complete, so an interrupted recovery leaves the original as it was.
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import IO, Any

from mcap.records import (
    Attachment,
    Channel,
    Chunk,
    DataEnd,
    Footer,
    Header,
    McapRecord,
    Message,
    Metadata,
    Schema,
)
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import Writer as McapWriter

from patchmon.recording._errors import RecordingError
from patchmon.recording._schemas import (
    _MAGIC,
    _MAX_RECORD,
    CELL_METADATA,
    TOPIC_FRAME,
    _compression,
    _is_builtin,
)

logger = logging.getLogger("patchmon.recording")


@dataclass(frozen=True)
class RecoveryReport:
    """What :func:`recover` kept of a file. ``recovered``: False when the file was intact and
    left as it was. ``frames`` and the session-time span ``t_start``..``t_end`` (s) count the
    complete frames of a patchmon recording (0 and None for other MCAP files);
    ``bytes_dropped``: the torn tail's size; ``damage``: where and why the data stopped."""

    path: Path
    recovered: bool
    messages: int
    frames: int
    t_start: float | None
    t_end: float | None
    bytes_dropped: int
    damage: str = ""

    def as_dict(self) -> dict[str, Any]:
        return {**asdict(self), "path": str(self.path)}

    def describe(self) -> str:
        if not self.recovered:
            n = f"{self.frames} frames, {self.messages} messages"
            return f"{self.path}: intact ({n}), left as is"
        span = "" if self.t_end is None else f", t {self.t_start:.2f}–{self.t_end:.2f} s"
        return (
            f"{self.path}: recovered {self.frames} frames ({self.messages} messages{span}); "
            f"dropped {self.bytes_dropped} bytes ({self.damage})"
        )


@dataclass
class _Scan:
    """Pass one: where the intact data ends and which messages to keep."""

    good_end: int
    intact: bool
    damage: str
    patchmon: bool
    keep_through: int | None
    """Patchmon recordings: the newest complete frame's seq (None: no complete frame)."""
    complete: dict[int, float]
    """seq → t of the complete frames."""
    messages: int


def recover(path: Path | str) -> RecoveryReport:
    """Rewrite ``path`` as a complete MCAP file holding everything intact in it (see the module
    docstring); an intact file is left untouched. Raises :class:`RecordingError` for a file that
    cannot be read or is not MCAP at all."""
    path = Path(path)
    try:
        size = path.stat().st_size
    except OSError as exc:
        raise RecordingError(path, f"cannot open the recording: {exc}") from exc
    if not path.is_file():
        raise RecordingError(path, "is not a file; give the path of an .mcap recording")
    scan = _scan(path, size)
    if scan.intact:
        return RecoveryReport(path, False, scan.messages, len(scan.complete), *_span(scan), 0)
    kept = _rewrite(path, size, scan)
    report = RecoveryReport(
        path,
        True,
        kept,
        len(scan.complete),
        *_span(scan),
        size - scan.good_end,
        scan.damage,
    )
    logger.info("%s", report.describe())
    return report


def check_mcap(path: Path | str) -> None:
    """Raise :class:`RecordingError` unless ``path`` is a readable file that starts as MCAP."""
    path = Path(path)
    if path.exists() and not path.is_file():
        raise RecordingError(path, "is not a file; give the path of an .mcap recording")
    _open_mcap(path).close()


def _span(scan: _Scan) -> tuple[float | None, float | None]:
    if not scan.complete:
        return None, None
    return min(scan.complete.values()), max(scan.complete.values())


def _records(f: IO[bytes], size: int) -> Iterator[tuple[int, McapRecord, list[McapRecord]]]:
    """``(end offset, record, the chunk's records)`` of the file's intact records, in order;
    raises ``_Torn`` at the first damage."""
    reader = StreamReader(
        f, emit_chunks=True, validate_crcs=True, record_size_limit=max(1, min(size, _MAX_RECORD))
    )
    records = iter(reader.records)
    while True:
        start = f.tell()
        try:
            record = next(records)
        except StopIteration:
            raise _Torn(f.tell(), "the file ends without a footer") from None
        except Exception as exc:  # noqa: BLE001 (torn or corrupt bytes surface as any error)
            if start >= size:
                cause = "the file ends without its footer (the writer never finished)"
                raise _Torn(start, cause) from None
            if f.tell() >= size:
                raise _Torn(start, "the last record was cut short") from None
            raise _Torn(start, f"corrupt record ({type(exc).__name__}: {exc})") from None
        inner: list[McapRecord] = []
        if isinstance(record, Chunk):
            try:
                inner = breakup_chunk(record, validate_crc=True)
            except Exception as exc:  # noqa: BLE001
                raise _Torn(start, f"chunk does not decode ({type(exc).__name__}: {exc})") from None
        yield f.tell(), record, inner
        if isinstance(record, Footer):
            return


class _Torn(Exception):
    def __init__(self, offset: int, cause: str) -> None:
        super().__init__(cause)
        self.offset = offset
        self.cause = f"at byte {offset}: {cause}"


def _open_mcap(path: Path) -> IO[bytes]:
    try:
        f = open(path, "rb")  # noqa: SIM115 (the caller closes it)
    except OSError as exc:
        raise RecordingError(path, f"cannot open the recording: {exc}") from exc
    if f.read(len(_MAGIC)) != _MAGIC:
        f.close()
        raise RecordingError(
            path,
            "is not an MCAP file (it does not start with the MCAP magic bytes); give the path "
            "of a .mcap recording",
        )
    f.seek(0)
    return f


def _scan(path: Path, size: int) -> _Scan:
    channels: dict[int, str] = {}
    headers: dict[int, tuple[float, set[str]]] = {}  # seq → t, topics still missing
    order: list[int] = []
    patchmon = False
    good_end, intact, damage, messages = len(_MAGIC), False, "", 0
    seen_data_end = False
    with _open_mcap(path) as f:
        try:
            for end, record, inner in _records(f, size):
                if isinstance(record, Metadata) and record.name == CELL_METADATA:
                    patchmon = True
                for r in inner or [record]:
                    if isinstance(r, Channel):
                        channels[r.id] = r.topic
                    elif isinstance(r, Message):
                        messages += 1
                        _note(r, channels.get(r.channel_id), headers, order)
                if isinstance(record, DataEnd):
                    seen_data_end = True
                if not seen_data_end:
                    good_end = end
                if isinstance(record, Footer):
                    intact = True
        except _Torn as torn:
            damage = torn.cause
    complete = {seq: headers[seq][0] for seq in order if not headers[seq][1]}
    keep = max(complete) if patchmon and complete else None
    return _Scan(good_end, intact, damage, patchmon, keep, complete if patchmon else {}, messages)


def _note(
    msg: Message,
    topic: str | None,
    headers: dict[int, tuple[float, set[str]]],
    order: list[int],
) -> None:
    """Track which frames have all their messages (the /frame header lists them: its
    ``topics`` and its Foxglove ``scene``)."""
    if topic == TOPIC_FRAME:
        try:
            header = json.loads(msg.data)
            seq, t = int(header["seq"]), float(header["t"])
            topics = set(header["topics"]) | set(header.get("scene", ()))
        except (ValueError, KeyError, TypeError):
            return
        headers[seq] = (t, topics)
        order.append(seq)
    elif topic is not None and msg.sequence in headers:
        headers[msg.sequence][1].discard(topic)


def _rewrite(path: Path, size: int, scan: _Scan) -> int:
    """Pass two: the kept records into ``<path>.recover.part``, then renamed over ``path``."""
    tmp = path.with_name(path.name + ".recover.part")
    kept = 0
    try:
        with _open_mcap(path) as src, open(tmp, "wb") as out:
            writer = McapWriter(out, compression=_compression())
            schemas: dict[int, int] = {}
            channels: dict[int, int] = {}
            topics: dict[int, str] = {}
            started = False
            try:
                for end, record, inner in _records(src, size):
                    if end > scan.good_end:
                        break
                    if isinstance(record, Header):
                        writer.start(profile=record.profile, library=record.library)
                        started = True
                        continue
                    if not started:
                        writer.start()
                        started = True
                    for r in inner or [record]:
                        kept += _copy(writer, r, scan, schemas, channels, topics)
            except _Torn:
                pass  # the torn tail, found in pass one
            if not started:
                writer.start()
            writer.finish()
            out.flush()
            os.fsync(out.fileno())
        os.replace(tmp, path)
    except BaseException as exc:
        tmp.unlink(missing_ok=True)
        if isinstance(exc, OSError):
            raise RecordingError(path, f"cannot write the recovered file: {exc}") from exc
        raise
    return kept


def _copy(
    writer: McapWriter,
    r: McapRecord,
    scan: _Scan,
    schemas: dict[int, int],
    channels: dict[int, int],
    topics: dict[int, str],
) -> int:
    """Copy one record of the data section; 1 for a kept message."""
    if isinstance(r, Metadata):
        writer.add_metadata(r.name, dict(r.metadata))
    elif isinstance(r, Attachment):
        writer.add_attachment(r.create_time, r.log_time, r.name, r.media_type, r.data)
    elif isinstance(r, Schema) and r.id not in schemas:
        schemas[r.id] = writer.register_schema(r.name, r.encoding, r.data)
    elif isinstance(r, Channel) and r.id not in channels:
        channels[r.id] = writer.register_channel(
            r.topic, r.message_encoding, schemas.get(r.schema_id, 0), dict(r.metadata)
        )
        topics[r.id] = r.topic
    elif isinstance(r, Message) and r.channel_id in channels:
        if scan.patchmon and (scan.keep_through is None or r.sequence > scan.keep_through):
            return 0  # a frame (or its extras) not complete in the file
        topic = topics[r.channel_id]
        framed = topic == TOPIC_FRAME or _is_builtin(topic)
        if scan.patchmon and framed and r.sequence not in scan.complete:
            return 0
        writer.add_message(
            channels[r.channel_id],
            log_time=r.log_time,
            data=r.data,
            publish_time=r.publish_time,
            sequence=r.sequence,
        )
        return 1
    return 0


__all__ = ["RecoveryReport", "check_mcap", "recover"]
