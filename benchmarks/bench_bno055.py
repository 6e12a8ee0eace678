"""BNO055 driver benchmark: per-sample decode cost, and the driver + emulator over a pty.

Prints JSON: ``decode_us`` (parse the reply frame, decode the 46-byte burst, run the
plausibility checks; median of 5 runs), and for 3 s of streaming at 100 Hz the achieved rate,
the CPU time per sample of both threads (driver and emulator, one process) and the latency from
request to reply (median, p99). Timings depend on the machine; nothing here is asserted.
"""

from __future__ import annotations

import json
import tempfile
import time
from pathlib import Path

import numpy as np

from handctl.devices import bno055_protocol as proto
from handctl.devices.base import DeviceContext
from handctl.devices.bno055 import Bno055Config, Bno055Device
from handctl.emulators.bno055 import Bno055Emulator, smooth_motion
from handctl.recording.clock import RecordingClock


def decode_cost_us(n: int = 20_000) -> float:
    """Median over 5 runs of the cost of turning one reply frame into a checked burst, µs."""
    frames = []
    for i in range(64):
        s = smooth_motion(0.01 * i)
        gravity = np.array([0.0, 0.0, proto.STANDARD_GRAVITY])
        data = proto.encode_burst(
            accel_m_s2=s.accel_m_s2,
            gyro_rad_s=s.gyro_rad_s,
            quaternion_wxyz=s.q_wxyz,
            linear_accel_m_s2=s.accel_m_s2 - gravity,
            gravity_m_s2=gravity,
            unit_sel=proto.UNIT_GYR_RPS,
        )
        frames.append(bytes((proto.READ_RESPONSE, len(data))) + data)
    runs = []
    for _ in range(5):
        t0 = time.perf_counter()
        for i in range(n):
            parsed = proto.parse_response(frames[i & 63], proto.BURST_LENGTH)
            proto.check_burst(proto.decode_burst(parsed.data, proto.UNIT_GYR_RPS))
        runs.append((time.perf_counter() - t0) / n * 1e6)
    return float(np.median(runs))


def stream(seconds: float = 3.0) -> dict[str, float]:
    """Driver and emulator over a pseudo-terminal for ``seconds`` at 100 Hz."""
    with tempfile.TemporaryDirectory() as tmp:
        emu = Bno055Emulator(Path(tmp) / "ttyBNO", boot_time_s=0.02)
        with emu:
            dev = Bno055Device(
                "imu", Bno055Config(port=str(emu.path)), DeviceContext(clock=RecordingClock())
            )
            dev.connect()
            try:
                dev.read()
                readings = []
                t0, c0 = time.monotonic(), time.process_time()
                while time.monotonic() - t0 < seconds:
                    readings += dev.read() or []
                wall, cpu = time.monotonic() - t0, time.process_time() - c0
            finally:
                dev.disconnect()
    latency_ms = np.array([r.log_time_ns - r.sample.stamp_ns for r in readings]) * 1e-6
    return {
        "samples": len(readings),
        "rate_hz": len(readings) / wall,
        "cpu_us_per_sample": cpu / len(readings) * 1e6,
        "latency_ms_median": float(np.median(latency_ms)),
        "latency_ms_p99": float(np.percentile(latency_ms, 99)),
    }


def main() -> None:
    """Run both measurements and print them as one JSON object."""
    print(json.dumps({"decode_us": decode_cost_us(), "stream_3s_100hz": stream()}, indent=2))


if __name__ == "__main__":
    main()
