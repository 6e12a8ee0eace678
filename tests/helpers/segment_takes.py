"""Synthetic inputs of the segment-length tests: a known skeleton moving, seen by IMUs and a camera.

The wrist positions come from :func:`handctl.body.skeleton.skeleton_points_G` and the camera's
own pose (``R_G_Sc = R_G_Bh R_Bh_Sc``), not from the measurement matrix under test; the hand
hangs from the forearm through the 2-DoF wrist (:func:`handctl.body.skeleton.wrist_rotation`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from handctl.body.hand import WRIST_NODES, default_hand_shape, forward_kinematics
from handctl.body.skeleton import (
    R_G_BT_FACING_NORTH,
    SegmentLengths,
    elbow_rotation,
    head_rotation,
    skeleton_points_G,
    upper_arm_rotation,
    wrist_rotation,
)
from handctl.calibration.streams import ImuTrack
from handctl.geometry.quaternions import (
    matrix_from_quaternion,
    quaternion_from_matrix,
    quaternion_from_rotvec,
)
from handctl.geometry.rotations import rotation_from_rotvec, rotation_x, rotation_z
from handctl.perception.track import DepthTrack

NS = 1_000_000_000
TRUE_LENGTHS = SegmentLengths(0.112, 0.186, 0.081, 0.193, 0.326, 0.256)


def small_rotation(rng: np.random.Generator, std_rad: float) -> np.ndarray:
    """A rotation (3, 3) whose rotation vector is N(0, std_rad²) per axis."""
    return matrix_from_quaternion(quaternion_from_rotvec(std_rad * rng.standard_normal(3)))


def _sines(rng: np.random.Generator, t: np.ndarray, amp: float, offset: float = 0.0) -> np.ndarray:
    out = np.full_like(t, offset)
    for _ in range(3):
        f = rng.uniform(0.1, 0.6)
        out += amp / 3 * np.sin(2 * np.pi * f * t + rng.uniform(0, 2 * np.pi))
    return out


@dataclass(frozen=True)
class SyntheticTake:
    """IMU tracks, a depth track and everything true about them.

    Attributes
    ----------
    imus : dict of str to ImuTrack
    track : DepthTrack
        The default hand (open) about the noisy wrist centre, its frame turned by the wrist's
        flexion and deviation and by a small white rotation (the network's hand frame noise).
    mounts : dict of str to (3, 3)
        True ``R_B_S``.
    R_Sh_Sc, R_G_Bt : (3, 3)
    lengths : SegmentLengths
    lag_s : float
        Camera log time minus capture time, relative to the IMUs.
    wrist_true_Sc : (N, 3)
        Noise-free wrist centre per camera frame.
    """

    imus: dict[str, ImuTrack]
    track: DepthTrack
    mounts: dict[str, np.ndarray]
    R_Sh_Sc: np.ndarray
    R_G_Bt: np.ndarray
    lengths: SegmentLengths
    lag_s: float
    wrist_true_Sc: np.ndarray


def synthetic_take(
    seed: int,
    *,
    duration_s: float = 40.0,
    lengths: SegmentLengths | None = None,
    noise_m: float = 0.006,
    lag_s: float = 0.023,
    jitter_s: float = 0.003,
    head_amp_rad: float = 0.5,
    alpha: float = 0.9,
    hand_noise_deg: float = 1.5,
) -> SyntheticTake:
    """A take of free arm and head motion with the hand always in view.

    Parameters
    ----------
    seed : int
    duration_s : float, s
    lengths : SegmentLengths, m, optional
        Default: :data:`TRUE_LENGTHS` (a 1.75 m person) scaled by 1 + 0.1 N(0, 1) per segment.
    noise_m : float, m
        Per-axis white noise of the wrist centre.
    lag_s, jitter_s : float, s
        Camera latency relative to the IMUs and its frame-to-frame jitter.
    head_amp_rad : float, rad
        Amplitude of head yaw and pitch (0: a still head).
    alpha : float
        Confidence of every joint.
    hand_noise_deg : float, deg
        Per-axis white rotation of each frame's hand about the wrist centre.
    """
    rng = np.random.default_rng(seed)
    if lengths is None:
        lengths = SegmentLengths.from_array(
            TRUE_LENGTHS.as_array() * (1.0 + 0.1 * rng.standard_normal(6))
        )
    R_G_Bt = rotation_z(rng.uniform(0, 2 * np.pi)) @ R_G_BT_FACING_NORTH
    mounts = {k: small_rotation(rng, 1.0) for k in ("head", "upper_arm", "forearm")}
    R_Bh_Sc = rotation_x(-0.6)
    R_Sh_Sc = mounts["head"].T @ R_Bh_Sc

    def body(t: np.ndarray, r: np.random.Generator) -> dict[str, np.ndarray]:
        R_G_Bh = R_G_Bt @ head_rotation(
            _sines(r, t, head_amp_rad),
            _sines(r, t, 0.6 * head_amp_rad, 0.3),
            _sines(r, t, 0.2 * head_amp_rad),
        )
        R_G_Bu = R_G_Bt @ upper_arm_rotation(
            _sines(r, t, 0.6, 0.4), _sines(r, t, 0.4, 0.2), _sines(r, t, 0.4)
        )
        R_G_Bf = R_G_Bu @ elbow_rotation(_sines(r, t, 0.5, 1.2), _sines(r, t, 0.6))
        R_G_H = R_G_Bf @ wrist_rotation(_sines(r, t, 0.5), _sines(r, t, 0.2))
        return {"head": R_G_Bh, "upper_arm": R_G_Bu, "forearm": R_G_Bf, "hand": R_G_H}

    motion_seed = int(rng.integers(2**31))
    t_imu = np.arange(0, duration_s, 0.01)
    t_cam = np.arange(0.05, duration_s - 0.15, 1 / 30)
    R_imu = body(t_imu, np.random.default_rng(motion_seed))
    R_cam = body(t_cam, np.random.default_rng(motion_seed))  # same sines, other times

    imus = {}
    for loc in ("head", "upper_arm", "forearm"):
        R_G_B = R_imu[loc]
        q = quaternion_from_matrix(R_G_B @ mounts[loc])
        t_log = np.round(t_imu * NS).astype(np.int64)
        imus[loc] = ImuTrack(
            location=loc,
            topic=f"/imu/{loc}",
            t_ns=t_log,
            stamp_ns=t_log,
            q_G_S=q,
            gyro_S=np.zeros((t_imu.size, 3)),
            accel_S=np.zeros((t_imu.size, 3)),
        )

    pts = skeleton_points_G(R_cam["head"], R_G_Bt, R_cam["upper_arm"], R_cam["forearm"], lengths)
    R_G_Sc = R_cam["head"] @ R_Bh_Sc
    wrist = np.einsum("nji,nj->ni", R_G_Sc, pts["G"] - pts["A"])
    noisy = wrist + noise_m * rng.standard_normal(wrist.shape)
    n = t_cam.size
    # Its own generator: the draws above stay those of the takes before the hand was added.
    hand_rng = np.random.default_rng(seed + 10_000)
    p_H = forward_kinematics(np.zeros(21), default_hand_shape())
    p_H = p_H - p_H[list(WRIST_NODES)].mean(axis=0)
    jitter = rotation_from_rotvec(np.radians(hand_noise_deg) * hand_rng.standard_normal((n, 3)))
    R_Sc_H = np.einsum("nji,njk->nik", R_G_Sc, R_cam["hand"]) @ jitter
    joints = np.einsum("nij,kj->nki", R_Sc_H, p_H) + noisy[:, None, :]
    log = t_cam + lag_s + jitter_s * rng.standard_normal(n)
    track = DepthTrack(
        log_time_ns=np.round(log * NS).astype(np.int64),
        found=np.ones(n, dtype=bool),
        joints_Sc=joints,
        alpha=np.full((n, 23), alpha),
        hand_ambiguous=np.zeros(n, dtype=bool),
        finger_ambiguous=np.zeros((n, 5), dtype=bool),
    )
    return SyntheticTake(imus, track, mounts, R_Sh_Sc, R_G_Bt, lengths, lag_s, wrist)
