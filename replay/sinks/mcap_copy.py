"""An MCAP writer that copies a chunked input's chunks through as they are, and adds new messages beside them.

The annotated log of an MCAP recording holds every input message unchanged. Through the ``mcap`` library's
:class:`~mcap.writer.Writer` that means decompressing every input chunk and compressing its messages again — for
a depth stream about 0.6 MB a frame each way, the largest part of the annotation's cost. The ``Writer`` has no
way to add an already-built chunk, so :class:`ChunkCopyWriter` writes the file's records itself, with the
library's record classes (``mcap.records``) and its :class:`~mcap.data_stream.RecordBuilder`:

- the header, then every schema and channel (the input's with their ids, the new ones after them), the input's
  metadata and attachments;
- each input chunk and the message-index records after it, byte for byte (its compression, CRC and inner
  records unchanged: a chunk's messages refer to the input's channel ids, which are kept);
- the new messages in chunks of their own (with message indexes), each written before the next input chunk
  that starts after its messages;
- the summary: schemas, channels, statistics (the input's counts plus the new ones), chunk indexes (the copied
  chunks' at their new offsets), attachment and metadata indexes, summary offsets, and the footer with its CRC.

Chunks may overlap in time (a copied chunk spans several frames, the estimates of those frames follow it):
readers that read in log-time order merge them by the chunk indexes (``mcap``'s and ``rosbags``' readers do);
a streaming reader sees each chunk's messages in order and the chunks in file order.

:func:`plan_chunk_copy` says whether an input can be copied this way: it needs the input's summary (schemas,
channels, statistics, chunk indexes) and message indexes that account for every message of the statistics
(so that no message lies outside a chunk). Otherwise the caller copies message by message.
"""

from __future__ import annotations

import io
import struct
import zlib
from collections import defaultdict
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import IO, Any

from mcap.data_stream import ReadDataStream, RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Message,
    MessageIndex,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

from replay.errors import LogReadError, ReplayError

MAGIC = b"\x89MCAP0\r\n"
_RECORD_HEAD = struct.Struct("<BQ")  # opcode, record length


@dataclass(frozen=True)
class CopiedChunk:
    """An input chunk to copy: its index record and the raw bytes of its message-index records."""

    index: ChunkIndex
    message_index_bytes: bytes
    message_counts: dict[int, int]


@dataclass(frozen=True)
class ChunkCopyPlan:
    """What :class:`ChunkCopyWriter` copies: the input's chunks in file order and its summary records."""

    chunks: list[CopiedChunk]
    schemas: dict[int, Schema]
    channels: dict[int, Channel]
    statistics: Statistics


def plan_chunk_copy(stream: IO[bytes], summary: Any, *, path: str = "") -> ChunkCopyPlan | None:
    """The chunks of an MCAP input (``summary`` from its reader) if every message lies in an indexed chunk, else
    None (no summary, no statistics or chunk indexes, a chunk without message indexes, messages outside chunks).
    Reads only the message-index records (a few kB a chunk)."""
    if summary is None or summary.statistics is None or not summary.chunk_indexes:
        return None
    stats = summary.statistics
    chunks: list[CopiedChunk] = []
    total = 0
    for ci in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
        if ci.message_index_length <= 0 or not ci.message_index_offsets:
            return None
        stream.seek(ci.chunk_start_offset + ci.chunk_length)
        raw = stream.read(ci.message_index_length)
        if len(raw) != ci.message_index_length:
            raise LogReadError(f"{path}: the message index of the chunk at offset {ci.chunk_start_offset} is cut off")
        counts = _message_index_counts(raw, path=path, offset=ci.chunk_start_offset)
        chunks.append(CopiedChunk(ci, raw, counts))
        total += sum(counts.values())
    if total != stats.message_count:
        return None
    channel_ids = {cid for c in chunks for cid in c.message_counts}
    if not channel_ids <= set(summary.channels):
        return None
    if any(ch.schema_id and ch.schema_id not in summary.schemas for ch in summary.channels.values()):
        return None
    return ChunkCopyPlan(chunks, dict(summary.schemas), dict(summary.channels), stats)


def _message_index_counts(raw: bytes, *, path: str, offset: int) -> dict[int, int]:
    counts: dict[int, int] = {}
    data = ReadDataStream(io.BytesIO(raw))
    while data.count < len(raw):
        opcode, length = data.read1(), data.read8()
        if opcode != Opcode.MESSAGE_INDEX:
            data.read(length)
            continue
        start = data.count
        mi = MessageIndex.read(data)
        if data.count - start != length:
            raise LogReadError(f"{path}: a malformed message index after the chunk at offset {offset}")
        if mi.records:
            counts[mi.channel_id] = counts.get(mi.channel_id, 0) + len(mi.records)
    return counts


def _compress(data: bytes, compression: str) -> bytes:
    if compression == "zstd":
        import zstandard

        return bytes(zstandard.compress(data))
    if compression == "lz4":
        import lz4.frame

        return bytes(lz4.frame.compress(data))
    return data


@dataclass
class _OpenChunk:
    records: RecordBuilder = field(default_factory=RecordBuilder)
    index: dict[int, list[tuple[int, int]]] = field(default_factory=dict)
    start: int = 0
    end: int = 0
    n: int = 0


class ChunkCopyWriter:
    """Writes the annotated MCAP to ``out`` (an open binary file, at position 0): the ``plan``'s chunks read from
    ``source`` (the input, open for reading), and new schemas, channels and messages.

    Call :meth:`start`, then :meth:`register_schema` / :meth:`register_channel` for the new topics (schema and
    channel records may stand anywhere before their messages), then, in log-time order, :meth:`copy_until` and
    :meth:`add_message`; then :meth:`finish`. ``compression`` ("zstd" | "lz4" | "none") is that of the new
    chunks; copied chunks keep theirs.
    """

    def __init__(
        self, out: IO[bytes], source: IO[bytes], plan: ChunkCopyPlan, *, compression: str = "zstd",
        chunk_size: int = 1 << 20, path: str = "",
    ) -> None:  # fmt: skip
        if compression not in ("zstd", "lz4", "none"):
            raise ReplayError(f"MCAP compression {compression!r} is not zstd, lz4 or none")
        self._out = out
        self._src = source
        self._plan = plan
        self._path = path
        self._compression = "" if compression == "none" else compression
        self._chunk_size = chunk_size
        self._schemas: dict[int, Schema] = dict(plan.schemas)
        self._channels: dict[int, Channel] = dict(plan.channels)
        self._next_chunk = 0
        self._chunk_indexes: list[ChunkIndex] = []
        self._attachment_indexes: list[AttachmentIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._counts: defaultdict[int, int] = defaultdict(int)
        self._n_new = 0
        self._new_start: int | None = None
        self._new_end = 0
        self._open = _OpenChunk()
        self.copied_messages = 0
        self.copied_chunks = 0

    # ------------------------------------------------------------------ records
    def _write(self, *records: Any) -> int:
        """Write records; returns the offset of the first."""
        b = RecordBuilder()
        for r in records:
            r.write(b)
        at = self._out.tell()
        self._out.write(b.end())
        return at

    def start(self, *, profile: str, library: str) -> None:
        """The magic, the header and the input's schemas and channels."""
        self._out.write(MAGIC)
        self._write(Header(profile=profile, library=library))
        self._write(*(self._schemas[i] for i in sorted(self._schemas)))
        self._write(*(self._channels[i] for i in sorted(self._channels)))

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        """A new schema's id (after the input's)."""
        sid = max(self._schemas, default=0) + 1
        self._schemas[sid] = Schema(id=sid, data=data, encoding=encoding, name=name)
        self._write(self._schemas[sid])
        return sid

    def register_channel(self, topic: str, message_encoding: str, schema_id: int, metadata: dict[str, str]) -> int:
        """A new channel's id (after the input's)."""
        cid = max(self._channels, default=0) + 1
        self._channels[cid] = Channel(id=cid, topic=topic, message_encoding=message_encoding, schema_id=schema_id,
                                      metadata=dict(metadata))
        self._write(self._channels[cid])
        return cid

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        at = self._write(Metadata(name=name, metadata=dict(data)))
        self._metadata_indexes.append(MetadataIndex(offset=at, length=self._out.tell() - at, name=name))

    def add_attachment(self, create_time: int, log_time: int, name: str, media_type: str, data: bytes) -> None:
        at = self._write(Attachment(create_time=create_time, log_time=log_time, name=name, media_type=media_type,
                                    data=data))
        self._attachment_indexes.append(AttachmentIndex(
            offset=at, length=self._out.tell() - at, create_time=create_time, log_time=log_time,
            data_size=len(data), name=name, media_type=media_type,
        ))  # fmt: skip

    # ------------------------------------------------------------------ chunks
    def copy_until(self, log_time_ns: int | None) -> None:
        """Copy the input chunks that start at or before ``log_time_ns`` (None: all that are left), each after the
        new messages added so far."""
        chunks = self._plan.chunks
        while self._next_chunk < len(chunks):
            c = chunks[self._next_chunk]
            if log_time_ns is not None and c.index.message_start_time > log_time_ns:
                return
            self._finish_open_chunk()
            self._copy(c)
            self._next_chunk += 1

    def _copy(self, c: CopiedChunk) -> None:
        ci = c.index
        self._src.seek(ci.chunk_start_offset)
        raw = self._src.read(ci.chunk_length)
        if len(raw) != ci.chunk_length:
            raise LogReadError(f"{self._path}: the chunk at offset {ci.chunk_start_offset} is cut off")
        opcode, length = _RECORD_HEAD.unpack_from(raw)
        if opcode != Opcode.CHUNK or length + _RECORD_HEAD.size != ci.chunk_length:
            raise LogReadError(
                f"{self._path}: the chunk index points at offset {ci.chunk_start_offset}, which holds no chunk of "
                f"{ci.chunk_length} bytes"
            )
        at = self._out.tell()
        self._out.write(raw)
        self._out.write(c.message_index_bytes)
        shift = at - ci.chunk_start_offset
        self._chunk_indexes.append(ChunkIndex(
            message_start_time=ci.message_start_time, message_end_time=ci.message_end_time, chunk_start_offset=at,
            chunk_length=ci.chunk_length,
            message_index_offsets={k: v + shift for k, v in ci.message_index_offsets.items()},
            message_index_length=ci.message_index_length, compression=ci.compression,
            compressed_size=ci.compressed_size, uncompressed_size=ci.uncompressed_size,
        ))  # fmt: skip
        n = 0
        for cid, k in c.message_counts.items():
            self._counts[cid] += k
            n += k
        self.copied_messages += n
        self.copied_chunks += 1

    def add_message(self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int = 0) -> None:
        """A new message, in the open chunk of new messages (written when it is full or an input chunk follows)."""
        if channel_id not in self._channels:
            raise ReplayError(f"ChunkCopyWriter.add_message: unknown channel id {channel_id}")
        oc = self._open
        oc.index.setdefault(channel_id, []).append((log_time, oc.records.count))
        Message(channel_id=channel_id, log_time=log_time, data=data, publish_time=publish_time,
                sequence=sequence).write(oc.records)
        oc.start = log_time if oc.n == 0 else min(oc.start, log_time)
        oc.end = max(oc.end, log_time)
        oc.n += 1
        self._counts[channel_id] += 1
        self._n_new += 1
        self._new_start = log_time if self._new_start is None else min(self._new_start, log_time)
        self._new_end = max(self._new_end, log_time)
        if oc.records.count >= self._chunk_size:
            self._finish_open_chunk()

    def _finish_open_chunk(self) -> None:
        oc = self._open
        if oc.n == 0:
            return
        data = oc.records.end()
        packed = _compress(data, self._compression)
        at = self._write(Chunk(compression=self._compression, data=packed, message_start_time=oc.start,
                               message_end_time=oc.end, uncompressed_crc=zlib.crc32(data),
                               uncompressed_size=len(data)))
        chunk_length = self._out.tell() - at
        offsets: dict[int, int] = {}
        b = RecordBuilder()
        for cid, recs in oc.index.items():
            offsets[cid] = at + chunk_length + b.count
            MessageIndex(channel_id=cid, records=recs).write(b)
        self._out.write(b.end())
        self._chunk_indexes.append(ChunkIndex(
            message_start_time=oc.start, message_end_time=oc.end, chunk_start_offset=at, chunk_length=chunk_length,
            message_index_offsets=offsets, message_index_length=self._out.tell() - at - chunk_length,
            compression=self._compression, compressed_size=len(packed), uncompressed_size=len(data),
        ))  # fmt: skip
        self._open = _OpenChunk()

    # ------------------------------------------------------------------ summary
    def finish(self) -> None:
        """Copy what is left of the input, write the last new chunk, the data end, the summary and the footer."""
        self.copy_until(None)
        self._finish_open_chunk()
        self._write(DataEnd(data_section_crc=0))
        stats_in = self._plan.statistics
        starts = [t for t in (stats_in.message_start_time if stats_in.message_count else None, self._new_start)
                  if t is not None]
        stats = Statistics(
            message_count=stats_in.message_count + self._n_new,
            schema_count=len(self._schemas),
            channel_count=len(self._channels),
            attachment_count=len(self._attachment_indexes),
            metadata_count=len(self._metadata_indexes),
            chunk_count=len(self._chunk_indexes),
            message_start_time=min(starts, default=0),
            message_end_time=max(stats_in.message_end_time if stats_in.message_count else 0, self._new_end),
            channel_message_counts={cid: self._counts[cid] for cid in sorted(self._counts)},
        )
        summary_start = self._out.tell()
        b = RecordBuilder()
        offsets: list[SummaryOffset] = []

        def group(opcode: Opcode, records: Iterable[Any]) -> None:
            start = b.count
            for r in records:
                r.write(b)
            if b.count > start:
                offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + start,
                                             group_length=b.count - start))

        group(Opcode.SCHEMA, (self._schemas[i] for i in sorted(self._schemas)))
        group(Opcode.CHANNEL, (self._channels[i] for i in sorted(self._channels)))
        group(Opcode.STATISTICS, [stats])
        group(Opcode.CHUNK_INDEX, self._chunk_indexes)
        group(Opcode.ATTACHMENT_INDEX, self._attachment_indexes)
        group(Opcode.METADATA_INDEX, self._metadata_indexes)
        summary_offset_start = summary_start + b.count
        for o in offsets:
            o.write(b)
        summary = b.end()
        # the footer's CRC covers the summary section and the footer's fields before the CRC (the MCAP spec)
        crc = zlib.crc32(summary)
        crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 8 + 8 + 4, summary_start, summary_offset_start), crc)
        self._out.write(summary)
        self._write(Footer(summary_start=summary_start, summary_offset_start=summary_offset_start, summary_crc=crc))
        self._out.write(MAGIC)
