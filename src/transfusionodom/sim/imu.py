"""The simulated IMU: 100 Hz specific force and angular rate in the body (= LiDAR) frame.

Readings come from the trajectory's exact derivatives (:mod:`.trajectory`): specific force
``f = R^T (a - g)`` with ``g = (0, 0, -9.81)`` m/s^2 (so a level IMU at rest reads
``az = +9.81``) and the body angular rate. The clock ticks every 10 ms with jitter, and now
and then an extra sample arrives between two ticks (as in KITTI's OXTS stream), so 10 to 13
samples fall between two scans. Noise: white noise (given as densities) plus a bias that
starts random and follows a random walk.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np


@dataclass(frozen=True)
class ImuNoise:
    """Noise levels; the discrete white-noise std is ``density * sqrt(rate)``."""

    accel_noise_density: float = 0.02   # m/s^2/sqrt(Hz)   (0.2 m/s^2 per sample at 100 Hz)
    gyro_noise_density: float = 1e-4    # rad/s/sqrt(Hz)   (1e-3 rad/s per sample at 100 Hz)
    accel_bias_walk: float = 1e-3       # m/s^3/sqrt(Hz)
    gyro_bias_walk: float = 1e-5        # rad/s^2/sqrt(Hz)
    accel_bias_init: float = 0.02       # std of the initial accelerometer bias, m/s^2
    gyro_bias_init: float = 5e-4        # std of the initial gyro bias, rad/s

    def scaled(self, s: float) -> "ImuNoise":
        return ImuNoise(**{k: v * s for k, v in asdict(self).items()})

    def to_dict(self) -> dict:
        return asdict(self)


RATE_HZ = 100.0


def imu_times(rng: np.random.Generator, t_start: float, t_end: float, jitter: float = 0.0015,
              extra_prob: float = 0.04) -> np.ndarray:
    """Strictly increasing sample times covering [t_start, t_end] (s)."""
    n = int(np.ceil((t_end - t_start) * RATE_HZ)) + 1
    base = t_start + np.arange(n) / RATE_HZ
    jit = rng.uniform(-jitter, jitter, n)
    jit[0] = jit[-1] = 0.0
    t = base + jit
    extra = rng.random(n - 1) < extra_prob
    mids = 0.5 * (t[:-1] + t[1:])[extra]
    return np.sort(np.r_[t, mids])


def simulate_imu(traj, times: np.ndarray, noise: ImuNoise | None, rng: np.random.Generator) -> np.ndarray:
    """(K, 7) rows ``[t, ax, ay, az, wx, wy, wz]`` (m/s^2 incl. gravity, rad/s), body frame."""
    times = np.asarray(times, np.float64)
    f = traj.specific_force(times)
    w = traj.angular_velocity(times)
    k = len(times)
    e = rng.standard_normal((6, k, 3))  # always drawn: the stream does not depend on the levels
    if noise is not None:
        dt = 1.0 / RATE_HZ
        ba = noise.accel_bias_init * e[0, 0] + np.cumsum(noise.accel_bias_walk * np.sqrt(dt) * e[1], axis=0)
        bg = noise.gyro_bias_init * e[2, 0] + np.cumsum(noise.gyro_bias_walk * np.sqrt(dt) * e[3], axis=0)
        f = f + ba + noise.accel_noise_density * np.sqrt(RATE_HZ) * e[4]
        w = w + bg + noise.gyro_noise_density * np.sqrt(RATE_HZ) * e[5]
    return np.c_[times, f, w]
