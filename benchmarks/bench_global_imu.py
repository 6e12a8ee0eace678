"""Global-tracking accuracy (issue 26, item 7) per IMU error model, on held-out simulated users.

For each user (``eval-2600``, ``eval-2601``, ... : names never used in training) and each IMU
error model of :data:`handctl.sim.imu_model.IMU_MODELS`, a calibration take and a test take of
the ``protocol`` scenario are simulated (IMUs at 100 Hz, the camera's hand position at 30 Hz);
the calibration take goes through the product's calibration, the test take through the global
EKF (:class:`handctl.fusion.global_ekf.GlobalEkf`) twice: with its heading-bias states
(``heading_bias``, the default :class:`EkfNoise`) and without them (``paper``, both
``heading_bias_*`` at 0: the filter before issue 26). The figures are those of the ``global``
section of ``metrics.json`` (:mod:`handctl.evaluation.fusion`):

* ``occluded_fused_m``: mean fused position error while the camera does not see the hand
  (out of view, occluded, N-pose); the target is ≤ 3 cm (the paper: 5.77 cm);
* ``manual_over_auto``: occluded mean of the IMU-only skeleton with tape-measured segments over
  the one with auto-calibrated segments (``manual_over_auto_occluded``, Fig. 14), both from the
  raw IMU readings; the target is ≥ 2.5;
* ``manual_over_auto_headed``: the same with each IMU's readings corrected by the heading bias
  the filter estimates (``manual_over_auto_occluded_headed``; the IMU-only skeleton a user gets
  after the camera last saw the hand, :mod:`handctl.evaluation.fusion` says why);
* ``reacquire_jump_m``: the largest correction when the camera sees the hand again after
  ≥ 0.5 s without an accepted camera update;
* ``auto_segment_mae_m``: mean absolute error of the auto-calibrated segments;
* ``imu_only_error_parts_m`` (per user and as means): the IMU-only skeleton's occluded error
  with one error source after another replaced by the truth (:func:`decompose`), for the
  product's refined calibration (``refined``), its N-pose mountings (``npose``) and the
  tape-measured segments (``manual``).

What is simulated and what stands in for the pipeline (so that 10+ users fit a loaded 2-core
machine; ``handctl demo --subject NAME`` runs the whole pipeline for one user):

* the camera's hand position is the truth plus 1 cm (3-D RMS) noise while the hand is in view
  and not occluded, at confidence 1; during the occlusion phase of the test take the occluder's
  centre is offered instead (the depth pipeline taking the object for the hand), which the gate
  must reject; the calibration take's depth track has the genuine frames only;
* the calibration is the product's own calls (:func:`product_calibration`, what ``handctl
  calibrate`` runs): the N-pose step (Eq. 9) and the segment step (filter, then the joint
  refinement of lengths, mountings and headings of :mod:`handctl.calibration.mount_refine`)
  on the calibration take (seed 1; the test take is seed 2, as in ``handctl demo``). Each take
  is its own power-on, so the calibration take's heading errors are not the test take's. The
  camera-to-IMU rotation is the rig's true one (the AprilTag calibration reaches 0.2°), the
  trunk the session's offline measurement, the prior the population's at the subject's height;
  the camera has no latency here;
* tape-measured segments are the subject's ``manual_measurements``.

Figures, 10 users eval-2600..2609, ``measured`` model (docs/global_tracking.md has them all,
per user and with the decomposition):

* before issue 26's second round (this stand-in with the truth plus 4 mm as the auto segments
  and the N-pose mountings, the refinement skipped): occluded fused 2.59 cm, manual / auto 1.48;
* the product's calibration with one heading per IMU (``--constant-headings --filters
  heading_bias``): occluded fused 2.36 cm, manual / auto 1.48 raw, 1.73 headed, segments
  10.1 mm off;
* now (``--models measured``): occluded fused 1.53 cm (``paper`` filter 2.26 cm), manual / auto
  2.09 raw (target not met), 3.11 headed (met), segments 3.3 mm off, largest re-acquisition
  jump 4.66 cm (``paper`` 6.21 cm), no occluder position accepted.

Prints one JSON object: per model and filter the per-user figures, their means and each
target's verdict.

Run: ``python benchmarks/bench_global_imu.py [--users N] [--first K] [--duration S]
[--models measured,datasheet]``
"""

from __future__ import annotations

import argparse
import json
import math
import time
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from handctl.body.hand import N_JOINTS, WRIST_NODES
from handctl.body.skeleton import SegmentLengths
from handctl.calibration.heading_knots import HEADING_KNOT_S
from handctl.calibration.npose import calibrate_npose
from handctl.calibration.segments import population_prior
from handctl.calibration.segments_refined import SegmentTake, calibrate_segments_refined
from handctl.calibration.streams import ImuTrack
from handctl.errors import CalibrationError
from handctl.fusion.global_ekf import (
    LOCATIONS,
    BodyCalibration,
    CameraReading,
    EkfNoise,
    GlobalEkf,
    ImuReading,
    ImuReadings,
    chain_position_Sc,
)
from handctl.geometry import matrix_from_quaternion
from handctl.perception.track import DepthTrack
from handctl.sim.imu_model import IMU_MODELS

REACQUIRE_GAP_NS = 500_000_000
"""A camera update after this long without an accepted one is a re-acquisition, ns."""

TARGET_OCCLUDED_M = 0.03
TARGET_MANUAL_OVER_AUTO = 2.5


@dataclass(frozen=True)
class Take:
    """One simulated take: IMU readings, truth and what the camera offers."""

    t_imu: np.ndarray  # (T,) ns
    q: dict[str, np.ndarray]  # location -> (T, 4) measured q_G_S
    gyro: dict[str, np.ndarray]  # location -> (T, 3) rad/s
    truth_Sc: np.ndarray  # (T, 3) m, wrist in Sc at the IMU times
    visible: np.ndarray  # (T,) bool
    t_cam: np.ndarray  # (C,) ns
    z_cam: np.ndarray  # (C, 3) m, offered camera positions
    genuine: np.ndarray  # (C,) bool, the hand (not the occluder)
    truth_segments: SegmentLengths
    manual_segments: SegmentLengths
    npose: np.ndarray  # (T,) bool, the N-pose phase
    R_Sh_Sc: np.ndarray
    R_G_Bt_measured: np.ndarray
    heading_error_deg: dict[str, float]  # location -> RMS heading error of the IMU, deg
    heading_error_rad: dict[str, np.ndarray]  # location -> (T,) true heading error, rad
    R_G_S_true: dict[str, np.ndarray]  # location -> (T, 3, 3) true orientation
    true_calibration: BodyCalibration  # the subject's true segments, mountings, rotations
    height_m: float


def simulate_take(subject: str, model: str, duration_s: float, seed: int) -> Take:
    """Simulate the IMUs and camera hand positions of one ``protocol`` take."""
    from handctl.config.rig import SimConfig
    from handctl.sim.imu_model import ImuNoise, ImuSimulator
    from handctl.sim.motion import Phase, in_view
    from handctl.sim.world import SimWorld, sample_times_ns

    world = SimWorld(
        SimConfig(subject=subject, scenario="protocol", seed=seed, imu_model=model),
        duration_s,
    )
    t_imu = sample_times_ns(duration_s, 100.0)
    st = world.motion.at(t_imu / 1e9)
    q: dict[str, np.ndarray] = {}
    gyro: dict[str, np.ndarray] = {}
    heading: dict[str, float] = {}
    heading_rad: dict[str, np.ndarray] = {}
    R_true: dict[str, np.ndarray] = {}
    for loc in LOCATIONS:
        # The simulator the rig's sim_imu device runs, on the same random stream.
        sim = ImuSimulator(ImuNoise.for_model(model), world.rng(f"imu/{loc}"))
        R_G_S, p_G = world.imu_pose(loc, st)
        track = sim.step_block(t_imu, R_G_S, p_G)
        q[loc], gyro[loc] = track.q_G_S, track.gyro_S
        heading[loc] = math.degrees(float(np.sqrt(np.mean(track.heading_error_rad**2))))
        heading_rad[loc], R_true[loc] = track.heading_error_rad, R_G_S
    truth = st.to_camera(st.p_G_wrist)
    t_cam = sample_times_ns(duration_s, 30.0)
    sc = world.motion.at(t_cam / 1e9)
    cam_truth = sc.to_camera(sc.p_G_wrist)
    cam_visible = in_view(cam_truth, world.intrinsics) & (sc.phase != Phase.OCCLUSION)
    occluder_seen = sc.occluder.active & (sc.phase == Phase.OCCLUSION)
    rng = np.random.default_rng([world.subject.seed % 2**63, 26])
    noisy = cam_truth + rng.normal(0.0, 0.01 / math.sqrt(3), cam_truth.shape)
    offered = cam_visible | occluder_seen
    z = np.where(cam_visible[:, None], noisy, sc.to_camera(sc.occluder.centre_G))
    s = world.subject
    return Take(
        t_imu=t_imu,
        q=q,
        gyro=gyro,
        truth_Sc=truth,
        visible=in_view(truth, world.intrinsics) & (st.phase != Phase.OCCLUSION),
        t_cam=t_cam[offered],
        z_cam=z[offered],
        genuine=cam_visible[offered],
        truth_segments=s.segments,
        manual_segments=s.manual_measurements,
        npose=st.phase == Phase.NPOSE,
        R_Sh_Sc=s.R_Sh_Sc,
        R_G_Bt_measured=s.R_G_Bt_measured,
        heading_error_deg=heading,
        heading_error_rad=heading_rad,
        R_G_S_true=R_true,
        true_calibration=BodyCalibration(
            s.segments, s.R_Bh_Sh, s.R_Bu_Su, s.R_Bf_Sf, s.R_Sh_Sc, s.R_G_Bt
        ),
        height_m=s.height_m,
    )


def imu_tracks(take: Take) -> dict[str, ImuTrack]:
    """The take's IMU readings as the calibration reads them from a session."""
    zeros = np.zeros((take.t_imu.shape[0], 3))
    return {
        loc: ImuTrack(
            loc, f"/imu/{loc}", take.t_imu, take.t_imu, take.q[loc], take.gyro[loc], zeros
        )
        for loc in LOCATIONS
    }


def depth_track(take: Take) -> DepthTrack:
    """The camera's hand positions as a depth track: both wrist nodes at the position,
    confidence 1, hand found; the frames where the occluder is offered instead are left out
    (the depth network's confidence is low on an occluded hand, which the segment step's
    ``alpha_min`` drops)."""
    t, z = take.t_cam[take.genuine], take.z_cam[take.genuine]
    n = t.shape[0]
    joints = np.full((n, N_JOINTS, 3), np.nan)
    alpha = np.zeros((n, N_JOINTS))
    for node in WRIST_NODES:
        joints[:, node] = z
        alpha[:, node] = 1.0
    no = np.zeros(n, dtype=bool)
    return DepthTrack(t, ~no, joints, alpha, no, np.zeros((n, 5), dtype=bool))


@dataclass(frozen=True)
class ProductCalibration:
    """What ``handctl calibrate`` gives from the calibration take, and the N-pose alone."""

    refined: BodyCalibration  # refined lengths and mountings (the profile's, what tracking uses)
    npose_only: BodyCalibration  # Eq. 9 mountings with the refined lengths (the paper's)


def product_calibration(calib: Take, heading_knot_s: float | None) -> ProductCalibration:
    """The calibration take through the product's own calls: the N-pose step
    (:func:`~handctl.calibration.npose.calibrate_npose`, Eq. 9), then the segment step
    (:func:`~handctl.calibration.segments_refined.calibrate_segments_refined`: the segment
    filter from the population prior at the subject's height, then the joint refinement of
    lengths, mountings and headings, with ``heading_knot_s``), on the camera's hand
    positions."""
    imus = imu_tracks(calib)
    npose = calibrate_npose(imus, calib.R_G_Bt_measured)
    step = calibrate_segments_refined(
        [SegmentTake(depth_track(calib), imus, calib.R_G_Bt_measured)],
        npose.R_B_S,
        calib.R_Sh_Sc,
        population_prior(calib.height_m),
        heading_knot_s=heading_knot_s,
    )
    ref = step.refinement
    mounts = [ref.mounts.get(loc, npose.R_B_S[loc]) for loc in LOCATIONS]
    basic = [npose.R_B_S[loc] for loc in LOCATIONS]
    rest = (calib.R_Sh_Sc, calib.R_G_Bt_measured)
    return ProductCalibration(
        BodyCalibration(ref.lengths, *mounts, *rest), BodyCalibration(ref.lengths, *basic, *rest)
    )


def replay(take: Take, cal: BodyCalibration, noise: EkfNoise) -> dict[str, Any]:
    """Run the global EKF over the take; return fused positions, its heading biases (at the
    IMU times) and re-acquisition jumps."""
    events = [(int(t), 0, i) for i, t in enumerate(take.t_imu) if i > 0]
    events += [(int(t), 1, j) for j, t in enumerate(take.t_cam)]
    events.sort()
    first = ImuReadings(
        int(take.t_imu[0]), *(ImuReading(take.q[loc][0], take.gyro[loc][0]) for loc in LOCATIONS)
    )
    f = GlobalEkf(cal, noise, first)
    fused = np.empty_like(take.truth_Sc)
    fused[0] = f.p_Sc
    heading = np.empty((fused.shape[0], 3))
    heading[0] = f.heading_biases
    jumps: list[float] = []
    outliers_accepted = 0
    last_ok: int | None = None
    for t, kind, i in events:
        if kind == 0:
            imu = {loc: ImuReading(take.q[loc][i], take.gyro[loc][i]) for loc in LOCATIONS}
            fused[i] = f.step(t, imu=imu).p_Sc
            heading[i] = f.heading_biases
            continue
        f.step(t)
        before = f.p_Sc
        est = f.step(t, camera=CameraReading(take.z_cam[i], 1.0))
        if est.camera_accepted:
            outliers_accepted += not bool(take.genuine[i])
            if last_ok is not None and t - last_ok >= REACQUIRE_GAP_NS:
                jumps.append(float(np.linalg.norm(est.p_Sc - before)))
            last_ok = t
    return {
        "fused": fused,
        "heading": heading,
        "jumps": jumps,
        "outliers_accepted": outliers_accepted,
    }


def _occluded_mean(take: Take, p: np.ndarray) -> float:
    return float(np.mean(np.linalg.norm(p - take.truth_Sc, axis=-1)[~take.visible]))


def decompose(take: Take, cal: BodyCalibration) -> dict[str, float]:
    """What the IMU-only skeleton's occluded error is made of (the benchmark reads the truth):
    its mean with one error source after another replaced by the truth, m.

    ``raw``: as tracked; ``no_heading``: the IMUs' true heading errors removed from their
    readings; ``no_heading_offset``: only each IMU's mean heading error over the take removed
    (the rest is the drift within the take); ``true_mounts``: the true mountings and trunk
    orientation (headings removed); ``true_segments``: the true segments too (what remains is
    the orientation white noise); ``segments_only``: true orientations, mountings and trunk,
    the calibration's segments.
    """
    R = {loc: matrix_from_quaternion(take.q[loc]) for loc in LOCATIONS}
    h = np.stack([take.heading_error_rad[loc] for loc in LOCATIONS], axis=-1)
    true = take.true_calibration

    def err(R_: dict[str, np.ndarray], c: BodyCalibration, hb: np.ndarray | None = None) -> float:
        return _occluded_mean(take, chain_position_Sc(*(R_[k] for k in LOCATIONS), c, hb))

    return {
        "raw": err(R, cal),
        "no_heading_offset": err(R, cal, np.broadcast_to(h.mean(axis=0), h.shape)),
        "no_heading": err(R, cal, h),
        "true_mounts": err(R, replace(true, segments=cal.segments), h),
        "true_segments": err(R, true, h),
        "segments_only": err(take.R_G_S_true, replace(true, segments=cal.segments)),
    }


def measure_user(
    subject: str,
    model: str,
    duration_s: float,
    filters: dict[str, EkfNoise],
    heading_knot_s: float | None = HEADING_KNOT_S,
) -> dict[str, dict[str, Any]] | None:
    """Every global-tracking figure of one user's test take under one IMU error model, for
    each filter configuration (name -> noise); None when the calibration fails."""
    calib = simulate_take(subject, model, duration_s, seed=1)
    take = simulate_take(subject, model, duration_s, seed=2)
    try:
        pc = product_calibration(calib, heading_knot_s)
    except CalibrationError:
        return None
    cal_auto = pc.refined
    cal_manual = replace(cal_auto, segments=take.manual_segments)
    R = [matrix_from_quaternion(take.q[loc]) for loc in LOCATIONS]
    imu_auto = _occluded_mean(take, chain_position_Sc(*R, cal_auto))
    imu_manual = _occluded_mean(take, chain_position_Sc(*R, cal_manual))
    seg_error = np.abs(cal_auto.segments.as_array() - take.truth_segments.as_array())
    parts = {
        "refined": decompose(take, cal_auto),
        "npose": decompose(take, replace(pc.npose_only, segments=cal_auto.segments)),
        "manual": decompose(take, cal_manual),
    }
    out = {}
    for name, noise in filters.items():
        run = replay(take, cal_auto, noise)
        headed_auto = _occluded_mean(take, chain_position_Sc(*R, cal_auto, run["heading"]))
        headed_manual = _occluded_mean(take, chain_position_Sc(*R, cal_manual, run["heading"]))
        visible_err = np.linalg.norm(run["fused"] - take.truth_Sc, axis=-1)[take.visible]
        out[name] = {
            "subject": subject,
            "occluded_fused_m": _occluded_mean(take, run["fused"]),
            "visible_fused_m": float(np.mean(visible_err)),
            "occluded_imu_auto_m": imu_auto,
            "occluded_imu_manual_m": imu_manual,
            "manual_over_auto": imu_manual / imu_auto,
            "occluded_imu_auto_headed_m": headed_auto,
            "occluded_imu_manual_headed_m": headed_manual,
            "manual_over_auto_headed": headed_manual / headed_auto,
            "reacquire_jump_m": max(run["jumps"]) if run["jumps"] else None,
            "outliers_accepted": run["outliers_accepted"],
            "occluded_share": float(np.mean(~take.visible)),
            "auto_segment_mae_m": float(seg_error.mean()),
            "imu_heading_error_rms_deg": take.heading_error_deg,
            "imu_only_error_parts_m": parts,
        }
    return out


def summarise(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Means over users of each figure, and the targets' verdicts."""
    keys = (
        "occluded_fused_m",
        "visible_fused_m",
        "occluded_imu_auto_m",
        "occluded_imu_manual_m",
        "occluded_imu_auto_headed_m",
        "occluded_imu_manual_headed_m",
        "auto_segment_mae_m",
    )
    mean = {k: float(np.mean([r[k] for r in rows])) for k in keys}
    jumps = [r["reacquire_jump_m"] for r in rows if r["reacquire_jump_m"] is not None]
    mean["manual_over_auto"] = mean["occluded_imu_manual_m"] / mean["occluded_imu_auto_m"]
    mean["manual_over_auto_headed"] = (
        mean["occluded_imu_manual_headed_m"] / mean["occluded_imu_auto_headed_m"]
    )
    mean["imu_only_error_parts_m"] = {
        cal: {k: float(np.mean([r["imu_only_error_parts_m"][cal][k] for r in rows])) for k in part}
        for cal, part in rows[0]["imu_only_error_parts_m"].items()
    }
    mean["reacquire_jump_max_m"] = max(jumps) if jumps else None
    mean["reacquire_jump_mean_m"] = float(np.mean(jumps)) if jumps else None
    mean["outliers_accepted"] = int(sum(r["outliers_accepted"] for r in rows))
    mean["targets"] = {
        "occluded_fused_le_3cm": mean["occluded_fused_m"] <= TARGET_OCCLUDED_M,
        "manual_over_auto_ge_2.5": mean["manual_over_auto"] >= TARGET_MANUAL_OVER_AUTO,
        "manual_over_auto_headed_ge_2.5": (
            mean["manual_over_auto_headed"] >= TARGET_MANUAL_OVER_AUTO
        ),
    }
    return mean


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--users", type=int, default=10, help="held-out users to simulate")
    parser.add_argument("--first", type=int, default=2600, help="first user: eval-<first>")
    parser.add_argument("--duration", type=float, default=40.0, help="take length, s")
    parser.add_argument(
        "--models", default=",".join(IMU_MODELS), help="comma-separated IMU error models"
    )
    parser.add_argument(
        "--filters", default="heading_bias,paper", help="comma-separated: heading_bias, paper"
    )
    parser.add_argument(
        "--constant-headings",
        action="store_true",
        help="calibrate with one heading per IMU (the refinement before its heading knots)",
    )
    parser.add_argument("--quiet", action="store_true", help="no per-user progress on stderr")
    args = parser.parse_args()
    models = [m.strip() for m in args.models.split(",") if m.strip()]
    unknown = [m for m in models if m not in IMU_MODELS]
    if unknown or args.users < 1 or args.duration <= 0:
        parser.error(f"need models from {IMU_MODELS}, --users >= 1, --duration > 0")

    from rich.console import Console
    from rich.progress import track
    from threadpoolctl import threadpool_limits

    subjects = [f"eval-{args.first + k}" for k in range(args.users)]
    known = {
        "heading_bias": EkfNoise(),
        "paper": EkfNoise(
            heading_bias_initial_std_rad=0, heading_bias_random_walk_rad_per_sqrt_s=0
        ),
    }
    names = [f.strip() for f in args.filters.split(",") if f.strip()]
    if not names or any(f not in known for f in names):
        parser.error(f"--filters must name some of {sorted(known)}")
    filters = {f: known[f] for f in names}
    knot_s = None if args.constant_headings else HEADING_KNOT_S
    out: dict[str, Any] = {
        "benchmark": "global_imu",
        "duration_s": args.duration,
        "subjects": subjects,
        "heading_knot_s": knot_s,
        "models": {},
    }
    t0 = time.perf_counter()
    with threadpool_limits(limits=1):
        for model in models:
            per_user = [
                measure_user(s, model, args.duration, filters, knot_s)
                for s in track(
                    subjects, description=model, disable=args.quiet, console=Console(stderr=True)
                )
            ]
            done = [u for u in per_user if u is not None]
            out["models"][model] = {
                name: {"mean": summarise(rows), "users": rows}
                for name in filters
                if (rows := [u[name] for u in done])
            }
            out["models"][model]["calibration_failed"] = [
                s for s, u in zip(subjects, per_user, strict=True) if u is None
            ]
    out["wall_s"] = time.perf_counter() - t0
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
