"""A plain, slow reference implementation of the global EKF, for tests and the benchmark.

Same filter as :class:`handctl.fusion.global_ekf.GlobalEkf` (same state, error-state
convention, process and measurement models, noise, Joseph form, gate, attitude reset), written
the obvious way so that the fast one can be checked against it:

* the state is one flat nominal vector ``[p, (q, omega, b) x 3, h x 3]`` (33 + 3 = 36 numbers),
  with ``boxplus`` / ``boxminus`` between it and the 33-D error state;
* the process ``f`` is Eq. 21 literally (the 4x4 ``Omega`` matrix, then renormalisation) and
  the skeleton is :func:`handctl.body.skeleton.wrist_in_camera`;
* every Jacobian (process, measurements, attitude reset) is a dense central difference of
  ``boxminus(g(boxplus(x, d)), g(x))`` over all 33 error coordinates;
* updates are dense: ``K = P H^T S^-1``, ``P = (I - K H) P (I - K H)^T + K R K^T``.

Nothing here is tuned for speed.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from numpy.typing import ArrayLike

from handctl.fusion.global_ekf import (
    LOCATIONS,
    STATE_DIM,
    BodyCalibration,
    EkfNoise,
    ImuReadings,
    Innovation,
    chain_position_Sc,
)
from handctl.geometry.checks import FloatArray
from handctl.geometry.quaternions import (
    matrix_from_quaternion,
    quaternion_conjugate,
    quaternion_from_rotvec,
    quaternion_multiply,
    quaternion_normalize,
    rotvec_from_quaternion,
)

NOMINAL_DIM = 36
"""Size of the nominal state: p (3), per IMU q (4), omega (3), b (3), then the three heading
biases h (rad)."""

_H_NOMINAL = slice(33, 36)
_H_ERR = slice(30, 33)

_STEP = 1e-6  # central-difference step on every error coordinate


def _q_slice(k: int) -> slice:
    return slice(3 + 10 * k, 7 + 10 * k)


def _w_slice(k: int) -> slice:
    return slice(7 + 10 * k, 10 + 10 * k)


def _b_slice(k: int) -> slice:
    return slice(10 + 10 * k, 13 + 10 * k)


def _err(k: int, part: int) -> slice:
    """Error-state slice of IMU k: part 0 attitude, 1 rate, 2 bias."""
    o = 3 + 9 * k + 3 * part
    return slice(o, o + 3)


def boxplus(x: FloatArray, d: FloatArray) -> FloatArray:
    """Nominal state (36,) plus an error state (33,): ``q <- Exp(dtheta) ⊗ q`` (error in G)."""
    out = x.copy()
    out[0:3] += d[0:3]
    for k in range(3):
        out[_q_slice(k)] = quaternion_normalize(
            quaternion_multiply(quaternion_from_rotvec(d[_err(k, 0)]), x[_q_slice(k)])
        )
        out[_w_slice(k)] += d[_err(k, 1)]
        out[_b_slice(k)] += d[_err(k, 2)]
    out[_H_NOMINAL] += d[_H_ERR]
    return out


def boxminus(x1: FloatArray, x2: FloatArray) -> FloatArray:
    """Error state (33,) that carries nominal state ``x2`` into ``x1``."""
    d = np.zeros(STATE_DIM)
    d[0:3] = x1[0:3] - x2[0:3]
    for k in range(3):
        rel = quaternion_multiply(x1[_q_slice(k)], quaternion_conjugate(x2[_q_slice(k)]))
        d[_err(k, 0)] = rotvec_from_quaternion(rel)
        d[_err(k, 1)] = x1[_w_slice(k)] - x2[_w_slice(k)]
        d[_err(k, 2)] = x1[_b_slice(k)] - x2[_b_slice(k)]
    d[_H_ERR] = x1[_H_NOMINAL] - x2[_H_NOMINAL]
    return d


def _numerical_jacobian(
    fun: Callable[[FloatArray], FloatArray], x: FloatArray, around: FloatArray | None = None
) -> FloatArray:
    """``d boxminus(fun(boxplus(x, d)), fun(boxplus(x, d0))) / d d`` at ``d0`` (zero unless
    ``around`` is given), by central differences over all 33 error coordinates."""
    d0 = np.zeros(STATE_DIM) if around is None else around
    y0 = fun(boxplus(x, d0))
    cols = []
    for i in range(STATE_DIM):
        e = np.zeros(STATE_DIM)
        e[i] = _STEP
        plus = fun(boxplus(x, d0 + e))
        minus = fun(boxplus(x, d0 - e))
        if plus.shape == (NOMINAL_DIM,):
            cols.append((boxminus(plus, y0) - boxminus(minus, y0)) / (2 * _STEP))
        else:
            cols.append((plus - minus) / (2 * _STEP))
    return np.stack(cols, axis=1)


class ReferenceEkf:
    """The global EKF, plainly (see the module docstring). Same constructor and updates as
    :class:`handctl.fusion.global_ekf.GlobalEkf`.

    Parameters
    ----------
    calibration : BodyCalibration
    noise : EkfNoise
    initial : ImuReadings
    """

    def __init__(self, calibration: BodyCalibration, noise: EkfNoise, initial: ImuReadings) -> None:
        self.calibration = calibration
        self.noise = noise
        self.t_ns = initial.t_ns
        x = np.zeros(NOMINAL_DIM)
        for k, loc in enumerate(LOCATIONS):
            reading = getattr(initial, loc)
            x[_q_slice(k)] = reading.q_G_S
            x[_w_slice(k)] = reading.gyro_S
        x[0:3] = self.chain(x)
        # Prior of the error state before the hand position is tied to the orientations.
        P0 = np.zeros((STATE_DIM, STATE_DIM))
        var_b = noise.gyro_bias_initial_std_rad_s**2
        var_g = noise.gyro_noise_std_rad_s**2
        var_h = noise.heading_bias_initial_std_rad**2
        for k in range(3):
            # R = Rz(-h) R_meas with h = 0 a priori: the heading error is -dh.
            z_err, h_err = _err(k, 0).start + 2, 30 + k
            P0[_err(k, 0), _err(k, 0)] = noise.orientation_covariance_G()
            P0[z_err, z_err] += var_h
            P0[h_err, h_err] = var_h
            P0[z_err, h_err] = P0[h_err, z_err] = -var_h
            P0[_err(k, 1), _err(k, 1)] = (var_g + var_b) * np.eye(3)
            P0[_err(k, 2), _err(k, 2)] = var_b * np.eye(3)
            P0[_err(k, 1), _err(k, 2)] = -var_b * np.eye(3)
            P0[_err(k, 2), _err(k, 1)] = -var_b * np.eye(3)
        # p = chain(q) + d with d ~ N(0, chain_std^2 I) independent of everything else.
        T = np.eye(STATE_DIM)
        T[0:3, :] = _numerical_jacobian(lambda s: self.chain(s), x)
        T[0:3, 0:3] = np.eye(3)
        P0[0:3, 0:3] = noise.chain_std_m**2 * np.eye(3)
        self.x = x
        self.P = T @ P0 @ T.T
        self.last_innovation: Innovation | None = None

    # -- models ------------------------------------------------------------------------------
    def chain(self, x: FloatArray) -> FloatArray:
        """Skeleton hand position (Eq. 20 without noise) of a nominal state, (3,) m."""
        R = [matrix_from_quaternion(x[_q_slice(k)]) for k in range(3)]
        return chain_position_Sc(R[0], R[1], R[2], self.calibration)

    @staticmethod
    def integrate_quaternion(q: FloatArray, omega: FloatArray, dt: float) -> FloatArray:
        """Eq. 21: ``q_t = (I + dt/2 Omega(omega)) q_{t-1}``, renormalised."""
        wx, wy, wz = omega
        Omega = np.array(
            [
                [0.0, -wx, -wy, -wz],
                [wx, 0.0, wz, -wy],
                [wy, -wz, 0.0, wx],
                [wz, wy, -wx, 0.0],
            ]
        )
        return quaternion_normalize((np.eye(4) + 0.5 * dt * Omega) @ q)

    def _lambda(self, dt: float) -> float:
        tau = self.noise.chain_correlation_s
        return math.exp(-dt / tau) if tau > 0 else 0.0

    def f(self, x: FloatArray, dt: float) -> FloatArray:
        """Process model (Eq. 19-23) on a nominal state."""
        out = x.copy()
        for k in range(3):
            out[_q_slice(k)] = self.integrate_quaternion(x[_q_slice(k)], x[_w_slice(k)], dt)
        out[0:3] = self.chain(out) + self._lambda(dt) * (x[0:3] - self.chain(x))
        return out

    def Q(self, dt: float) -> FloatArray:
        """Process noise covariance on the error state for a step of ``dt`` s."""
        nz = self.noise
        lam = self._lambda(dt)
        q = np.zeros(STATE_DIM)
        q[0:3] = nz.chain_std_m**2 * (1 - lam**2)
        for k in range(3):
            q[_err(k, 0)] = nz.attitude_random_walk_rad_per_sqrt_s**2 * dt
            q[_err(k, 1)] = nz.angular_rate_random_walk_rad_s_per_sqrt_s**2 * dt
            q[_err(k, 2)] = nz.gyro_bias_random_walk_rad_s_per_sqrt_s**2 * dt
        q[_H_ERR] = nz.heading_bias_random_walk_rad_per_sqrt_s**2 * dt
        return np.diag(q)

    # -- filter steps ----------------------------------------------------------------------------
    def predict(self, dt_s: float) -> None:
        """Propagate by ``dt_s`` seconds: ``x <- f(x)``, ``P <- F P F^T + Q``."""
        dt = float(dt_s)
        if dt < 0:
            raise ValueError(f"dt_s must be >= 0, got {dt}")
        self.t_ns += round(dt * 1e9)
        if dt == 0:
            return
        F = _numerical_jacobian(lambda s: self.f(s, dt), self.x)
        self.x = self.f(self.x, dt)
        self.P = F @ self.P @ F.T + self.Q(dt)

    def _update(
        self,
        h: Callable[[FloatArray], FloatArray],
        residual: Callable[[FloatArray, FloatArray], FloatArray],
        z: FloatArray,
        R: FloatArray,
        gate: float | None,
    ) -> tuple[FloatArray, FloatArray, float, bool]:
        """Generic EKF update with a residual hook (like filterpy's ``residual_z``)."""
        y = residual(z, h(self.x))
        H = -_numerical_jacobian(lambda s: residual(z, h(s)), self.x)
        S = H @ self.P @ H.T + R
        nis = float(y @ np.linalg.inv(S) @ y)
        accepted = gate is None or nis <= gate
        if accepted:
            K = self.P @ H.T @ np.linalg.inv(S)
            dx = K @ y
            A = np.eye(STATE_DIM) - K @ H
            P = A @ self.P @ A.T + K @ R @ K.T
            x_new = boxplus(self.x, dx)
            # Re-express the error around the corrected state.
            Gam = _numerical_jacobian(lambda s: s, self.x, around=dx)
            self.x = x_new
            self.P = Gam @ P @ Gam.T
        return y, S, nis, accepted

    def update_imu(self, location: str, q_G_S: ArrayLike, gyro_S: ArrayLike) -> Innovation:
        """Orientation (Eq. 26, the output ``Rz(h) R``) and gyro (Eq. 27) of one IMU."""
        k = LOCATIONS.index(location)
        z = np.concatenate([quaternion_normalize(q_G_S), np.asarray(gyro_S, dtype=float)])

        def h(x: FloatArray) -> FloatArray:
            heading = quaternion_from_rotvec(np.array([0.0, 0.0, x[33 + k]]))
            q_out = quaternion_multiply(heading, x[_q_slice(k)])
            return np.concatenate([q_out, x[_w_slice(k)] + x[_b_slice(k)]])

        def residual(z: FloatArray, hx: FloatArray) -> FloatArray:
            rel = quaternion_multiply(z[:4], quaternion_conjugate(hx[:4]))
            return np.concatenate([rotvec_from_quaternion(rel), z[4:] - hx[4:]])

        R = np.zeros((6, 6))
        R[:3, :3] = self.noise.orientation_covariance_G()
        R[3:, 3:] = self.noise.gyro_noise_std_rad_s**2 * np.eye(3)
        y, S, nis, ok = self._update(h, residual, z, R, None)
        self.last_innovation = Innovation("imu", location, y, S, nis, ok)
        return self.last_innovation

    def update_camera(self, p_Sc: ArrayLike, alpha: float) -> Innovation:
        """Camera hand position (Eq. 25), gated."""
        sigma = self.noise.camera_sigma_m(alpha)
        y, S, nis, ok = self._update(
            lambda x: x[0:3],
            lambda z, hx: z - hx,
            np.asarray(p_Sc, dtype=float),
            sigma**2 * np.eye(3),
            self.noise.camera_gate_chi2,
        )
        self.last_innovation = Innovation("camera", None, y, S, nis, ok)
        return self.last_innovation

    # -- views like GlobalEkf's --------------------------------------------------------------------
    @property
    def p_Sc(self) -> FloatArray:
        """Hand position in the camera frame, (3,) m."""
        return self.x[0:3].copy()

    def q_G_S(self, location: str) -> FloatArray:
        """Orientation of one IMU (w, x, y, z), w >= 0."""
        q = self.x[_q_slice(LOCATIONS.index(location))]
        return (-q if q[0] < 0 else q).copy()

    def omega_S(self, location: str) -> FloatArray:
        """Angular velocity of one IMU, (3,) rad/s."""
        return self.x[_w_slice(LOCATIONS.index(location))].copy()

    def gyro_bias_S(self, location: str) -> FloatArray:
        """Gyro bias of one IMU, (3,) rad/s."""
        return self.x[_b_slice(LOCATIONS.index(location))].copy()

    def heading_bias(self, location: str) -> float:
        """Heading bias of one IMU's orientation output, rad."""
        return float(self.x[33 + LOCATIONS.index(location)])

    @property
    def heading_biases(self) -> FloatArray:
        """Heading biases of the three IMUs in :data:`LOCATIONS` order, (3,) rad."""
        return self.x[_H_NOMINAL].copy()
