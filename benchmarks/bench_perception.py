"""Speed of the depth perception per frame on one core: crop, network, confidence, and in all.

Renders frames of a simulated ``free`` take (subject ``eval-bench``, never used in training),
then times, per frame and on one CPU thread (``torch.set_num_threads(1)``), the hand crop,
the network with its joint aggregation, the heatmap confidence with the grid DBSCAN, and the
whole :meth:`DepthPoseEstimator.estimate`; the confidence is also timed with scikit-learn's
DBSCAN (``method="sklearn"``) in the same run and reported as a ratio, and the estimator's own
path (α only, :func:`heatmap_alphas` over the maps of 16 frames; ``estimate_batch`` of 16
frames) per frame. Prints one JSON object
(median ms per frame; the target for network + confidence is 10 ms).

Run: ``python benchmarks/bench_perception.py [--frames N] [--weights PATH]``
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable

import numpy as np

TARGET_MS = 10.0


def _median_ms(fn: Callable[[int], object], n: int) -> float:
    fn(0)
    times = []
    for i in range(n):
        t0 = time.perf_counter()
        fn(i)
        times.append(time.perf_counter() - t0)
    return float(np.median(times) * 1000.0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=40)
    parser.add_argument("--weights", default=None, help="weights .pt (default: shipped)")
    args = parser.parse_args()

    import os

    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import torch

    from handctl.config.rig import SimConfig
    from handctl.perception.confidence import heatmap_alphas, joint_confidences
    from handctl.perception.crop import crop_hand
    from handctl.perception.estimator import DepthPoseEstimator
    from handctl.perception.network import aggregate
    from handctl.sim.depth_render import render_depth
    from handctl.sim.world import SimWorld

    torch.set_num_threads(1)
    world = SimWorld(SimConfig(subject="eval-bench", scenario="free", seed=0), 30.0)
    states = world.motion.at(np.linspace(1.0, 29.0, args.frames))
    joints = states.to_camera(states.hand_joints_G(world.subject.hand))
    rng = np.random.default_rng(0)
    intr = world.intrinsics
    frames = [
        render_depth(world.scene(states[i], joints[i]), intr, rng).depth_mm
        for i in range(args.frames)
    ]
    est = DepthPoseEstimator.load(args.weights)
    size = est.config.input_size
    crops = [crop_hand(f, intr, input_size=size) for f in frames]
    xs = [torch.from_numpy(c[1])[None, None] for c in crops]
    with torch.inference_mode():
        # The heatmaps exactly as the estimator hands them to the confidence.
        heat = [est.model(x)["heat2d"][0].clamp_min(0.0).pow(est.heatmap_power).numpy() for x in xs]

    def network(i: int) -> None:
        with torch.inference_mode():
            aggregate(est.model(xs[i]), xs[i], est.config)

    crop_ms = _median_ms(lambda i: crop_hand(frames[i], intr, input_size=size), args.frames)
    net_ms = _median_ms(network, args.frames)
    conf_ms = _median_ms(lambda i: joint_confidences(heat[i]), args.frames)
    conf_sk_ms = _median_ms(lambda i: joint_confidences(heat[i], method="sklearn"), args.frames)
    # The estimator's path: α only, the maps of a batch of 16 frames in one call.
    stack = np.stack(heat)
    batch = 16
    alpha_ms = _median_ms(
        lambda i: heatmap_alphas(stack[(i * batch) % len(stack) :][:batch]),
        max(1, args.frames // batch),
    ) / min(batch, len(stack))
    total_ms = _median_ms(lambda i: est.estimate(frames[i], intr), args.frames)
    batch_ms = _median_ms(
        lambda i: est.estimate_batch(frames[(i * batch) % len(frames) :][:batch], intr),
        max(1, args.frames // batch),
    ) / min(batch, len(frames))
    print(
        json.dumps(
            {
                "benchmark": "perception_per_frame",
                "threads": torch.get_num_threads(),
                "frames": args.frames,
                "input_px": size,
                "heatmap_px": size // 2,
                "crop_ms": round(crop_ms, 3),
                "network_ms": round(net_ms, 3),
                "confidence_ms": round(conf_ms, 3),
                "confidence_sklearn_ms": round(conf_sk_ms, 3),
                "confidence_speedup_vs_sklearn": round(conf_sk_ms / conf_ms, 2),
                "confidence_alpha_batched_ms": round(alpha_ms, 3),
                "network_plus_confidence_ms": round(net_ms + conf_ms, 3),
                "estimate_total_ms": round(total_ms, 3),
                "estimate_batch16_ms_per_frame": round(batch_ms, 3),
                "target_ms": TARGET_MS,
                "meets_target": bool(net_ms + conf_ms <= TARGET_MS),
            }
        )
    )


if __name__ == "__main__":
    main()
