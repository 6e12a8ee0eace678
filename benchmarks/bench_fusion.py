"""Real-time factor of the fusion engine on a 60 s session, depth network included.

The whole replay of :func:`handctl.evaluation.fusion.replay_fusion` is timed: reading and
decoding the session's sensor streams, the depth-to-pose network on every depth frame (batched,
``--batch``), the glove model, local fusion at camera rate and the EKF at IMU rate. With batches
the engine runs both networks in a helper thread beside the filters, so ``depth_network_s``
overlaps the rest (``other_s`` is what is left of the wall time, not the filters' own cost). Writing
``fused.mcap`` is not part of it (``handctl eval`` reports it separately). Without ``--session``
a 60 s ``protocol`` take of the held-out subject ``eval-0001`` is recorded first (not timed).

By default (``--ahead``) the depth poses are computed ahead in a worker process that reads the
take itself (:class:`handctl.perception.ahead.DepthPosesAhead`, as ``handctl eval`` does on a
multi-core CPU): ``depth_network_s`` is then the engine's wait for them and ``depth_worker_s``
the worker's own network time; ``--no-ahead`` measures the one-process replay, the reference.
Starting the worker and loading its weights is not timed (``replay_call_s`` includes it), as
loading the in-process estimator is not.

Prints one JSON object: session seconds, wall seconds, ``realtime_factor`` (session s / wall s),
the time in the network (ms per frame) and in the glove model, the torch threads and device.

Run: ``python benchmarks/bench_fusion.py [--session FILE] [--subject NAME] [--device cpu|cuda]
[--batch N] [--threads N] [--duration S] [--no-ahead] [--compare]``
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path
from typing import Any


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--session", type=Path, help="session to replay (default: record one)")
    parser.add_argument("--subject", help="subject profile to use (default: the rig's defaults)")
    parser.add_argument("--device", default="cpu", help="torch device of both networks")
    parser.add_argument("--batch", type=int, default=16, help="depth frames per network call")
    parser.add_argument(
        "--threads",
        type=int,
        default=0,
        help="torch threads (0: as `handctl eval` runs it, one fewer than torch's default "
        "with batches: the engine's networks run in a helper thread beside the filters)",
    )
    parser.add_argument("--duration", type=float, default=60.0, help="recorded take, s")
    parser.add_argument(
        "--ahead",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="depth poses computed ahead in a worker process (as `handctl eval` does on a "
        "multi-core CPU)",
    )
    parser.add_argument(
        "--compare",
        action="store_true",
        help="also replay in one process (the reference) and report the speed-up and whether "
        "the estimates are the same",
    )
    parser.add_argument("--glove-model", help="glove model .pt (default: personal, else base)")
    args = parser.parse_args()

    import torch

    if args.threads > 0:
        torch.set_num_threads(args.threads)
    elif args.batch > 1 and not args.device.startswith("cuda"):
        torch.set_num_threads(max(1, torch.get_num_threads() - 1))
    from handctl.calibration.profile import CalibrationProfile
    from handctl.perception.estimator import DepthPoseEstimator

    with tempfile.TemporaryDirectory() as tmp:
        session = args.session
        if session is None:
            from handctl.cli.main import main as cli

            session = Path(tmp) / "protocol.mcap"
            rc = cli(
                [
                    "record",
                    "--quiet",
                    "--scenario",
                    "protocol",
                    "--subject",
                    "eval-0001",
                    "--seed",
                    "1",
                    "--duration",
                    str(args.duration),
                    "--out",
                    str(session),
                ]
            )
            if rc != 0:
                raise SystemExit(rc)
        profile = (
            None
            if args.subject is None
            else CalibrationProfile.for_subject(args.subject, missing_ok=True)
        )
        estimator = DepthPoseEstimator.load(None, device=args.device)
        ahead = args.ahead and args.batch > 1 and not args.device.startswith("cuda")
        result = _replay(session, profile, estimator, args, ahead=ahead)
        if args.compare and ahead:
            reference = _replay(session, profile, estimator, args, ahead=False)
            result["one_process_realtime_factor"] = reference["realtime_factor"]
            result["speedup_over_one_process"] = reference["wall_s"] / result["wall_s"]
            result["same_estimates_as_one_process"] = reference.pop("_table") == result["_table"]
        result.pop("_table")
    result["session"] = str(args.session) if args.session else "recorded eval-0001 protocol"
    result["torch_threads"] = torch.get_num_threads()
    print(json.dumps(result, indent=2))


def _replay(session: Path, profile: Any, estimator: Any, args: Any, *, ahead: bool) -> dict:
    """One timed replay, with the depth poses computed ahead or in process."""
    from handctl.evaluation.fusion import replay_fusion
    from handctl.fusion.engine import FusionParams
    from handctl.fusion.setup import build_setup
    from handctl.perception.ahead import DepthPosesAhead

    worker = DepthPosesAhead(session, estimator, batch=args.batch).start() if ahead else None
    try:
        setup, sources = build_setup(
            session,
            profile,
            depth_estimator=estimator if worker is None else worker,
            glove_model_path=args.glove_model,
            device="cuda" if args.device.startswith("cuda") else "cpu",
            params=FusionParams(depth_batch=args.batch),
        )
        t0 = time.perf_counter()
        replay = replay_fusion(session, setup)
        total = time.perf_counter() - t0
    finally:
        if worker is not None:
            worker.close()
    frames = replay.counts["camera"]
    return {
        "benchmark": "fusion_engine_replay",
        "duration_s": replay.duration_s,
        "wall_s": replay.wall_s,
        "replay_call_s": total,
        "realtime_factor": replay.duration_s / replay.wall_s,
        "depth_network_s": replay.depth_s,
        "depth_in_worker": worker is not None,
        "depth_worker_s": replay.depth_worker_s,
        "depth_fallback_batches": None if worker is None else worker.fallback_batches,
        "depth_ms_per_frame": 1000.0 * replay.depth_s / max(frames, 1),
        "glove_model_s": replay.glove_s,
        "other_s": replay.wall_s - replay.depth_s - replay.glove_s,
        "samples": replay.counts,
        "estimates": len(replay.estimates),
        "depth_batch": args.batch,
        "device": args.device,
        "calibration_source": sources.as_dict(),
        "_table": [(e.t_ns, e.angles.tobytes(), e.p_Sc.tobytes()) for e in replay.estimates],
    }


if __name__ == "__main__":
    main()
