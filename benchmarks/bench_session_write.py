"""Speed of writing (and reading back) a 60 s full-rig session; prints JSON.

Load (the simulated rig's rates): 3 IMUs × 100 Hz, glove 60 Hz, depth 640×480 uint16 at 30 Hz with
its camera info, and about 10 k truth messages (hand angles 60 Hz, joints and position 30 Hz, three
true IMU orientations at ~16.7 Hz, a few phase texts). Depth frames look like a real sensor's: a
slanted wall with depth-dependent noise, 5 % holes and a nearer hand-sized blob, so zstd sees
realistic entropy. Samples are built before timing; the timed part is what the recorder's writer
thread does: encode, compress, write.

Reference, same process and load: ``mcap.writer.Writer`` (zstd at its fixed level 3) fed with the
same CDR bytes, i.e. what the file would cost through the ``mcap`` library's own writer. The
``mcap_ros2`` encoder is timed on IMU messages only (it encodes ``uint8[]`` byte by byte, far
too slow for images).

Run: ``python benchmarks/bench_session_write.py [--seconds 60] [--repeats 2] [--out DIR]``.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from handctl.session import topics
from handctl.session.messages import SCHEMA_ENCODING, encode, message_type_for
from handctl.session.reader import SessionReader
from handctl.session.recover import recover
from handctl.session.samples import (
    CameraInfoSample,
    DepthImage,
    GloveSample,
    HandAnglesSample,
    HandJointsSample,
    ImuSample,
    PointSample,
    QuaternionSample,
    SampleValue,
    TextSample,
)
from handctl.session.writer import SessionWriter

NS = 1_000_000_000


def depth_frames(rng: np.random.Generator, n: int) -> list[np.ndarray]:
    """Synthetic 480×640 depth frames in mm (a noisy wall, holes and a hand-sized blob)."""
    yy, xx = np.mgrid[0:480, 0:640].astype(np.float64)
    wall = 1.6 + 0.002 * xx + 0.001 * yy  # m
    frames = []
    for i in range(n):
        z = wall.copy()
        cx, cy = 320 + 80 * np.sin(i), 240 + 40 * np.cos(i)
        blob = (xx - cx) ** 2 / 90**2 + (yy - cy) ** 2 / 110**2 < 1.0
        z[blob] = 0.45 + 0.02 * np.sin(xx[blob] / 15.0)
        z += rng.normal(0.0, 1.0, z.shape) * 0.0015 * z**2  # RealSense-like: σ grows with z²
        mm = np.round(z * 1000.0).astype(np.uint16)
        mm[rng.random(mm.shape) < 0.05] = 0
        frames.append(mm)
    return frames


def build_load(seconds: float, seed: int = 0) -> list[tuple[str, SampleValue, int]]:
    """(topic, sample, log_time_ns) of a full-rig take, sorted by log time."""
    rng = np.random.default_rng(seed)
    out: list[tuple[str, SampleValue, int]] = []

    def times(rate_hz: float, jitter_ns: int = 200_000) -> np.ndarray:
        n = int(seconds * rate_hz)
        base = (np.arange(n) * (NS / rate_hz)).astype(np.int64) + NS
        return base + rng.integers(0, jitter_ns, n)

    for topic in (topics.IMU_HEAD, topics.IMU_UPPER_ARM, topics.IMU_FOREARM):
        for t in times(100):
            q = rng.normal(size=4)
            q /= np.linalg.norm(q)
            out.append(
                (topic, ImuSample(int(t) - 3000, "S", q, rng.normal(size=3), rng.normal(size=3)), t)
            )
    for i, t in enumerate(times(60)):
        channels = rng.normal(size=44).astype(np.float32)
        out.append((topics.GLOVE_RAW, GloveSample(int(t), "glove", i, channels), t))
    frames = depth_frames(rng, 16)
    K = np.array([[384.0, 0, 320], [0, 384.0, 240], [0, 0, 1]])
    for i, t in enumerate(times(30)):
        out.append((topics.DEPTH_IMAGE, DepthImage(int(t), "Sc", frames[i % len(frames)]), t))
        out.append((topics.DEPTH_INFO, CameraInfoSample(int(t), "Sc", 640, 480, K, np.zeros(5)), t))
    for t in times(60):
        out.append(
            (topics.TRUTH_HAND_ANGLES, HandAnglesSample(int(t), "hand", rng.normal(size=21)), t)
        )
    for t in times(30):
        positions = rng.normal(size=(23, 3))
        visible = rng.random(23) < 0.7
        out.append(
            (topics.TRUTH_HAND_JOINTS, HandJointsSample(int(t), "G", positions, visible, 3), t)
        )
        out.append((topics.TRUTH_HAND_POSITION, PointSample(int(t), "G", rng.normal(size=3)), t))
    for topic in (topics.TRUTH_IMU_HEAD, topics.TRUTH_IMU_UPPER_ARM, topics.TRUTH_IMU_FOREARM):
        for t in times(1000 / 60):
            q = rng.normal(size=4)
            out.append((topic, QuaternionSample(int(t), "G", q / np.linalg.norm(q)), t))
    for k in range(int(seconds // 6)):
        t = NS + k * 6 * NS
        out.append((topics.TRUTH_PHASE, TextSample(t, f"phase-{k}"), t))
    out.sort(key=lambda item: item[2])
    return out


def time_handctl(load: list[tuple[str, SampleValue, int]], path: Path, level: int) -> float:
    start = time.perf_counter()
    with SessionWriter(path, zstd_level=level, overwrite=True) as writer:
        writer.add_json_metadata("bench", {"seconds": load[-1][2] / NS})
        for topic, sample, log_time in load:
            writer.write(topic, sample, log_time)
    return time.perf_counter() - start


def time_mcap_reference(load: list[tuple[str, SampleValue, int]], path: Path) -> float:
    from mcap.writer import CompressionType, Writer

    start = time.perf_counter()
    with open(path, "wb") as stream:
        writer = Writer(stream, chunk_size=256 * 1024, compression=CompressionType.ZSTD)
        writer.start(profile="ros2", library="bench")
        schemas: dict[str, int] = {}
        channels: dict[str, int] = {}
        for topic, sample, log_time in load:
            message_type, data = encode(sample)
            if topic not in channels:
                if message_type.name not in schemas:
                    schemas[message_type.name] = writer.register_schema(
                        message_type.name, SCHEMA_ENCODING, message_type.schema
                    )
                channels[topic] = writer.register_channel(topic, "cdr", schemas[message_type.name])
            writer.add_message(channels[topic], log_time, bytes(data), log_time)
        writer.finish()
    return time.perf_counter() - start


def time_encoders(load: list[tuple[str, SampleValue, int]]) -> dict[str, float]:
    from types import SimpleNamespace

    from mcap_ros2._dynamic import serialize_dynamic

    imus = [s for _, s, _ in load if isinstance(s, ImuSample)]
    message_type = message_type_for(ImuSample)
    start = time.perf_counter()
    for s in imus:
        message_type.encode(s)
    ours = (time.perf_counter() - start) / len(imus)

    ros2_encode = serialize_dynamic(message_type.name, message_type.schema.decode())[
        message_type.name
    ]
    zero9 = [0.0] * 9
    start = time.perf_counter()
    for s in imus:
        q, g, a = s.q_G_S, s.gyro_S, s.accel_S
        ros2_encode(
            SimpleNamespace(
                header=SimpleNamespace(
                    stamp=SimpleNamespace(sec=s.stamp_ns // NS, nanosec=s.stamp_ns % NS),
                    frame_id=s.frame_id,
                ),
                orientation=SimpleNamespace(x=q[1], y=q[2], z=q[3], w=q[0]),
                orientation_covariance=zero9,
                angular_velocity=SimpleNamespace(x=g[0], y=g[1], z=g[2]),
                angular_velocity_covariance=zero9,
                linear_acceleration=SimpleNamespace(x=a[0], y=a[1], z=a[2]),
                linear_acceleration_covariance=zero9,
            )
        )
    theirs = (time.perf_counter() - start) / len(imus)
    return {"imu_encode_us": ours * 1e6, "mcap_ros2_imu_encode_us": theirs * 1e6}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--repeats", type=int, default=2, help="best of N interleaved runs")
    parser.add_argument("--out", type=Path, default=None, help="folder for the files (temp)")
    args = parser.parse_args()

    build_start = time.perf_counter()
    load = build_load(args.seconds)
    build_s = time.perf_counter() - build_start
    raw_bytes = sum(s.depth_mm.nbytes if isinstance(s, DepthImage) else 0 for _, s, _ in load)

    with tempfile.TemporaryDirectory() as tmp:
        folder = args.out or Path(tmp)
        folder.mkdir(parents=True, exist_ok=True)
        ours_path = folder / "bench_handctl.mcap"
        level3_path = folder / "bench_handctl_l3.mcap"
        runs: dict[str, list[float]] = {"ours": [], "level3": [], "reference": []}
        # Interleaved repeats, best of each: page-cache writeback of earlier files otherwise
        # penalises whichever run comes later.
        for _ in range(args.repeats):
            runs["ours"].append(time_handctl(load, ours_path, level=1))
            runs["level3"].append(time_handctl(load, level3_path, level=3))
            runs["reference"].append(time_mcap_reference(load, folder / "bench_mcap_writer.mcap"))
        write_s, level3_s, reference_s = (min(runs[k]) for k in ("ours", "level3", "reference"))
        ours_size = ours_path.stat().st_size
        level3_size = level3_path.stat().st_size

        read_start = time.perf_counter()
        with SessionReader(ours_path) as reader:
            read_count = sum(1 for _ in reader.samples())
        read_s = time.perf_counter() - read_start

        truncated = folder / "bench_truncated.mcap"
        with open(ours_path, "rb") as src, open(truncated, "wb") as dst:
            dst.write(src.read(int(ours_size * 0.7)))
        recover_start = time.perf_counter()
        report = recover(truncated, folder / "bench_recovered.mcap", overwrite=True)
        recover_s = time.perf_counter() - recover_start

    counts: dict[str, int] = {}
    for topic, _, _ in load:
        counts[topic] = counts.get(topic, 0) + 1
    result = {
        "benchmark": "session_write",
        "seconds_of_data": args.seconds,
        "messages": len(load),
        "messages_per_topic": counts,
        "depth_raw_mb": raw_bytes / 1e6,
        "build_samples_s": build_s,
        "write_s": write_s,
        "write_runs_s": runs["ours"],
        "write_mb_per_s_raw_depth": raw_bytes / 1e6 / write_s,
        "file_mb": ours_size / 1e6,
        "write_zstd3_s": level3_s,
        "file_zstd3_mb": level3_size / 1e6,
        "mcap_writer_reference_s": reference_s,
        "speedup_vs_mcap_writer": reference_s / write_s,
        "read_all_s": read_s,
        "read_count": read_count,
        "recover_70pct_s": recover_s,
        "recover_kept_messages": report.message_count,
        **time_encoders(load),
        "cpu_count": os.cpu_count(),
    }
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
