"""A chunked, indexed MCAP container writer with a configurable compression level.

``mcap.writer.Writer`` compresses every chunk at zstd's default level 3, which costs about
3.6 ms per noisy 640×480 depth frame (6.5 s for a 60 s take); level 1 takes 0.7 ms at a ratio of
0.77 instead of 0.64. So this module lays out the file itself and reuses ``mcap.records`` for the
serialisation of every record except the hot ones (Message, Chunk, Message Index), which it
packs directly into one buffer per chunk.

Layout: magic, Header; then Schema, Channel, Metadata and Attachment records outside chunks,
written as they are added (so a truncated file keeps them), and Chunks each followed by their
Message Index records; DataEnd; a summary section with every Schema, Channel, Statistics, Chunk
Index, Attachment Index and Metadata Index plus Summary Offsets; Footer (with summary CRC); magic.
"""

from __future__ import annotations

import struct
import tempfile
import time
import zlib
from collections import defaultdict
from typing import IO, BinaryIO

import numpy as np
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    McapRecord,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

__all__ = ["COMPRESSIONS", "MAGIC", "McapFileWriter"]

MAGIC = b"\x89MCAP0\r\n"
COMPRESSIONS = ("zstd", "lz4", "none")

# opcode, record length, channel id, sequence, log time, publish time
_MESSAGE_HEADER = struct.Struct("<BQHIQQ")
_MESSAGE_FIXED = 2 + 4 + 8 + 8
# opcode, record length, start time, end time, uncompressed size, uncompressed crc
_CHUNK_HEADER = struct.Struct("<BQQQQI")
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")
# opcode, record length, channel id, byte length of the (log time, offset) pairs
_INDEX_HEADER = struct.Struct("<BQHI")


def _serialise(record: McapRecord) -> bytes:
    builder = RecordBuilder()
    record.write(builder)
    return builder.end()


class McapFileWriter:
    """Writes one MCAP file to a binary stream.

    Parameters
    ----------
    stream : BinaryIO
        Writable binary stream positioned at its start. It is flushed after every chunk and
        every record written outside a chunk, and is not closed by :meth:`finish`.
    chunk_size : int
        A chunk is closed once its uncompressed records exceed this many bytes.
    compression : str
        ``"zstd"``, ``"lz4"`` or ``"none"``.
    zstd_level : int
        zstd compression level (negative levels are faster still).
    """

    def __init__(
        self,
        stream: BinaryIO,
        *,
        chunk_size: int = 256 * 1024,
        compression: str = "zstd",
        zstd_level: int = 1,
    ) -> None:
        if compression not in COMPRESSIONS:
            raise ValueError(f"compression must be one of {COMPRESSIONS}, got {compression!r}")
        self._stream = stream
        self._offset = 0
        self._chunk_size = chunk_size
        self._compression = "" if compression == "none" else compression
        if compression == "zstd":
            import zstandard

            # The frame checksum (xxh64, a few GB/s) makes the decompressor refuse a chunk with a
            # flipped bit instead of handing back changed samples; a full CRC-32 check of every
            # chunk on read would cost ~0.4 s per minute of depth stream.
            self._compress = zstandard.ZstdCompressor(
                level=zstd_level, write_checksum=True
            ).compress
        elif compression == "lz4":
            import lz4.frame

            self._compress = lz4.frame.compress
        else:
            self._compress = bytes

        self._schemas: list[Schema] = []
        self._channels: list[Channel] = []
        # Chunk indexes are kept serialised, and beyond 1 MiB in a temporary file: a long take
        # has one chunk per depth frame or so, ~0.3 MB of index a minute that the summary
        # needs only at the end (as Python objects they grew the recorder by ~3 MB a minute).
        self._chunk_index_records: IO[bytes] = tempfile.SpooledTemporaryFile(  # noqa: SIM115
            max_size=1 << 20
        )
        self._chunk_index_length = 0
        self._chunk_count = 0
        self._metadata_indexes: list[MetadataIndex] = []
        self._attachment_indexes: list[AttachmentIndex] = []
        self._message_counts: dict[int, int] = defaultdict(int)
        self._message_count = 0
        self._start_time: int | None = None
        self._end_time = 0

        self._chunk = bytearray()
        self._chunk_index: dict[int, list[tuple[int, int]]] = {}
        self._chunk_start = 0
        self._chunk_end = 0
        self._pending_since: float | None = None
        self._finished = False

    # --- properties ---------------------------------------------------------------------------

    @property
    def pending_since(self) -> float | None:
        """``time.monotonic()`` when the oldest message not yet written was added, or None."""
        return self._pending_since

    @property
    def message_count(self) -> int:
        """Messages added so far."""
        return self._message_count

    @property
    def bytes_written(self) -> int:
        """Bytes handed to the stream so far."""
        return self._offset

    # --- records ------------------------------------------------------------------------------

    def replace_stream(self, stream: BinaryIO) -> None:
        """Go on writing to ``stream``, which must already hold every byte written so far
        (the session writer moves a take whose folder was removed back into place)."""
        self._stream = stream

    def _write(self, data: bytes | bytearray | memoryview) -> None:
        self._stream.write(data)
        self._offset += len(data)

    def start(self, profile: str, library: str) -> None:
        """Write the magic and the Header record."""
        self._write(MAGIC)
        self._write(_serialise(Header(profile=profile, library=library)))
        self._stream.flush()

    def add_schema(self, name: str, encoding: str, data: bytes) -> int:
        """Write a Schema record; returns its id (1, 2, …)."""
        schema = Schema(id=len(self._schemas) + 1, data=data, encoding=encoding, name=name)
        self._schemas.append(schema)
        self._write(_serialise(schema))
        self._stream.flush()
        return schema.id

    def add_channel(
        self,
        topic: str,
        message_encoding: str,
        schema_id: int,
        metadata: dict[str, str] | None = None,
    ) -> int:
        """Write a Channel record; returns its id (1, 2, …)."""
        channel = Channel(
            id=len(self._channels) + 1,
            topic=topic,
            message_encoding=message_encoding,
            metadata=dict(metadata or {}),
            schema_id=schema_id,
        )
        self._channels.append(channel)
        self._write(_serialise(channel))
        self._stream.flush()
        return channel.id

    def add_metadata(self, name: str, mapping: dict[str, str]) -> None:
        """Write a Metadata record (outside any chunk)."""
        data = _serialise(Metadata(name=name, metadata=dict(mapping)))
        self._metadata_indexes.append(
            MetadataIndex(offset=self._offset, length=len(data), name=name)
        )
        self._write(data)
        self._stream.flush()

    def add_attachment(
        self, log_time: int, create_time: int, name: str, media_type: str, data: bytes
    ) -> None:
        """Write an Attachment record (outside any chunk)."""
        record = _serialise(
            Attachment(
                create_time=create_time,
                log_time=log_time,
                name=name,
                media_type=media_type,
                data=data,
            )
        )
        self._attachment_indexes.append(
            AttachmentIndex(
                offset=self._offset,
                length=len(record),
                log_time=log_time,
                create_time=create_time,
                data_size=len(data),
                name=name,
                media_type=media_type,
            )
        )
        self._write(record)
        self._stream.flush()

    def add_message(
        self,
        channel_id: int,
        log_time: int,
        publish_time: int,
        sequence: int,
        data: bytes | bytearray | memoryview,
    ) -> None:
        """Add a Message record to the open chunk; closes the chunk once it is full.

        Parameters
        ----------
        channel_id : int
            Id returned by :meth:`add_channel`.
        log_time, publish_time : int
            Times in ns (uint64).
        sequence : int
            Per-channel counter (uint32).
        data : bytes-like
            The encoded message.
        """
        chunk = self._chunk
        if not self._chunk_index:
            self._chunk_start = self._chunk_end = log_time
            self._pending_since = time.monotonic()
        elif log_time < self._chunk_start:
            self._chunk_start = log_time
        elif log_time > self._chunk_end:
            self._chunk_end = log_time
        entries = self._chunk_index.get(channel_id)
        if entries is None:
            entries = self._chunk_index[channel_id] = []
        entries.append((log_time, len(chunk)))
        chunk += _MESSAGE_HEADER.pack(
            Opcode.MESSAGE, _MESSAGE_FIXED + len(data), channel_id, sequence, log_time, publish_time
        )
        chunk += data

        self._message_counts[channel_id] += 1
        self._message_count += 1
        if self._start_time is None or log_time < self._start_time:
            self._start_time = log_time
        if log_time > self._end_time:
            self._end_time = log_time
        if len(chunk) > self._chunk_size:
            self.flush_chunk()

    def flush_chunk(self) -> None:
        """Write the open chunk (if it holds messages) and its indexes, then flush the stream."""
        if self._chunk_index:
            raw = self._chunk
            compressed = self._compress(raw)
            compression = self._compression.encode()
            length = 8 + 8 + 8 + 4 + 4 + len(compression) + 8 + len(compressed)
            chunk_offset = self._offset
            self._write(
                _CHUNK_HEADER.pack(
                    Opcode.CHUNK,
                    length,
                    self._chunk_start,
                    self._chunk_end,
                    len(raw),
                    zlib.crc32(raw),
                )
                + _U32.pack(len(compression))
                + compression
                + _U64.pack(len(compressed))
            )
            self._write(compressed)
            chunk_length = self._offset - chunk_offset

            index_offsets: dict[int, int] = {}
            indexes = bytearray()
            for channel_id, entries in self._chunk_index.items():
                index_offsets[channel_id] = self._offset + len(indexes)
                pairs = np.asarray(entries, dtype="<u8").tobytes()
                indexes += _INDEX_HEADER.pack(
                    Opcode.MESSAGE_INDEX, 2 + 4 + len(pairs), channel_id, len(pairs)
                )
                indexes += pairs
            self._write(indexes)
            self._chunk_count += 1
            record = _serialise(
                ChunkIndex(
                    message_start_time=self._chunk_start,
                    message_end_time=self._chunk_end,
                    chunk_start_offset=chunk_offset,
                    chunk_length=chunk_length,
                    message_index_offsets=index_offsets,
                    message_index_length=len(indexes),
                    compression=self._compression,
                    compressed_size=len(compressed),
                    uncompressed_size=len(raw),
                )
            )
            self._chunk_index_records.write(record)
            self._chunk_index_length += len(record)
            self._chunk = bytearray()
            self._chunk_index = {}
            self._pending_since = None
        self._stream.flush()

    def finish(self) -> None:
        """Write the last chunk, the summary section and the footer. The stream stays open."""
        if self._finished:
            return
        self.flush_chunk()
        self._write(_serialise(DataEnd(data_section_crc=0)))

        summary_start = self._offset
        offsets: list[SummaryOffset] = []
        crc = 0

        def put(data: bytes | bytearray) -> None:
            nonlocal crc
            crc = zlib.crc32(data, crc)
            self._write(data)

        def group(opcode: int, records: list[McapRecord]) -> None:
            if not records:
                return
            data = b"".join(_serialise(record) for record in records)
            offsets.append(
                SummaryOffset(group_opcode=opcode, group_start=self._offset, group_length=len(data))
            )
            put(data)

        group(Opcode.SCHEMA, list(self._schemas))
        group(Opcode.CHANNEL, list(self._channels))
        group(
            Opcode.STATISTICS,
            [
                Statistics(
                    attachment_count=len(self._attachment_indexes),
                    channel_count=len(self._channels),
                    channel_message_counts=dict(self._message_counts),
                    chunk_count=self._chunk_count,
                    message_count=self._message_count,
                    message_end_time=self._end_time,
                    message_start_time=self._start_time or 0,
                    metadata_count=len(self._metadata_indexes),
                    schema_count=len(self._schemas),
                )
            ],
        )
        spool = self._chunk_index_records
        if self._chunk_index_length:
            offsets.append(
                SummaryOffset(
                    group_opcode=Opcode.CHUNK_INDEX,
                    group_start=self._offset,
                    group_length=self._chunk_index_length,
                )
            )
            spool.seek(0)
            while block := spool.read(1 << 20):
                put(block)
        spool.close()
        group(Opcode.ATTACHMENT_INDEX, list(self._attachment_indexes))
        group(Opcode.METADATA_INDEX, list(self._metadata_indexes))
        summary_offset_start = self._offset
        put(b"".join(_serialise(offset) for offset in offsets))

        footer_prefix = struct.pack(
            "<BQQQ", Opcode.FOOTER, 8 + 8 + 4, summary_start, summary_offset_start
        )
        self._write(
            _serialise(
                Footer(
                    summary_start=summary_start,
                    summary_offset_start=summary_offset_start,
                    summary_crc=zlib.crc32(footer_prefix, crc),
                )
            )
        )
        self._write(MAGIC)
        self._stream.flush()
        self._finished = True
