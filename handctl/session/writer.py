"""Write one take as an MCAP session file (docs/conventions.md §7).

The writer picks the ROS 2 message type from each sample's class, registers one schema per type
and one channel per topic on first use, and encodes messages as CDR. Chunks are zstd-compressed
(level 1 by default: the compression runs in the recorder's writer thread and must keep up with a
640×480 depth stream). A chunk is closed and handed to the operating system when it is full or
when its oldest message is ``flush_interval_s`` old, whichever comes first; a small timer thread
enforces the age limit even when no data arrives, so a killed recorder loses at most about
``flush_interval_s`` of data, and ``handctl recover`` restores the rest.

Each image topic (:data:`OWN_CHUNK_TYPES`: depth, colour) is written in chunks of its own, and every
other topic shares a second series of chunks (docs/conventions.md §7 fixes the chunks' size and age,
not how topics share them). A reader that wants only the small streams (IMUs, glove, ``/fusion/*``:
calibration, export) then finds in the chunk indexes which chunks hold them and decompresses only
those: for a 60 s fused take about 19 MB instead of 1.1 GB. The writer keeps one open batch per
series (the container writer has one open chunk), closes a series' batch into a chunk when it is
full or its oldest message is due, and so chunks of different series overlap in time, which MCAP
allows (readers order messages by log time across chunks, and equal log times by file position).
Before a message joins its series, any other series' open batch holding a message at the same log
time is closed first: equal log times (a depth frame and its ``camera_info``) keep the order they
were written in, whichever reader reads them.
"""

from __future__ import annotations

import json
import operator
import os
import shutil
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any, BinaryIO

from handctl import __version__
from handctl.errors import ConfigError, SessionFormatError
from handctl.session.mcapfile import COMPRESSIONS, McapFileWriter
from handctl.session.messages import MESSAGE_ENCODING, SCHEMA_ENCODING, message_type_for
from handctl.session.samples import SampleValue
from handctl.session.topics import is_valid_topic

__all__ = ["LIBRARY", "OWN_CHUNK_TYPES", "PROFILE", "SessionWriter"]

PROFILE = "ros2"
LIBRARY = f"handctl {__version__}"
OWN_CHUNK_TYPES: frozenset[str] = frozenset({"sensor_msgs/msg/Image"})
"""Message types whose topics are written in chunks of their own, one topic per chunk."""
# Key of the chunk series that every other topic shares (channel ids start at 1).
_SHARED = 0
# The container writer never closes a chunk by itself: the session writer decides.
_NO_LIMIT = 2**63
# Bytes of a Message record besides its data (opcode, length, channel, sequence, two times).
_RECORD_OVERHEAD = 1 + 8 + 2 + 4 + 8 + 8


@dataclass(slots=True)
class _Batch:
    """Messages of one chunk series not yet handed to the container writer."""

    messages: list[tuple[int, int, int, bytes | bytearray]] = field(default_factory=list)
    times: set[int] = field(default_factory=set)
    size: int = 0
    since: float | None = None


class SessionWriter:
    """Writes typed samples to one MCAP file.

    Not thread-safe: call it from one thread (the recorder's writer thread). The internal flush
    timer takes a lock, so it never interleaves with that thread.

    Parameters
    ----------
    path : str or Path
        Output file; its parent folders are created on :meth:`open`.
    chunk_size : int
        Uncompressed bytes after which a chunk is closed (per chunk series: each image topic,
        and the other topics together).
    compression : str
        ``"zstd"``, ``"lz4"`` or ``"none"``.
    flush_interval_s : float
        Longest time, s, that a message may wait in memory before it is written.
    zstd_level : int
        zstd level (1 is fast; 3, zstd's default, is about 5× slower on noisy depth images).
    fsync : bool
        Also ``fsync`` on each timed flush, so that data survives a power loss, not only a
        killed process. Costs a disk sync per second.
    overwrite : bool
        Replace an existing file instead of refusing to.
    warn : callable, optional
        Called with a one-line message when the writer repairs something on its own (the
        output folder was removed during the take and has been recreated).

    Examples
    --------
    >>> with SessionWriter("take.mcap") as w:                     # doctest: +SKIP
    ...     w.add_json_metadata("rig", {"imus": 3})
    ...     w.write("/imu/head", imu_sample, time.monotonic_ns())
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        chunk_size: int = 256 * 1024,
        compression: str = "zstd",
        flush_interval_s: float = 1.0,
        zstd_level: int = 1,
        fsync: bool = False,
        overwrite: bool = False,
        warn: Callable[[str], None] | None = None,
    ) -> None:
        if compression not in COMPRESSIONS:
            raise ConfigError(f"compression must be one of {COMPRESSIONS}, got {compression!r}")
        if chunk_size <= 0:
            raise ConfigError(f"chunk_size must be positive, got {chunk_size}")
        if not flush_interval_s > 0:
            raise ConfigError(f"flush_interval_s must be positive, got {flush_interval_s}")
        self._path = Path(path)
        self._chunk_size = int(chunk_size)
        self._compression = compression
        self._flush_interval_s = float(flush_interval_s)
        self._zstd_level = int(zstd_level)
        self._fsync = fsync
        self._overwrite = overwrite
        self._warn = warn
        #: How many times the file was put back after its folder was removed mid-take.
        self.restored = 0

        self._file: BinaryIO | None = None
        self._mcap: McapFileWriter | None = None
        self._closed = False
        self._schemas: dict[str, int] = {}
        # topic -> (channel id, sample class, next sequence number, chunk series)
        self._channels: dict[str, tuple[int, type, int, int]] = {}
        # chunk series (the channel id of an image topic, or _SHARED) -> its open batch
        self._batches: dict[int, _Batch] = {}
        self._metadata_names: set[str] = set()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._timer: threading.Thread | None = None
        self._timer_error: BaseException | None = None

    # --- lifecycle ----------------------------------------------------------------------------

    @property
    def path(self) -> Path:
        """The output file."""
        return self._path

    @property
    def is_open(self) -> bool:
        """Whether :meth:`open` was called and :meth:`close` not yet."""
        return self._mcap is not None

    @property
    def message_count(self) -> int:
        """Messages written so far."""
        if self._mcap is None:
            return 0
        return self._mcap.message_count + sum(len(b.messages) for b in self._batches.values())

    @property
    def bytes_written(self) -> int:
        """Bytes handed to the operating system so far (the open chunks not included)."""
        return 0 if self._mcap is None else self._mcap.bytes_written

    def open(self) -> SessionWriter:
        """Create the file and write its header.

        Raises
        ------
        SessionFormatError
            The file cannot be created (exists, folder not writable, …), or the writer was
            already used.
        """
        if self._mcap is not None or self._closed:
            raise SessionFormatError(f"session writer for {self._path} was already opened")
        try:
            self._path.parent.mkdir(parents=True, exist_ok=True)
            self._file = open(self._path, "wb" if self._overwrite else "xb")  # noqa: SIM115
        except FileExistsError:
            raise SessionFormatError(
                f"cannot write session {self._path}: file exists (--force replaces it)"
            ) from None
        except OSError as exc:
            raise SessionFormatError(
                f"cannot write session {self._path}: {exc.strerror or exc}"
            ) from None
        self._mcap = McapFileWriter(
            self._file,
            chunk_size=_NO_LIMIT,
            compression=self._compression,
            zstd_level=self._zstd_level,
        )
        with self._io_errors():
            self._mcap.start(profile=PROFILE, library=LIBRARY)
        self._timer = threading.Thread(
            target=self._flush_loop, name=f"session-flush:{self._path.name}", daemon=True
        )
        self._timer.start()
        return self

    def close(self) -> None:
        """Write the last chunk, the index and the footer, and close the file. Idempotent."""
        if self._mcap is None:
            self._closed = True
            return
        self._stop.set()
        if self._timer is not None:
            self._timer.join()
        mcap, file = self._mcap, self._file
        self._mcap, self._file, self._closed = None, None, True
        try:
            with self._io_errors():
                self._write_batches_locked(mcap, list(self._batches.values()))
                mcap.finish()
                assert file is not None
                file.flush()
                if self._fsync:
                    os.fsync(file.fileno())
        finally:
            if file is not None:
                file.close()
        self._raise_timer_error()

    def __enter__(self) -> SessionWriter:
        return self.open()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        # Finish the file even when the take failed: what was recorded stays readable.
        self.close()

    # --- content ------------------------------------------------------------------------------

    def write(self, topic: str, sample: SampleValue, log_time_ns: int) -> None:
        """Append one sample.

        Parameters
        ----------
        topic : str
            ROS 2 topic name, e.g. ``"/imu/head"``; one sample class per topic.
        sample : SampleValue
            The typed sample; its class selects the message type.
        log_time_ns : int
            Host monotonic acquisition time, ns (uint64).

        Raises
        ------
        SessionFormatError
            Writer not open, invalid topic, a topic reused for another class, a log time out
            of range, or an I/O error.
        """
        mcap = self._require_open()
        entry = self._channels.get(topic)
        if entry is None:
            entry = self._register(mcap, topic, type(sample))
        channel_id, sample_type, sequence, series = entry
        if type(sample) is not sample_type:
            raise SessionFormatError(
                f"topic {topic} carries {sample_type.__name__}, got {type(sample).__name__}"
            )
        try:
            log_time = operator.index(log_time_ns)
        except TypeError:
            raise SessionFormatError(
                f"log time must be integer nanoseconds, got {log_time_ns!r}"
            ) from None
        if not 0 <= log_time < 2**64:
            raise SessionFormatError(f"log time {log_time} ns is outside uint64")
        data = message_type_for(sample_type).encode(sample)
        self._channels[topic] = (channel_id, sample_type, (sequence + 1) % 2**32, series)
        with self._lock, self._io_errors():
            # Readers return equal log times in file order: a message of another series at
            # this log time, written before this one, must reach the file first.
            tied = [b for k, b in self._batches.items() if k != series and log_time in b.times]
            self._write_batches_locked(mcap, tied)
            batch = self._batches[series]
            if batch.since is None:
                batch.since = time.monotonic()
            batch.messages.append((channel_id, log_time, sequence, data))
            batch.times.add(log_time)
            batch.size += _RECORD_OVERHEAD + len(data)
            if batch.size > self._chunk_size:
                self._write_batches_locked(mcap, [batch])
            self._flush_if_due_locked(mcap)

    def add_metadata(self, name: str, mapping: dict[str, str]) -> None:
        """Add a metadata record of string keys and values (each name once per file)."""
        mcap = self._require_open()
        if not isinstance(name, str) or not name:
            raise SessionFormatError(f"metadata name must be a non-empty str, got {name!r}")
        if name in self._metadata_names:
            raise SessionFormatError(f"metadata {name!r} was already written to {self._path}")
        for key, value in mapping.items():
            if not isinstance(key, str) or not isinstance(value, str):
                raise SessionFormatError(
                    f"metadata {name!r}: keys and values must be str, got {key!r}: {value!r}"
                    " (use add_json_metadata for other values)"
                )
        self._metadata_names.add(name)
        with self._lock, self._io_errors():
            mcap.add_metadata(name, dict(mapping))

    def add_json_metadata(self, name: str, obj: dict[str, Any]) -> None:
        """Add a metadata record whose values are JSON: each top-level value is JSON-encoded.

        Read it back with :meth:`handctl.session.reader.SessionReader.json_metadata`; nested
        values (lists, dicts, numbers, booleans, null) round-trip.
        """
        if not isinstance(obj, dict):
            raise SessionFormatError(f"metadata {name!r} must be a dict, got {type(obj).__name__}")
        encoded: dict[str, str] = {}
        for key, value in obj.items():
            if not isinstance(key, str):
                raise SessionFormatError(f"metadata {name!r}: key {key!r} is not a str")
            try:
                encoded[key] = json.dumps(value, ensure_ascii=False, allow_nan=False)
            except (TypeError, ValueError) as exc:
                raise SessionFormatError(
                    f"metadata {name!r}: value of {key!r} is not JSON: {exc}"
                ) from None
        self.add_metadata(name, encoded)

    def flush(self) -> None:
        """Close the open chunks now and hand everything to the operating system."""
        mcap = self._require_open()
        with self._lock, self._io_errors():
            self._write_batches_locked(mcap, list(self._batches.values()))
            mcap.flush_chunk()

    # --- internals ----------------------------------------------------------------------------

    def _require_open(self) -> McapFileWriter:
        self._raise_timer_error()
        if self._mcap is None:
            state = "closed" if self._closed else "not open"
            raise SessionFormatError(f"session writer for {self._path} is {state}")
        return self._mcap

    def _register(
        self, mcap: McapFileWriter, topic: str, sample_type: type
    ) -> tuple[int, type, int, int]:
        if not isinstance(topic, str) or not is_valid_topic(topic):
            raise SessionFormatError(
                f"invalid topic name {topic!r}: use '/'-separated words of letters, digits, '_'"
            )
        message_type = message_type_for(sample_type)
        with self._lock, self._io_errors():
            schema_id = self._schemas.get(message_type.name)
            if schema_id is None:
                schema_id = mcap.add_schema(message_type.name, SCHEMA_ENCODING, message_type.schema)
                self._schemas[message_type.name] = schema_id
            channel_id = mcap.add_channel(topic, MESSAGE_ENCODING, schema_id)
            series = channel_id if message_type.name in OWN_CHUNK_TYPES else _SHARED
            self._batches.setdefault(series, _Batch())
        entry = (channel_id, sample_type, 0, series)
        self._channels[topic] = entry
        return entry

    def _pending_since(self) -> float | None:
        """``time.monotonic()`` when the oldest message not yet written was added, or None."""
        return min((b.since for b in self._batches.values() if b.since is not None), default=None)

    def _write_batches_locked(self, mcap: McapFileWriter, batches: list[_Batch]) -> None:
        """Hand each batch (oldest first) to the container writer as one chunk."""
        for batch in sorted(batches, key=lambda b: b.since or 0.0):
            if not batch.messages:
                continue
            messages = batch.messages
            batch.messages, batch.size, batch.since = [], 0, None
            batch.times.clear()
            for channel_id, log_time, sequence, data in messages:
                # publish_time: the host time too; the device's clock is in the header stamp.
                mcap.add_message(channel_id, log_time, log_time, sequence, data)
            mcap.flush_chunk()

    def _flush_if_due_locked(self, mcap: McapFileWriter) -> bool:
        limit = time.monotonic() - self._flush_interval_s
        due = [b for b in self._batches.values() if b.since is not None and b.since <= limit]
        if not due:
            return False
        self._restore_if_unlinked_locked(mcap)
        self._write_batches_locked(mcap, due)
        return True

    def _restore_if_unlinked_locked(self, mcap: McapFileWriter) -> None:
        """Put the file back if someone removed it (or its folder) during the take.

        Writing to an unlinked file succeeds silently and the take vanishes when it is closed;
        instead the bytes written so far are copied to a new file at the same path (read back
        through ``/proc/self/fd``, Linux) and writing goes on there.
        """
        file = self._file
        if file is None or os.fstat(file.fileno()).st_nlink > 0:
            return
        file.flush()
        proc_path = Path(f"/proc/self/fd/{file.fileno()}")
        if not proc_path.exists():
            raise SessionFormatError(
                f"cannot write session {self._path}: the file was removed during the take"
            )
        self._path.parent.mkdir(parents=True, exist_ok=True)
        with proc_path.open("rb") as old, self._path.open("xb") as new:
            shutil.copyfileobj(old, new, 1 << 20)
        replacement = self._path.open("ab")
        mcap.replace_stream(replacement)
        file.close()
        self._file = replacement
        self.restored += 1
        if self._warn is not None:
            self._warn(f"{self._path} was removed during the take; recreated it, nothing lost")

    def _flush_loop(self) -> None:
        # Sleeps until the oldest buffered message reaches the flush interval, then writes it.
        interval = self._flush_interval_s
        wait = interval
        while not self._stop.wait(wait):
            try:
                with self._lock:
                    mcap = self._mcap
                    if mcap is None:
                        return
                    self._restore_if_unlinked_locked(mcap)
                    if self._flush_if_due_locked(mcap) and self._fsync and self._file is not None:
                        os.fsync(self._file.fileno())
                    since = self._pending_since()
                    wait = interval if since is None else since + interval - time.monotonic()
                    wait = max(wait, 0.005)
            except BaseException as exc:  # reported to the writer thread on its next call
                self._timer_error = exc
                return

    def _raise_timer_error(self) -> None:
        error, self._timer_error = self._timer_error, None
        if error is None:
            return
        if isinstance(error, OSError):
            raise SessionFormatError(
                f"cannot write session {self._path}: {error.strerror or error}"
            ) from None
        raise error

    def _io_errors(self) -> _IoErrors:
        return _IoErrors(self._path)


class _IoErrors:
    """Context manager turning ``OSError`` (disk full, device gone) into SessionFormatError."""

    __slots__ = ("_path",)

    def __init__(self, path: Path) -> None:
        self._path = path

    def __enter__(self) -> None:
        return None

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if isinstance(exc, OSError):
            kept = ""
            if self._path.is_file() and self._path.stat().st_size > 0:
                kept = (
                    f"; what was written so far is kept: `handctl recover {self._path}` "
                    "rebuilds its index"
                )
            raise SessionFormatError(
                f"cannot write session {self._path}: {exc.strerror or exc}{kept}"
            ) from None
