"""Sample factories shared by the session tests."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from handctl.session import topics
from handctl.session.samples import (
    CameraInfoSample,
    ColorImage,
    DepthImage,
    GloveSample,
    HandAnglesSample,
    HandJointsSample,
    ImuSample,
    PointSample,
    QuaternionSample,
    SampleValue,
    TextSample,
    ViewState,
)
from handctl.session.writer import SessionWriter

NS = 1_000_000_000


def unit_quaternion(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    return q / np.linalg.norm(q)


def one_of_each(
    rng: np.random.Generator, stamp_ns: int = 1_700_000_000_123_456_789
) -> list[tuple[str, SampleValue]]:
    """One sample of every class, with random but exactly representable values."""
    K = np.array([[384.5, 0.0, 320.25], [0.0, 383.75, 240.5], [0.0, 0.0, 1.0]])
    return [
        (
            topics.IMU_HEAD,
            ImuSample(stamp_ns, "Sh", unit_quaternion(rng), rng.normal(size=3), rng.normal(size=3)),
        ),
        (
            topics.GLOVE_RAW,
            GloveSample(stamp_ns, "glove", 4_000_000_000, rng.normal(size=44).astype(np.float32)),
        ),
        (
            topics.DEPTH_IMAGE,
            DepthImage(stamp_ns, "Sc", rng.integers(0, 65536, (48, 64), dtype=np.uint16)),
        ),
        (
            topics.COLOR_IMAGE,
            ColorImage(stamp_ns, "Sc", rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)),
        ),
        (
            topics.DEPTH_INFO,
            CameraInfoSample(stamp_ns, "Sc", 64, 48, K, rng.normal(size=5) * 0.01),
        ),
        (topics.TRUTH_HAND_ANGLES, HandAnglesSample(stamp_ns, "hand", rng.normal(size=21))),
        (
            topics.TRUTH_HAND_JOINTS,
            HandJointsSample(
                stamp_ns,
                "G",
                rng.normal(size=(23, 3)),
                rng.random(23) < 0.5,
                ViewState.PARTIAL,
            ),
        ),
        (topics.TRUTH_HAND_POSITION, PointSample(stamp_ns, "G", rng.normal(size=3))),
        (topics.TRUTH_IMU_HEAD, QuaternionSample(stamp_ns, "G", unit_quaternion(rng))),
        (topics.TRUTH_PHASE, TextSample(stamp_ns, "n-pose ✋")),
    ]


def imu_stream(
    rng: np.random.Generator, n: int, start_ns: int, period_ns: int, frame: str = "S"
) -> list[tuple[int, ImuSample]]:
    """(log time, sample) of an IMU at a fixed period; the device clock runs 1 ms behind."""
    out = []
    for i in range(n):
        t = start_ns + i * period_ns
        out.append(
            (
                t,
                ImuSample(
                    t - 1_000_000, frame, unit_quaternion(rng), rng.normal(size=3), [0, 0, 9.81]
                ),
            )
        )
    return out


def write_small_take(
    path: Path,
    rng: np.random.Generator,
    *,
    chunk_size: int = 2048,
    seconds: float = 2.0,
    compression: str = "zstd",
) -> dict[str, list[tuple[int, SampleValue]]]:
    """A few seconds of IMU, glove and depth written with tiny chunks (many chunks).

    Returns what was written per topic, as (log time, sample) in write order.
    """
    streams: dict[str, list[tuple[int, SampleValue]]] = {
        topics.IMU_HEAD: list(imu_stream(rng, int(100 * seconds), NS, NS // 100)),
        topics.IMU_FOREARM: list(imu_stream(rng, int(100 * seconds), NS + 3_000_000, NS // 100)),
        topics.GLOVE_RAW: [
            (
                NS + i * NS // 60,
                GloveSample(NS + i * NS // 60, "glove", i, rng.normal(size=44).astype(np.float32)),
            )
            for i in range(int(60 * seconds))
        ],
        topics.DEPTH_IMAGE: [
            (
                NS + i * NS // 30,
                DepthImage(
                    NS + i * NS // 30, "Sc", rng.integers(0, 3000, (24, 32), dtype=np.uint16)
                ),
            )
            for i in range(int(30 * seconds))
        ],
    }
    merged = sorted(
        ((t, topic, s) for topic, items in streams.items() for t, s in items),
        key=lambda x: x[0],
    )
    with SessionWriter(path, chunk_size=chunk_size, compression=compression) as writer:
        writer.add_metadata("subject", {"id": "s01", "hand": "right"})
        writer.add_json_metadata("rig", {"imus": 3, "rates": {"imu": 100, "glove": 60}})
        for t, topic, sample in merged:
            writer.write(topic, sample, t)
    return streams
