"""The depth estimator's free-space carving on simulated takes: joint error and confidence AUROC
with and without it, take by take (issue 23).

Replays every ``--every``-th depth frame of each session given (simulated takes, which carry
truth; e.g. the held-out ``eval-*`` users of ``handctl record --sim``) through the estimator
twice, with ``free_space`` off (the network's joints as they are) and on (the shipped default,
:mod:`handctl.perception.surface`), and scores both with the ``perception`` section of
``handctl eval`` (:mod:`handctl.evaluation.perception`: mean joint error over clear frames,
AUROC of α). Prints one JSON object per session and one with the means. The carving is meant
for real frames (``bench_real_depth.py``); on simulated takes it should change little.

Run: ``python benchmarks/bench_free_space.py SESSION.mcap [SESSION.mcap ...] [--every K]
[--model PT]``
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from handctl.evaluation.perception import perception_section
from handctl.evaluation.replay import replay_perception
from handctl.perception.estimator import DepthPoseEstimator


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("sessions", nargs="+", type=Path, help="simulated takes (.mcap)")
    parser.add_argument("--every", type=int, default=2, help="replay every K-th depth frame")
    parser.add_argument("--model", type=Path, default=None, help="weights (.pt); default shipped")
    args = parser.parse_args(argv)
    estimators = {on: DepthPoseEstimator.load(args.model, free_space=on) for on in (False, True)}
    rows = []
    for session in args.sessions:
        row: dict = {"session": session.name}
        for on, estimator in estimators.items():
            result = replay_perception(session, estimator, every=args.every)
            section = perception_section(result.records)
            key = "free_space" if on else "network_alone"
            row[key] = {
                "joint_error_mm": section["joint_error_mm"]["mean"],
                "confidence_auroc": section["confidence_auroc"],
            }
        rows.append(row)
        print(json.dumps(row), flush=True)
    means = {
        key: {
            metric: float(np.mean([r[key][metric] for r in rows]))
            for metric in ("joint_error_mm", "confidence_auroc")
        }
        for key in ("network_alone", "free_space")
    }
    print(json.dumps({"sessions": len(rows), "every": args.every, "mean": means}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
