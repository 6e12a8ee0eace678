"""A BNO055-like inertial measurement unit: absolute orientation, gyroscope and accelerometer.

The simulated sensor reproduces the error sources that the calibration and the global-tracking
EKF (paper Sec. 5.3-5.4) must cope with:

* **orientation** (the chip's NDOF fusion output, ``R_G_S``): white noise plus a heading error
  about G's vertical axis, made of an initial offset per IMU and a slow random walk (the
  magnetometer-referenced heading of a consumer IMU wanders, roll and pitch do not, because
  gravity pins them);
* **gyroscope**: the true angular velocity in the sensor frame, plus a bias that starts at a
  random value and performs a random walk (Eq. 23), plus white noise;
* **accelerometer**: specific force in the sensor frame (gravity reaction plus linear
  acceleration), plus a slowly wandering bias and white noise.

Generation is block-wise: :class:`ImuSimulator` keeps the bias, the heading error and the last
samples needed for finite differences between calls, and draws each noise process from its own
random stream, so any split of a trajectory into blocks gives bit-identical output to one call
over the whole trajectory (the recorder generates about one second at a time).

Two error models (``[sim] imu_model`` of the rig, :data:`IMU_MODELS`):

* ``"measured"`` (the default since issue 26) and ``"measured-cold"``: the fused heading as
  BNO055 users measure it.
  Each take is a power-on, so every IMU draws its errors afresh. The figures and where they come
  from:

  - **power-on heading offset**, 3° (1σ): a turntable test of the fused yaw returning to the same
    stop point gave about ±3° 1σ repeatability (Adafruit forum, "BNO055 Possible use in
    +/- 1.0 deg pointing system", 2017); users who restore a saved calibration profile after a
    power cycle still read headings tens of degrees apart (Bosch Sensortec community, "BNO055
    heading wrong after calibration recall", 2022: 160° vs 114° for the same direction);
  - **heading that behaves like integrated gyro once moving**: while the sensor turns, the
    fused heading follows the gyro, with a rate bias (0.1 °/s, 1σ, per power-on) and a gain
    error on the vertical rate (2 %, 1σ); "turn through 360 degrees ... the heading can be up to
    30 degrees wrong" (Bosch community, "BNO055 unreliable calibration & heading readings",
    2022: 8 %, the tail of the gain error). At rest the heading does not drift (the Bosch
    moderator in "BNO055 Heading Drifts": a stationary sensor's heading drifting is "very
    unlikely" unless the field changes);
  - **the magnetometer pulls the heading back**, slowly: the fused heading relaxes towards the
    magnetic heading with a time constant of 30 s (users see "a few minutes" for the heading to
    come close after a restored profile, Bosch community 2022; a lag of tens of seconds is the
    part that matters over a take; our estimate, not a published figure);
  - **magnetic disturbance episodes** near the body and objects (the rig's own electronics,
    a metal table, a laptop): on average one every 30 s per IMU, 1-6 s long, each bending the
    magnetic heading by 20° (1σ) while it lasts; users report headings "wildly inconsistent ...
    up to a full 180 degrees off" on a drone (PX4-Autopilot PR 21413, 2023), ±20° drift indoors
    (Bosch community 2022), and Bosch's own advice to keep the chip away from currents; the
    sizes here are for a body-worn rig indoors (our estimate within those reports);
  - **calibration status after every power-on**: the magnetometer's calibration status starts
    at 0 and reaches 3 only after the sensor has been turned through enough orientations
    (360-1080° of accumulated rotation here; the datasheet, §3.10-3.11, asks for "a few random
    movements" / a figure-8, and the profile is lost on power-on: "The datasheet documents that
    the sensor requires calibration on every POR", Bosch community "Calibration Status not
    stable"); until then the magnetic heading carries an extra error of 10° (1σ) that fades as
    the calibration progresses (the fused heading "very wrong" until the status is 3, Bosch
    community 2022). :attr:`ImuTrack.calibration_status` holds the 0-3 status. In ``"measured"``
    the user has done this calibration motion after power-on, before recording (Bosch's
    instruction; the take starts at status 3, the power-on heading offset stays); in
    ``"measured-cold"`` the take starts at power-on, and an N-pose held at its start is
    recorded with the magnetometer still uncalibrated;
  - **slow rotations ignored**: the fusion does not follow rotations slower than about 3 °/s
    ("at about 3deg/s the angle and the gyroscope values returned by the fusion are static ...
    above 5-10 deg/s it's working", BoschSensortec/BNO055_SensorAPI issue 12, where Bosch
    confirms "a threshold to prevent drift under small movements"; a robot turning below
    0.35 rad/s saw its orientation freeze, arduino-libraries/Arduino_NineAxesMotion issue 3).
    Below the threshold the vertical part of the rotation is missing from the output; in NDOF
    mode the magnetometer pulls it back, in IMU mode (``fusion_mode="imu"``, no magnetometer)
    it stays missing and the heading is pure integrated gyro.

  The tilt (roll and pitch) stays as in the datasheet model: gravity pins it.

* ``"datasheet"``: the model before issue 26 (1° heading offset, 0.3°/√min heading walk, 0.5°
  white noise), kept so that figures measured with it can be reproduced: with
  ``imu_model = "datasheet"`` every take is bit-identical to the takes recorded before.

The real 9-axis recordings in ``data/broad`` (a research IMU, no on-chip fusion) show gyro noise
and bias changes at the datasheet levels kept here; they have no BNO055 fusion output to compare
the heading against.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import Literal

import numpy as np

from handctl.errors import ConfigError, ShapeError
from handctl.geometry import (
    check_quaternion,
    check_rotation_matrix,
    matrix_from_quaternion,
    quaternion_canonical,
    quaternion_conjugate,
    quaternion_from_matrix,
    quaternion_from_rotvec,
    quaternion_multiply,
    quaternion_normalize,
    rotvec_from_quaternion,
)

STANDARD_GRAVITY_M_S2 = 9.80665
"""Magnitude of gravity used by the simulator, m/s² (standard gravity)."""

IMU_RATE_HZ = 100.0
"""Nominal output rate of the simulated IMUs, Hz (the BNO055's fusion output rate)."""

IMU_MODELS: tuple[str, ...] = ("measured", "measured-cold", "datasheet")
"""Names of the error models (module docstring): what BNO055 users measure, once the user has
done the calibration motion after power-on (the default) or with the take starting at power-on
(``measured-cold``), and the datasheet-level model used before issue 26."""

_NS_PER_S = 1e9


@dataclass(frozen=True)
class ImuNoise:
    """Error model of one IMU; defaults describe a BNO055 in NDOF fusion mode at 100 Hz as its
    users measure it (the ``"measured"`` model of the module docstring, which cites each
    figure); :meth:`datasheet` gives the model before issue 26.

    White-noise levels are per-sample standard deviations at :data:`IMU_RATE_HZ`; random walks
    are given as the standard deviation growth per square-root second, so their variance grows
    linearly with time whatever the sampling rate.
    """

    orientation_noise_rad: float = math.radians(0.5)
    """Per-axis standard deviation of the white rotation-vector noise on the fused orientation,
    rad (0.5° per axis, i.e. about 0.87° RMS total angle; Bosch quotes about 1° heading and
    less for roll and pitch)."""
    heading_offset_std_rad: float = math.radians(3.0)
    """Standard deviation of the constant heading error about G's z axis drawn at power-on, rad
    (3°: the turntable repeatability users measure; 1° in the datasheet model)."""
    heading_random_walk_rad_per_sqrt_s: float = math.radians(0.3) / math.sqrt(60.0)
    """Heading random walk about G's z axis, rad/√s (the heading error's standard deviation
    grows by 0.3° in the first minute, 0.95° after ten)."""
    gyro_noise_rad_s: float = math.radians(0.1)
    """Per-axis white gyroscope noise per sample, rad/s (BNO055 noise density
    0.014 °/s/√Hz over a 50 Hz bandwidth ≈ 0.1 °/s; a real research IMU in ``data/broad``
    shows about 0.06 °/s at the same bandwidth)."""
    gyro_bias_std_rad_s: float = math.radians(0.5)
    """Per-axis standard deviation of the initial gyroscope bias, rad/s (BNO055 zero-rate
    offset is specified as ±1 °/s)."""
    gyro_bias_random_walk_rad_s_per_sqrt_s: float = math.radians(0.002)
    """Per-axis gyroscope bias random walk, rad/s/√s (0.002 °/s/√s: about 0.025 °/s of bias
    change over 150 s; the real IMU in ``data/broad`` changes by 0.003-0.03 °/s over 150 s)."""
    accel_noise_m_s2: float = 0.012
    """Per-axis white accelerometer noise per sample, m/s² (BNO055 noise density
    150 µg/√Hz over the 62.5 Hz bandwidth of fusion mode)."""
    accel_bias_std_m_s2: float = 0.05
    """Per-axis standard deviation of the initial accelerometer bias, m/s² (residual offset
    after the chip's own calibration)."""
    accel_bias_random_walk_m_s2_per_sqrt_s: float = 0.0005
    """Per-axis accelerometer bias random walk, m/s²/√s."""
    gravity_m_s2: float = STANDARD_GRAVITY_M_S2
    """Magnitude of gravity, m/s²; G's z axis points up, so a sensor at rest reads
    +gravity along its axis that points up."""
    heading_rate_bias_std_rad_s: float = math.radians(0.1)
    """Standard deviation of the fused heading's rate bias while the sensor turns, rad/s (drawn
    at power-on; no drift at rest)."""
    heading_gain_error_std: float = 0.02
    """Standard deviation of the fused heading's gain error on the vertical rotation rate
    (dimensionless; 0.02: a full turn ends 7° off)."""
    magnetic_time_constant_s: float = 30.0
    """Time constant with which the fused heading relaxes towards the magnetic heading in NDOF
    mode, s (0: it follows the magnetic heading at once)."""
    disturbance_rate_hz: float = 1.0 / 30.0
    """Mean rate of magnetic disturbance episodes, Hz (a Poisson process per IMU)."""
    disturbance_duration_min_s: float = 1.0
    """Shortest disturbance episode, s (lengths are uniform between min and max)."""
    disturbance_duration_max_s: float = 6.0
    """Longest disturbance episode, s."""
    disturbance_heading_std_rad: float = math.radians(20.0)
    """Standard deviation of the magnetic heading error during an episode, rad."""
    uncalibrated_heading_std_rad: float = math.radians(10.0)
    """Standard deviation of the magnetic heading error at power-on before the magnetometer is
    calibrated, rad; it fades linearly as the calibration progresses."""
    calibration_rotation_min_rad: float = 2.0 * math.pi
    """Least accumulated rotation (integral of the rotation rate's magnitude) the magnetometer
    needs after power-on to reach calibration status 3, rad (uniform between min and max)."""
    calibration_rotation_max_rad: float = 6.0 * math.pi
    """Most accumulated rotation the calibration needs, rad."""
    slow_rotation_threshold_rad_s: float = math.radians(3.0)
    """Rotation rate below which the fusion does not follow the vertical part of a rotation,
    rad/s (0: it follows every rotation)."""
    cold_start: bool = False
    """The take starts at the IMUs' power-on, so the magnetometer calibrates during it (status
    0 at the start); ``False``: the user did the calibration motion after power-on and before
    recording, as Bosch asks (status 3 at the start; the heading offset stays)."""
    fusion_mode: Literal["ndof", "imu"] = "ndof"
    """The chip's fusion mode: ``"ndof"`` (magnetometer pulls the heading towards the magnetic
    heading) or ``"imu"`` (no magnetometer: no pull, no disturbances, heading is integrated
    gyro)."""

    def __post_init__(self) -> None:
        if self.fusion_mode not in ("ndof", "imu"):
            raise ConfigError(
                f"ImuNoise.fusion_mode must be 'ndof' or 'imu', got {self.fusion_mode!r}"
            )
        if not isinstance(self.cold_start, bool):
            raise ConfigError(f"ImuNoise.cold_start must be a bool, got {self.cold_start!r}")
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name in ("fusion_mode", "cold_start"):
                continue
            if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
                raise ConfigError(f"ImuNoise.{f.name} must be a finite number >= 0, got {value!r}")
        if self.disturbance_duration_max_s < self.disturbance_duration_min_s:
            raise ConfigError("ImuNoise.disturbance_duration_max_s must be >= its min")
        if self.calibration_rotation_max_rad < self.calibration_rotation_min_rad:
            raise ConfigError("ImuNoise.calibration_rotation_max_rad must be >= its min")

    @classmethod
    def noiseless(cls) -> ImuNoise:
        """An error model with every noise, bias and drift term set to zero (gravity kept)."""
        keep = ("gravity_m_s2", "fusion_mode", "cold_start")
        return cls(**{f.name: 0.0 for f in fields(cls) if f.name not in keep})

    @classmethod
    def datasheet(cls) -> ImuNoise:
        """The datasheet-level model used before issue 26: a 1° heading offset, the heading walk
        and white noise, none of the fused-heading dynamics of the measured model."""
        return replace(
            cls(),
            heading_offset_std_rad=math.radians(1.0),
            heading_rate_bias_std_rad_s=0.0,
            heading_gain_error_std=0.0,
            magnetic_time_constant_s=0.0,
            disturbance_rate_hz=0.0,
            disturbance_heading_std_rad=0.0,
            uncalibrated_heading_std_rad=0.0,
            calibration_rotation_min_rad=0.0,
            calibration_rotation_max_rad=0.0,
            slow_rotation_threshold_rad_s=0.0,
        )

    @classmethod
    def for_model(cls, name: str) -> ImuNoise:
        """The error model called ``name`` (one of :data:`IMU_MODELS`).

        Raises
        ------
        ConfigError
            If ``name`` is not a known model.
        """
        if name == "measured":
            return cls()
        if name == "measured-cold":
            return cls(cold_start=True)
        if name == "datasheet":
            return cls.datasheet()
        raise ConfigError(f"unknown IMU error model {name!r}; expected one of {IMU_MODELS}")


@dataclass(frozen=True)
class ImuTrack:
    """Measurements of one IMU over T samples, with the simulator's hidden error states.

    Attributes
    ----------
    t_ns : (T,) int64
        Sample timestamps, ns.
    q_G_S : (T, 4) float64
        Measured absolute orientation ``R_G_S`` as unit quaternions (w, x, y, z), w >= 0.
    gyro_S : (T, 3) float64
        Measured angular velocity in the sensor frame, rad/s (truth + bias + noise).
    accel_S : (T, 3) float64
        Measured specific force in the sensor frame, m/s² (gravity reaction + linear
        acceleration + bias + noise).
    gyro_bias_S : (T, 3) float64
        True gyroscope bias at each sample, rad/s (for tests and evaluation only).
    accel_bias_S : (T, 3) float64
        True accelerometer bias at each sample, m/s².
    heading_error_rad : (T,) float64
        True heading error of the orientation output about G's z axis, rad: the measured
        orientation is ``Rz(heading_error) @ R_G_S_true @ exp(white noise)``.
    calibration_status : (T,) int8
        The magnetometer's calibration status 0-3 as the chip reports it (3: calibrated).
    disturbed : (T,) bool
        A magnetic disturbance episode is under way (for tests and evaluation only).
    """

    t_ns: np.ndarray
    q_G_S: np.ndarray
    gyro_S: np.ndarray
    accel_S: np.ndarray
    gyro_bias_S: np.ndarray
    accel_bias_S: np.ndarray
    heading_error_rad: np.ndarray
    calibration_status: np.ndarray
    disturbed: np.ndarray

    def __len__(self) -> int:
        return int(self.t_ns.shape[0])

    @staticmethod
    def concatenate(tracks: list[ImuTrack]) -> ImuTrack:
        """Join consecutive blocks into one track (e.g. the blocks of one stream)."""
        if not tracks:
            raise ValueError("ImuTrack.concatenate needs at least one track")
        return ImuTrack(
            **{
                f.name: np.concatenate([getattr(t, f.name) for t in tracks], axis=0)
                for f in fields(ImuTrack)
            }
        )


def imu_timestamps(duration_s: float, rate_hz: float = IMU_RATE_HZ, t0_ns: int = 0) -> np.ndarray:
    """Uniform sample times of an IMU stream.

    Parameters
    ----------
    duration_s : float
        Length of the stream, s; samples are taken in ``[0, duration_s)``.
    rate_hz : float
        Sampling rate, Hz.
    t0_ns : int
        Time of the first sample, ns.

    Returns
    -------
    (T,) int64
        Timestamps, ns.
    """
    if not (rate_hz > 0 and duration_s >= 0):
        raise ValueError(f"need rate_hz > 0 and duration_s >= 0, got {rate_hz}, {duration_s}")
    n = math.floor(duration_s * rate_hz + 1e-9)
    return t0_ns + np.round(np.arange(n) * (_NS_PER_S / rate_hz)).astype(np.int64)


def _heading_quaternion(psi: np.ndarray) -> np.ndarray:
    """Rotations by ``psi`` (T,) rad about G's z axis as (T, 4) quaternions (w, x, y, z)."""
    q = np.zeros((psi.shape[0], 4))
    q[:, 0] = np.cos(psi / 2.0)
    q[:, 3] = np.sin(psi / 2.0)
    return q


def _orientation_as_quaternion(orientation: np.ndarray, n: int) -> np.ndarray:
    """Validate (T,3,3) matrices or (T,4) quaternions and return (T,4) unit quaternions."""
    o = np.asarray(orientation, dtype=float)
    if o.shape == (n, 3, 3):
        check_rotation_matrix(o, "R_G_S", atol=1e-5)
        return quaternion_canonical(quaternion_from_matrix(o))
    if o.shape == (n, 4):
        return check_quaternion(o, "q_G_S", normalize=True)
    raise ShapeError(f"R_G_S must have shape ({n}, 3, 3) or ({n}, 4), got {o.shape}")


def _check_vectors(v: np.ndarray | None, n: int, name: str) -> np.ndarray | None:
    if v is None:
        return None
    a = np.asarray(v, dtype=float)
    if a.shape != (n, 3):
        raise ShapeError(f"{name} must have shape ({n}, 3), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ShapeError(f"{name} must be finite")
    return a


class ImuSimulator:
    """Stateful generator of one IMU's measurements, block after block.

    Parameters
    ----------
    noise : ImuNoise
        Error model.
    rng : numpy.random.Generator
        Source of randomness; independent child streams are spawned from it for the initial
        states and for each noise process, so the output does not depend on how the
        trajectory is split into blocks.

    Notes
    -----
    Unless given explicitly, the true angular velocity and linear acceleration are derived
    causally from the trajectory, so that a block needs no samples from the future:

    * ``omega_S[k]`` is the constant body-frame rate that carries ``R_G_S[k-1]`` into
      ``R_G_S[k]`` (the mean rate over the last sample interval, half a sample late). Integrating
      the bias- and noise-free gyro therefore reproduces the true orientations exactly.
    * ``a_G[k]`` is the second difference of ``p_G[k-2..k]`` (one sample late).

    The first sample of a stream has no predecessor: its angular velocity is zero, and the
    first two samples have zero linear acceleration (every scripted take starts at rest).
    """

    def __init__(self, noise: ImuNoise, rng: np.random.Generator) -> None:
        self.noise = noise
        (
            init_rng,
            self._orient_rng,
            self._heading_rng,
            self._gyro_rng,
            self._gyro_bias_rng,
            self._accel_rng,
            self._accel_bias_rng,
        ) = rng.spawn(7)
        self._gyro_bias = noise.gyro_bias_std_rad_s * init_rng.standard_normal(3)
        self._accel_bias = noise.accel_bias_std_m_s2 * init_rng.standard_normal(3)
        self._heading = noise.heading_offset_std_rad * float(init_rng.standard_normal())
        # The fused-heading dynamics of the measured model draw from streams of their own
        # (the 8th and 9th children of ``rng``), so the datasheet model's output does not change.
        fusion_init_rng, self._disturbance_rng = rng.spawn(2)
        self._rate_bias = noise.heading_rate_bias_std_rad_s * float(
            fusion_init_rng.standard_normal()
        )
        self._gain_error = noise.heading_gain_error_std * float(fusion_init_rng.standard_normal())
        self._uncalibrated = noise.uncalibrated_heading_std_rad * float(
            fusion_init_rng.standard_normal()
        )
        self._calibration_needed = float(
            fusion_init_rng.uniform(
                noise.calibration_rotation_min_rad, noise.calibration_rotation_max_rad
            )
        )
        # Accumulated rotation since power-on, rad: a warm start has finished its calibration.
        self._rotated = 0.0 if noise.cold_start else self._calibration_needed
        self._fusion_heading: float | None = None  # fused-heading error state, rad
        self._next_episode_ns: int | None = None
        self._episode_end_ns = -1
        self._episode_heading = 0.0
        self._last_t_ns: int | None = None
        self._last_q: np.ndarray | None = None
        # Last two (time, position) pairs, oldest first, for the causal second difference.
        self._p_hist: list[tuple[int, np.ndarray]] = []

    def step_block(
        self,
        t_ns: np.ndarray,
        R_G_S: np.ndarray,
        p_G: np.ndarray | None = None,
        *,
        omega_S: np.ndarray | None = None,
        a_G: np.ndarray | None = None,
    ) -> ImuTrack:
        """Simulate the next block of samples.

        Parameters
        ----------
        t_ns : (T,) int64
            Sample times, ns, strictly increasing and later than the previous block's.
        R_G_S : (T, 3, 3) or (T, 4)
            True sensor orientation: rotation matrices or unit quaternions (w, x, y, z).
        p_G : (T, 3) or None
            True sensor position in G, m; ``None`` means no linear acceleration.
        omega_S : (T, 3) or None
            True angular velocity in the sensor frame, rad/s, if known analytically;
            otherwise derived from ``R_G_S``.
        a_G : (T, 3) or None
            True linear acceleration in G, m/s², if known analytically; otherwise derived from
            ``p_G``. Takes precedence over ``p_G``.

        Returns
        -------
        ImuTrack
            The block's measurements and hidden error states.
        """
        t = np.asarray(t_ns)
        if t.ndim != 1 or t.shape[0] == 0 or not np.issubdtype(t.dtype, np.integer):
            raise ShapeError(f"t_ns must be a non-empty 1-D integer array, got {t.dtype} {t.shape}")
        t = t.astype(np.int64)
        n = t.shape[0]
        prev_t = self._last_t_ns
        t_full = t if prev_t is None else np.concatenate([[prev_t], t])
        if np.any(np.diff(t_full) <= 0):
            raise ValueError("t_ns must be strictly increasing and continue the previous block")
        q_true = _orientation_as_quaternion(R_G_S, n)
        omega = _check_vectors(omega_S, n, "omega_S")
        acc_lin = _check_vectors(a_G, n, "a_G")
        pos = _check_vectors(p_G, n, "p_G")

        # Sample intervals, s; the very first sample of a stream has none (0).
        dt = np.diff(t_full).astype(float) / _NS_PER_S
        if prev_t is None:
            dt = np.concatenate([[0.0], dt])
        sqrt_dt = np.sqrt(dt)

        if omega is None:
            omega = self._causal_rate(q_true, dt)
        if acc_lin is None:
            acc_lin = self._causal_acceleration(t, pos)

        nz = self.noise
        walk = self._accumulate(
            np.array([self._heading]),
            nz.heading_random_walk_rad_per_sqrt_s * sqrt_dt * self._heading_rng.standard_normal(n),
        )
        gyro_bias = self._accumulate(
            self._gyro_bias,
            nz.gyro_bias_random_walk_rad_s_per_sqrt_s
            * sqrt_dt[:, None]
            * self._gyro_bias_rng.standard_normal((n, 3)),
        )
        accel_bias = self._accumulate(
            self._accel_bias,
            nz.accel_bias_random_walk_m_s2_per_sqrt_s
            * sqrt_dt[:, None]
            * self._accel_bias_rng.standard_normal((n, 3)),
        )
        orient_noise = nz.orientation_noise_rad * self._orient_rng.standard_normal((n, 3))
        gyro_noise = nz.gyro_noise_rad_s * self._gyro_rng.standard_normal((n, 3))
        accel_noise = nz.accel_noise_m_s2 * self._accel_rng.standard_normal((n, 3))

        R_G_S_true = matrix_from_quaternion(q_true)
        vertical_rate = np.einsum("tj,tj->t", R_G_S_true[:, 2, :], omega)
        fusion, status, disturbed = self._fused_heading(
            t, dt, np.linalg.norm(omega, axis=-1), vertical_rate
        )
        heading = walk + fusion

        q_meas = quaternion_multiply(
            quaternion_multiply(_heading_quaternion(heading), q_true),
            quaternion_from_rotvec(orient_noise),
        )
        q_meas = quaternion_canonical(quaternion_normalize(q_meas))

        R_S_G = np.swapaxes(R_G_S_true, -1, -2)
        specific_force_G = acc_lin + np.array([0.0, 0.0, nz.gravity_m_s2])
        accel = np.einsum("tij,tj->ti", R_S_G, specific_force_G) + accel_bias + accel_noise
        gyro = omega + gyro_bias + gyro_noise

        self._heading = float(walk[-1])
        self._gyro_bias = gyro_bias[-1].copy()
        self._accel_bias = accel_bias[-1].copy()
        self._last_t_ns = int(t[-1])
        self._last_q = q_true[-1].copy()
        return ImuTrack(
            t_ns=t,
            q_G_S=q_meas,
            gyro_S=gyro,
            accel_S=accel,
            gyro_bias_S=gyro_bias,
            accel_bias_S=accel_bias,
            heading_error_rad=heading,
            calibration_status=status,
            disturbed=disturbed,
        )

    def _fused_heading(
        self, t: np.ndarray, dt: np.ndarray, rate: np.ndarray, vertical_rate: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The fused-heading error of the measured model, sample by sample.

        Parameters
        ----------
        t : (T,) int64
            Sample times, ns.
        dt : (T,) float
            Sample intervals, s (0 for the first sample of the stream).
        rate : (T,) float
            Magnitude of the true angular velocity, rad/s.
        vertical_rate : (T,) float
            Its component about G's vertical axis, rad/s.

        Returns
        -------
        fusion : (T,) float
            Heading error added to the offset and walk, rad::

                e_k = a_k e_{k-1} + (1 - a_k) m_k + d_k,   a_k = exp(-dt_k / tau)

            ``m`` the magnetic heading's error (uncalibrated part plus disturbance episode),
            ``d`` what the fusion gets wrong of the rotation in the step: all of its vertical
            part below the slow-rotation threshold, else the gain error and the rate bias.
            In IMU mode ``a = 1``; with ``tau = 0`` the heading is the magnetic one.
        status : (T,) int8
            Magnetometer calibration status 0-3.
        disturbed : (T,) bool
            A disturbance episode is under way.
        """
        nz = self.noise
        n = t.shape[0]
        fusion = np.empty(n)
        status = np.empty(n, np.int8)
        disturbed = np.zeros(n, bool)
        ndof = nz.fusion_mode == "ndof"
        tau = nz.magnetic_time_constant_s
        if self._next_episode_ns is None:
            self._next_episode_ns = int(t[0]) + self._episode_wait_ns()
        e = self._fusion_heading
        for k in range(n):
            tk = int(t[k])
            self._rotated += float(rate[k] * dt[k])
            progress = (
                1.0
                if self._rotated >= self._calibration_needed
                else self._rotated / self._calibration_needed
            )
            status[k] = min(3, int(3.0 * progress))
            m = self._uncalibrated * (1.0 - progress)
            if ndof and tk >= self._next_episode_ns:
                length = self._disturbance_rng.uniform(
                    nz.disturbance_duration_min_s, nz.disturbance_duration_max_s
                )
                self._episode_end_ns = tk + round(length * _NS_PER_S)
                self._episode_heading = nz.disturbance_heading_std_rad * float(
                    self._disturbance_rng.standard_normal()
                )
                self._next_episode_ns = self._episode_end_ns + self._episode_wait_ns()
            if ndof and tk < self._episode_end_ns:
                m += self._episode_heading
                disturbed[k] = True
                status[k] = min(status[k], 1)  # the chip drops its calibration level
            if e is None:
                e = m  # at power-on the fusion starts from the magnetic heading
            else:
                if rate[k] < nz.slow_rotation_threshold_rad_s:
                    d = -vertical_rate[k] * dt[k]
                else:
                    d = (self._gain_error * vertical_rate[k] + self._rate_bias) * dt[k]
                if not ndof:
                    a = 1.0
                elif tau > 0:
                    a = math.exp(-dt[k] / tau)
                else:
                    a = 0.0
                e = a * e + (1.0 - a) * m + d
            fusion[k] = e
        self._fusion_heading = e
        return fusion, status, disturbed

    def _episode_wait_ns(self) -> int:
        """Time to the next disturbance episode, ns (exponential; never when the rate is 0)."""
        rate = self.noise.disturbance_rate_hz
        if rate <= 0:
            return 2**62
        return round(self._disturbance_rng.exponential(1.0 / rate) * _NS_PER_S)

    @staticmethod
    def _accumulate(start: np.ndarray, increments: np.ndarray) -> np.ndarray:
        """Random-walk states ``start + cumsum(increments)``, summed strictly left to right so
        that splitting the walk into blocks changes no bit."""
        stacked = np.concatenate([start[None, ...], increments.reshape(-1, *start.shape)])
        return np.cumsum(stacked, axis=0)[1:].reshape(increments.shape)

    def _causal_rate(self, q_true: np.ndarray, dt: np.ndarray) -> np.ndarray:
        """Body-frame angular velocity (T, 3) rad/s carrying each orientation's predecessor
        into it; zero for the first sample of the stream."""
        if self._last_q is None:
            prev = q_true[:-1]
        else:
            prev = np.concatenate([[self._last_q], q_true[:-1]])
        rate = np.zeros_like(q_true[:, :3])
        first = 1 if self._last_q is None else 0
        if prev.shape[0] > 0 and q_true.shape[0] > first:
            rel = quaternion_canonical(
                quaternion_multiply(quaternion_conjugate(prev), q_true[first:])
            )
            rate[first:] = rotvec_from_quaternion(rel) / dt[first:, None]
        return rate

    def _causal_acceleration(self, t: np.ndarray, pos: np.ndarray | None) -> np.ndarray:
        """Linear acceleration in G (T, 3) m/s² from the causal second difference of the
        positions; zero where fewer than two earlier positions are known."""
        n = t.shape[0]
        if pos is None:
            self._p_hist = []
            return np.zeros((n, 3))
        hist_t = np.array([h[0] for h in self._p_hist], dtype=np.int64)
        hist_p = np.array([h[1] for h in self._p_hist]).reshape(-1, 3)
        all_t = np.concatenate([hist_t, t])
        pp = np.concatenate([hist_p, pos])
        m = hist_t.shape[0]
        acc = np.zeros((n, 3))
        if all_t.shape[0] >= 3:
            # Differences of integer times first: absolute epoch times in float lose precision.
            step = np.diff(all_t).astype(float) / _NS_PER_S
            v = np.diff(pp, axis=0) / step[:, None]
            mid = 0.5 * (step[1:] + step[:-1])
            a = np.diff(v, axis=0) / mid[:, None]  # a[j] belongs to sample j + 2 of all_t
            start = max(0, 2 - m)
            acc[start:] = a[start + m - 2 :]
        self._p_hist = [(int(ti), pi.copy()) for ti, pi in zip(all_t[-2:], pp[-2:], strict=True)]
        return acc


def simulate_imu(
    t_ns: np.ndarray,
    R_G_S: np.ndarray,
    p_G: np.ndarray | None,
    rng: np.random.Generator,
    noise: ImuNoise | None = None,
    *,
    omega_S: np.ndarray | None = None,
    a_G: np.ndarray | None = None,
) -> ImuTrack:
    """Simulate one IMU over a whole trajectory (one block of :class:`ImuSimulator`).

    Parameters
    ----------
    t_ns : (T,) int64
        Sample times, ns, strictly increasing.
    R_G_S : (T, 3, 3) or (T, 4)
        True sensor orientations: rotation matrices or unit quaternions (w, x, y, z).
    p_G : (T, 3) or None
        True sensor positions in G, m; ``None`` means no linear acceleration.
    rng : numpy.random.Generator
        Source of randomness (same seed → same output as the block-wise simulator).
    noise : ImuNoise, optional
        Error model; BNO055 defaults when omitted.
    omega_S, a_G : (T, 3), optional
        Analytic true angular velocity (sensor frame, rad/s) and linear acceleration
        (G, m/s²); derived from the trajectory when omitted (see :class:`ImuSimulator`).

    Returns
    -------
    ImuTrack
        Measurements and hidden error states.
    """
    sim = ImuSimulator(ImuNoise() if noise is None else noise, rng)
    return sim.step_block(t_ns, R_G_S, p_G, omega_S=omega_S, a_G=a_G)
