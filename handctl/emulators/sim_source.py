"""What an emulated device senses, taken from the simulated world of the take.

An emulator asks its ``source(t_s)`` for the quantity its sensor measures at ``t_s`` seconds of
the take. These sources come from the same :class:`~handctl.sim.world.SimWorld` that the
``sim_*`` devices read, so an emulated IMU on the forearm measures exactly what the simulated
forearm IMU would (its orientation ``R_G_S`` with heading drift, gyro with bias, accelerometer,
all in the sensor frame), and the depth camera beside it sees the same hand: an emulated take can
be calibrated and tracked like a simulated one.

The world's stream is sampled over the whole take once, up front (an emulator's turn must not
wait for the simulator), and interpolated between samples; before the first and after the last
sample the source holds the end value.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from handctl.sim.world import SampleStream, SimWorld

_NS = 1_000_000_000


def _collect(stream: SampleStream, role: str) -> tuple[np.ndarray, list[Any]]:
    times: list[int] = []
    samples: list[Any] = []
    while (block := stream.next_block()) is not None:
        for tick in block:
            times.append(tick.t_ns)
            samples.append(tick.items[role])
    return np.asarray(times, dtype=np.int64), samples


class SampledSignal:
    """A signal known at sample times, read at any time by linear interpolation.

    Parameters
    ----------
    t_s : np.ndarray
        Sample times, shape (T,), s, strictly increasing (T >= 1).
    values : np.ndarray
        Samples, shape (T, ...).
    """

    def __init__(self, t_s: np.ndarray, values: np.ndarray) -> None:
        from handctl.errors import ShapeError

        self.t_s = np.asarray(t_s, dtype=np.float64)
        self.values = np.asarray(values)
        if self.t_s.ndim != 1 or self.t_s.size < 1 or self.values.shape[0] != self.t_s.size:
            raise ShapeError(
                f"need (T,) times and (T, ...) values with T >= 1, got {self.t_s.shape} "
                f"and {self.values.shape}"
            )
        if np.any(np.diff(self.t_s) <= 0):
            raise ValueError("sample times must increase strictly")

    def bracket(self, t_s: float) -> tuple[int, int, float]:
        """Indices of the samples around ``t_s`` and the weight of the second, in [0, 1]."""
        n = self.t_s.size
        if n == 1 or t_s <= self.t_s[0]:
            return 0, 0, 0.0
        if t_s >= self.t_s[-1]:
            return n - 1, n - 1, 0.0
        j = int(np.searchsorted(self.t_s, t_s, side="right"))
        i = j - 1
        w = (t_s - self.t_s[i]) / (self.t_s[j] - self.t_s[i])
        return i, j, float(w)

    def __call__(self, t_s: float) -> np.ndarray:
        """The interpolated value at ``t_s`` (s), shape ``values.shape[1:]``."""
        i, j, w = self.bracket(t_s)
        return (1.0 - w) * self.values[i] + w * self.values[j]


def imu_arrays(
    world: SimWorld, segment: str, rate_hz: float = 100.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The simulated IMU on ``segment`` over the take, as the sim device would read it.

    Returns
    -------
    t_s : np.ndarray
        (T,) sample times, s since the start of the take.
    q_G_S : np.ndarray
        (T, 4) orientation, w x y z, unit norm, sign-continuous along the take.
    gyro_S : np.ndarray
        (T, 3) angular rate in the sensor frame, rad/s.
    accel_S : np.ndarray
        (T, 3) specific force in the sensor frame, m/s².
    """
    times, samples = _collect(world.imu_stream(segment, rate_hz, f"imu_{segment}"), "imu")
    q = np.array([s.q_G_S for s in samples], dtype=np.float64).reshape(-1, 4)
    # q and -q are one rotation; interpolating across a sign flip would pass through zero.
    for k in range(1, len(q)):
        if np.dot(q[k], q[k - 1]) < 0:
            q[k] = -q[k]
    gyro = np.array([s.gyro_S for s in samples], dtype=np.float64).reshape(-1, 3)
    accel = np.array([s.accel_S for s in samples], dtype=np.float64).reshape(-1, 3)
    return times / _NS, q, gyro, accel


def imu_source(world: SimWorld, segment: str, rate_hz: float = 100.0) -> Callable[[float], Any]:
    """``source(t_s) -> ImuState`` for a BNO055 emulator: the simulated IMU on ``segment``.

    Parameters
    ----------
    world
        The take's simulated world.
    segment
        ``"head"``, ``"upper_arm"``, ``"forearm"`` or ``"board"``.
    rate_hz
        Rate at which the world's IMU stream is sampled (the BNO055's fusion rate, 100 Hz).

    Returns
    -------
    callable
        ``source(t_s)`` with ``t_s`` in s since the start of the take, giving
        :class:`handctl.emulators.bno055.ImuState` (q_wxyz (4,), gyro_rad_s (3,),
        accel_m_s2 (3,), sensor frame); orientation normalised linear interpolation.
    """
    from handctl.emulators.bno055 import ImuState
    from handctl.errors import ConfigError

    t_s, q, gyro, accel = imu_arrays(world, segment, rate_hz)
    if t_s.size == 0:
        raise ConfigError(
            f"the simulated IMU on {segment!r} has no samples in this take "
            f"(scenario {world.config.scenario!r})"
        )
    q_sig, gyro_sig, accel_sig = (SampledSignal(t_s, v) for v in (q, gyro, accel))

    def source(time_s: float) -> ImuState:
        qi = q_sig(time_s)
        return ImuState(qi / np.linalg.norm(qi), gyro_sig(time_s), accel_sig(time_s))

    return source


def glove_source(world: SimWorld, rate_hz: float = 60.0) -> Callable[[float], np.ndarray]:
    """``source(t_s) -> (44,) float32``: the simulated glove's channels at ``t_s`` of the take.

    Parameters
    ----------
    world
        The take's simulated world.
    rate_hz
        Rate at which the world's glove stream is sampled (the glove's frame rate).
    """
    times, samples = _collect(world.glove_stream(rate_hz, "glove"), "glove")
    values = np.array([s.channels for s in samples], dtype=np.float64)
    signal = SampledSignal(times / _NS, values)

    def source(time_s: float) -> np.ndarray:
        return signal(time_s).astype(np.float32)

    return source


class ShiftedSource:
    """A source read at ``t_s + offset_s``: maps an emulator's time onto the take's time.

    An emulator counts time from its own start; the world counts from the start of the take.
    The rig sets :attr:`offset_s` when it starts the emulator against the recording clock.
    """

    def __init__(self, source: Callable[[float], Any], offset_s: float = 0.0) -> None:
        self.source = source
        self.offset_s = float(offset_s)

    def __call__(self, t_s: float) -> Any:
        return self.source(t_s + self.offset_s)
