"""Generators of hostile and damaged session files, one function per *class* of bad input.

Each takes a random generator and writes a file that differs from a valid take in one way the
class describes (where, and by how much, is drawn), so the tests and
``benchmarks/bench_hostile.py`` check the class, not one crafted file:

- ``bomb``: a chunk whose compressed frame inflates to far more than its record states (the
  zstd frame states its own size; lz4 too);
- ``restated``: a chunk or message index stating a huge size (2^30 to 2^44 bytes), with the
  summary CRC made to match, so only the size checks can catch it;
- ``flipped_plain``: one flipped byte inside an uncompressed chunk (only its CRC tells);
- ``length_past_end``: a record whose length points past the end of a truncated file;
- ``flipped``: one flipped bit anywhere in the middle of a take.
"""

from __future__ import annotations

import os
import struct
import subprocess
import sys
import time
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from handctl.session import mcapfile, topics
from handctl.session.reader import SessionReader
from handctl.session.records import iter_records

from helpers.session_factories import write_small_take

_FOOTER = struct.Struct("<BQQQI")
_MAGIC = 8


def write_take(path: Path, rng: np.random.Generator, compression: str = "zstd") -> Path:
    """A valid two-second take with many small chunks."""
    write_small_take(path, rng, chunk_size=2048, seconds=2.0, compression=compression)
    return path


def _chunks(path: Path) -> list:
    """The chunk indexes of the chunks holding a depth frame (what every probe reads)."""
    with SessionReader(path) as reader:
        depth = {c.id for c in reader._channels_by_topic()[topics.DEPTH_IMAGE]}
        reader._message_indexes()
        return [
            c
            for c, index in zip(reader._chunks, reader._chunk_messages, strict=True)
            if depth & index.times.keys()
        ]


def _fix_summary_crc(buf: bytearray) -> None:
    footer_at = len(buf) - _MAGIC - _FOOTER.size
    _, _, summary_start, _, _ = _FOOTER.unpack_from(buf, footer_at)
    crc = zlib.crc32(bytes(buf[summary_start : len(buf) - _MAGIC - 4]))
    struct.pack_into("<I", buf, len(buf) - _MAGIC - 4, crc)


def _chunk_index_fields(buf: bytearray, chunk_start: int) -> dict[str, int]:
    """Offsets in ``buf`` of the size fields of the Chunk Index record of the chunk at
    ``chunk_start``."""
    footer_at = len(buf) - _MAGIC - _FOOTER.size
    _, _, summary_start, _, _ = _FOOTER.unpack_from(buf, footer_at)
    for opcode, body, _ in iter_records(bytes(buf), summary_start, footer_at):
        if opcode != 0x08 or struct.unpack_from("<Q", buf, body + 16)[0] != chunk_start:
            continue
        (map_len,) = struct.unpack_from("<I", buf, body + 32)
        mil = body + 36 + map_len
        (clen,) = struct.unpack_from("<I", buf, mil + 8)
        csize = mil + 12 + clen
        return {
            "message_index_length": mil,
            "compressed_size": csize,
            "uncompressed_size": csize + 8,
        }
    raise AssertionError("no chunk index for that chunk")


def bomb(path: Path, rng: np.random.Generator, compression: str = "zstd") -> Path:
    """A take in which one chunk with a depth frame inflates to 1 GiB (its record states the
    true size of its records)."""
    inflate = 1 << 30
    if compression == "zstd":
        import zstandard

        cobj = zstandard.ZstdCompressor(level=1, write_checksum=True).compressobj(size=inflate)
    else:
        import lz4.frame

        lz = lz4.frame.LZ4FrameCompressor()
        header = lz.begin(source_size=inflate)
    block = bytes(1 << 20)
    parts = [] if compression == "zstd" else [header]
    for _ in range(inflate // len(block)):
        parts.append(cobj.compress(block) if compression == "zstd" else lz.compress(block))
    parts.append(cobj.flush() if compression == "zstd" else lz.flush())
    frame = b"".join(parts)
    target = int(rng.integers(1, 8))
    original = mcapfile.McapFileWriter.flush_chunk
    count = {"n": 0}

    def flush(self: mcapfile.McapFileWriter) -> None:
        depth = {c.id for c in self._channels if c.topic == topics.DEPTH_IMAGE}
        if depth & self._chunk_index.keys():
            count["n"] += 1
            real = self._compress
            if count["n"] == target:
                self._compress = lambda raw: frame
            try:
                original(self)
            finally:
                self._compress = real
        else:
            original(self)

    mcapfile.McapFileWriter.flush_chunk = flush  # type: ignore[method-assign]
    try:
        write_take(path, rng, compression)
    finally:
        mcapfile.McapFileWriter.flush_chunk = original  # type: ignore[method-assign]
    return path


def restated(path: Path, rng: np.random.Generator, field: str) -> Path:
    """One chunk (or its message index) states ``field`` as 2^30..2^44 bytes, in its chunk index
    and (for the chunk's own sizes) in the chunk record too; the summary CRC is recomputed."""
    write_take(path, rng)
    chunks = _chunks(path)
    chunk = chunks[int(rng.integers(len(chunks)))]
    value = 1 << int(rng.integers(30, 45))
    buf = bytearray(path.read_bytes())
    struct.pack_into("<Q", buf, _chunk_index_fields(buf, chunk.chunk_start_offset)[field], value)
    if field == "uncompressed_size":
        struct.pack_into("<Q", buf, chunk.chunk_start_offset + 9 + 16, value)
    _fix_summary_crc(buf)
    path.write_bytes(bytes(buf))
    return path


def flipped_plain(path: Path, rng: np.random.Generator) -> Path:
    """One flipped byte inside the records of an uncompressed chunk (the CRC alone tells)."""
    write_take(path, rng, compression="none")
    chunks = _chunks(path)
    chunk = chunks[int(rng.integers(len(chunks)))]
    start = chunk.chunk_start_offset + chunk.chunk_length - chunk.compressed_size
    buf = bytearray(path.read_bytes())
    buf[start + int(rng.integers(chunk.compressed_size))] ^= 1 << int(rng.integers(8))
    path.write_bytes(bytes(buf))
    return path


def length_past_end(path: Path, rng: np.random.Generator) -> Path:
    """A truncated take whose chunk record states a length past the end of the file."""
    write_take(path, rng)
    chunks = _chunks(path)
    chunk = chunks[int(rng.integers(len(chunks) // 2, len(chunks)))]
    buf = bytearray(path.read_bytes()[: chunk.chunk_start_offset + chunk.chunk_length])
    struct.pack_into("<Q", buf, chunk.chunk_start_offset + 1, len(buf) * int(rng.integers(2, 1000)))
    path.write_bytes(bytes(buf))
    return path


def flipped(path: Path, rng: np.random.Generator, source: Path) -> Path:
    """``source`` with one bit flipped between a quarter and three quarters of its length."""
    buf = bytearray(source.read_bytes())
    buf[int(rng.integers(len(buf) // 4, 3 * len(buf) // 4))] ^= 1 << int(rng.integers(8))
    path.write_bytes(bytes(buf))
    return path


#: Damaged-session classes by name: each writes its file from a generator.
SESSION_CLASSES: dict[str, Callable[[Path, np.random.Generator], Path]] = {
    "zstd bomb": lambda p, r: bomb(p, r, "zstd"),
    "lz4 bomb": lambda p, r: bomb(p, r, "lz4"),
    "huge uncompressed size": lambda p, r: restated(p, r, "uncompressed_size"),
    "huge compressed size": lambda p, r: restated(p, r, "compressed_size"),
    "huge message index": lambda p, r: restated(p, r, "message_index_length"),
    "flipped byte, uncompressed chunk": flipped_plain,
    "record length past the end": length_past_end,
}


#: Address-space cap of a probed command: a bomb that gets through fails the probe with a
#: MemoryError instead of taking the machine's memory.
MEMORY_CAP_BYTES = 3 << 30
REPO = Path(__file__).resolve().parents[2]


@dataclass(frozen=True)
class Outcome:
    """How a probed ``handctl`` command ended."""

    rc: int
    stderr: str
    stdout: str
    peak_rss_mb: float
    wall_s: float
    timed_out: bool

    @property
    def stderr_lines(self) -> int:
        return len([line for line in self.stderr.splitlines() if line.strip()])

    @property
    def traceback(self) -> bool:
        return "Traceback" in self.stderr


# The peak is the process's own high-water mark (VmHWM, kB): ru_maxrss also counts the memory
# of the parent it was forked from (Linux carries it over exec), so a child of a large test
# process would report the parent's size.
_WRAPPER = """
import atexit, resource, sys
cap = int(sys.argv[2])
resource.setrlimit(resource.RLIMIT_AS, (cap, cap))
def _peak_kb():
    try:
        with open("/proc/self/status") as f:
            return next(l.split()[1] for l in f if l.startswith("VmHWM:"))
    except (OSError, StopIteration):
        return str(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)
atexit.register(lambda: open(sys.argv[1], "w").write(_peak_kb()))
from handctl.cli.main import main
sys.exit(main(sys.argv[3:]))
"""


def run_capped(
    args: list[str],
    *,
    timeout_s: float = 180.0,
    cwd: Path | None = None,
    env: tuple[tuple[str, str], ...] = (),
) -> Outcome:
    """``handctl ARGS`` in a subprocess under :data:`MEMORY_CAP_BYTES` of address space; the
    child reports its own peak resident memory."""
    import tempfile

    env_vars = {
        **os.environ,
        **dict(env),
        "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]),
        "OMP_NUM_THREADS": "1",
        "OPENBLAS_NUM_THREADS": "1",
        "COLUMNS": "200",
    }
    with tempfile.TemporaryDirectory() as tmp:
        rss_file = Path(tmp) / "rss"
        t0 = time.monotonic()
        child = subprocess.Popen(
            [sys.executable, "-c", _WRAPPER, str(rss_file), str(MEMORY_CAP_BYTES), *args],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            env=env_vars,
            cwd=cwd,
        )
        timed_out = False
        try:
            out, err = child.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            child.kill()
            out, err = child.communicate()
            timed_out = True
        wall = time.monotonic() - t0
        peak = float(rss_file.read_text()) / 1024 if rss_file.exists() else float("nan")
    return Outcome(
        child.returncode,
        err.decode(errors="replace"),
        out.decode(errors="replace"),
        peak,
        wall,
        timed_out,
    )


# --- inputs for the other commands -------------------------------------------------------------


def nested_json(depth: int) -> str:
    """A JSON document nested ``depth`` arrays deep (far past any recursion limit)."""
    return "[" * depth + "]" * depth


def rewrite(src: Path, dst: Path, change: Callable[[str, object], object | None]) -> Path:
    """``src`` written again sample by sample through ``change(topic, value)`` (None drops a
    sample), with its metadata records."""
    from handctl.session.writer import SessionWriter

    with SessionReader(src) as reader, SessionWriter(dst, overwrite=True) as writer:
        for name, record in reader.metadata().items():
            writer.add_metadata(name, record)
        for sample in reader.samples():
            value = change(sample.topic, sample.value)
            if value is not None:
                writer.write(sample.topic, value, sample.log_time_ns)
    return dst


def with_depth_shape(src: Path, dst: Path, shape: tuple[int, int]) -> Path:
    """``src`` with every depth image replaced by one of ``shape`` (0×0, 1×307200, ...)."""
    from handctl.session.samples import DepthImage

    def change(topic: str, value: object) -> object:
        if isinstance(value, DepthImage):
            return DepthImage(value.stamp_ns, value.frame_id, np.zeros(shape, np.uint16))
        return value

    return rewrite(src, dst, change)


def with_foreign_depth_schema(src: Path, dst: Path) -> Path:
    """``src`` with IMU samples on the depth topic instead of images (a schema mismatch)."""
    from handctl.session.samples import DepthImage, ImuSample

    def change(topic: str, value: object) -> object:
        if isinstance(value, DepthImage):
            q = np.array([1.0, 0.0, 0.0, 0.0])
            return ImuSample(value.stamp_ns, value.frame_id, q, np.zeros(3), np.zeros(3))
        return value

    return rewrite(src, dst, change)


def with_nan_glove(src: Path, dst: Path) -> Path:
    """``src`` with every glove channel NaN."""
    import dataclasses

    from handctl.session.samples import GloveSample

    def change(topic: str, value: object) -> object:
        if isinstance(value, GloveSample):
            return dataclasses.replace(value, channels=np.full_like(value.channels, np.nan))
        return value

    return rewrite(src, dst, change)


def with_nested_trunk(src: Path, dst: Path) -> Path:
    """``src`` whose ``trunk`` metadata value is JSON nested 100 000 deep."""
    from handctl.session.writer import SessionWriter

    with SessionReader(src) as reader, SessionWriter(dst, overwrite=True) as writer:
        for name, record in reader.metadata().items():
            if name == "trunk":
                record = {"q_G_Bt": nested_json(100_000)}
            writer.add_metadata(name, record)
        for sample in reader.samples():
            writer.write(sample.topic, sample.value, sample.log_time_ns)
    return dst


def nan_profile(root: Path, subject: str = "nanprobe") -> str:
    """A calibration profile under ``root`` whose N-pose mounting quaternion holds a NaN."""
    imus = "".join(
        f"""
[npose.imus.{loc}]
frames = "q_B{loc[0]}_S{loc[0]}"
q = [{"nan" if loc == "head" else "1.0"}, 0.0, 0.0, 0.0]
std_deg = 3.7
n_samples = 1000
spread_deg = 0.9
"""
        for loc in ("head", "upper_arm", "forearm")
    )
    text = f"""[profile]
subject = "{subject}"
format = 1

[npose]

[npose.imus]
{imus}
[npose.window]
start_ns = 0
end_ns = 10000000000
duration_s = 10.0
gyro_rms_rad_s = 0.04
"""
    (root / subject).mkdir(parents=True, exist_ok=True)
    (root / subject / "calibration.toml").write_text(text)
    return subject


def weights_with_shipped_sidecar(path: Path, payload: bytes) -> Path:
    """``payload`` as a depth-pose weights file, beside a copy of the shipped sidecar."""
    from handctl.perception.estimator import DEFAULT_WEIGHTS

    path.write_bytes(payload)
    path.with_suffix(".json").write_bytes(DEFAULT_WEIGHTS.with_suffix(".json").read_bytes())
    return path


class _Gadget:
    """Pickled in a 'model' file: loading it unsafely would construct this object."""

    def __reduce__(self) -> tuple:
        return (print, ("pickle executed",))


def pickle_payload() -> bytes:
    import pickle

    return pickle.dumps({"state": _Gadget()})


@dataclass(frozen=True)
class Probe:
    """One class of bad command-line input: ``build(workdir, take)`` makes its files and
    returns the ``handctl`` arguments; ``heavy`` ones load the networks (eval)."""

    name: str
    build: Callable[[Path, Path], list[str]]
    heavy: bool = False
    env: tuple[tuple[str, str], ...] = ()


def _eval(take: Path, work: Path, *extra: str) -> list[str]:
    return ["eval", str(take), "--out", str(work / "report"), "-q", "--frames", "2", *extra]


CLI_PROBES: tuple[Probe, ...] = (
    Probe("record --set sim.seed=-1", lambda w, t: ["record", "--set", "sim.seed=-1"]),
    Probe("record --seed 2**70", lambda w, t: ["record", "--seed", str(2**70)]),
    Probe("record --duration 1e12", lambda w, t: ["record", "--duration", "1e12"]),
    Probe("record --duration 5e5 (disk)", lambda w, t: ["record", "--duration", "5e5"]),
    Probe(
        "inspect --snapshots, 0x0 depth",
        lambda w, t: [
            "inspect",
            str(with_depth_shape(t, w / "a.mcap", (0, 0))),
            "--snapshots",
            str(w),
        ],
    ),
    Probe(
        "inspect --snapshots, 1x307200 depth",
        lambda w, t: [
            "inspect",
            str(with_depth_shape(t, w / "b.mcap", (1, 307200))),
            "--snapshots",
            str(w),
        ],
    ),
    Probe(
        "inspect --snapshots, foreign depth schema",
        lambda w, t: [
            "inspect",
            str(with_foreign_depth_schema(t, w / "c.mcap")),
            "--snapshots",
            str(w),
        ],
    ),
    Probe(
        "calibrate npose, nested trunk JSON",
        lambda w, t: [
            "calibrate",
            "npose",
            str(with_nested_trunk(t, w / "d.mcap")),
            "--subject",
            "x",
        ],
    ),
    Probe(
        "eval --model pickle",
        lambda w, t: _eval(
            t, w, "--model", str(weights_with_shipped_sidecar(w / "p.pt", pickle_payload()))
        ),
        heavy=True,
    ),
    Probe(
        "eval --model random bytes",
        lambda w, t: _eval(
            t, w, "--model", str(weights_with_shipped_sidecar(w / "r.pt", os.urandom(4096)))
        ),
        heavy=True,
    ),
    Probe(
        "eval --merge nested JSON",
        lambda w, t: _eval(t, w, "--merge", str(_write(w / "m.json", nested_json(100_000)))),
    ),
    Probe(
        "eval --glove-model without fusion",
        lambda w, t: _eval(t, w, "--sections", "perception", "--glove-model", str(w / "g.pt")),
        heavy=True,
    ),
    Probe(
        "eval --no-fused --merge alpha, no fusion",
        lambda w, t: _eval(t, w, "--no-fused", "--merge", "alpha"),
        heavy=True,
    ),
    Probe(
        "eval, glove sidecar not UTF-8",
        lambda w, t: [
            "eval",
            str(t),
            "--out",
            str(w / "report"),
            "-q",
            "--sections",
            "fusion",
            "--glove-model",
            str(_glove_model_with_bad_sidecar(w)),
        ],
        heavy=True,
    ),
    Probe(
        "eval, profile with NaN quaternion",
        lambda w, t: _eval(t, w, "--subject", nan_profile(w / "subjects")),
        heavy=True,
        env=(("HANDCTL_SUBJECTS_DIR", "subjects"),),
    ),
    Probe(
        "eval, NaN glove readings",
        lambda w, t: _eval(t and with_nan_glove(t, w / "n.mcap"), w, "--sections", "glove"),
        heavy=True,
    ),
)


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def _glove_model_with_bad_sidecar(work: Path) -> Path:
    model = work / "glove.pt"
    model.write_bytes(b"not used")
    model.with_suffix(".json").write_bytes(b"\xff\xfe{\x00bad")
    return model
