"""Smooth vehicle trajectories whose derivatives are exact, so the simulated IMU is exact.

A :class:`Trajectory` is the pose of the LiDAR frame (the simulator's IMU body frame) in the
world as two quintic interpolating B-splines of time: position (x, y, z) and Euler angles
(roll, pitch, yaw; ``R = Rz(yaw) Ry(pitch) Rx(roll)``, docs/ARCHITECTURE.md). Velocity,
acceleration and the body angular rate are the splines' own derivatives, so the IMU
computed from them is consistent with the ground-truth poses to numerical precision.

Two generators:

* :func:`town_trajectory`: Ackermann-like driving (the velocity is along the heading, no side
  slip): a C2 speed profile 0-15 m/s with accelerations and stops, curvature as a function of
  arc length with smooth (clothoid-like) entries into turns of radii 8-250 m; the driver slows
  down ahead of each turn to keep the lateral acceleration near 2.5 m/s^2, height and attitude from the terrain's slope, plus small
  suspension motion (pitch under braking, roll in turns, speed-scaled oscillations) and, with
  ``vibration_rng``, road-excited body vibration (:func:`.realism.body_vibration`).
* :func:`replay_trajectory`: a real KITTI ground truth (Velodyne frame), lightly smoothed so
  that it has derivatives.
"""

from __future__ import annotations

import numpy as np
from scipy.integrate import cumulative_trapezoid
from scipy.interpolate import make_interp_spline
from scipy.ndimage import gaussian_filter1d
from scipy.spatial.transform import Rotation

from transfusionodom.sim.realism import body_vibration

GRAVITY = np.array([0.0, 0.0, -9.81])  # world frame, m/s^2


class Trajectory:
    """Pose of the LiDAR (= IMU body) frame in the world, smooth in time (s)."""

    def __init__(self, t: np.ndarray, xyz: np.ndarray, euler: np.ndarray):
        t = np.asarray(t, np.float64)
        self.t_min, self.t_max = float(t[0]), float(t[-1])
        self._p = make_interp_spline(t, np.asarray(xyz, np.float64), k=5)
        self._e = make_interp_spline(t, np.asarray(euler, np.float64), k=5)
        self._v = self._p.derivative(1)
        self._a = self._p.derivative(2)
        self._de = self._e.derivative(1)

    def position(self, t) -> np.ndarray:
        """(N, 3) world position of the LiDAR, m."""
        return self._p(np.atleast_1d(t))

    def velocity(self, t) -> np.ndarray:
        """(N, 3) world-frame velocity, m/s."""
        return self._v(np.atleast_1d(t))

    def acceleration(self, t) -> np.ndarray:
        """(N, 3) world-frame acceleration (without gravity), m/s^2."""
        return self._a(np.atleast_1d(t))

    def euler(self, t) -> np.ndarray:
        """(N, 3) roll, pitch, yaw (rad; yaw unwrapped)."""
        return self._e(np.atleast_1d(t))

    def rotation(self, t) -> np.ndarray:
        """(N, 3, 3) R_world_body."""
        return Rotation.from_euler("xyz", self.euler(t)).as_matrix()

    def pose(self, t) -> np.ndarray:
        """(N, 4, 4) T_world_body."""
        t = np.atleast_1d(t)
        T = np.tile(np.eye(4), (len(t), 1, 1))
        T[:, :3, :3] = self.rotation(t)
        T[:, :3, 3] = self.position(t)
        return T

    def angular_velocity(self, t) -> np.ndarray:
        """(N, 3) body-frame angular rate (rad/s) from the Euler rates (ZYX kinematics)."""
        t = np.atleast_1d(t)
        r, p, _ = self.euler(t).T
        dr, dp, dy = self._de(t).T
        return np.stack([dr - dy * np.sin(p),
                         dp * np.cos(r) + dy * np.sin(r) * np.cos(p),
                         -dp * np.sin(r) + dy * np.cos(r) * np.cos(p)], axis=1)

    def specific_force(self, t) -> np.ndarray:
        """(N, 3) accelerometer reading without noise: ``R^T (a - g)``, body frame, m/s^2."""
        t = np.atleast_1d(t)
        R = self.rotation(t)
        return np.einsum("nji,nj->ni", R, self.acceleration(t) - GRAVITY)


def _smootherstep(x):
    x = np.clip(x, 0.0, 1.0)
    return x * x * x * (x * (6 * x - 15) + 10)


def _speed_profile(rng: np.random.Generator, t: np.ndarray) -> np.ndarray:
    """C2 speed (m/s) in [0, 15]: holds, smooth accelerations (<= 2.5 m/s^2) and stops."""
    cur = 0.0 if rng.random() < 0.25 else float(rng.uniform(4.0, 12.0))
    v = np.full_like(t, cur)
    tt = t[0] + (rng.uniform(1.5, 4.0) if cur == 0 else 0.0)
    while tt < t[-1]:
        if cur > 0:
            tt += rng.uniform(2.0, 9.0)
        nxt = (float(rng.uniform(5.0, 15.0)) if cur == 0
               else 0.0 if rng.random() < 0.2 else float(rng.uniform(3.0, 15.0)))
        T = max(1.5, 1.875 * abs(nxt - cur) / rng.uniform(1.2, 2.5))
        m = t >= tt
        v[m] = cur + (nxt - cur) * _smootherstep((t[m] - tt) / T)
        tt += T
        cur = nxt
        if cur == 0:
            tt += rng.uniform(1.0, 3.0)
    return v


RADII = (8.0, 12.0, 20.0, 35.0, 60.0, 120.0, 250.0)
A_LAT_MAX = 2.5   # m/s^2, the lateral acceleration the driver allows
A_BRAKE = 1.8     # m/s^2, deceleration used to slow down before a turn


def _curvature_profile(rng: np.random.Generator, s: np.ndarray) -> np.ndarray:
    """Curvature (1/m) on an arc-length grid ``s``: straights and turns of several radii with
    smooth (clothoid-like) entries and exits."""
    kappa = np.zeros_like(s)
    pos = rng.uniform(10.0, 40.0)
    heading = 0.0
    while pos < s[-1]:
        angle = rng.uniform(np.deg2rad(25.0), np.deg2rad(100.0))
        sign = 1.0 if rng.random() < 0.5 else -1.0
        if abs(heading + sign * angle) > 1.2 * np.pi:
            sign = -sign
        R = float(RADII[int(rng.integers(len(RADII)))])
        L = angle * R
        ramp = min(0.35 * L, 12.0)
        c = L - ramp  # integral of the smooth window = ramp + c = L -> heading change = angle
        w = _smootherstep((s - pos) / ramp) - _smootherstep((s - pos - ramp - c) / ramp)
        kappa += sign / R * w
        heading += sign * angle
        pos += 2 * ramp + c + rng.uniform(15.0, 80.0)
    return kappa


def _speed_limit(s: np.ndarray, kappa: np.ndarray) -> np.ndarray:
    """Speed (m/s) allowed at each arc length: lateral acceleration in turns, braking ahead of them."""
    vlim = np.sqrt(A_LAT_MAX / np.maximum(np.abs(kappa), 1e-4))
    v2 = vlim ** 2
    for i in range(len(s) - 2, -1, -1):  # look ahead: be able to brake down to the next limit
        v2[i] = min(v2[i], v2[i + 1] + 2 * A_BRAKE * (s[i + 1] - s[i]))
    return np.sqrt(v2)


def town_trajectory(rng: np.random.Generator, duration: float, terrain, sensor_height: float,
                    margin: float = 1.0, dt: float = 0.005,
                    vibration_rng: np.random.Generator | None = None) -> tuple[Trajectory, np.ndarray]:
    """A drive of ``duration`` s (plus ``margin`` s either side) over ``terrain``; with
    ``vibration_rng`` the body also vibrates (its own stream: the drive is the same without it).

    Returns the trajectory and the driven path (M, 2) in the world xy plane.
    """
    t = np.arange(-margin, duration + margin + dt / 2, dt)
    v_plan = _speed_profile(rng, t)
    s_grid = np.arange(0.0, 16.0 * (t[-1] - t[0]) + 50.0, 0.25)
    k_grid = _curvature_profile(rng, s_grid)
    vlim = _speed_limit(s_grid, k_grid)
    v = np.empty_like(t)
    s_now = 0.0
    for i in range(len(t)):  # the driver follows the plan but never exceeds the limit ahead
        v[i] = min(v_plan[i], np.interp(s_now, s_grid, vlim))
        s_now += v[i] * dt
    v = np.maximum(gaussian_filter1d(v, 0.35 / dt, mode="nearest"), 0.0)
    s = cumulative_trapezoid(v, t, initial=0.0)
    kappa = np.interp(s, s_grid, k_grid)
    yaw = rng.uniform(-np.pi, np.pi) + cumulative_trapezoid(v * kappa, t, initial=0.0)
    x = cumulative_trapezoid(v * np.cos(yaw), t, initial=0.0)
    y = cumulative_trapezoid(v * np.sin(yaw), t, initial=0.0)
    z = terrain.height(x, y) + sensor_height
    gx, gy = terrain.gradient(x, y)
    slope_f = gx * np.cos(yaw) + gy * np.sin(yaw)
    slope_l = -gx * np.sin(yaw) + gy * np.cos(yaw)
    a_long = np.gradient(v, t)
    a_lat = v ** 2 * kappa
    osc = np.zeros((2, len(t)))
    for k in range(2):
        for _ in range(2):
            osc[k] += rng.uniform(0.001, 0.003) * np.sin(2 * np.pi * rng.uniform(0.7, 2.0) * t + rng.uniform(0, 6.3))
    osc *= v / 15.0
    pitch = -np.arctan(slope_f) - 0.004 * a_long + osc[0]
    roll = np.arctan(slope_l) + 0.006 * a_lat + osc[1]
    euler = np.c_[roll, pitch, yaw]
    step = path_step = 4  # knots every 20 ms; the world is built along the path at this spacing, vibration or not
    if vibration_rng is not None:
        step = 1  # knots every 5 ms: the 15 Hz band is resolved
        euler = euler + body_vibration(vibration_rng, t, v)
    traj = Trajectory(t[::step], np.c_[x, y, z][::step], euler[::step])
    return traj, np.c_[x, y][::path_step]


def replay_trajectory(poses_velo: np.ndarray, times: np.ndarray, smooth_frames: float = 1.5) -> Trajectory:
    """A smooth trajectory through real poses (N, 4, 4) (Velodyne frame) at ``times`` (N,)."""
    xyz = _smooth(poses_velo[:, :3, 3], smooth_frames)
    eul = np.unwrap(Rotation.from_matrix(poses_velo[:, :3, :3]).as_euler("xyz"), axis=0)
    return Trajectory(times, xyz, _smooth(eul, smooth_frames))


def _smooth(x: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian smoothing along axis 0 that keeps the ends and linear trends there (odd reflection)."""
    k = min(int(np.ceil(4 * sigma)), len(x) - 1)
    if sigma <= 0 or k < 1:
        return x.copy()
    pad = np.concatenate([2 * x[:1] - x[k:0:-1], x, 2 * x[-1:] - x[-2:-k - 2:-1]])
    return gaussian_filter1d(pad, sigma, axis=0, mode="nearest")[k:k + len(x)]
