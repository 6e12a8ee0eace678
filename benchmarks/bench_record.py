"""Speed of a simulated recording of the full rig against real time; prints JSON.

Records a take of the ``protocol`` scenario (three IMUs at 100 Hz, glove at 60 Hz, depth camera
at 30 Hz, all truth) as fast as it goes, through the same :class:`Recorder` that ``handctl
record`` uses, and reports the wall time against the take's length (the reference: a live rig
records 60 s of session in 60 s). The target of issue 2 is at least 3x faster than real time on
a 2-core machine. Setting up the simulated world (subject, motion script, ICVL fingers) is
timed separately and included in the total.

Run: ``python benchmarks/bench_record.py [--seconds 60] [--scenario protocol] [--out DIR]``.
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
    args = parser.parse_args()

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
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
