"""Issue 22's held-out users: every summary target as a mean over new simulated users, and the
local merge on real ICVL finger motion beside the motion library's.

Each user is a whole ``handctl demo`` (:func:`handctl.pipeline.demo.run_demo`: calibration take,
AprilTag take, calibration, glove side-tuning, test take, evaluation) with the shipped models,
into ``OUT/USER``; a user whose report is there is kept, so an interrupted run goes on. After
each user the calibration and AprilTag takes and ``fused.mcap`` are removed (about 1.5 GB a
user; ``--keep-takes`` keeps them): the report, the test take, the profile and ``demo.json``
stay, which is what the figures and the merge need.

Prints one JSON object:

* ``library`` / ``icvl``: per summary target (:data:`handctl.evaluation.targets.TARGETS`) the
  mean over the users, how many users met it and whether the mean does; ``failed`` lists users
  whose demo failed, with the message;
* ``merge``: :func:`benchmarks.bench_local_fusion.demo_accuracy` on each set (the learned merge
  through its temporal stage over the better of depth and the recalibrated glove, joint MAE and
  Table 4's mean angle deviation) and ``icvl_minus_library``, which issue 22 wants within 0.05.

Run: ``python benchmarks/bench_heldout_users.py --out runs/hd [--users eval-2800..2819]
[--icvl-users eval-2850..2859 --icvl DIR] [--keep-takes]``. ``DIR`` is an ICVL folder (e.g.
``../shared/data/icvl``); without ``--icvl`` only the library users run. About 3.5 minutes a user
on 2 slow cores.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # run as a script

from benchmarks.bench_local_fusion import demo_accuracy
from handctl.errors import HandctlError
from handctl.evaluation.targets import TARGETS, summary_rows
from handctl.fitting.data import parse_users
from handctl.fusion.error_model import load_error_model
from handctl.fusion.learned_merge import load_learned_merge
from handctl.pipeline.demo import run_demo

_BIG = ("sessions/calibration.mcap", "sessions/apriltag.mcap", "report/fused.mcap")


def make_user(out: Path, user: str, fingers: str, keep_takes: bool) -> str | None:
    """The user's demo folder (kept when its run finished); the error message, or None.

    ``demo.json`` is the demo's last write: a folder without it is the remains of a run that was
    stopped (its report may be there, its side-tuned glove not yet) and is made again.
    """
    folder = out / user
    if (folder / "demo.json").is_file() and (folder / "report" / "metrics.json").is_file():
        return None
    if folder.exists():
        print(f"{user}: an unfinished run's folder, made again", file=sys.stderr, flush=True)
        shutil.rmtree(folder)
    t0 = time.perf_counter()
    try:
        run_demo(folder, subject=user, fingers=fingers)
    except HandctlError as exc:
        return str(exc)
    finally:
        if not keep_takes:
            for name in _BIG:
                (folder / name).unlink(missing_ok=True)
    print(f"{user}: {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)
    return None


def target_means(folders: list[Path]) -> dict[str, Any]:
    """Per target: mean over the folders' reports, users meeting it, whether the mean does."""
    values: dict[str, list[float]] = {}
    for folder in folders:
        metrics = json.loads((folder / "report" / "metrics.json").read_text(encoding="utf-8"))
        for row in summary_rows(metrics):
            if row.value is not None:
                values.setdefault(row.figure, []).append(float(row.value))
    out: dict[str, Any] = {}
    for t in TARGETS:
        v = np.asarray(values.get(t.figure, []))
        if not v.size:
            continue
        meets = v >= t.limit if t.at_least else v <= t.limit
        mean = float(v.mean())
        out[t.figure] = {
            "mean": mean,
            "limit": t.limit,
            "mean_meets": bool(mean >= t.limit if t.at_least else mean <= t.limit),
            "users_meeting": int(meets.sum()),
            "users": int(v.size),
        }
    return out


def run_set(out: Path, users: list[str], fingers: str, keep_takes: bool) -> dict[str, Any]:
    failed = {u: msg for u in users if (msg := make_user(out, u, fingers, keep_takes))}
    done = [out / u for u in users if (out / u / "report" / "metrics.json").is_file()]
    return {"fingers": fingers, "folders": done, "failed": failed}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True, help="folder of the users' demo folders")
    ap.add_argument("--users", default="eval-2800..2819", help="users on the motion library")
    ap.add_argument("--icvl-users", default="eval-2850..2859", help="users on ICVL motion")
    ap.add_argument("--icvl", type=Path, help="ICVL folder (real finger motion)")
    ap.add_argument("--keep-takes", action="store_true", help="keep the calibration takes")
    args = ap.parse_args()
    sets = {"library": run_set(args.out, parse_users(args.users), "library", args.keep_takes)}
    if args.icvl is not None:
        spec = f"icvl:{args.icvl.resolve()}"
        sets["icvl"] = run_set(args.out, parse_users(args.icvl_users), spec, args.keep_takes)
    learned, model = load_learned_merge(), load_error_model()
    report: dict[str, Any] = {}
    merge: dict[str, Any] = {}
    for name, s in sets.items():
        report[name] = {
            "fingers": s["fingers"],
            "failed": s["failed"],
            "targets": target_means(s["folders"]),
        }
        acc = demo_accuracy(s["folders"], learned, model, cache=True)
        merge[name] = acc["mean_over_best_single"]["merged_learned"]
    if "icvl" in merge:
        merge["icvl_minus_library"] = {
            k: merge["icvl"][k] - merge["library"][k] for k in ("joint_mae", "mean_angle_dev")
        }
    report["merge"] = merge
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
