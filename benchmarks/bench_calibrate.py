"""Speed and accuracy of ``handctl calibrate all`` on a 60 s protocol take plus an AprilTag take.

Records (once, cached in ``--cache``) a 60 s ``protocol`` take and a 45 s ``apriltag`` take of a
held-out subject (``eval-bench`` by default, never used in training), then runs the calibration
pipeline as ``handctl calibrate all`` does and prints one JSON object: wall seconds per step and in
all (the issue's target: ≤ 10 s), the same as a fraction of the protocol take's duration (the
reference: real time), and each result's error against the simulated truth (the mountings and
lengths tracking uses, and the N-pose and filter values they were refined from).

Run: ``python benchmarks/bench_calibrate.py [--subject NAME] [--cache DIR] [--threads N]``
"""

from __future__ import annotations

import argparse
import json
import math
import tempfile
import time
from pathlib import Path

import numpy as np

TARGET_S = 10.0
PROTOCOL_S = 60.0
APRILTAG_S = 45.0


def _record(path: Path, subject: str, scenario: str, duration: float, *extra: str) -> Path:
    from handctl.cli.main import main

    if not path.exists():
        args = ["record", "--quiet", "--out", str(path), "--scenario", scenario]
        args += ["--subject", subject, "--seed", "7", "--duration", str(duration), *extra]
        if main(args) != 0:
            raise SystemExit(f"recording {path} failed")
    return path


def _deg(R: np.ndarray, R_true: np.ndarray) -> float:
    from handctl.geometry.rotations import rotation_angle

    return math.degrees(float(rotation_angle(R, R_true)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--subject", default="eval-bench")
    parser.add_argument("--cache", default=str(Path(tempfile.gettempdir()) / "handctl-bench"))
    parser.add_argument(
        "--threads", type=int, default=None, help="torch threads (default: torch's)"
    )
    args = parser.parse_args()

    import torch

    from handctl.calibration.pipeline import calibrate
    from handctl.sim.subject import Subject

    if args.threads:
        torch.set_num_threads(args.threads)
    cache = Path(args.cache)
    cache.mkdir(parents=True, exist_ok=True)
    proto = _record(cache / f"{args.subject}_protocol.mcap", args.subject, "protocol", PROTOCOL_S)
    april = _record(
        cache / f"{args.subject}_apriltag.mcap",
        args.subject,
        "apriltag",
        APRILTAG_S,
        "--set",
        "devices.depth_camera.rate_hz=10",
        "--set",
        "devices.glove.enabled=false",
    )
    root = Path(tempfile.mkdtemp(prefix="handctl-bench-subjects-"))
    t0 = time.perf_counter()
    run = calibrate("all", [proto, april], args.subject, root=root)
    total = time.perf_counter() - t0

    truth = Subject.from_name(args.subject)
    npose, cam = run.results["npose"], run.results["camera_imu"]
    seg, bones, refined = run.results["segments"], run.results["bones"], run.results["refinement"]
    seg_err = refined.lengths.as_array() - truth.segments.as_array()
    filter_err = seg.lengths.as_array() - truth.segments.as_array()
    true_mounts = {"head": truth.R_Bh_Sh, "upper_arm": truth.R_Bu_Su, "forearm": truth.R_Bf_Sf}
    bone_err = np.asarray(bones.lengths_m).ravel() - truth.hand.bone_lengths_m.ravel()
    print(
        json.dumps(
            {
                "benchmark": "calibrate_all",
                "subject": args.subject,
                "protocol_s": PROTOCOL_S,
                "apriltag_s": APRILTAG_S,
                "torch_threads": torch.get_num_threads(),
                "wall_s": {k: round(v, 3) for k, v in run.timings_s.items()},
                "total_s": round(total, 3),
                "target_s": TARGET_S,
                "fraction_of_real_time": round(total / PROTOCOL_S, 4),
                "errors": {
                    "npose_deg": {k: _deg(npose.R_B_S[k], R) for k, R in true_mounts.items()},
                    "mounting_deg": {k: _deg(refined.mounts[k], R) for k, R in true_mounts.items()},
                    "camera_imu_deg": _deg(cam.R_Sh_Sc, truth.R_Sh_Sc),
                    "segments_mm": [round(1e3 * e, 2) for e in seg_err],
                    "segments_mean_abs_mm": round(1e3 * float(np.abs(seg_err).mean()), 2),
                    "segments_filter_mm": [round(1e3 * e, 2) for e in filter_err],
                    "segment_updates": int(seg.n_updates),
                    "bones_mean_abs_mm": round(1e3 * float(np.abs(bone_err).mean()), 2),
                },
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
