"""Global hand tracking: the EKF of paper Sec. 5.4 (Eq. 17-27) over hand position and three IMUs.

State (Eq. 17-18), nominal part::

    x = [p, y_head, y_upper_arm, y_forearm],   y = (q, omega, b)

* ``p`` (3,), m: the hand (wrist) position in the camera frame ``Sc``;
* ``q`` (4,): the IMU's absolute orientation as a unit quaternion (w, x, y, z). The paper calls
  it "the rotation from G to the sensor frame"; its Eq. 21 (``q_t = (I + dt/2 Omega(omega))
  q_{t-1}`` with ``omega`` in the sensor frame) is ``q_t = q_{t-1} ⊗ (1, omega dt / 2)``, which
  is the kinematics of the sensor-to-global rotation. handctl's name for that is ``R_G_S``
  (maps sensor coordinates to G, docs/conventions.md §3), and that is what ``q`` holds here;
* ``omega`` (3,), rad/s: angular velocity in the sensor frame; ``b`` (3,), rad/s: gyro bias.

Beyond the paper, a **heading bias** ``h`` (rad) per IMU: the IMU's fused orientation output is
``Rz(h) R_G_S``, ``R_G_S`` its true orientation (``Rz`` a rotation about G's vertical). The
paper takes the output as ``R_G_S`` plus white noise; a BNO055's heading is off by a few degrees
after each power-on and wanders while it moves and near magnetic disturbances
(``handctl/sim/imu_model.py`` cites what users measure). Eq. 26 then measures ``Rz(h) R``; the
gyro tells ``R``'s motion, the camera (through the skeleton, Eq. 20 and 25) tells its absolute
heading, so ``h`` is learnt while the hand is seen and carried through occlusions (a random
walk). With a zero prior and zero random walk (``EkfNoise.heading_bias_*``) the filter is the
paper's.

Error state and covariance. The quaternions are handled multiplicatively (an error-state EKF):
the covariance ``P`` (33, 33) is over ``[dp, (dtheta, domega, db) x 3, dh x 3]`` with a 3-dof
attitude error per IMU defined in G, ``R_true = Exp(dtheta) R_nominal`` (a rotation vector,
rad). The paper's additive 4-vector (Eq. 21 with ``e^q``) has a covariance of rank 3 on a 4-D
vector (the unit-norm direction has no variance), so a 4x4 block is singular up to the process
noise and is pushed off the unit sphere by every additive correction; the 3-dof error has a
full-rank block and corrections that stay rotations. To first order they are the same filter:
for a unit ``q``, ``q ⊗ (1, dtheta_S / 2) = q + (1/2) Xi(q) dtheta_S`` with ``Xi`` (4x3) of
orthonormal columns spanning the tangent space of the unit sphere at ``q``, so Eq. 21's additive
error is ``e^q = (1/2) Xi(q) R_S_G dtheta`` and ``P_qq = (1/4) Xi R_S_G P_thth R_G_S Xi^T``; the
Jacobians of Eq. 21 and of Eq. 26 map the same way and the updates agree to first order in the
error.

Process model (Eq. 19-23), per step of ``dt`` seconds:

* ``q_t = normalize((I + dt/2 Omega(omega)) q_{t-1})`` (Eq. 21, first order, renormalised);
* ``omega_t = omega_{t-1} + e^omega`` (Eq. 22), ``b_t = b_{t-1} + e^b`` (Eq. 23);
* ``p_t = chain(q_t) + lambda (p_{t-1} - chain(q_{t-1})) + e^p`` with ``lambda = exp(-dt/tau)``.
  ``chain`` is the skeleton of Eq. 20 (wrist in the camera frame from the three orientations and
  the subject's calibration). With ``tau = 0`` this is exactly Eq. 20 (``p_t = chain(q_t) +
  e^p``, white ``e^p``). The skeleton's error is not white, though (wrong segment lengths,
  mounting and heading errors change slowly with the pose), so by default the difference
  ``p - chain(q)`` is a first-order Gauss-Markov process with correlation time ``tau`` and
  stationary standard deviation ``EkfNoise.chain_std_m``: what the camera taught the filter
  about the skeleton's error survives between camera frames and fades out of view. ``p`` is
  still a function of the orientations plus ``e^p``, not an independent random walk. (With
  white ``e^p`` the camera's correction of ``p`` is overwritten by the next IMU predict and
  only the small orientation corrections remain: on a simulated 24 s take with N-pose
  mountings the fused error in view is 7.2 cm against the skeleton's 7.3 cm; with the default
  ``tau`` it is 0.5 cm, and 3.0 cm against 6.5 cm while the camera does not see the hand.)

Measurements (Eq. 24-27): each IMU's orientation (Eq. 26, residual ``Log(R_meas R^T Rz(h)^T)``
on the manifold; noise in G, heading separate from tilt), each IMU's gyro ``omega + b`` (Eq. 27) and
the camera's hand position ``p`` (Eq. 25) with standard deviation ``sigma(alpha) = sigma_0 /
max(alpha, alpha_min)`` per axis, gated by its Mahalanobis distance. All covariance updates use
the Joseph form. The trunk is static (``R_G_Bt`` is part of the calibration).

:mod:`handctl.fusion.reference_ekf` implements the same filter plainly, with numerical
Jacobians, for tests and the benchmark.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, fields

import numpy as np
from numpy.typing import ArrayLike

from handctl.body.skeleton import SegmentLengths, segment_vectors, wrist_in_camera
from handctl.errors import ConfigError, ShapeError
from handctl.geometry.checks import FloatArray, check_rotation_matrix, check_shape
from handctl.geometry.rotations import rotation_z

LOCATIONS: tuple[str, ...] = ("head", "upper_arm", "forearm")
"""IMU locations in state order (Eq. 18: ``y^h, y^u, y^f``)."""

STATE_DIM = 33
"""Size of the error state: ``dp`` (3), ``(dtheta, domega, db)`` (3 + 3 + 3) per IMU, then the
three IMUs' heading biases ``dh`` (1 each)."""

_NS_PER_S = 1e9
_I3 = np.eye(3)
_I3.setflags(write=False)


def p_slice() -> slice:
    """Error-state indices of the hand position ``dp`` (camera frame, m)."""
    return slice(0, 3)


def imu_slices(location: str) -> tuple[slice, slice, slice]:
    """Error-state indices of one IMU's attitude error (rad, in G), rate (rad/s) and bias (rad/s).

    Parameters
    ----------
    location : str
        One of :data:`LOCATIONS`.

    Returns
    -------
    (slice, slice, slice)
        ``dtheta``, ``domega``, ``db``.
    """
    k = _location_index(location)
    o = 3 + 9 * k
    return slice(o, o + 3), slice(o + 3, o + 6), slice(o + 6, o + 9)


def heading_index(location: str) -> int:
    """Error-state index of one IMU's heading bias (rad, about G's vertical axis)."""
    return 30 + _location_index(location)


def _location_index(location: str) -> int:
    try:
        return LOCATIONS.index(location)
    except ValueError:
        raise ValueError(f"IMU location must be one of {LOCATIONS}, got {location!r}") from None


# -- inputs ------------------------------------------------------------------------------------


def _rotation_field(value: ArrayLike, name: str) -> FloatArray:
    R = check_rotation_matrix(check_shape(value, (3, 3), name), name, atol=1e-5)
    if R.shape != (3, 3):
        raise ShapeError(f"{name} must have shape (3, 3), got {R.shape}")
    out = np.array(R, dtype=np.float64)
    out.setflags(write=False)
    return out


@dataclass(frozen=True)
class BodyCalibration:
    """What the EKF's skeleton (Eq. 20) needs to know about the subject and the rig.

    Rotation names follow docs/conventions.md §3: ``R_a_b`` maps frame-b coordinates to frame a.

    Attributes
    ----------
    segments : SegmentLengths
        ``l1..l6`` (AB, BC, CD, DE, EF, FG), m: auto-calibrated (Sec. 5.3.2) or tape-measured.
    R_Bh_Sh, R_Bu_Su, R_Bf_Sf : ndarray, shape (3, 3)
        IMU mounting rotations, sensor to body frame (N-pose calibration, Eq. 9).
    R_Sh_Sc : ndarray, shape (3, 3)
        Camera to head-IMU rotation (AprilTag calibration, Eq. 14-15).
    R_G_Bt : ndarray, shape (3, 3)
        Trunk to global, measured offline; the trunk is static (Sec. 5.1).
    """

    segments: SegmentLengths
    R_Bh_Sh: FloatArray
    R_Bu_Su: FloatArray
    R_Bf_Sf: FloatArray
    R_Sh_Sc: FloatArray
    R_G_Bt: FloatArray

    def __post_init__(self) -> None:
        if not isinstance(self.segments, SegmentLengths):
            raise TypeError(
                f"segments must be a SegmentLengths, got {type(self.segments).__name__}"
            )
        for name in ("R_Bh_Sh", "R_Bu_Su", "R_Bf_Sf", "R_Sh_Sc", "R_G_Bt"):
            object.__setattr__(self, name, _rotation_field(getattr(self, name), name))


@dataclass(frozen=True)
class EkfNoise:
    """Noise model of the global EKF. Defaults follow the simulated BNO055 of
    ``handctl/sim/imu_model.py`` (the magnitudes, not the module) and a depth hand position
    good to about 1 cm.

    Standard deviations; white measurement noise per sample, random walks per square-root
    second (their variance grows linearly with time whatever the rate).
    """

    orientation_tilt_std_rad: float = math.radians(0.5)
    """Orientation measurement noise about G's horizontal axes, rad (BNO055 fusion output:
    0.5° white noise; roll and pitch are pinned by gravity)."""
    orientation_heading_std_rad: float = math.radians(1.1)
    """Orientation measurement noise about G's vertical axis, rad: the 0.5° white noise plus
    about 1° of heading error treated as white, so that the camera and the gyro weigh more on
    the heading than on the tilt (the slowly varying heading error of a BNO055, several
    degrees, is the heading-bias state's: ``heading_bias_*``)."""
    gyro_noise_std_rad_s: float = math.radians(0.1)
    """Gyro white noise per sample, rad/s (Eq. 27's ``v^omega``; BNO055 about 0.1°/s)."""
    gyro_bias_initial_std_rad_s: float = math.radians(1.0)
    """Prior standard deviation of each gyro bias component, rad/s (BNO055 zero-rate offset
    ±1°/s)."""
    gyro_bias_random_walk_rad_s_per_sqrt_s: float = math.radians(0.002)
    """Bias random walk ``e^b`` (Eq. 23), rad/s/√s."""
    angular_rate_random_walk_rad_s_per_sqrt_s: float = 5.0
    """Angular-velocity random walk ``e^omega`` (Eq. 22), rad/s/√s: arm and head angular
    accelerations of tens of rad/s²."""
    attitude_random_walk_rad_per_sqrt_s: float = math.radians(0.1)
    """Attitude process noise ``e^q`` (Eq. 21), rad/√s: the first-order integration's error and
    the angular acceleration within a step. Small, so that the orientation measurements and the
    integrated gyro tell the bias apart (0.5°/√s slows the bias estimate several times)."""
    chain_std_m: float = 0.04
    """Stationary standard deviation of the skeleton's error ``p - chain(q)`` per axis, m
    (``e^p`` of Eq. 20): segment-length, mounting and heading errors of the calibration (an
    N-pose mounting a few degrees off and 1 cm segment errors give about 5 cm in 3-D)."""
    chain_correlation_s: float = 20.0
    """Correlation time ``tau`` of ``p - chain(q)``, s; 0 gives the paper's white ``e^p``. The
    skeleton's error comes from constant calibration errors seen through a slowly changing pose:
    on simulated takes it changes by about 2 cm in 4 s, which a 5 cm process explains with tau
    of tens of seconds."""
    camera_std_m: float = 0.006
    """Camera hand-position noise ``sigma_0`` per axis at confidence ``alpha = 1``, m (about
    1 cm in 3-D, the depth network's held-out mean joint error)."""
    camera_alpha_min: float = 0.05
    """Floor of ``alpha`` in ``sigma(alpha) = sigma_0 / max(alpha, alpha_min)`` (at most
    ``sigma_0 / alpha_min`` = 20 cm by default)."""
    heading_bias_initial_std_rad: float = math.radians(3.0)
    """Prior standard deviation of each IMU's heading bias ``h`` (the fused orientation output
    is ``Rz(h) R_G_S``), rad: the BNO055's power-on heading repeatability (3° 1σ,
    ``handctl/sim/imu_model.py``). 0 together with a zero random walk gives the filter without
    heading-bias states."""
    heading_bias_random_walk_rad_per_sqrt_s: float = math.radians(0.5)
    """Random walk of the heading biases, rad/√s: the fused heading follows the gyro while the
    sensor turns (rate bias, gain error), is pulled by magnetic disturbances and by the
    magnetometer's recalibration; 0.5°/√s lets the camera re-teach a few degrees within
    seconds of seeing the hand, and holds the estimate through an occlusion."""
    camera_gate_chi2: float = 16.27
    """Mahalanobis gate on the camera innovation (squared distance): 99.9 % of chi² with 3
    degrees of freedom; ``inf`` accepts everything."""

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            ok = isinstance(value, int | float) and not isinstance(value, bool)
            if ok and f.name == "camera_gate_chi2":
                ok = value > 0 and not math.isnan(value)
            elif ok:
                ok = math.isfinite(value) and value >= 0
            if not ok:
                raise ConfigError(f"EkfNoise.{f.name} must be a finite number >= 0, got {value!r}")
            object.__setattr__(self, f.name, float(value))
        for name in (
            "orientation_tilt_std_rad",
            "orientation_heading_std_rad",
            "gyro_noise_std_rad_s",
            "camera_std_m",
        ):
            if getattr(self, name) <= 0:
                raise ConfigError(f"EkfNoise.{name} must be positive, got {getattr(self, name)}")
        if not 0 < self.camera_alpha_min <= 1:
            raise ConfigError(
                f"EkfNoise.camera_alpha_min must be in (0, 1], got {self.camera_alpha_min}"
            )

    def camera_sigma_m(self, alpha: float) -> float:
        """Per-axis standard deviation of the camera hand position at confidence ``alpha``, m.

        ``sigma(alpha) = camera_std_m / max(alpha, camera_alpha_min)``: the depth estimate of the
        two wrist nodes is as good as ``camera_std_m`` when confident and its weight falls as
        ``alpha**2`` (the information) when it is not.
        """
        return self.camera_std_m / max(float(alpha), self.camera_alpha_min)

    def orientation_covariance_G(self) -> FloatArray:
        """Covariance of the orientation residual (rotation vector in G), shape (3, 3), rad²."""
        t, h = self.orientation_tilt_std_rad**2, self.orientation_heading_std_rad**2
        return np.diag([t, t, h])


def _vector(value: ArrayLike, n: int, name: str) -> FloatArray:
    """A finite float64 vector of shape (n,), else ShapeError (light: called at 100 Hz)."""
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ShapeError(f"{name} must be a numeric array, got {type(value).__name__}") from exc
    if a.shape != (n,):
        raise ShapeError(f"{name} must have shape ({n},), got {a.shape}")
    if not np.isfinite(a).all():
        raise ShapeError(f"{name} must be finite")
    return a


def _unit_quaternion(value: ArrayLike, name: str) -> FloatArray:
    q = _vector(value, 4, name)
    norm = math.sqrt(float(q @ q))
    if norm < 1e-6:
        raise ValueError(f"{name} must have non-zero norm")
    return q / norm


@dataclass(frozen=True)
class ImuReading:
    """One sample of one IMU.

    Attributes
    ----------
    q_G_S : ndarray, shape (4,)
        Absolute orientation ``R_G_S`` (w, x, y, z); normalised on construction.
    gyro_S : ndarray, shape (3,), rad/s
        Angular velocity in the sensor frame (``omega + b + noise``).
    """

    q_G_S: FloatArray
    gyro_S: FloatArray

    def __post_init__(self) -> None:
        object.__setattr__(self, "q_G_S", _unit_quaternion(self.q_G_S, "q_G_S"))
        object.__setattr__(self, "gyro_S", _vector(self.gyro_S, 3, "gyro_S"))


@dataclass(frozen=True)
class ImuReadings:
    """One reading of each of the three IMUs at one time: what the filter starts from.

    Attributes
    ----------
    t_ns : int
        Time of the readings, ns (the filter's clock starts here).
    head, upper_arm, forearm : ImuReading
    """

    t_ns: int
    head: ImuReading
    upper_arm: ImuReading
    forearm: ImuReading

    def __post_init__(self) -> None:
        if not isinstance(self.t_ns, int | np.integer) or isinstance(self.t_ns, bool):
            raise TypeError(f"t_ns must be an integer (ns), got {self.t_ns!r}")
        object.__setattr__(self, "t_ns", int(self.t_ns))
        for loc in LOCATIONS:
            if not isinstance(getattr(self, loc), ImuReading):
                raise TypeError(f"ImuReadings.{loc} must be an ImuReading")

    def as_dict(self) -> dict[str, ImuReading]:
        """``{location: reading}`` in :data:`LOCATIONS` order."""
        return {loc: getattr(self, loc) for loc in LOCATIONS}


@dataclass(frozen=True)
class CameraReading:
    """The camera's hand position (mean of the two wrist nodes, Sec. 5.2) and its confidence.

    Attributes
    ----------
    p_Sc : ndarray, shape (3,), m
        Hand position in the camera frame.
    alpha : float
        Depth confidence of the two wrist nodes (Eq. 7), in [0, 1].
    """

    p_Sc: FloatArray
    alpha: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "p_Sc", _vector(self.p_Sc, 3, "p_Sc"))
        object.__setattr__(self, "alpha", _alpha(self.alpha))


def _alpha(alpha: float) -> float:
    try:
        a = float(alpha)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"alpha must be a number in [0, 1], got {alpha!r}") from exc
    if not 0.0 <= a <= 1.0:
        raise ValueError(f"alpha must be in [0, 1], got {a}")
    return a


@dataclass(frozen=True)
class Innovation:
    """Diagnostics of the last measurement update.

    Attributes
    ----------
    kind : str
        ``"imu"`` (orientation and gyro of one IMU) or ``"camera"``.
    location : str | None
        The IMU's location, ``None`` for the camera.
    residual : ndarray, shape (m,)
        Innovation ``z - h(x)``: for an IMU ``[Log(R_meas R^T) (rad, G), gyro - omega - b
        (rad/s)]``, for the camera ``z - p`` (m).
    S : ndarray, shape (m, m)
        Innovation covariance.
    nis : float
        Normalised innovation squared ``residual^T S^-1 residual``.
    accepted : bool
        False when the Mahalanobis gate rejected a camera measurement (the state is unchanged).
    """

    kind: str
    location: str | None
    residual: FloatArray
    S: FloatArray
    nis: float
    accepted: bool


@dataclass(frozen=True)
class GlobalEstimate:
    """The filter's estimate after :meth:`GlobalEkf.step`.

    Attributes
    ----------
    t_ns : int
        Time of the estimate, ns.
    p_Sc : ndarray, shape (3,), m
        Fused hand position in the camera frame.
    p_cov : ndarray, shape (3, 3), m²
        Its covariance.
    camera_accepted : bool | None
        Whether the step's camera measurement passed the gate; ``None`` if it had none.
    """

    t_ns: int
    p_Sc: FloatArray
    p_cov: FloatArray
    camera_accepted: bool | None = field(default=None)


# -- the skeleton of Eq. 20 --------------------------------------------------------------------


def chain_position_Sc(
    R_G_Sh: ArrayLike,
    R_G_Su: ArrayLike,
    R_G_Sf: ArrayLike,
    calibration: BodyCalibration,
    heading_bias_rad: ArrayLike | None = None,
) -> FloatArray:
    """Hand (wrist) position in the camera frame from the three IMU orientations alone.

    Eq. 20 without noise (the IMU-only skeleton baseline of Fig. 14, ``imu_auto`` or
    ``imu_manual`` depending on the calibration's segments)::

        p = R_Sc_G (R_G_Bh AC^Bh + R_G_Bt CE^Bt + R_G_Bu EF^Bu + R_G_Bf FG^Bf)
        R_Sc_G = R_Sh_Sc^T R_G_Sh^T,  R_G_Bh = R_G_Sh R_Bh_Sh^T,  R_G_Bu = R_G_Su R_Bu_Su^T, ...

    With ``heading_bias_rad`` the orientations are first corrected by the heading biases the
    filter estimates (:meth:`GlobalEkf.heading_bias`: an IMU's output is ``Rz(h) R_G_S``, so
    ``R_G_S = Rz(-h) R_meas``): the IMU-only skeleton with the IMUs' headings as last taught
    by the camera (the ``*_headed`` figures of ``metrics.json``).

    Parameters
    ----------
    R_G_Sh, R_G_Su, R_G_Sf : array_like, shape (3, 3) or (T, 3, 3)
        Head, upper-arm and forearm IMU orientations (sensor to G). Leading dimensions broadcast.
    calibration : BodyCalibration
    heading_bias_rad : array_like, shape (3,) or (T, 3), rad, optional
        Heading bias of each IMU in :data:`LOCATIONS` order.

    Returns
    -------
    ndarray, shape (..., 3), m
    """
    Rh = check_rotation_matrix(R_G_Sh, "R_G_Sh", atol=1e-4)
    Ru = check_rotation_matrix(R_G_Su, "R_G_Su", atol=1e-4)
    Rf = check_rotation_matrix(R_G_Sf, "R_G_Sf", atol=1e-4)
    if heading_bias_rad is not None:
        h = np.asarray(heading_bias_rad, dtype=np.float64)
        if h.shape[-1:] != (3,) or not np.isfinite(h).all():
            raise ShapeError(f"heading_bias_rad must be finite with shape (..., 3), got {h.shape}")
        Rh, Ru, Rf = (rotation_z(-h[..., k]) @ R for k, R in enumerate((Rh, Ru, Rf)))
    c = calibration
    R_Sc_G = c.R_Sh_Sc.T @ np.swapaxes(Rh, -1, -2)
    return wrist_in_camera(
        R_Sc_G, Rh @ c.R_Bh_Sh.T, c.R_G_Bt, Ru @ c.R_Bu_Su.T, Rf @ c.R_Bf_Sf.T, c.segments
    )


# -- small SO(3) helpers, unvalidated (the filter's inner loop) ----------------------------------
# They take the elements out as Python floats (``tolist``): the same IEEE double arithmetic as on
# numpy scalars, without numpy's per-element overhead.


def _skew(v: FloatArray) -> FloatArray:
    x, y, z = v.tolist()
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def _qmul(a: FloatArray, b: FloatArray) -> FloatArray:
    w1, x1, y1, z1 = a.tolist()
    w2, x2, y2, z2 = b.tolist()
    return np.array(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ]
    )


def _qmat(q: FloatArray) -> FloatArray:
    w, x, y, z = q.tolist()
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def _qexp(v: FloatArray) -> FloatArray:
    """Unit quaternion of the rotation vector ``v`` (rad)."""
    a = math.sqrt(float(v @ v))
    s = 0.5 if a < 1e-8 else math.sin(0.5 * a) / a
    x, y, z = v.tolist()
    return np.array([math.cos(0.5 * a), s * x, s * y, s * z])


def _qlog(q: FloatArray) -> FloatArray:
    """Rotation vector (rad, angle in [0, pi]) of a unit quaternion."""
    if q[0] < 0:
        q = -q
    s = math.sqrt(float(q[1:] @ q[1:]))
    if s < 1e-8:
        return q[1:] * (2.0 / q[0])
    return q[1:] * (2.0 * math.atan2(s, q[0]) / s)


def _jr(v: FloatArray) -> FloatArray:
    """Right Jacobian of SO(3) at the rotation vector ``v``: ``Exp(v + e) ≈ Exp(v) Exp(Jr e)``."""
    a2 = float(v @ v)
    K = _skew(v)
    if a2 < 1e-10:
        return _I3 - 0.5 * K + (K @ K) / 6.0
    a = math.sqrt(a2)
    return _I3 - ((1 - math.cos(a)) / a2) * K + ((a - math.sin(a)) / (a2 * a)) * (K @ K)


def _jr_inv(v: FloatArray) -> FloatArray:
    """Inverse of :func:`_jr`."""
    a2 = float(v @ v)
    K = _skew(v)
    if a2 < 1e-10:
        return _I3 + 0.5 * K + (K @ K) / 12.0
    a = math.sqrt(a2)
    c = 1.0 / a2 - (1 + math.cos(a)) / (2 * a * math.sin(a))
    return _I3 + 0.5 * K + c * (K @ K)


def _first_order_increment(omega: FloatArray, dt: float) -> tuple[FloatArray, FloatArray]:
    """Eq. 21's normalised step: ``q_t = q ⊗ u`` with ``u = normalize(1, omega dt / 2)``.

    Returns
    -------
    u : (4,)
        The increment quaternion.
    dg : (3, 3)
        Derivative of ``Log(u)`` (the increment's rotation vector, ``2 atan(|omega| dt / 2)``
        along ``omega``) with respect to ``omega``, s.
    """
    half = 0.5 * dt * omega
    u = np.array([1.0, half[0], half[1], half[2]])
    u /= math.sqrt(float(u @ u))
    s = math.sqrt(float(omega @ omega))
    if s * dt < 1e-9:
        return u, dt * _I3
    n = omega / s
    f = 2.0 * math.atan(0.5 * s * dt)
    df = dt / (1.0 + (0.5 * s * dt) ** 2)
    nn = np.outer(n, n)
    return u, (f / s) * (_I3 - nn) + df * nn


# -- the filter ---------------------------------------------------------------------------------


class GlobalEkf:
    """Error-state EKF of paper Sec. 5.4 over hand position and three IMUs (module docstring).

    Parameters
    ----------
    calibration : BodyCalibration
        Segments, mountings, camera-to-IMU rotation and the static trunk's orientation.
    noise : EkfNoise
        Process and measurement noise.
    initial : ImuReadings
        One reading of every IMU: the orientations start at the measured ones (covariance of
        the orientation measurement), the biases at zero (prior ``gyro_bias_initial_std_rad_s``),
        the rates at the gyro readings, and the hand position at the skeleton's (Eq. 20).

    Notes
    -----
    The filter is complete after construction: every method may be called at once.
    """

    def __init__(self, calibration: BodyCalibration, noise: EkfNoise, initial: ImuReadings) -> None:
        if not isinstance(calibration, BodyCalibration):
            raise TypeError(
                f"calibration must be a BodyCalibration, got {type(calibration).__name__}"
            )
        if not isinstance(noise, EkfNoise):
            raise TypeError(f"noise must be an EkfNoise, got {type(noise).__name__}")
        if not isinstance(initial, ImuReadings):
            raise TypeError(f"initial must be ImuReadings, got {type(initial).__name__}")
        self._calibration = calibration
        self._noise = noise
        c = calibration
        vec = segment_vectors(c.segments)
        # Constant pieces of the skeleton, so that chain(q) is three products and a sum.
        self._R_Sc_Sh = c.R_Sh_Sc.T.copy()
        self._c_AC_Sc = self._R_Sc_Sh @ c.R_Bh_Sh.T @ vec.AC_Bh  # camera to neck, in Sc
        self._CE_G = c.R_G_Bt @ vec.CE_Bt
        self._EF_Su = c.R_Bu_Su.T @ vec.EF_Bu
        self._FG_Sf = c.R_Bf_Sf.T @ vec.FG_Bf
        self._R_orient = noise.orientation_covariance_G()
        self._R_gyro = noise.gyro_noise_std_rad_s**2 * _I3
        self._R_imu = np.zeros((6, 6))
        self._R_imu[:3, :3] = self._R_orient
        self._R_imu[3:, 3:] = self._R_gyro

        self._t_ns = initial.t_ns
        self._q = np.zeros((3, 4))
        self._omega = np.zeros((3, 3))
        self._bias = np.zeros((3, 3))
        self._heading = np.zeros(3)
        P = np.zeros((STATE_DIM, STATE_DIM))
        var_b = noise.gyro_bias_initial_std_rad_s**2
        var_g = noise.gyro_noise_std_rad_s**2
        var_h = noise.heading_bias_initial_std_rad**2
        for k, reading in enumerate(initial.as_dict().values()):
            self._q[k] = reading.q_G_S  # R = Rz(-h) R_meas with h = 0 a priori
            self._omega[k] = reading.gyro_S  # omega = gyro - b with b = 0 a priori
            th, om, b = (slice(3 + 9 * k + 3 * j, 6 + 9 * k + 3 * j) for j in range(3))
            P[th, th] = self._R_orient
            P[th.start + 2, th.start + 2] += var_h  # the true heading is off by -h
            P[th.start + 2, 30 + k] = P[30 + k, th.start + 2] = -var_h
            P[30 + k, 30 + k] = var_h
            P[om, om] = (var_g + var_b) * _I3
            P[b, b] = var_b * _I3
            P[om, b] = P[b, om] = -var_b * _I3  # omega and b share the reading's bias
        self._R = np.stack([_qmat(q) for q in self._q])
        p, C = self._chain(self._R)
        # p = chain(q) + d: dp = C dtheta + dd, with dd independent of the orientations.
        J = np.zeros((3, STATE_DIM))
        J[:, self._theta_cols] = C
        P[:3, :] = J @ P
        P[:, :3] = P[:3, :].T
        P[:3, :3] = C @ P[self._theta_cols][:, self._theta_cols] @ C.T
        P[:3, :3] += noise.chain_std_m**2 * _I3
        self._p = p
        self._P = P
        self._last: Innovation | None = None

    _theta_cols = np.r_[3:6, 12:15, 21:24]
    _imu_cols = tuple(np.r_[3 + 9 * k : 12 + 9 * k, 30 + k] for k in range(3))

    # -- read-only views -------------------------------------------------------------------------
    @property
    def calibration(self) -> BodyCalibration:
        """The calibration the skeleton uses."""
        return self._calibration

    @property
    def noise(self) -> EkfNoise:
        """The noise model."""
        return self._noise

    @property
    def t_ns(self) -> int:
        """Time of the current estimate, ns."""
        return self._t_ns

    @property
    def p_Sc(self) -> FloatArray:
        """Fused hand position in the camera frame, shape (3,), m."""
        return self._p.copy()

    @property
    def P(self) -> FloatArray:
        """Error-state covariance, shape (33, 33) (layout: :func:`p_slice`, :func:`imu_slices`,
        :func:`heading_index`)."""
        return self._P.copy()

    @property
    def last_innovation(self) -> Innovation | None:
        """Diagnostics of the last measurement update (``None`` before the first)."""
        return self._last

    def q_G_S(self, location: str) -> FloatArray:
        """Estimated orientation ``R_G_S`` of one IMU, shape (4,), (w, x, y, z) with w >= 0."""
        q = self._q[_location_index(location)]
        return (-q if q[0] < 0 else q).copy()

    def omega_S(self, location: str) -> FloatArray:
        """Estimated angular velocity of one IMU in its sensor frame, shape (3,), rad/s."""
        return self._omega[_location_index(location)].copy()

    def gyro_bias_S(self, location: str) -> FloatArray:
        """Estimated gyro bias of one IMU in its sensor frame, shape (3,), rad/s."""
        return self._bias[_location_index(location)].copy()

    @property
    def heading_biases(self) -> FloatArray:
        """Estimated heading biases of the three IMUs in :data:`LOCATIONS` order, shape (3,),
        rad (:meth:`heading_bias`)."""
        return self._heading.copy()

    def heading_bias(self, location: str) -> float:
        """Estimated heading bias ``h`` of one IMU's orientation output, rad (the output is
        ``Rz(h) R_G_S``)."""
        return float(self._heading[_location_index(location)])

    def chain_position_Sc(self) -> FloatArray:
        """The skeleton's hand position (Eq. 20 without ``e^p``) at the estimated orientations,
        shape (3,), m."""
        return self._chain(self._R)[0]

    def hand_position_G(self, p_G_C: ArrayLike | None = None) -> FloatArray:
        """Fused hand position in the global frame, shape (3,), m.

        The camera's position in G is not part of the state: with the trunk static, the neck
        joint C is the fixed point of the skeleton, so the hand is returned relative to it
        (``R_G_Sc (p - AC^Sc)``), plus ``p_G_C`` when given.

        Parameters
        ----------
        p_G_C : array_like, shape (3,), m, optional
            Neck joint C in G.
        """
        R_G_Sc = self._R[0] @ self._calibration.R_Sh_Sc
        out = R_G_Sc @ (self._p - self._c_AC_Sc)
        if p_G_C is not None:
            out = out + _vector(p_G_C, 3, "p_G_C")
        return out

    # -- skeleton ------------------------------------------------------------------------------
    def _chain(self, R: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Skeleton position (3,) m and its Jacobian (3, 9) w.r.t. the three attitude errors.

        ``p = c_AC + R_Sc_G w``, ``w = CE^G + R_u EF^Su + R_f FG^Sf``, ``R_Sc_G = R_Sc_Sh R_h^T``;
        a global error ``Exp(d) R`` turns ``R_h^T w`` into ``R_h^T (w - d x w)`` and ``R_u a``
        into ``R_u a + d x R_u a``.
        """
        R_Sc_G = self._R_Sc_Sh @ R[0].T
        u = R[1] @ self._EF_Su
        f = R[2] @ self._FG_Sf
        w = self._CE_G + u + f
        C = np.empty((3, 9))
        C[:, 0:3] = R_Sc_G @ _skew(w)
        C[:, 3:6] = -R_Sc_G @ _skew(u)
        C[:, 6:9] = -R_Sc_G @ _skew(f)
        return self._c_AC_Sc + R_Sc_G @ w, C

    # -- process -------------------------------------------------------------------------------
    def predict(self, dt_s: float) -> None:
        """Propagate the state by ``dt_s`` seconds (Eq. 19-23).

        Parameters
        ----------
        dt_s : float
            Step, s, >= 0 (0 leaves the state unchanged).
        """
        dt = float(dt_s)
        if not (math.isfinite(dt) and dt >= 0):
            raise ShapeError(f"dt_s must be a finite number >= 0, got {dt_s!r}")
        self._t_ns += round(dt * _NS_PER_S)
        if dt == 0.0:
            return
        nz = self._noise
        p_prev, C_prev = self._chain(self._R)
        F = np.eye(STATE_DIM)
        G = []
        for k in range(3):
            u, dg = _first_order_increment(self._omega[k], dt)
            q = _qmul(self._q[k], u)
            self._q[k] = q / math.sqrt(float(q @ q))
            self._R[k] = _qmat(self._q[k])
            # Exp(dth+) R_t = Exp(dth) R_{t-1} Exp(g(omega + dom)) = Exp(dth + R_t Jr Dg dom) R_t
            Gk = self._R[k] @ _jr(_qlog(u)) @ dg
            G.append(Gk)
            o = 3 + 9 * k
            F[o : o + 3, o + 3 : o + 6] = Gk
        p_new, C_new = self._chain(self._R)
        tau = nz.chain_correlation_s
        lam = math.exp(-dt / tau) if tau > 0 else 0.0
        self._p = p_new + lam * (self._p - p_prev)
        F[:3, :3] = lam * _I3
        for k in range(3):
            o = 3 + 9 * k
            Ck = C_new[:, 3 * k : 3 * k + 3]
            F[:3, o : o + 3] = Ck - lam * C_prev[:, 3 * k : 3 * k + 3]
            F[:3, o + 3 : o + 6] = Ck @ G[k]
        # F = I except the hand rows, the attitude-rate blocks and lambda: apply it by blocks.
        # The hand rows and columns first: they need the attitude blocks before F touches them.
        P = self._P.copy()
        rows = F[:3, 3:]
        P[:3, :] = lam * P[:3, :] + rows @ P[3:, :]
        for k in range(3):
            o = 3 + 9 * k
            P[o : o + 3, :] += G[k] @ P[o + 3 : o + 6, :]
        P[:, :3] = lam * P[:, :3] + P[:, 3:] @ rows.T
        for k in range(3):
            o = 3 + 9 * k
            P[:, o : o + 3] += P[:, o + 3 : o + 6] @ G[k].T
        q_diag = np.empty(STATE_DIM)
        q_diag[:3] = nz.chain_std_m**2 * (1.0 - lam * lam)
        for k in range(3):
            o = 3 + 9 * k
            q_diag[o : o + 3] = nz.attitude_random_walk_rad_per_sqrt_s**2 * dt
            q_diag[o + 3 : o + 6] = nz.angular_rate_random_walk_rad_s_per_sqrt_s**2 * dt
            q_diag[o + 6 : o + 9] = nz.gyro_bias_random_walk_rad_s_per_sqrt_s**2 * dt
        q_diag[30:33] = nz.heading_bias_random_walk_rad_per_sqrt_s**2 * dt
        P[np.diag_indices(STATE_DIM)] += q_diag
        self._P = 0.5 * (P + P.T)

    # -- measurements --------------------------------------------------------------------------
    def _update(
        self, cols: FloatArray | slice, H: FloatArray, y: FloatArray, R: FloatArray
    ) -> tuple[FloatArray, FloatArray, float, FloatArray]:
        """Kalman gain and Joseph-form covariance for a measurement touching ``cols`` only.

        Returns the error-state correction (33,), ``S``, the NIS and the new covariance; the
        caller decides (gate) whether to apply them.
        """
        P = self._P
        PHt = P[:, cols] @ H.T
        S = H @ PHt[cols, :] + R
        S = 0.5 * (S + S.T)
        Sinv_y = np.linalg.solve(S, y)
        nis = float(y @ Sinv_y)
        K = np.linalg.solve(S, PHt.T).T
        # Joseph form (I - K H) P (I - K H)^T + K R K^T, as products: K H is non-zero only in
        # the measured columns, so each factor costs a (33, c) x (c, 33) product, not 33^3.
        KH = K @ H
        B = P - KH @ P[cols, :]  # (I - K H) P
        P_new = B - B[:, cols] @ KH.T + K @ R @ K.T
        return PHt @ Sinv_y, S, nis, 0.5 * (P_new + P_new.T)

    def _inject(self, dx: FloatArray, P: FloatArray) -> None:
        """Add the error-state correction to the nominal state and reset the attitude errors.

        After ``R <- Exp(dth) R`` the remaining error is ``Log(Exp(dth + e) Exp(-dth)) ≈
        Jl(dth) e``: the covariance's attitude rows and columns are transformed by ``Jl = Jr^T``.
        """
        self._p = self._p + dx[:3]
        for k in range(3):
            o = 3 + 9 * k
            dth = dx[o : o + 3]
            if dth.any():
                q = _qmul(_qexp(dth), self._q[k])
                self._q[k] = q / math.sqrt(float(q @ q))
                self._R[k] = _qmat(self._q[k])
                jl = _jr(dth).T
                P[o : o + 3, :] = jl @ P[o : o + 3, :]
                P[:, o : o + 3] = P[:, o : o + 3] @ jl.T
            self._omega[k] += dx[o + 3 : o + 6]
            self._bias[k] += dx[o + 6 : o + 9]
        self._heading += dx[30:33]
        self._P = 0.5 * (P + P.T)

    def update_imu(self, location: str, q_G_S: ArrayLike, gyro_S: ArrayLike) -> Innovation:
        """Fuse one IMU's orientation (Eq. 26) and gyro (Eq. 27) readings.

        The orientation residual lives on the manifold, ``r = Log(R_meas (Rz(h) R)^T)`` (rotation
        vector in G, rad); with ``Rz(h + dh) Exp(dtheta) R = Exp(dh z + Rz(h) dtheta) Rz(h) R``
        its Jacobians w.r.t. the attitude error and the heading bias are ``Jr(r)^-1 Rz(h)`` and
        ``Jr(r)^-1 z``.

        Parameters
        ----------
        location : str
            One of :data:`LOCATIONS`.
        q_G_S : array_like, shape (4,)
            Measured ``R_G_S`` (w, x, y, z); normalised here.
        gyro_S : array_like, shape (3,), rad/s
            Measured angular velocity in the sensor frame.

        Returns
        -------
        Innovation
        """
        k = _location_index(location)
        qm = _unit_quaternion(q_G_S, "q_G_S")
        gyro = _vector(gyro_S, 3, "gyro_S")
        h = float(self._heading[k])
        q_pred = _qmul(np.array([math.cos(0.5 * h), 0.0, 0.0, math.sin(0.5 * h)]), self._q[k])
        r = _qlog(_qmul(qm, q_pred * np.array([1.0, -1.0, -1.0, -1.0])))
        y = np.concatenate([r, gyro - self._omega[k] - self._bias[k]])
        H = np.zeros((6, 10))
        jri = _jr_inv(r)
        c, sn = math.cos(h), math.sin(h)
        H[:3, :3] = jri @ np.array([[c, -sn, 0.0], [sn, c, 0.0], [0.0, 0.0, 1.0]])
        H[:3, 9] = jri[:, 2]
        H[3:, 3:6] = _I3
        H[3:, 6:9] = _I3
        dx, S, nis, P = self._update(self._imu_cols[k], H, y, self._R_imu)
        self._inject(dx, P)
        self._last = Innovation("imu", location, y, S, nis, True)
        return self._last

    def update_camera(self, p_Sc: ArrayLike, alpha: float) -> Innovation:
        """Fuse the camera's hand position (Eq. 25) with noise ``sigma(alpha)`` per axis.

        The update is skipped (``accepted=False``) when the innovation's squared Mahalanobis
        distance exceeds ``EkfNoise.camera_gate_chi2``: a jump the filter cannot explain, e.g.
        an object in front of the hand that the depth pipeline takes for it.

        Parameters
        ----------
        p_Sc : array_like, shape (3,), m
            Hand position in the camera frame (mean of the two wrist nodes).
        alpha : float
            Depth confidence of the wrist nodes, in [0, 1].

        Returns
        -------
        Innovation
        """
        z = _vector(p_Sc, 3, "p_Sc")
        sigma = self._noise.camera_sigma_m(_alpha(alpha))
        y = z - self._p
        dx, S, nis, P = self._update(slice(0, 3), _I3, y, sigma * sigma * _I3)
        accepted = nis <= self._noise.camera_gate_chi2
        if accepted:
            self._inject(dx, P)
        self._last = Innovation("camera", None, y, S, nis, accepted)
        return self._last

    def step(
        self,
        t_ns: int,
        *,
        imu: Mapping[str, ImuReading] | None = None,
        camera: CameraReading | None = None,
    ) -> GlobalEstimate:
        """Predict to ``t_ns``, then fuse the IMU readings and the camera reading taken then.

        Parameters
        ----------
        t_ns : int
            Time of the samples, ns; not earlier than :attr:`t_ns`.
        imu : mapping of str to ImuReading, optional
            Readings by location (any subset of :data:`LOCATIONS`).
        camera : CameraReading, optional
            The camera's hand position, when the camera sees the hand.

        Returns
        -------
        GlobalEstimate
        """
        if not isinstance(t_ns, int | np.integer) or isinstance(t_ns, bool):
            raise TypeError(f"t_ns must be an integer (ns), got {t_ns!r}")
        dt_ns = int(t_ns) - self._t_ns
        if dt_ns < 0:
            raise ValueError(
                f"samples must be time-ordered: t_ns {int(t_ns)} is before the filter's "
                f"{self._t_ns}"
            )
        self.predict(dt_ns / _NS_PER_S)
        self._t_ns = int(t_ns)
        for location, reading in (imu or {}).items():
            if not isinstance(reading, ImuReading):
                raise TypeError(f"imu[{location!r}] must be an ImuReading")
            self.update_imu(location, reading.q_G_S, reading.gyro_S)
        accepted = None
        if camera is not None:
            if not isinstance(camera, CameraReading):
                raise TypeError("camera must be a CameraReading")
            accepted = self.update_camera(camera.p_Sc, camera.alpha).accepted
        return GlobalEstimate(self._t_ns, self.p_Sc, self._P[:3, :3].copy(), accepted)
