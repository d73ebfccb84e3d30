"""The run log's MCAP file writer: chunked, zstd, indexed, with a cheap message path.

:class:`ChunkedWriter` writes the same file as mcap's ``mcap.writer.Writer``
with chunking, every index, statistics, summary offsets and CRCs (its
defaults), byte for byte when both compress at the same zstd level
(``tests/daemon/test_mcapfile.py``). It exists because that writer's
``add_message`` builds a ``Message`` record through about twenty Python calls
(a dataclass, a ``BytesIO``, a seek back for the length) and updates the
statistics per message: about 6 us per message, 30 us of a tick's five, more
than the JSON of the tick. Here a message is one ``struct.pack`` of its
31-byte head appended with its data to the open chunk's ``bytearray``, and its
index entry two list items; counts, times and indexes are summed up when the
chunk closes.

What is the library's and what is ours: every record other than Message and
Message Index (header, schemas, channels, metadata, attachments, chunks, data
end, statistics, indexes, summary offsets, footer) is serialised by
``mcap.records``; the layout follows ``mcap.writer.Writer``: schema and channel
records go into the first chunk that holds a message (and, repeated, into the
summary), metadata and attachments are written outside chunks at once, each
chunk is followed by its message indexes (one per channel, in the order of the
channel's first message in the chunk), a chunk without messages is not
written.

Chunks close only when :meth:`ChunkedWriter.flush` is called (the caller
decides where chunks end; the run-log writer closes them by size and age). A
closed chunk and its message indexes reach the stream in one ``write``.
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Sequence
from typing import Any, Protocol

import zstandard
from mcap.data_stream import RecordBuilder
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
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

__all__ = ["MCAP_MAGIC", "MESSAGE_HEAD_BYTES", "ChunkedWriter"]

#: The 8 bytes at both ends of an MCAP file.
MCAP_MAGIC = b"\x89MCAP0\r\n"
# Message record head: opcode u8, record length u64, channel id u16, sequence u32,
# log time u64, publish time u64 (then the data)
_MESSAGE = struct.Struct("<BQHIQQ")
#: Bytes of a Message record around its data.
MESSAGE_HEAD_BYTES = _MESSAGE.size
_MESSAGE_FIXED = MESSAGE_HEAD_BYTES - 9  # record length of a message without its data
_FOOTER_HEAD = struct.Struct("<BQQQ")


class _Stream(Protocol):
    def write(self, data: bytes | bytearray | memoryview, /) -> int: ...
    def tell(self) -> int: ...


class ChunkedWriter:
    """One MCAP file on ``stream`` (``write`` and ``tell``), zstd chunks at ``level``.

    Call :meth:`start` first, :meth:`finish` last; :meth:`add_message` appends to
    the open chunk, :meth:`flush` closes it. Channel ids and schema ids are
    1, 2, ... in registration order, as mcap's writer assigns them.
    """

    def __init__(self, stream: _Stream, level: int = 3) -> None:
        self._stream = stream
        self._level = level
        self._zstd = zstandard.ZstdCompressor(level=level)
        self._rb = RecordBuilder()
        self._schemas: list[Schema] = []
        self._channels: list[Channel] = []
        self._chunk = bytearray()  # the open chunk's records, uncompressed
        self._index: list[list[int]] = [[]]  # per channel id: log time, offset, log time, offset ...
        self._chunk_indexes: list[ChunkIndex] = []
        self._attachment_indexes: list[AttachmentIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._stats = Statistics(attachment_count=0, channel_count=0, channel_message_counts={},
                                 chunk_count=0, message_count=0, metadata_count=0, message_start_time=0,
                                 message_end_time=0, schema_count=0)

    # ------------------------------------------------------------ records outside chunks

    def _write_records(self) -> None:
        self._stream.write(self._rb.end())

    def start(self, profile: str = "", library: str = "") -> None:
        """The magic and the header record."""
        self._stream.write(MCAP_MAGIC)
        Header(profile, library).write(self._rb)
        self._write_records()

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        """A schema, in the next chunk and the summary; returns its id."""
        schema = Schema(id=len(self._schemas) + 1, data=data, encoding=encoding, name=name)
        self._schemas.append(schema)
        self._stats.schema_count += 1
        self._chunk += self._record(schema)
        return schema.id

    def register_channel(self, topic: str, message_encoding: str, schema_id: int,
                         metadata: dict[str, str] | None = None) -> int:
        """A channel, in the next chunk and the summary; returns its id."""
        channel = Channel(id=len(self._channels) + 1, topic=topic, message_encoding=message_encoding,
                          schema_id=schema_id, metadata=dict(metadata or {}))
        self._channels.append(channel)
        self._index.append([])
        self._stats.channel_count += 1
        self._chunk += self._record(channel)
        return channel.id

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """A metadata record, written at once (outside the open chunk)."""
        offset = self._stream.tell()
        Metadata(name=name, metadata=data).write(self._rb)
        self._metadata_indexes.append(MetadataIndex(offset=offset, length=self._rb.count, name=name))
        self._stats.metadata_count += 1
        self._write_records()

    def add_attachment(self, create_time: int, log_time: int, name: str, media_type: str,
                       data: bytes) -> None:
        """An attachment record, written at once (outside the open chunk)."""
        offset = self._stream.tell()
        Attachment(create_time=create_time, log_time=log_time, name=name, media_type=media_type,
                   data=data).write(self._rb)
        self._attachment_indexes.append(AttachmentIndex(
            offset=offset, length=self._rb.count, create_time=create_time, log_time=log_time,
            data_size=len(data), name=name, media_type=media_type))
        self._stats.attachment_count += 1
        self._write_records()

    @staticmethod
    def _record(record: Any) -> bytes:
        rb = RecordBuilder()
        record.write(rb)
        return rb.end()

    # ------------------------------------------------------------ messages and chunks

    @property
    def open_chunk_bytes(self) -> int:
        """Bytes of records in the open chunk, uncompressed (mcap's chunk builder's
        ``count``: flushing once it exceeds a chunk size chunks as mcap's writer does)."""
        return len(self._chunk)

    def add_message(self, channel_id: int, log_time: int, data: bytes, publish_time: int,
                    sequence: int = 0) -> None:
        """Append one message to the open chunk (no I/O)."""
        chunk = self._chunk
        self._index[channel_id] += (log_time, len(chunk))
        chunk += _MESSAGE.pack(Opcode.MESSAGE, _MESSAGE_FIXED + len(data), channel_id, sequence, log_time,
                               publish_time)
        chunk += data

    def add_messages(self, log_time: int, channel_ids: Sequence[int], datas: Sequence[bytes],
                     sequences: Sequence[int]) -> None:
        """:meth:`add_message` for messages of one log time (= publish time), in order,
        without a call per message."""
        chunk, index, pack = self._chunk, self._index, _MESSAGE.pack
        for cid, data, seq in zip(channel_ids, datas, sequences, strict=True):
            index[cid] += (log_time, len(chunk))
            chunk += pack(Opcode.MESSAGE, _MESSAGE_FIXED + len(data), cid, seq, log_time, log_time)
            chunk += data

    def flush(self) -> None:
        """Close the open chunk, if it holds a message: compress it and write it with
        its message indexes."""
        used = [(ix[1], cid, ix) for cid, ix in enumerate(self._index) if ix]
        if not used:
            return
        used.sort()  # the channels in the order of their first message in the chunk
        raw = bytes(self._chunk)
        compressed = self._zstd.compress(raw)
        start = min(min(ix[0::2]) for _, _, ix in used)
        end = max(max(ix[0::2]) for _, _, ix in used)
        chunk = Chunk(compression="zstd", data=compressed, message_start_time=start, message_end_time=end,
                      uncompressed_crc=zlib.crc32(raw), uncompressed_size=len(raw))
        chunk_offset = self._stream.tell()
        out = bytearray(self._record(chunk))
        chunk_length = len(out)
        offsets = {}
        for _, cid, ix in used:
            offsets[cid] = chunk_offset + len(out)
            size = 8 * len(ix)
            out += struct.pack(f"<BQHI{len(ix)}Q", Opcode.MESSAGE_INDEX, 6 + size, cid, size, *ix)
        # written before anything counts it (as mcap's writer does): a write that raises
        # leaves the chunk open and the summary without it
        self._stream.write(out)
        self._chunk_indexes.append(ChunkIndex(
            message_start_time=start, message_end_time=end, chunk_start_offset=chunk_offset,
            chunk_length=chunk_length, message_index_offsets=offsets,
            message_index_length=len(out) - chunk_length,
            compression="zstd", compressed_size=len(compressed), uncompressed_size=len(raw)))
        st = self._stats
        counts = st.channel_message_counts
        n = 0
        for _, cid, ix in used:
            counts[cid] = counts.get(cid, 0) + len(ix) // 2
            n += len(ix) // 2
        st.message_start_time = start if st.message_count == 0 else min(start, st.message_start_time)
        st.message_end_time = max(end, st.message_end_time)
        st.message_count += n
        st.chunk_count += 1
        self._chunk = bytearray()
        for ix in self._index:
            ix.clear()

    # ------------------------------------------------------------ the end

    def finish(self) -> None:
        """Close the open chunk, then data end, summary, footer and magic (the stream
        stays open)."""
        self.flush()
        DataEnd(0).write(self._rb)
        self._write_records()
        summary_start = self._stream.tell()
        rb = RecordBuilder()
        groups: list[SummaryOffset] = []

        def group(opcode: int, records: list[Any]) -> None:
            first = rb.count
            for r in records:
                r.write(rb)
            groups.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + first,
                                        group_length=rb.count - first))

        group(Opcode.SCHEMA, self._schemas)
        group(Opcode.CHANNEL, self._channels)
        group(Opcode.STATISTICS, [self._stats])
        group(Opcode.CHUNK_INDEX, self._chunk_indexes)
        group(Opcode.ATTACHMENT_INDEX, self._attachment_indexes)
        group(Opcode.METADATA_INDEX, self._metadata_indexes)
        offsets_start = summary_start + rb.count
        for g in groups:
            g.write(rb)
        summary = rb.end()
        crc = zlib.crc32(_FOOTER_HEAD.pack(Opcode.FOOTER, 20, summary_start, offsets_start),
                         zlib.crc32(summary))
        Footer(summary_start=summary_start, summary_offset_start=offsets_start,
               summary_crc=crc).write(self._rb)
        self._stream.write(summary + self._rb.end() + MCAP_MAGIC)
