"""MCAP writing with mcap's own layout and records, the message record packed directly.

mcap's `Writer` spends about 7 us of Python on each message (a Message object, its
fields written one by one into a stream, the statistics and the index updated through
several calls), more than the JSON encoding of an estimate and most of what replay's
output writer does. This writer makes the same file, byte for byte (tests/
test_mcapwriter.py writes the same calls through both and compares the files): the
header, schemas, channels, chunks, chunk indexes, statistics, summary and footer are
mcap's own record classes written by its RecordBuilder; only the message record (a
fixed 31-byte head and the data) and the message index records (a head and the
(time, offset) pairs) are packed here with one struct call each, and the chunk the
messages go into is a list of byte strings. The options are those this project uses
(mcap.writer.Writer's defaults but LZ4 compression): chunks of 1 MiB, every index, the
summary with schemas, channels and statistics, summary offsets, summary CRC.

Shell code: it owns no file, only writes to the stream it is given (opened "wb", at
offset 0: positions are counted here, not asked of the stream).
"""
from __future__ import annotations

import struct
import zlib
from typing import BinaryIO

import lz4.frame
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (Channel, Chunk, ChunkIndex, DataEnd, Footer, Header, Schema,
                          Statistics, SummaryOffset)

MAGIC = b"\x89MCAP0\r\n"
CHUNK_SIZE = 1024 * 1024           # mcap.writer.Writer's default chunk_size
_MESSAGE_HEAD = struct.Struct("<BQHIQQ")   # opcode, record length, channel, sequence, times
_MESSAGE_FIXED = _MESSAGE_HEAD.size - 9    # the record's own fields before the data
_INDEX_HEAD = struct.Struct("<BQHI")       # opcode, record length, channel, records' bytes
_FOOTER_CRC_HEAD = struct.Struct("<BQQQ")


def _record_bytes(record) -> bytes:
    b = RecordBuilder()
    record.write(b)
    return b.end()


class Writer:
    """mcap.writer.Writer(stream, compression=CompressionType.LZ4) for schemas, channels
    and messages (no attachments, no metadata), with the same method names."""

    def __init__(self, stream: BinaryIO, chunk_size: int = CHUNK_SIZE):
        self._stream = stream
        self._pos = 0                       # bytes written to the stream
        self._chunk_size = chunk_size
        self._schemas: list[Schema] = []
        self._channels: list[Channel] = []
        self._chunk_indexes: list[ChunkIndex] = []
        # the chunk in progress: its records, their size, its messages' index and times
        self._chunk: list[bytes] = []
        self._chunk_len = 0
        self._chunk_messages = 0
        self._chunk_index: dict[int, list[tuple[int, int]]] = {}
        self._chunk_start = self._chunk_end = 0
        # statistics
        self._message_count = 0
        self._start_time = self._end_time = 0
        self._channel_counts: dict[int, int] = {}

    def _write(self, data: bytes) -> None:
        self._stream.write(data)
        self._pos += len(data)

    def start(self, profile: str = "", library: str = "") -> None:
        self._write(MAGIC)
        self._write(_record_bytes(Header(profile, library)))

    def _to_chunk(self, data: bytes) -> None:
        self._chunk.append(data)
        self._chunk_len += len(data)
        if self._chunk_len > self._chunk_size:
            self._finalize_chunk()

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        schema = Schema(id=len(self._schemas) + 1, data=data, encoding=encoding, name=name)
        self._schemas.append(schema)
        self._to_chunk(_record_bytes(schema))
        return schema.id

    def register_channel(self, topic: str, message_encoding: str, schema_id: int,
                         metadata: dict[str, str] | None = None) -> int:
        channel = Channel(id=len(self._channels) + 1, topic=topic,
                          message_encoding=message_encoding, schema_id=schema_id,
                          metadata=dict(metadata or {}))
        self._channels.append(channel)
        self._to_chunk(_record_bytes(channel))
        return channel.id

    def add_message(self, channel_id: int, log_time: int, data: bytes, publish_time: int,
                    sequence: int = 0) -> None:
        # statistics (mcap's: the first message's time starts the range, the end starts
        # at 0), then the chunk's own range and index, then the record
        if not self._message_count or log_time < self._start_time:
            self._start_time = log_time
        if log_time > self._end_time:
            self._end_time = log_time
        counts = self._channel_counts
        counts[channel_id] = counts.get(channel_id, 0) + 1
        self._message_count += 1
        if not self._chunk_messages or log_time < self._chunk_start:
            self._chunk_start = log_time
        if log_time > self._chunk_end:
            self._chunk_end = log_time
        index = self._chunk_index.get(channel_id)
        if index is None:
            index = self._chunk_index[channel_id] = []
        index.append((log_time, self._chunk_len))
        self._chunk_messages += 1
        self._chunk.append(_MESSAGE_HEAD.pack(Opcode.MESSAGE, _MESSAGE_FIXED + len(data),
                                              channel_id, sequence, log_time, publish_time))
        self._chunk.append(data)
        self._chunk_len += _MESSAGE_HEAD.size + len(data)
        if self._chunk_len > self._chunk_size:
            self._finalize_chunk()

    def _finalize_chunk(self) -> None:
        if not self._chunk_messages:
            return                     # schema and channel records wait for a message
        data = b"".join(self._chunk)
        compressed = lz4.frame.compress(data)
        chunk = Chunk(compression="lz4", data=compressed, message_start_time=self._chunk_start,
                      message_end_time=self._chunk_end, uncompressed_crc=zlib.crc32(data),
                      uncompressed_size=len(data))
        chunk_start = self._pos
        chunk_record = _record_bytes(chunk)
        self._write(chunk_record)
        index = ChunkIndex(message_start_time=chunk.message_start_time,
                           message_end_time=chunk.message_end_time,
                           chunk_start_offset=chunk_start, chunk_length=len(chunk_record),
                           message_index_offsets={}, message_index_length=0,
                           compression=chunk.compression, compressed_size=len(compressed),
                           uncompressed_size=chunk.uncompressed_size)
        # the message index records (MessageIndex.write's bytes, packed at once)
        parts = []
        at = self._pos
        for channel_id, records in self._chunk_index.items():
            index.message_index_offsets[channel_id] = at
            n = 2 * len(records)
            parts.append(_INDEX_HEAD.pack(Opcode.MESSAGE_INDEX, 6 + 8 * n, channel_id, 8 * n))
            parts.append(struct.pack(f"<{n}Q", *[v for r in records for v in r]))
            at += _INDEX_HEAD.size + 8 * n
        index.message_index_length = at - self._pos
        self._write(b"".join(parts))
        self._chunk_indexes.append(index)
        self._chunk = []
        self._chunk_len = 0
        self._chunk_messages = 0
        self._chunk_index = {}
        self._chunk_start = self._chunk_end = 0

    def flush(self) -> None:
        """Write the chunk in progress (if it holds a message) and flush the stream."""
        self._finalize_chunk()
        self._stream.flush()

    def finish(self) -> None:
        """The last chunk, the data end, the summary, the footer and the closing magic
        (the stream is left open)."""
        self._finalize_chunk()
        self._write(_record_bytes(DataEnd(0)))
        summary_start = self._pos
        b = RecordBuilder()
        offsets = []

        def group(opcode: Opcode, records) -> None:
            start = b.count
            for r in records:
                r.write(b)
            offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + start,
                                         group_length=b.count - start))

        group(Opcode.SCHEMA, self._schemas)
        group(Opcode.CHANNEL, self._channels)
        group(Opcode.STATISTICS, [Statistics(
            message_count=self._message_count, schema_count=len(self._schemas),
            channel_count=len(self._channels), attachment_count=0, metadata_count=0,
            chunk_count=len(self._chunk_indexes), message_start_time=self._start_time,
            message_end_time=self._end_time, channel_message_counts=self._channel_counts)])
        group(Opcode.CHUNK_INDEX, self._chunk_indexes)
        group(Opcode.ATTACHMENT_INDEX, [])
        group(Opcode.METADATA_INDEX, [])
        summary_offset_start = summary_start + b.count
        for offset in offsets:
            offset.write(b)
        summary = b.end()
        crc = zlib.crc32(_FOOTER_CRC_HEAD.pack(Opcode.FOOTER, 8 + 8 + 4, summary_start,
                                               summary_offset_start), zlib.crc32(summary))
        self._write(summary)
        self._write(_record_bytes(Footer(summary_start=summary_start,
                                         summary_offset_start=summary_offset_start,
                                         summary_crc=crc)))
        self._write(MAGIC)
