"""Live tracking on the simulated rig, paced in real time: latency and real-time margin.

Runs :class:`handctl.live.tracker.LiveTracker` headless (or with the Foxglove server, ``--server``)
on a ``free`` take of ``--duration`` seconds (20 by default), recording it at the same time, then
replays the recorded take offline through the same engine with its replay batching as the
reference. Prints one JSON object:

* ``latency``: sample -> fused output (publish time minus the log time of the newest input the
  estimate depends on), median and p99, ms; ``capture_latency`` the same from capture time;
* ``realtime_margin``: fusion wall time per second of input, live (below 1: keeps up), and the
  offline replay's for reference (``offline_per_input_s``), plus their ratio;
* ``rates_hz``: input and estimate rates; ``depth_skipped`` / ``dropped``: what live fusion had
  to leave out to stay current.

Run: ``python benchmarks/bench_live.py [--duration S] [--server] [--threads N]``
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=20.0, help="seconds of live input")
    parser.add_argument("--scenario", default="free")
    parser.add_argument("--server", action="store_true", help="publish to a Foxglove server")
    parser.add_argument("--threads", type=int, default=1, help="torch threads while tracking")
    args = parser.parse_args()

    import torch

    from handctl.config.rig import load_rig
    from handctl.evaluation.fusion import replay_fusion
    from handctl.fusion.engine import FusionParams
    from handctl.fusion.setup import build_setup
    from handctl.live.server import LiveServer
    from handctl.live.tracker import LiveTracker, TrackerOptions
    from handctl.perception.estimator import DepthPoseEstimator

    rig = load_rig(
        None, [f"recorder.duration_s={args.duration}", f"sim.scenario={args.scenario!r}"]
    )
    estimator = DepthPoseEstimator.load(None)
    with tempfile.TemporaryDirectory() as tmp:
        take = Path(tmp) / "live.mcap"
        server = LiveServer(port=0).start() if args.server else None
        try:
            report = LiveTracker(
                rig,
                None,
                out=take,
                publisher=server,
                depth_estimator=estimator,
                options=TrackerOptions(torch_threads=args.threads),
            ).run()
        finally:
            if server is not None:
                server.stop()
        previous = torch.get_num_threads()
        torch.set_num_threads(args.threads)
        try:
            setup, _ = build_setup(take, None, depth_estimator=estimator, params=FusionParams())
            offline = replay_fusion(take, setup)
        finally:
            torch.set_num_threads(previous)

    live = report.as_dict()
    offline_ratio = offline.wall_s / offline.duration_s
    print(
        json.dumps(
            {
                "benchmark": "live tracking, simulated rig paced in real time",
                "scenario": args.scenario,
                "server": bool(args.server),
                "torch_threads": args.threads,
                "duration_s": live["duration_s"],
                "latency": live["latency"],
                "capture_latency": live["capture_latency"],
                "realtime_margin": live["realtime_margin"],
                "offline_per_input_s": round(offline_ratio, 4),
                "live_over_offline": round(report.realtime_margin / offline_ratio, 3),
                "rates_hz": live["rates_hz"],
                "estimates": live["estimates"],
                "offline_estimates": {
                    k: sum(1 for e in offline.estimates if e.kind == k) for k in ("camera", "glove")
                },
                "depth_skipped": live["depth_skipped"],
                "dropped": live["dropped"],
                "max_backlog": live["max_backlog"],
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
