"""Tests of the BNO055-like IMU model: noise statistics, kinematics, block streaming, real data."""

from __future__ import annotations

import dataclasses
import itertools
import math
from pathlib import Path

import numpy as np
import pytest

from handctl.errors import ConfigError, ShapeError
from handctl.geometry import (
    matrix_from_quaternion,
    quaternion_angle,
    quaternion_conjugate,
    quaternion_from_rotvec,
    quaternion_multiply,
    rotvec_from_quaternion,
)
from handctl.sim.imu_model import (
    STANDARD_GRAVITY_M_S2,
    ImuNoise,
    ImuSimulator,
    ImuTrack,
    imu_timestamps,
    simulate_imu,
)

GRAVITY_REACTION_G = np.array([0.0, 0.0, STANDARD_GRAVITY_M_S2])
BROAD_DIR = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "broad"


def _trajectory(duration_s: float = 20.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A smooth tumbling and translating sensor: t_ns (T,), q (T, 4), p_G (T, 3)."""
    t = imu_timestamps(duration_s)
    s = t / 1e9
    rotvec = np.stack([0.6 * np.sin(0.9 * s), 0.4 * np.cos(0.5 * s), 0.3 * s], axis=1)
    p = np.stack([0.3 * np.sin(1.3 * s), 0.2 * np.cos(0.7 * s), 0.05 * s**2], axis=1)
    return t, quaternion_from_rotvec(rotvec), p


def test_timestamps_are_uniform_100hz() -> None:
    t = imu_timestamps(2.0, t0_ns=5)
    assert t.dtype == np.int64 and t.shape == (200,)
    assert t[0] == 5 and np.all(np.diff(t) == 10_000_000)


def test_shapes_units_and_unit_quaternions() -> None:
    t, q, p = _trajectory(3.0)
    track = simulate_imu(t, q, p, np.random.default_rng(0))
    n = t.shape[0]
    assert len(track) == n
    assert track.q_G_S.shape == (n, 4) and track.gyro_S.shape == (n, 3)
    assert track.accel_S.shape == (n, 3) and track.gyro_bias_S.shape == (n, 3)
    np.testing.assert_allclose(np.linalg.norm(track.q_G_S, axis=1), 1.0, atol=1e-12)
    assert np.all(track.q_G_S[:, 0] >= 0.0)
    # Rotation matrices as input give the same measurements as quaternions.
    again = simulate_imu(t, matrix_from_quaternion(q), p, np.random.default_rng(0))
    np.testing.assert_allclose(again.q_G_S, track.q_G_S, atol=1e-12)
    np.testing.assert_allclose(again.gyro_S, track.gyro_S, atol=1e-9)


def test_orientation_noise_statistics_match_configuration() -> None:
    t = imu_timestamps(200.0)
    q = quaternion_from_rotvec(np.tile([0.3, -0.2, 1.0], (t.shape[0], 1)))
    sigma = math.radians(0.7)
    noise = dataclasses.replace(ImuNoise.noiseless(), orientation_noise_rad=sigma)
    track = simulate_imu(t, q, None, np.random.default_rng(1), noise)
    # Error in the sensor frame: R_true^T R_meas = exp(noise).
    err = rotvec_from_quaternion(quaternion_multiply(quaternion_conjugate(q), track.q_G_S))
    np.testing.assert_allclose(err.std(axis=0), sigma, rtol=0.05)
    np.testing.assert_allclose(err.mean(axis=0), 0.0, atol=0.05 * sigma)
    rms_angle = np.sqrt(np.mean(quaternion_angle(q, track.q_G_S) ** 2))
    assert rms_angle == pytest.approx(math.sqrt(3) * sigma, rel=0.05)


def test_heading_error_is_about_vertical_and_drifts() -> None:
    t = imu_timestamps(600.0)
    q = quaternion_from_rotvec(np.tile([0.5, 0.1, -0.4], (t.shape[0], 1)))
    noise = dataclasses.replace(
        ImuNoise.noiseless(),
        heading_offset_std_rad=math.radians(1.0),
        heading_random_walk_rad_per_sqrt_s=ImuNoise().heading_random_walk_rad_per_sqrt_s,
    )
    track = simulate_imu(t, q, None, np.random.default_rng(2), noise)
    # Global-frame error R_meas R_true^T is a pure rotation about G's z by heading_error.
    err_G = rotvec_from_quaternion(quaternion_multiply(track.q_G_S, quaternion_conjugate(q)))
    np.testing.assert_allclose(err_G[:, :2], 0.0, atol=1e-9)
    np.testing.assert_allclose(err_G[:, 2], track.heading_error_rad, atol=1e-9)
    # The walk moves: the heading changes over ten minutes but stays within a few degrees.
    assert track.heading_error_rad[-1] != track.heading_error_rad[0]
    assert np.max(np.abs(track.heading_error_rad)) < math.radians(8.0)


def test_heading_random_walk_variance_grows_linearly() -> None:
    rw = math.radians(0.4) / math.sqrt(60.0)
    noise = dataclasses.replace(ImuNoise.noiseless(), heading_random_walk_rad_per_sqrt_s=rw)
    t = imu_timestamps(120.0, rate_hz=10.0)
    q = np.tile([1.0, 0.0, 0.0, 0.0], (t.shape[0], 1))
    walks = np.array(
        [
            simulate_imu(t, q, None, np.random.default_rng(100 + k), noise).heading_error_rad
            for k in range(300)
        ]
    )
    elapsed = (t - t[0]) / 1e9
    for i in (300, 600, 1199):
        assert walks[:, i].var() == pytest.approx(rw**2 * elapsed[i], rel=0.2)


def test_gyro_integrates_to_the_true_rotation_after_removing_bias() -> None:
    t, q, _ = _trajectory(20.0)
    noise = dataclasses.replace(ImuNoise(), gyro_noise_rad_s=0.0)
    track = simulate_imu(t, q, None, np.random.default_rng(3), noise)
    dt = np.diff(t) / 1e9
    est = q[0]
    raw = q[0]
    for k in range(1, t.shape[0]):
        est = quaternion_multiply(
            est, quaternion_from_rotvec((track.gyro_S[k] - track.gyro_bias_S[k]) * dt[k - 1])
        )
        raw = quaternion_multiply(raw, quaternion_from_rotvec(track.gyro_S[k] * dt[k - 1]))
    assert quaternion_angle(est, q[-1]) < 1e-9
    # Without the bias removed, 20 s of a ~0.5 °/s bias leaves degrees of error.
    bias_norm = np.linalg.norm(track.gyro_bias_S.mean(axis=0))
    assert quaternion_angle(raw, q[-1]) > 0.5 * bias_norm * 20.0


def test_gyro_bias_random_walk_variance_grows_linearly() -> None:
    rw = math.radians(0.01)
    noise = dataclasses.replace(ImuNoise.noiseless(), gyro_bias_random_walk_rad_s_per_sqrt_s=rw)
    t = imu_timestamps(100.0, rate_hz=10.0)
    q = np.tile([1.0, 0.0, 0.0, 0.0], (t.shape[0], 1))
    bias = np.array(
        [
            simulate_imu(t, q, None, np.random.default_rng(200 + k), noise).gyro_bias_S
            for k in range(200)
        ]
    )  # (runs, T, 3), zero initial bias
    elapsed = (t - t[0]) / 1e9
    var = bias.var(axis=(0, 2))
    for i in (250, 500, 999):
        assert var[i] == pytest.approx(rw**2 * elapsed[i], rel=0.15)
    slope = np.polyfit(elapsed[1:], var[1:], 1)[0]
    assert slope == pytest.approx(rw**2, rel=0.15)


def test_gyro_white_noise_and_initial_bias_levels() -> None:
    t = imu_timestamps(100.0)
    q = np.tile([1.0, 0.0, 0.0, 0.0], (t.shape[0], 1))
    nz = ImuNoise()
    track = simulate_imu(t, q, None, np.random.default_rng(4), nz)
    resid = track.gyro_S - track.gyro_bias_S
    np.testing.assert_allclose(resid.std(axis=0), nz.gyro_noise_rad_s, rtol=0.05)
    initial = np.array(
        [
            simulate_imu(t[:2], q[:2], None, np.random.default_rng(k), nz).gyro_bias_S[0]
            for k in range(400)
        ]
    )
    assert initial.std() == pytest.approx(nz.gyro_bias_std_rad_s, rel=0.1)


def test_accelerometer_at_rest_reads_gravity_along_the_upward_axis() -> None:
    n = 500
    t = imu_timestamps(n / 100.0)
    # Sensor x axis pointing up: rotate the sensor by -90° about y (x -> +z in G).
    R_G_S = np.tile(np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]]), (n, 1, 1))
    still = np.tile(np.array([1.0, 2.0, 0.5]), (n, 1))
    track = simulate_imu(t, R_G_S, still, np.random.default_rng(5), ImuNoise.noiseless())
    np.testing.assert_allclose(track.accel_S, [[STANDARD_GRAVITY_M_S2, 0.0, 0.0]] * n, atol=1e-9)
    noisy = simulate_imu(t, R_G_S, still, np.random.default_rng(5))
    np.testing.assert_allclose(
        (noisy.accel_S - noisy.accel_bias_S).mean(axis=0),
        [STANDARD_GRAVITY_M_S2, 0.0, 0.0],
        atol=3e-3,
    )


def test_accelerometer_includes_linear_acceleration() -> None:
    t, q, p = _trajectory(10.0)
    s = t / 1e9
    a_G = np.stack(
        [-0.3 * 1.3**2 * np.sin(1.3 * s), -0.2 * 0.7**2 * np.cos(0.7 * s), np.full_like(s, 0.1)],
        axis=1,
    )
    track = simulate_imu(t, q, p, np.random.default_rng(6), ImuNoise.noiseless())
    R_S_G = np.swapaxes(matrix_from_quaternion(q), 1, 2)
    # The causal second difference belongs to the previous sample (10 ms late).
    expected = np.einsum("tij,tj->ti", R_S_G[2:], a_G[1:-1] + GRAVITY_REACTION_G)
    np.testing.assert_allclose(track.accel_S[2:], expected, atol=1e-4)
    analytic = simulate_imu(t, q, None, np.random.default_rng(6), ImuNoise.noiseless(), a_G=a_G)
    np.testing.assert_allclose(
        analytic.accel_S,
        np.einsum("tij,tj->ti", R_S_G, a_G + GRAVITY_REACTION_G),
        atol=1e-12,
    )


@pytest.mark.parametrize("cuts", [(1, 2, 150), (37, 100, 101, 999), (500,)])
def test_blocks_give_identical_output_to_one_call(cuts: tuple[int, ...]) -> None:
    t, q, p = _trajectory(20.0)
    whole = simulate_imu(t, q, p, np.random.default_rng(7))
    sim = ImuSimulator(ImuNoise(), np.random.default_rng(7))
    edges = [0, *cuts, t.shape[0]]
    blocks = [sim.step_block(t[a:b], q[a:b], p[a:b]) for a, b in itertools.pairwise(edges)]
    joined = ImuTrack.concatenate(blocks)
    for f in dataclasses.fields(ImuTrack):
        np.testing.assert_array_equal(
            getattr(joined, f.name), getattr(whole, f.name), err_msg=f.name
        )


def test_same_seed_same_output_other_seed_differs() -> None:
    t, q, p = _trajectory(2.0)
    a = simulate_imu(t, q, p, np.random.default_rng(8))
    b = simulate_imu(t, q, p, np.random.default_rng(8))
    c = simulate_imu(t, q, p, np.random.default_rng(9))
    np.testing.assert_array_equal(a.gyro_S, b.gyro_S)
    assert not np.allclose(a.gyro_S, c.gyro_S)


def test_bad_inputs_raise_clear_errors() -> None:
    t, q, p = _trajectory(1.0)
    rng = np.random.default_rng(0)
    with pytest.raises(ShapeError, match="R_G_S"):
        simulate_imu(t, q[:, :3], p, rng)
    with pytest.raises(ShapeError, match="p_G"):
        simulate_imu(t, q, p[:-1], rng)
    with pytest.raises(ValueError, match="t_ns"):
        simulate_imu(t[::-1].copy(), q, p, rng)
    with pytest.raises(ShapeError, match="t_ns"):
        simulate_imu(t.astype(float), q, p, rng)
    with pytest.raises(ConfigError, match="gyro_noise_rad_s"):
        ImuNoise(gyro_noise_rad_s=-1.0)
    sim = ImuSimulator(ImuNoise(), rng)
    sim.step_block(t[:10], q[:10])
    with pytest.raises(ValueError, match="continue"):
        sim.step_block(t[5:15], q[5:15])


def _rest_runs(moving: np.ndarray, min_len: int) -> list[tuple[int, int]]:
    rest = np.concatenate([[0], (~moving).astype(int), [0]])
    edges = np.flatnonzero(np.diff(rest))
    return [
        (int(a), int(b)) for a, b in zip(edges[::2], edges[1::2], strict=True) if b - a >= min_len
    ]


@pytest.mark.skipif(not BROAD_DIR.is_dir(), reason=f"real IMU data absent: {BROAD_DIR}")
def test_gyro_noise_and_bias_in_the_range_of_a_real_imu() -> None:
    h5py = pytest.importorskip("h5py")
    nz = ImuNoise()
    # The model's white noise as a density, (rad/s)/sqrt(Hz): std over the Nyquist band.
    model_density = nz.gyro_noise_rad_s / math.sqrt(100.0 / 2.0)
    files = sorted(BROAD_DIR.glob("*.hdf5"))
    assert files
    for path in files:
        with h5py.File(path, "r") as f:
            fs = float(f.attrs["sampling_rate"])
            gyr = np.asarray(f["imu_gyr"])
            moving = np.asarray(f["movement"]).astype(bool).ravel()
        runs = _rest_runs(moving, int(10 * fs))
        assert len(runs) >= 2, path.name
        for a, b in runs:
            seg = gyr[a:b]
            # Differences cancel the bias and slow drift: white noise std = diff std / sqrt 2.
            white = np.diff(seg, axis=0).std(axis=0) / math.sqrt(2.0)
            real_density = white / math.sqrt(fs / 2.0)
            assert np.all(real_density > model_density / 4) and np.all(
                real_density < model_density * 4
            )
            # Real rest bias is a plausible draw of the model's initial bias (within 3 sigma).
            assert np.all(np.abs(seg.mean(axis=0)) < 3 * nz.gyro_bias_std_rad_s)
        # Bias change between the first and last rest (2-3 min apart) fits the random walk.
        (a0, b0), (a1, b1) = runs[0], runs[-1]
        gap_s = ((a1 + b1) - (a0 + b0)) / 2 / fs
        change = gyr[a1:b1].mean(axis=0) - gyr[a0:b0].mean(axis=0)
        walk_std = nz.gyro_bias_random_walk_rad_s_per_sqrt_s * math.sqrt(gap_s)
        assert np.all(np.abs(change) < 4 * walk_std), (path.name, change, walk_std)


# -- the measured model (issue 26) and the datasheet model it replaced --------------------------


def _yaw_trajectory(rate_rad_s: float, duration_s: float) -> tuple[np.ndarray, np.ndarray]:
    """A sensor turning about G's vertical axis at a constant rate: t_ns (T,), q (T, 4)."""
    t = imu_timestamps(duration_s)
    return t, quaternion_from_rotvec(np.outer(rate_rad_s * t / 1e9, [0.0, 0.0, 1.0]))


def _only(**overrides: float | str) -> ImuNoise:
    return dataclasses.replace(ImuNoise.noiseless(), **overrides)


def test_datasheet_model_reproduces_the_takes_recorded_before_issue_26() -> None:
    """Values printed by the module as it was at 944243b, for this trajectory and seed."""
    t, q, p = _trajectory(5.0)
    track = simulate_imu(t, q, p, np.random.default_rng(11), ImuNoise.datasheet())
    before = [
        [0.9807387575860449, 0.001824154875828369, 0.19516694781604124, 0.0076173688200569575],
        [0.8978715488314792, 0.22870731272349637, 0.06496488116279817, 0.37053908177311184],
        [0.6781512361267069, -0.2588145094667256, -0.14815253268979484, 0.6716969388696937],
    ]
    np.testing.assert_allclose(track.q_G_S[[0, 250, 499]], before, rtol=0, atol=1e-14)
    np.testing.assert_allclose(
        track.heading_error_rad[[0, 499]], [0.011406493667239935, 0.01045026824769703], atol=1e-15
    )
    assert np.all(track.calibration_status == 3) and not track.disturbed.any()


def test_model_names_and_the_rig_setting() -> None:
    assert ImuNoise.for_model("measured") == ImuNoise()
    assert ImuNoise.for_model("datasheet") == ImuNoise.datasheet()
    assert ImuNoise.for_model("measured-cold") == ImuNoise(cold_start=True)
    with pytest.raises(ConfigError, match="unknown IMU error model 'ideal'"):
        ImuNoise.for_model("ideal")
    with pytest.raises(ConfigError, match="fusion_mode"):
        ImuNoise(fusion_mode="m4g")  # type: ignore[arg-type]
    from handctl.config.rig import load_rig, sim_rig

    assert sim_rig().sim.imu_model == "measured"
    assert load_rig(None, ["sim.imu_model=datasheet"]).sim.imu_model == "datasheet"
    with pytest.raises(ConfigError, match="imu_model"):
        load_rig(None, ["sim.imu_model=ideal"])


def test_power_on_heading_offset_is_3_degrees_one_sigma() -> None:
    t, q = _yaw_trajectory(0.0, 0.05)
    noise = _only(heading_offset_std_rad=ImuNoise().heading_offset_std_rad)
    first = [
        simulate_imu(t, q, None, np.random.default_rng(300 + k), noise).heading_error_rad[0]
        for k in range(400)
    ]
    assert math.degrees(float(np.std(first))) == pytest.approx(3.0, rel=0.12)


def test_heading_follows_the_gyro_while_turning_and_holds_at_rest() -> None:
    """Gain error and rate bias act while turning; nothing drifts at rest; the error of a
    40 s turn is the gain error times the angle plus the bias times the time."""
    nz = ImuNoise()
    noise = _only(
        heading_gain_error_std=nz.heading_gain_error_std,
        heading_rate_bias_std_rad_s=nz.heading_rate_bias_std_rad_s,
        slow_rotation_threshold_rad_s=nz.slow_rotation_threshold_rad_s,
        fusion_mode="imu",
    )
    rate = math.radians(30.0)
    t, q = _yaw_trajectory(rate, 40.0)
    rng = np.random.default_rng(5)
    sim = ImuSimulator(noise, rng)
    turning = sim.step_block(t, q)
    gain, bias = sim._gain_error, sim._rate_bias
    elapsed = (t - t[0]) / 1e9
    np.testing.assert_allclose(turning.heading_error_rad, (gain * rate + bias) * elapsed, atol=1e-9)
    assert abs(turning.heading_error_rad[-1]) > math.radians(0.5)
    # Then the sensor stops (it holds its last orientation): the error stays where it was.
    t_rest = t[-1] + imu_timestamps(10.0)[1:]
    rest = sim.step_block(t_rest, np.repeat(q[-1:], t_rest.shape[0], axis=0))
    np.testing.assert_allclose(rest.heading_error_rad, turning.heading_error_rad[-1], atol=1e-12)


@pytest.mark.parametrize(("rate_deg_s", "lost"), [(2.0, True), (10.0, False)])
def test_slow_rotations_are_ignored_in_imu_mode(rate_deg_s: float, lost: bool) -> None:
    noise = _only(slow_rotation_threshold_rad_s=math.radians(3.0), fusion_mode="imu")
    t, q = _yaw_trajectory(math.radians(rate_deg_s), 20.0)
    track = simulate_imu(t, q, None, np.random.default_rng(6), noise)
    turned = math.radians(rate_deg_s) * (t[-1] - t[0]) / 1e9
    # The output does not turn below the threshold: its heading error is minus the rotation.
    expected = -turned if lost else 0.0
    assert track.heading_error_rad[-1] == pytest.approx(expected, abs=1e-9)


def test_ndof_magnetometer_pulls_a_missed_slow_rotation_back() -> None:
    noise = _only(slow_rotation_threshold_rad_s=math.radians(3.0), magnetic_time_constant_s=5.0)
    rate = math.radians(2.0)
    t, q = _yaw_trajectory(rate, 60.0)
    err = simulate_imu(t, q, None, np.random.default_rng(6), noise).heading_error_rad
    # e' = -rate - e / tau: the error settles at -rate * tau instead of growing to -120°.
    assert err[-1] == pytest.approx(-rate * 5.0, rel=0.01)


def test_disturbance_episodes_pull_the_heading_and_drop_the_calibration_level() -> None:
    nz = ImuNoise()
    noise = _only(
        disturbance_rate_hz=nz.disturbance_rate_hz,
        disturbance_duration_min_s=nz.disturbance_duration_min_s,
        disturbance_duration_max_s=nz.disturbance_duration_max_s,
        disturbance_heading_std_rad=nz.disturbance_heading_std_rad,
        magnetic_time_constant_s=nz.magnetic_time_constant_s,
    )
    t, q = _yaw_trajectory(0.0, 600.0)
    track = simulate_imu(t, q, None, np.random.default_rng(8), noise)
    d = track.disturbed.astype(int)
    starts, ends = np.flatnonzero(np.diff(d) == 1), np.flatnonzero(np.diff(d) == -1)
    lengths = (ends - starts[: ends.shape[0]]) / 100.0
    assert 10 <= starts.shape[0] <= 32  # one per 30 s on average over 600 s
    assert np.all((lengths >= 0.99) & (lengths <= 6.01))
    assert np.all(track.calibration_status[track.disturbed] <= 1)
    assert np.all(track.calibration_status[~track.disturbed] == 3)
    # Episodes pull the heading; after one it relaxes back with the magnetometer's time constant.
    err = track.heading_error_rad
    assert np.abs(err).max() > math.radians(1.0)
    k = int(ends[0]) + 1
    assert not track.disturbed[k : k + 101].any()
    assert err[k + 100] == pytest.approx(err[k] * math.exp(-1.0 / 30.0), rel=1e-6)


def test_calibration_status_rises_with_rotation_and_its_error_fades() -> None:
    nz = ImuNoise()
    noise = _only(
        uncalibrated_heading_std_rad=nz.uncalibrated_heading_std_rad,
        calibration_rotation_min_rad=nz.calibration_rotation_min_rad,
        calibration_rotation_max_rad=nz.calibration_rotation_max_rad,
        cold_start=True,
    )  # magnetic_time_constant_s = 0: the fused heading is the magnetic one
    rate = math.radians(45.0)
    t, q = _yaw_trajectory(rate, 60.0)
    sim = ImuSimulator(noise, np.random.default_rng(9))
    track = sim.step_block(t, q)
    status = track.calibration_status
    assert status[0] == 0 and status[-1] == 3 and np.all(np.diff(status) >= 0)
    done = int(np.argmax(status == 3))
    rotated = rate * (t[done] - t[0]) / 1e9
    assert rotated == pytest.approx(sim._calibration_needed, abs=rate * 0.02)
    assert abs(track.heading_error_rad[0]) > 0 and track.heading_error_rad[done] == 0.0
    # A warm start (the default): the user calibrated before recording.
    warm = simulate_imu(
        t, q, None, np.random.default_rng(9), dataclasses.replace(noise, cold_start=False)
    )
    assert np.all(warm.calibration_status == 3) and np.all(warm.heading_error_rad == 0.0)


def test_simulated_rig_uses_the_configured_model() -> None:
    from handctl.config.rig import SimConfig
    from handctl.sim.world import SimWorld

    def heading_rms(model: str) -> float:
        world = SimWorld(SimConfig(subject="eval-0001", scenario="protocol", imu_model=model), 20.0)
        stream = world.imu_stream("forearm", 100.0, "forearm")
        ticks = [tick for block in iter(stream.next_block, None) for tick in block]
        q_meas = np.array([tk.items["imu"].q_G_S for tk in ticks])
        q_true = np.array([tk.items["truth"].q for tk in ticks])
        err = quaternion_angle(q_meas, q_true)
        return math.degrees(float(np.sqrt(np.mean(err**2))))

    datasheet, measured = heading_rms("datasheet"), heading_rms("measured")
    assert datasheet < 2.0
    assert measured > 1.5 * datasheet
