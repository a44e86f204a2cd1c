"""Reading recordings back, finished or cut short, and recovering truncated ones.

A finished file is read through its summary (chunk index, channels, statistics). A file
whose writer died has no summary: it is scanned once from the start, every complete chunk
is kept (CRC-checked), and reading stops cleanly at the first incomplete record; the
`truncation` says where. Either way messages come out in log-time order, merged across
chunks, without loading the file into memory.
"""

from __future__ import annotations

import heapq
import io
import os
import struct
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.reader import SeekingReader
from mcap.records import Attachment, Channel, Chunk, DataEnd, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer
from mcap_protobuf.decoder import DecoderFactory

from gta_app.recording import payloads, topics
from gta_core import names
from gta_core.messages import ArmState, Frame, Intrinsics, JointCommand

# What a record cut off mid-way raises inside the mcap library.
_CUT = (McapError, ValueError, struct.error, zstandard.ZstdError, EOFError, UnicodeDecodeError)


def _why(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__


class RecordingError(ValueError):
    """The file is not a recording this version can read; the message says why."""


@dataclass(frozen=True, slots=True)
class Truncation:
    """Where a file without a footer stops being readable."""

    offset: int  # first byte that could not be read as a complete record
    file_size: int
    reason: str
    last_log_time_ns: int | None  # newest message kept

    @property
    def lost_bytes(self) -> int:
        return self.file_size - self.offset


@dataclass(frozen=True, slots=True)
class RecordedMessage:
    """One message as recorded; `data` is decoded (protobuf message or JSON dict) unless raw."""

    topic: str
    log_time_ns: int
    publish_time_ns: int
    sequence: int
    data: Any


@dataclass(frozen=True, slots=True)
class _ChunkRef:
    offset: int
    start_ns: int
    end_ns: int
    channel_ids: frozenset[int] | None  # channels with messages in this chunk; None: not indexed


@dataclass(slots=True)
class _Scan:
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    chunks: list[_ChunkRef] = field(default_factory=list)
    metadata: list[Metadata] = field(default_factory=list)
    truncation: Truncation | None = None


def _scan(stream: IO[bytes], file_size: int) -> _Scan:
    """One pass over the records of a file, keeping every complete chunk's location."""
    scan = _Scan()
    reader = StreamReader(stream, emit_chunks=True)
    records = reader.records
    last_time: int | None = None
    offset = 0
    try:
        while True:
            offset = stream.tell()
            record = next(records, None)
            if record is None or isinstance(record, (DataEnd, Footer)):
                if not isinstance(record, Footer):
                    end = stream.tell()
                    scan.truncation = Truncation(
                        end, file_size, "no footer: summary and index missing, every data record intact", last_time
                    )
                return scan
            if isinstance(record, Chunk):
                channel_ids = set()
                for inner in breakup_chunk(record, validate_crc=True):
                    if isinstance(inner, Message):
                        channel_ids.add(inner.channel_id)
                    elif isinstance(inner, Schema):
                        scan.schemas[inner.id] = inner
                    elif isinstance(inner, Channel):
                        scan.channels[inner.id] = inner
                scan.chunks.append(
                    _ChunkRef(offset, record.message_start_time, record.message_end_time, frozenset(channel_ids))
                )
                last_time = record.message_end_time if last_time is None else max(last_time, record.message_end_time)
            elif isinstance(record, Schema):
                scan.schemas[record.id] = record
            elif isinstance(record, Channel):
                scan.channels[record.id] = record
            elif isinstance(record, Metadata):
                scan.metadata.append(record)
    except _CUT as exc:
        scan.truncation = Truncation(offset, file_size, _why(exc), last_time)
        return scan


class _JsonDecoder:
    def decoder_for(self, message_encoding: str, schema: Schema | None) -> Any:
        return payloads.load_json if message_encoding == topics.JSON else None


class Recording:
    """An open recording. Use as a context manager or call `close()`."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._file = open(self.path, "rb")
        try:
            self._open()
        except BaseException:
            self._file.close()
            raise

    def _open(self) -> None:
        size = os.fstat(self._file.fileno()).st_size
        magic = self._file.read(8)
        if magic != b"\x89MCAP0\r\n":
            raise RecordingError(f"{self.path} is not an MCAP file (it starts with {magic[:8]!r})")
        self._file.seek(0)
        self.truncation: Truncation | None = None
        summary = None
        footer_read = True
        try:
            summary = SeekingReader(self._file).get_summary()
        except (*_CUT, OSError):
            footer_read = False
        if summary is not None and summary.chunk_indexes:
            self._schemas = summary.schemas
            self._channels = summary.channels
            self._chunks = [
                _ChunkRef(c.chunk_start_offset, c.message_start_time, c.message_end_time,
                          frozenset(c.message_index_offsets) or None)
                for c in summary.chunk_indexes
            ]
            self._file.seek(0)
            self._metadata_records = list(SeekingReader(self._file).iter_metadata())
        else:
            self._file.seek(0)
            scan = _scan(self._file, size)
            self._schemas, self._channels, self._chunks = scan.schemas, scan.channels, scan.chunks
            self._metadata_records = scan.metadata
            self.truncation = None if footer_read else scan.truncation
        self._chunks.sort(key=lambda c: (c.start_ns, c.offset))
        self.metadata: dict[str, str] = {}
        self.summary_metadata: dict[str, str] = {}
        for record in self._metadata_records:
            if record.name == topics.EPISODE_METADATA:
                self.metadata = dict(record.metadata)
            elif record.name == topics.SUMMARY_METADATA:
                self.summary_metadata = dict(record.metadata)
        self.schema_version = self._check_version()
        self._decoders: dict[int, Any] = {}
        self._factories = [DecoderFactory(), _JsonDecoder()]

    def _check_version(self) -> int:
        if not self.metadata:
            raise RecordingError(f"{self.path} has no '{topics.EPISODE_METADATA}' metadata: not a gta-app recording")
        raw = self.metadata.get("schema_version", "")
        try:
            version = int(raw)
        except ValueError:
            raise RecordingError(f"{self.path}: schema_version {raw!r} is not an integer") from None
        if version not in topics.SUPPORTED_SCHEMA_VERSIONS:
            supported = ", ".join(str(v) for v in sorted(topics.SUPPORTED_SCHEMA_VERSIONS))
            raise RecordingError(
                f"{self.path} was written with recording schema version {version}; "
                f"this gta-app reads version(s) {supported}"
            )
        return version

    @property
    def truncated(self) -> bool:
        return self.truncation is not None

    @property
    def topics(self) -> list[str]:
        return sorted({channel.topic for channel in self._channels.values()})

    @property
    def start_ns(self) -> int | None:
        return min((c.start_ns for c in self._chunks), default=None)

    @property
    def end_ns(self) -> int | None:
        return max((c.end_ns for c in self._chunks), default=None)

    def _decoder(self, channel: Channel) -> Any:
        decoder = self._decoders.get(channel.id)
        if decoder is None:
            schema = self._schemas.get(channel.schema_id)
            for factory in self._factories:
                decoder = factory.decoder_for(channel.message_encoding, schema)
                if decoder is not None:
                    break
            else:
                raise RecordingError(f"{self.path}: no decoder for {channel.topic} ({channel.message_encoding})")
            self._decoders[channel.id] = decoder
        return decoder

    def _read_chunk(self, ref: _ChunkRef) -> list[Message]:
        try:
            self._file.seek(ref.offset + 1 + 8)
            chunk = Chunk.read(ReadDataStream(self._file))
            return [r for r in breakup_chunk(chunk, validate_crc=True) if isinstance(r, Message)]
        except _CUT as exc:
            raise RecordingError(
                f"{self.path}: the chunk at byte {ref.offset} is corrupt ({_why(exc)}); "
                f"`gta-app recover {self.path} -o FIXED.mcap` keeps every intact chunk"
            ) from None

    def messages(
        self,
        topics: Iterable[str] | str | None = None,
        *,
        start_ns: int | None = None,
        end_ns: int | None = None,
        decode: bool = True,
    ) -> Iterator[RecordedMessage]:
        """Messages in log-time order (ties in file order), optionally only some topics and
        those with start_ns <= log time < end_ns. `decode=False` leaves `data` as bytes."""
        wanted = {topics} if isinstance(topics, str) else None if topics is None else set(topics)
        ids = {cid for cid, ch in self._channels.items() if wanted is None or ch.topic in wanted}
        # A heap of chunks (by first time) and messages: a message is yielded only once
        # every chunk that could hold an earlier one has been opened.
        heap: list[tuple[int, int, int, Any]] = []
        for index, ref in enumerate(self._chunks):
            in_range = (end_ns is None or ref.start_ns < end_ns) and (start_ns is None or ref.end_ns >= start_ns)
            if in_range and (ref.channel_ids is None or not ref.channel_ids.isdisjoint(ids)):
                heap.append((ref.start_ns, 0, index, ref))
        heapq.heapify(heap)
        order = 0
        while heap:
            _, kind, _, item = heapq.heappop(heap)
            if kind == 0:
                for message in self._read_chunk(item):
                    if message.channel_id in ids and (start_ns is None or message.log_time >= start_ns) and (
                        end_ns is None or message.log_time < end_ns
                    ):
                        order += 1
                        heapq.heappush(heap, (message.log_time, 1, order, message))
                continue
            channel = self._channels[item.channel_id]
            data = self._decoder(channel)(item.data) if decode else item.data
            yield RecordedMessage(channel.topic, item.log_time, item.publish_time, item.sequence, data)

    # -- typed views for replay --------------------------------------------------------------

    def intrinsics(self, camera: str) -> Intrinsics | None:
        """The first recorded calibration of a camera."""
        for message in self.messages(names.calibration_topic(camera)):
            return payloads.intrinsics_from_calibration(message.data)
        return None

    def frames(self, camera: str) -> Iterator[Frame]:
        intrinsics = self.intrinsics(camera)
        for message in self.messages(names.image_topic(camera)):
            yield payloads.decode_frame(message.data, camera, message.sequence, stamp_ns=message.log_time_ns,
                                        intrinsics=intrinsics)

    def states(self) -> Iterator[ArmState]:
        for message in self.messages(names.ROBOT_STATE):
            yield payloads.arm_state_from_message(message.data)

    def commands(self) -> Iterator[JointCommand]:
        for message in self.messages(names.ROBOT_COMMAND):
            yield payloads.command_from_message(message.data)

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> Recording:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def open_recording(path: str | Path) -> Recording:
    """Open a finished or truncated recording; raises RecordingError on anything else."""
    return Recording(path)


@dataclass(frozen=True, slots=True)
class SkippedChunk:
    """A chunk `recover` left out because its contents are corrupt; the chunks after it are kept."""

    offset: int
    reason: str
    start_ns: int
    end_ns: int


@dataclass(frozen=True, slots=True)
class RecoveryReport:
    """What `recover` kept from a damaged file and where the damage began."""

    source: Path
    output: Path
    messages: int
    per_topic: dict[str, int]
    schemas: int
    channels: int
    metadata: int
    attachments: int
    truncation: Truncation | None  # None: the source was complete
    last_log_time_ns: int | None
    skipped: tuple[SkippedChunk, ...] = ()


def recover(in_path: str | Path, out_path: str | Path) -> RecoveryReport:
    """Copy every complete record of `in_path` into a new, fully indexed `out_path`.

    Schemas, channels, metadata, attachments and every message of every intact chunk are
    kept. A chunk whose contents are corrupt (CRC mismatch, undecodable compression) is
    skipped and reading goes on with the next record; reading stops at the first record
    whose framing is broken (a cut). `out_path` must not exist, and is removed again when
    it cannot be written to the end (a full disk): a half-written copy would pass for a repair.
    """
    in_path, out_path = Path(in_path), Path(out_path)
    with open(in_path, "rb") as source:
        if source.read(8) != b"\x89MCAP0\r\n":
            raise RecordingError(f"{in_path} is not an MCAP file")
        source.seek(0)
        size = os.fstat(source.fileno()).st_size
        try:
            out = open(out_path, "xb")
        except FileExistsError:
            raise FileExistsError(f"{out_path} already exists; choose another output path") from None
        try:
            with out:
                return _copy(source, size, in_path, out, out_path)
        except BaseException:
            out_path.unlink(missing_ok=True)
            raise


def _summary_definitions(source: io.BufferedReader) -> list[Schema | Channel]:
    """The schemas and channels of a file whose summary is readable, so messages after a
    corrupt first chunk (where the recorder defined its channels) still have a channel."""
    try:
        summary = SeekingReader(source).get_summary()
    except (*_CUT, OSError):
        summary = None
    finally:
        source.seek(0)
    if summary is None:
        return []
    return [*summary.schemas.values(), *summary.channels.values()]


def _copy(source: io.BufferedReader, size: int, in_path: Path, out: IO[bytes], out_path: Path) -> RecoveryReport:
    writer = Writer(out, chunk_size=4 * 1024 * 1024, compression=CompressionType.ZSTD)
    writer.start(library="gta-app recover")
    schema_ids: dict[int, int] = {}
    channel_ids: dict[int, int] = {}
    channel_topics: dict[int, str] = {}
    per_topic: dict[str, int] = {}
    counts = {"metadata": 0, "attachments": 0}
    last_time: int | None = None
    truncation: Truncation | None = None
    skipped: list[SkippedChunk] = []

    def take(record: Any) -> None:
        nonlocal last_time
        if isinstance(record, Schema) and record.id not in schema_ids:
            schema_ids[record.id] = writer.register_schema(record.name, record.encoding, record.data)
        elif isinstance(record, Channel) and record.id not in channel_ids:
            channel_ids[record.id] = writer.register_channel(
                record.topic, record.message_encoding, schema_ids.get(record.schema_id, 0), record.metadata
            )
            channel_topics[record.id] = record.topic
        elif isinstance(record, Message):
            if record.channel_id not in channel_ids:
                raise McapError(f"message on unknown channel {record.channel_id}")
            writer.add_message(
                channel_ids[record.channel_id], record.log_time, record.data, record.publish_time, record.sequence
            )
            topic = channel_topics[record.channel_id]
            per_topic[topic] = per_topic.get(topic, 0) + 1
            last_time = record.log_time if last_time is None else max(last_time, record.log_time)
        elif isinstance(record, Metadata):
            writer.add_metadata(record.name, record.metadata)
            counts["metadata"] += 1
        elif isinstance(record, Attachment):
            writer.add_attachment(record.create_time, record.log_time, record.name, record.media_type, record.data)
            counts["attachments"] += 1

    for definition in _summary_definitions(source):
        take(definition)
    # Chunks are checked one by one (their CRCs), so one corrupt chunk costs only itself.
    records = StreamReader(source, emit_chunks=True).records
    offset = 0
    try:
        for record in records:
            if isinstance(record, (DataEnd, Footer)):
                break
            if isinstance(record, Chunk):
                try:
                    inner = breakup_chunk(record, validate_crc=True)
                except _CUT as exc:
                    skipped.append(SkippedChunk(offset, _why(exc), record.message_start_time, record.message_end_time))
                    inner = []
                for item in inner:
                    take(item)
            else:
                take(record)
            offset = source.tell()
    except _CUT as exc:
        truncation = Truncation(offset, size, _why(exc), last_time)
    writer.finish()
    out.flush()
    os.fsync(out.fileno())
    return RecoveryReport(
        source=in_path, output=out_path, messages=sum(per_topic.values()), per_topic=per_topic,
        schemas=len(schema_ids), channels=len(channel_ids), metadata=counts["metadata"],
        attachments=counts["attachments"], truncation=truncation, last_log_time_ns=last_time,
        skipped=tuple(skipped),
    )
