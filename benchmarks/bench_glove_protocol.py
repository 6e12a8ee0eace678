"""Cost of decoding the glove's wire protocol, per frame and per byte; prints JSON.

Measures, on a stream of 44-channel SAMPLE frames (198 bytes each):

- ``FrameDecoder.feed`` on a clean stream fed in 64-byte (USB packet) and 4096-byte chunks;
- the same with 0.2 % of the bytes corrupted (about a third of the frames hit), per good frame;
- the whole driver path, bytes to ``Reading(GloveSample)``, through :class:`GloveDevice` over an
  in-memory transport;
- the reference: the least any decoder must do, parsing frames already known to be aligned
  (header unpack, CRC-32, channel array), so ``ratio_to_reference`` is the price of streaming
  and resynchronisation.

Run: ``python benchmarks/bench_glove_protocol.py [--frames 5000] [--repeat 3]``.
"""

from __future__ import annotations

import argparse
import binascii
import json
import struct
import time
from collections.abc import Callable
from typing import Any

import numpy as np


def _best(fn: Callable[[], Any], repeat: int) -> float:
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=5000, help="frames in the stream")
    parser.add_argument("--repeat", type=int, default=3, help="best of this many runs")
    args = parser.parse_args()

    from handctl.devices.base import DeviceContext
    from handctl.devices.glove import GloveDevice, GloveSerialConfig
    from handctl.devices.glove_protocol import FrameDecoder, encode_sample
    from handctl.recording.clock import RecordingClock

    rng = np.random.default_rng(0)
    values = rng.uniform(10, 40, (args.frames, 44)).astype(np.float32)
    frames = [encode_sample(k, 1_000_000 + k * 16_667, values[k]) for k in range(args.frames)]
    clean = b"".join(frames)
    noisy_buf = np.frombuffer(clean, np.uint8).copy()
    hit = rng.random(noisy_buf.size) < 0.002
    noisy_buf[hit] ^= (1 << rng.integers(0, 8, hit.sum())).astype(np.uint8)
    noisy = noisy_buf.tobytes()

    def decode(stream: bytes, chunk: int) -> Callable[[], int]:
        def run() -> int:
            decoder = FrameDecoder(max_payload=176)
            n = 0
            for i in range(0, len(stream), chunk):
                n += len(decoder.feed(stream[i : i + chunk]))
            return n

        return run

    header = struct.Struct("<2sBBHIQ")

    def reference() -> int:
        n = 0
        for frame in frames:
            header.unpack_from(frame)
            if binascii.crc32(frame[2:-4]) == struct.unpack_from("<I", frame, len(frame) - 4)[0]:
                np.frombuffer(frame, "<f4", 44, 18).astype(np.float32)
                n += 1
        return n

    class MemoryTransport:
        description = "memory"

        def __init__(self, data: bytes, chunk: int) -> None:
            self._chunks = [data[i : i + chunk] for i in range(0, len(data), chunk)]

        def open(self) -> None:
            return None

        def close(self) -> None:
            return None

        def write(self, data: bytes) -> None:
            return None

        def read(self, max_bytes: int, timeout_s: float) -> bytes:
            return self._chunks.pop(0) if self._chunks else b""

    class MemoryGlove(GloveDevice):
        config_class = GloveSerialConfig
        stream = b""

        def _make_transport(self) -> MemoryTransport:
            return MemoryTransport(self.stream, 4096)

    def driver() -> int:
        device = MemoryGlove("glove", GloveSerialConfig(), DeviceContext(clock=RecordingClock()))
        device.stream = clean
        device.connect()
        n = 0
        while n < args.frames:
            n += len(device.read())
        device.disconnect()
        return n

    good_noisy = decode(noisy, 4096)()
    assert decode(clean, 64)() == args.frames == reference() == driver()
    timings = {
        "clean_64B_chunks": _best(decode(clean, 64), args.repeat) / args.frames,
        "clean_4096B_chunks": _best(decode(clean, 4096), args.repeat) / args.frames,
        "corrupt_0.2pct_per_good_frame": _best(decode(noisy, 4096), args.repeat) / good_noisy,
        "driver_bytes_to_reading": _best(driver, args.repeat) / args.frames,
        "reference_aligned_parse": _best(reference, args.repeat) / args.frames,
    }
    frame_bytes = len(frames[0])
    per_frame_us = {key: round(value * 1e6, 2) for key, value in timings.items()}
    result = {
        "benchmark": "glove wire protocol decode",
        "frames": args.frames,
        "frame_bytes": frame_bytes,
        "decode_us_per_frame": per_frame_us,
        "throughput_MB_s_4096B_chunks": round(frame_bytes / timings["clean_4096B_chunks"] / 1e6, 1),
        "frames_per_s_driver": round(1.0 / timings["driver_bytes_to_reading"]),
        "ratio_to_reference": round(
            timings["clean_4096B_chunks"] / timings["reference_aligned_parse"], 2
        ),
        "cpu_fraction_at_60_hz_driver": round(60.0 * timings["driver_bytes_to_reading"], 5),
        "good_frames_in_corrupted_stream": f"{good_noisy}/{args.frames}",
        "reference": "aligned parse: header unpack + CRC-32 + channel array per known frame",
    }
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
