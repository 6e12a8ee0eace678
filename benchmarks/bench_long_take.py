"""A long simulated take at the real rate: memory stays flat, nothing is dropped; prints JSON.

Records ``--minutes`` (default 30) of the full simulated rig paced in real time, as a live rig
runs, through the same :class:`~handctl.recording.recorder.Recorder` that ``handctl record``
uses. A sampling thread notes the process's resident memory (``VmRSS``) every
``--every`` seconds; the figures are the memory at 10 % of the take and at its end (growth
after the start-up, which should be ~0), the peak, the readings dropped by the recorder (real-time
mode drops a batch rather than block a device) and the messages per topic against what the
nominal rates give for the take's length (the reference).

Run: ``python benchmarks/bench_long_take.py [--minutes 30] [--every 10] [--out TAKE.mcap]``
(without ``--out`` the take goes to a temporary file that is deleted afterwards; a 30-minute take
with the depth camera is about 20 GB).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import threading
import time
from pathlib import Path


def _rss_mib() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=30.0)
    parser.add_argument("--every", type=float, default=10.0, help="memory sampling period, s")
    parser.add_argument("--out", type=Path, default=None, help="keep the take here")
    parser.add_argument(
        "--no-camera", action="store_true", help="leave the depth camera out (small file)"
    )
    args = parser.parse_args()

    from handctl.config.rig import load_rig
    from handctl.recording.recorder import Recorder

    seconds = args.minutes * 60.0
    sets = [f"recorder.duration_s={seconds}", "sim.scenario='free'"]
    if args.no_camera:
        sets.append("devices.depth_camera.enabled=false")
    rig = load_rig(None, sets)

    samples: list[tuple[float, float]] = []
    stop = threading.Event()
    t0 = time.monotonic()

    def sample_memory() -> None:
        while not stop.wait(args.every):
            samples.append((time.monotonic() - t0, _rss_mib()))

    with tempfile.TemporaryDirectory() as tmp:
        path = args.out or Path(tmp) / "long_take.mcap"
        sampler = threading.Thread(target=sample_memory, daemon=True)
        sampler.start()
        report = Recorder(rig, path, realtime=True, overwrite=True).run()
        stop.set()
        sampler.join()
        size = path.stat().st_size

    rates = {
        cfg.topic if hasattr(cfg, "topic") else name: cfg.rate_hz
        for name, cfg in rig.enabled_devices().items()
        if hasattr(cfg, "rate_hz") and hasattr(cfg, "topic")
    }
    if not args.no_camera:
        rates["/camera/depth/image_raw"] = rig.devices["depth_camera"].rate_hz
    counts = {
        topic: {
            "messages": report.messages.get(topic, 0),
            "nominal": round(rate * report.duration_s),
            "ratio": round(report.messages.get(topic, 0) / (rate * report.duration_s), 4),
        }
        for topic, rate in sorted(rates.items())
        if report.messages.get(topic, 0) or topic != "/imu/board"
    }
    early = [m for t, m in samples if t >= 0.1 * seconds]
    result = {
        "benchmark": "long simulated take at the real rate",
        "session_s": round(report.duration_s, 1),
        "wall_s": round(report.wall_s, 1),
        "file_gib": round(size / 2**30, 2),
        "rss_mib": {
            "at_10_percent": round(early[0], 1) if early else None,
            "at_end": round(samples[-1][1], 1) if samples else None,
            "peak": round(max(m for _, m in samples), 1) if samples else None,
            "growth_after_10_percent": round(samples[-1][1] - early[0], 1) if early else None,
            "over_time": [
                [round(t), round(m, 1)] for t, m in samples[:: max(1, len(samples) // 30)]
            ],
        },
        "dropped": {name: d["dropped"] for name, d in report.devices.items()},
        "queue_peak": report.queue_peak,
        "queue_size": rig.recorder.queue_size,
        "faults": {name: len(d["faults"]) for name, d in report.devices.items()},
        "messages_vs_nominal": counts,
        "reference": "nominal rates × take length (a live rig drops nothing)",
    }
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
