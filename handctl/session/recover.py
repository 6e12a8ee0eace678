"""Rebuild a complete, indexed session file from a truncated one (``handctl recover``).

A recorder killed mid-take leaves a file that ends inside some record: no summary, no footer.
This module parses the file record by record with its own loop (``mcap``'s stream reader stops
with an exception and no offset at the first short read) and keeps every complete record in
front of the cut: schemas, channels, metadata, attachments, messages outside chunks and every
chunk whose bytes are all present and whose CRC matches. It stops at the first incomplete or
damaged record, so what it keeps is always a prefix of the take. The kept messages are written
to a new file through the normal container writer, with a ``recovery`` metadata record that
says what happened.
"""

from __future__ import annotations

import datetime as dt
import io
import os
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Attachment, Channel, Chunk, Header, Message, Metadata, Schema
from mcap.stream_reader import breakup_chunk

from handctl import __version__
from handctl.errors import SessionFormatError
from handctl.session.mcapfile import MAGIC, McapFileWriter
from handctl.session.writer import LIBRARY, PROFILE

__all__ = ["RECOVERY_METADATA", "RecoveryReport", "recover"]

RECOVERY_METADATA = "recovery"
"""Name of the metadata record that :func:`recover` adds."""

_RECORD_HEADER = struct.Struct("<BQ")


@dataclass(frozen=True, slots=True)
class RecoveryReport:
    """What :func:`recover` kept.

    Attributes
    ----------
    source, destination : Path
        The damaged input and the rebuilt output.
    messages : dict of str to int
        Messages kept per topic.
    start_ns, end_ns : int or None
        Earliest and latest log time kept, ns (None when no message was kept).
    bytes_total : int
        Size of the source.
    bytes_ignored : int
        Bytes at the end of the source that were not part of a complete record (0 when the data
        section was complete).
    metadata_records : int
        Metadata records kept (the added ``recovery`` record not counted).
    chunks : int
        Complete chunks read.
    complete : bool
        The source's data section ended properly (only its index, if anything, was missing).
    stop_reason : str
        Why parsing stopped.
    """

    source: Path
    destination: Path
    messages: dict[str, int] = field(default_factory=dict)
    start_ns: int | None = None
    end_ns: int | None = None
    bytes_total: int = 0
    bytes_ignored: int = 0
    metadata_records: int = 0
    chunks: int = 0
    complete: bool = False
    stop_reason: str = ""

    @property
    def message_count(self) -> int:
        """Messages kept, all topics."""
        return sum(self.messages.values())

    @property
    def duration_s(self) -> float:
        """Log-time span kept, s."""
        if self.start_ns is None or self.end_ns is None:
            return 0.0
        return (self.end_ns - self.start_ns) / 1e9

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        return {
            "source": str(self.source),
            "destination": str(self.destination),
            "messages": dict(self.messages),
            "message_count": self.message_count,
            "start_ns": self.start_ns,
            "end_ns": self.end_ns,
            "duration_s": self.duration_s,
            "bytes_total": self.bytes_total,
            "bytes_ignored": self.bytes_ignored,
            "metadata_records": self.metadata_records,
            "chunks": self.chunks,
            "complete": self.complete,
            "stop_reason": self.stop_reason,
        }


class _Copier:
    """Forwards parsed records of the source to the new file, renumbering ids."""

    def __init__(self, out: McapFileWriter) -> None:
        self.out = out
        self.schema_ids: dict[int, int] = {0: 0}
        self.channels: dict[int, tuple[int, str]] = {}  # old id -> (new id, topic)
        self.metadata_names: set[str] = set()
        self.messages: dict[str, int] = {}
        self.metadata_records = 0
        self.start_ns: int | None = None
        self.end_ns: int | None = None

    def schema(self, record: Schema) -> None:
        if record.id not in self.schema_ids:
            self.schema_ids[record.id] = self.out.add_schema(
                record.name, record.encoding, record.data
            )

    def channel(self, record: Channel) -> None:
        if record.id in self.channels:
            return
        if record.schema_id not in self.schema_ids:
            raise SessionFormatError(f"channel {record.topic} refers to a missing schema")
        new_id = self.out.add_channel(
            record.topic,
            record.message_encoding,
            self.schema_ids[record.schema_id],
            record.metadata,
        )
        self.channels[record.id] = (new_id, record.topic)

    def message(self, record: Message) -> None:
        if record.channel_id not in self.channels:
            raise SessionFormatError(f"a message refers to missing channel {record.channel_id}")
        new_id, topic = self.channels[record.channel_id]
        self.out.add_message(
            new_id, record.log_time, record.publish_time, record.sequence, record.data
        )
        self.messages[topic] = self.messages.get(topic, 0) + 1
        t = record.log_time
        self.start_ns = t if self.start_ns is None else min(self.start_ns, t)
        self.end_ns = t if self.end_ns is None else max(self.end_ns, t)

    def metadata(self, record: Metadata) -> None:
        # A file recovered before already holds a "recovery" record; keep it under a new name.
        name, n = record.name, 1
        while name in self.metadata_names or name == RECOVERY_METADATA:
            name = f"{record.name}.{n}"
            n += 1
        self.metadata_names.add(name)
        self.out.add_metadata(name, record.metadata)
        self.metadata_records += 1


def _record_name(opcode: int) -> str:
    try:
        return Opcode(opcode).name.lower()
    except ValueError:
        return f"unknown (opcode {opcode:#04x})"


def _parse(body: bytes, reader: Any) -> Any:
    return reader(ReadDataStream(io.BytesIO(body)))


def _copy_records(src: BinaryIO, size: int, copier: _Copier) -> tuple[int, int, bool, str]:
    """Copy complete records; returns (end of last good record, chunks, complete, reason)."""
    pos = len(MAGIC)
    chunks = 0
    while True:
        head = src.read(_RECORD_HEADER.size)
        if len(head) < _RECORD_HEADER.size:
            return (
                pos,
                chunks,
                False,
                "file ends between records" if not head else ("file ends inside a record header"),
            )
        opcode, length = _RECORD_HEADER.unpack(head)
        if pos + _RECORD_HEADER.size + length > size:
            return pos, chunks, False, f"file ends inside a {_record_name(opcode)} record"
        body = src.read(length)
        try:
            if opcode == Opcode.HEADER:
                _parse(body, Header.read)
            elif opcode == Opcode.SCHEMA:
                copier.schema(_parse(body, Schema.read))
            elif opcode == Opcode.CHANNEL:
                copier.channel(_parse(body, Channel.read))
            elif opcode == Opcode.MESSAGE:
                copier.message(Message.read(ReadDataStream(io.BytesIO(body)), length))
            elif opcode == Opcode.CHUNK:
                chunk = _parse(body, Chunk.read)
                # All or nothing: parse and CRC-check the whole chunk before copying any of it.
                records = breakup_chunk(chunk, validate_crc=True)
                for record in records:
                    if isinstance(record, Schema):
                        copier.schema(record)
                    elif isinstance(record, Channel):
                        copier.channel(record)
                    elif isinstance(record, Message):
                        copier.message(record)
                chunks += 1
            elif opcode == Opcode.METADATA:
                copier.metadata(_parse(body, Metadata.read))
            elif opcode == Opcode.ATTACHMENT:
                a = _parse(body, Attachment.read)
                copier.out.add_attachment(a.log_time, a.create_time, a.name, a.media_type, a.data)
            elif opcode in (Opcode.DATA_END, Opcode.FOOTER):
                return pos + _RECORD_HEADER.size + length, chunks, True, "data section complete"
            # Message indexes, chunk indexes and other summary records are rebuilt, not copied.
        except SessionFormatError as exc:
            return pos, chunks, False, f"inconsistent record at byte {pos}: {exc}"
        except (McapError, struct.error, ValueError, UnicodeDecodeError, EOFError) as exc:
            return pos, chunks, False, f"damaged record at byte {pos}: {exc}"
        except Exception as exc:
            # zstandard / lz4 raise their own error types for a corrupt chunk.
            if type(exc).__module__.split(".")[0] not in ("zstandard", "zstd", "lz4"):
                raise
            return pos, chunks, False, f"corrupt chunk at byte {pos}: {exc}"
        pos += _RECORD_HEADER.size + length


def recover(
    src: str | os.PathLike[str], dst: str | os.PathLike[str], *, overwrite: bool = False
) -> RecoveryReport:
    """Write a complete, indexed copy of everything readable in a (truncated) session file.

    Parameters
    ----------
    src : str or Path
        The damaged session (a complete one works too).
    dst : str or Path
        The new file; written to ``dst`` + ``.partial`` first and renamed when done.
    overwrite : bool
        Replace ``dst`` if it exists.

    Returns
    -------
    RecoveryReport

    Raises
    ------
    SessionFormatError
        ``src`` is missing or not MCAP, ``dst`` is ``src``, exists, or cannot be written.
    """
    src_path, dst_path = Path(src), Path(dst)
    if not src_path.is_file():
        what = "is a folder" if src_path.is_dir() else "does not exist"
        raise SessionFormatError(f"cannot recover {src_path}: it {what}")
    if dst_path.exists() and dst_path.resolve() == src_path.resolve():
        raise SessionFormatError(f"cannot recover {src_path} onto itself: choose another output")
    if dst_path.exists() and not overwrite:
        raise SessionFormatError(
            f"cannot write {dst_path}: file exists (pass overwrite=True to replace)"
        )
    partial = dst_path.with_name(dst_path.name + ".partial")
    try:
        source = open(src_path, "rb")  # noqa: SIM115
    except OSError as exc:
        raise SessionFormatError(f"cannot read {src_path}: {exc.strerror or exc}") from None
    with source:
        size = os.fstat(source.fileno()).st_size
        if source.read(len(MAGIC)) != MAGIC:
            raise SessionFormatError(f"{src_path.name} is not an MCAP file")
        try:
            dst_path.parent.mkdir(parents=True, exist_ok=True)
            out_file = open(partial, "wb")  # noqa: SIM115
        except OSError as exc:
            raise SessionFormatError(f"cannot write {dst_path}: {exc.strerror or exc}") from None
        try:
            with out_file:
                out = McapFileWriter(out_file)
                out.start(profile=PROFILE, library=LIBRARY)
                copier = _Copier(out)
                end, chunks, complete, reason = _copy_records(source, size, copier)
                ignored = 0 if complete else size - end
                out.add_metadata(
                    RECOVERY_METADATA,
                    {
                        "source": src_path.name,
                        "recovered_at": dt.datetime.now(dt.timezone.utc).isoformat(
                            timespec="seconds"
                        ),
                        "tool": f"handctl {__version__}",
                        "bytes_total": str(size),
                        "bytes_ignored": str(ignored),
                        "messages": str(sum(copier.messages.values())),
                        "complete": str(complete).lower(),
                        "stop_reason": reason,
                    },
                )
                out.finish()
            os.replace(partial, dst_path)
        except OSError as exc:
            partial.unlink(missing_ok=True)
            raise SessionFormatError(f"cannot write {dst_path}: {exc.strerror or exc}") from None
        except BaseException:
            partial.unlink(missing_ok=True)
            raise
    return RecoveryReport(
        source=src_path,
        destination=dst_path,
        messages=dict(copier.messages),
        start_ns=copier.start_ns,
        end_ns=copier.end_ns,
        bytes_total=size,
        bytes_ignored=ignored,
        metadata_records=copier.metadata_records,
        chunks=chunks,
        complete=complete,
        stop_reason=reason,
    )
