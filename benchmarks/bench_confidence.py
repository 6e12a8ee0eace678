"""Speed of the heatmap confidence (handctl.perception.confidence) for one frame of 23 heatmaps.

Each frame holds 23 heatmaps of the network's size: a mix of sharp peaks with low noise (most
joints of a clear view), wider peaks, two or three competing blobs, and diffuse noise (occluded
joints). The whole confidence (filter, DBSCAN, covariance, local maxima, κ, α) is timed with our
grid DBSCAN and with scikit-learn's DBSCAN (``method="sklearn"``) in the same process, on one
core (BLAS and OpenMP pools limited to one thread), and the two must give identical α.

Prints one JSON object per heatmap size: ms per frame (median) for both paths, the speed-up, the
share of the 10 ms per-frame budget (network + confidence) the confidence takes, the same for the
DBSCAN step alone (on the confidence's own point masks, 23 per frame), and the α distribution.

Run: ``python benchmarks/bench_confidence.py [--frames N] [--sizes 32 48 64]``
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable

import numpy as np

from handctl.perception.confidence import ConfidenceParams, joint_confidences
from handctl.perception.dbscan import dbscan_mask

FRAME_BUDGET_MS = 10.0
N_JOINTS = 23


def _blob(n: int, rng: np.random.Generator, sigma: float, amp: float = 1.0) -> np.ndarray:
    yy, xx = np.mgrid[:n, :n].astype(np.float64)
    r, c = rng.uniform(0.1 * n, 0.9 * n, 2)
    return amp * np.exp(-((yy - r) ** 2 + (xx - c) ** 2) / (2.0 * sigma**2))


def frame(n: int, rng: np.random.Generator) -> np.ndarray:
    """23 heatmaps (n, n): 12 sharp, 4 wide, 4 with competing blobs, 3 diffuse; float32."""
    maps = []
    for j in range(N_JOINTS):
        if j < 12:
            h = _blob(n, rng, rng.uniform(0.02, 0.05) * n)
        elif j < 16:
            h = _blob(n, rng, rng.uniform(0.08, 0.18) * n)
        elif j < 20:
            h = _blob(n, rng, 0.04 * n)
            for _ in range(int(rng.integers(1, 3))):
                h += _blob(n, rng, rng.uniform(0.03, 0.12) * n, rng.uniform(0.3, 1.0))
        else:
            h = np.abs(rng.normal(0.0, 1.0, (n, n)))
        h += rng.normal(0.0, 0.02, (n, n))
        maps.append(h)
    return np.stack(maps).astype(np.float32)


def _time_ms(fn: Callable[[np.ndarray], object], frames: list[np.ndarray]) -> float:
    fn(frames[0])  # warm caches (filter matrices)
    times = []
    for f in frames:
        t0 = time.perf_counter()
        fn(f)
        times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times))


def main() -> None:
    from threadpoolctl import threadpool_limits

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=200)
    parser.add_argument("--sizes", type=int, nargs="+", default=[32, 48, 64])
    args = parser.parse_args()

    with threadpool_limits(limits=1):
        for n in args.sizes:
            rng = np.random.default_rng(n)
            frames = [frame(n, rng) for _ in range(args.frames)]
            ref_frames = frames[: max(5, args.frames // 10)]
            ms_grid = _time_ms(lambda h: joint_confidences(h), frames)
            ms_sklearn = _time_ms(lambda h: joint_confidences(h, method="sklearn"), ref_frames)
            # DBSCAN alone, on the very point masks the confidence clusters.
            p = ConfidenceParams()
            masks = [
                np.stack([x.filtered >= p.point_threshold for x in joint_confidences(f)[1]])
                for f in frames
            ]
            kw = {"eps": p.eps_px, "min_samples": p.min_samples}
            db_grid = _time_ms(lambda m, kw=kw: dbscan_mask(m, **kw), masks)
            db_sklearn = _time_ms(
                lambda m, kw=kw: dbscan_mask(m, **kw, method="sklearn"), masks[:20]
            )
            alphas = np.stack([joint_confidences(f)[0] for f in ref_frames])
            alphas_ref = np.stack([joint_confidences(f, method="sklearn")[0] for f in ref_frames])
            print(
                json.dumps(
                    {
                        "benchmark": "confidence",
                        "heatmaps_per_frame": N_JOINTS,
                        "heatmap_px": [n, n],
                        "frames": args.frames,
                        "ms_per_frame": round(ms_grid, 3),
                        "ms_per_frame_sklearn": round(ms_sklearn, 3),
                        "speedup_vs_sklearn": round(ms_sklearn / ms_grid, 2),
                        "share_of_10ms_budget": round(ms_grid / FRAME_BUDGET_MS, 3),
                        "dbscan_ms_per_frame": round(db_grid, 3),
                        "dbscan_ms_per_frame_sklearn": round(db_sklearn, 3),
                        "dbscan_speedup_vs_sklearn": round(db_sklearn / db_grid, 2),
                        "points_per_frame": int(np.mean([m.sum() for m in masks])),
                        "alpha_identical_to_sklearn": bool(np.array_equal(alphas, alphas_ref)),
                        "alpha_quartiles": [
                            round(float(q), 3)
                            for q in np.quantile(alphas, [0.0, 0.25, 0.5, 0.75, 1.0])
                        ],
                        "threads": 1,
                    }
                )
            )


if __name__ == "__main__":
    main()
