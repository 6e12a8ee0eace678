"""Speed of a simulated recording of the full rig against real time; prints JSON.

Records a take of the ``protocol`` scenario (three IMUs at 100 Hz, glove at 60 Hz, depth camera
at 30 Hz, all truth) as fast as it goes, through the same :class:`Recorder` that ``handctl
record`` uses, and reports the wall time against the take's length (the reference: a live rig
records 60 s of session in 60 s). The target of issue 2 is at least 3x faster than real time on
a 2-core machine. Setting up the simulated world (subject, motion script, ICVL fingers) is
timed separately and included in the total.

With ``--emulated S`` it also records S seconds of the emulated rig (``configs/rig/emulated.toml``:
three BNO055s and the glove on pseudo-terminals through the real drivers, the simulated camera
paced in real time) and reports each stream's recorded rate against its nominal rate (the
reference; issue 7 asks for every stream within 2 %), counted over the stream's span, plus the
drivers' counters and the clock estimates.

Run: ``python benchmarks/bench_record.py [--seconds 60] [--scenario protocol] [--out DIR]
[--emulated 30] [--skip-sim]``.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=60.0, help="length of the take, s")
    parser.add_argument("--scenario", default="protocol")
    parser.add_argument("--subject", default="bench-subject")
    parser.add_argument("--out", type=Path, default=None, help="keep the take in this folder")
    parser.add_argument(
        "--emulated", type=float, default=0.0, help="also record this many s of the emulated rig"
    )
    parser.add_argument("--skip-sim", action="store_true", help="only the emulated rig")
    args = parser.parse_args()
    results = []
    if not args.skip_sim:
        results.append(bench_sim(args))
    if args.emulated > 0:
        results.append(bench_emulated(args.emulated, args.out))
    print(json.dumps(results[0] if len(results) == 1 else results, indent=2))


def bench_sim(args: argparse.Namespace) -> dict:
    """The simulated rig as fast as it goes, against real time."""

    from handctl.config.rig import load_rig
    from handctl.recording.recorder import Recorder
    from handctl.sim.world import SimWorld

    rig = load_rig(
        None,
        [
            f"recorder.duration_s={args.seconds}",
            f"sim.scenario={args.scenario!r}",
            f"sim.subject={args.subject!r}",
        ],
    )
    t0 = time.perf_counter()
    SimWorld(rig.sim, args.seconds)  # world set-up alone (the recorder builds its own)
    world_s = time.perf_counter() - t0

    with tempfile.TemporaryDirectory() as tmp:
        folder = args.out or Path(tmp)
        path = folder / f"bench_{args.scenario}.mcap"
        t0 = time.perf_counter()
        report = Recorder(rig, path, overwrite=True).run()
        wall = time.perf_counter() - t0
        size = path.stat().st_size
    result = {
        "benchmark": "simulated recording, full rig",
        "scenario": args.scenario,
        "session_s": round(report.duration_s, 3),
        "wall_s": round(wall, 3),
        "world_setup_s": round(world_s, 3),
        "realtime_factor": round(report.duration_s / wall, 3),
        "reference": "real time (a live rig records 1 s of session per second)",
        "target_realtime_factor": 3.0,
        "messages": sum(report.messages.values()),
        "file_mb": round(size / 1e6, 1),
    }
    return result


#: Nominal rates of the emulated rig's streams, Hz.
EMULATED_NOMINAL_HZ = {
    "/imu/head": 100.0,
    "/imu/upper_arm": 100.0,
    "/imu/forearm": 100.0,
    "/glove/raw": 60.0,
    "/camera/depth/image_raw": 30.0,
}


def bench_emulated(seconds: float, keep: Path | None) -> dict:
    """The emulated rig in real time: each stream's recorded rate against its nominal rate."""
    import os

    from handctl.config.rig import load_rig
    from handctl.recording.recorder import Recorder
    from handctl.session.reader import SessionReader

    rig_path = Path(__file__).resolve().parents[1] / "configs" / "rig" / "emulated.toml"
    rig = load_rig(rig_path, [f"recorder.duration_s={seconds}"])
    with tempfile.TemporaryDirectory() as tmp:
        path = (keep or Path(tmp)) / "bench_emulated.mcap"
        cpu0 = os.times()
        t0 = time.perf_counter()
        report = Recorder(rig, path, overwrite=True).run()
        wall = time.perf_counter() - t0
        cpu1 = os.times()
        streams = {}
        with SessionReader(path) as reader:
            for topic, nominal in EMULATED_NOMINAL_HZ.items():
                t = reader.log_times(topic) * 1e-9
                span = float(t[-1] - t[0]) if t.size > 1 else 0.0
                rate = (t.size - 1) / span if span > 0 else 0.0
                streams[topic] = {
                    "count": int(t.size),
                    "rate_hz": round(rate, 3),
                    "nominal_hz": nominal,
                    "ratio": round(rate / nominal, 4),
                    "within_2pct": abs(rate / nominal - 1.0) <= 0.02,
                    "max_gap_s": round(float(t[1:].__sub__(t[:-1]).max()), 4)
                    if t.size > 1
                    else None,
                }
    cpu = (cpu1.user - cpu0.user) + (cpu1.system - cpu0.system)
    return {
        "benchmark": "emulated rig, real time, through the real drivers",
        "session_s": round(report.duration_s, 3),
        "wall_s": round(wall, 3),
        "cpu_s_per_s": round(cpu / max(report.duration_s, 1e-9), 3),
        "reference": "nominal rates (BNO055 100 Hz, glove 60 Hz, camera 30 Hz)",
        "streams": streams,
        "faults": {n: d["faults"] for n, d in report.devices.items() if d["faults"]},
        "driver_stats": {n: d["stats"] for n, d in report.devices.items() if d["stats"]},
        "clock_drift_ppm": {
            n: (d.get("clock") or {}).get("drift_ppm")
            for n, d in report.devices.items()
            if d.get("clock")
        },
    }


if __name__ == "__main__":
    main()
