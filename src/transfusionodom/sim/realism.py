"""Optional realism effects of the simulator (docs/simulator.md, "Realism options"); all off by default.

* ``sweep``: rotating-sweep motion distortion. KITTI's HDL-64E spins clockwise seen from above
  (azimuth ``atan2(y, x)`` decreasing with time), its sweep starts and ends facing backwards and
  it faces forward (triggering the cameras, the time of ``timestamps.txt``) half-way through, so
  the column at azimuth ``a`` fires at ``t_start + (pi - a) / (2 pi) * period``. Each column's
  rays leave the sensor pose of that instant and the points stay in that column's own sensor
  frame (no deskewing), as in KITTI raw; ``timestamps_start.txt`` / ``timestamps_end.txt``
  bracket every scan.
* ``imu_rate`` 10 (KITTI sync: one OXTS sample per scan) or 100 (extract, the default clock);
  ``imu_profile="oxts"`` (noise and bias of an OXTS RT3000-class unit); ``imu_latency`` (s: the
  reading stamped t is the state at t - latency); ``imu_extrinsic`` (the IMU sits where KITTI's
  ``calib_imu_to_velo.txt`` puts it, rotated and offset from the LiDAR).
* ``degenerate``: tunnels, long featureless walls and open fields along the road (:mod:`.degenerate`).
* ``vibration``: road-excited body vibration (town preset): small-angle roll, pitch and yaw shaking in
  the 4-15 Hz band (wheel hop and the body's higher modes), its rate RMS growing with speed
  (:data:`VIBRATION_RATE_RMS` at 15 m/s). It is part of the true motion, so the LiDAR sees it and the
  IMU reads it; a 10 Hz point-sampled gyro aliases it, a 100 Hz one resolves it.
* ``beams="kitti"``: the HDL-64E S2's two blocks (+2 to -8.33 deg at 1/3 deg, -8.83 to -24.33 deg at
  1/2 deg); ``losses``: see-through glass and range-limited returns of dark surfaces.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

import numpy as np

from transfusionodom.errors import UserError
from transfusionodom.sim.imu import RATE_HZ, ImuNoise

IMU_RATES = (100, 10)
IMU_PROFILES = ("sim", "oxts")
BEAM_TABLES = ("uniform", "kitti")

# KITTI 2011_09_26 calib_imu_to_velo.txt: p_velo = R p_imu + T
KITTI_R_VELO_IMU = np.array([[9.999976e-01, 7.553071e-04, -2.035826e-03],
                             [-7.854027e-04, 9.998898e-01, -1.482298e-02],
                             [2.024406e-03, 1.482454e-02, 9.998881e-01]])
KITTI_T_VELO_IMU = np.array([-8.086759e-01, 3.195559e-01, -7.997231e-01])

# HDL-64E S2 (Velodyne's manual): upper block 32 lasers +2 .. -8.33 deg (~1/3 deg apart), lower block
# 32 lasers -8.83 .. -24.33 deg (~1/2 deg apart); the nominal field of view is +2 .. -24.8 deg.
HDL64_KITTI_EL = tuple(np.r_[np.linspace(2.0, -8.33, 32), np.linspace(-8.83, -24.33, 32)].round(4).tolist())

# OXTS RT3000-class levels (data-sheet class, not fitted to any drive): angular random walk
# 0.2 deg/sqrt(h), gyro bias 0.01 deg/s at switch-on drifting 2 deg/h-ish, accelerometer vibration noise
# as the default profile, a 5 mg initial accelerometer bias.
OXTS_NOISE = ImuNoise(accel_noise_density=0.02, gyro_noise_density=np.deg2rad(0.2) / 60.0,
                      accel_bias_walk=1e-3, gyro_bias_walk=1e-5, accel_bias_init=0.05,
                      gyro_bias_init=np.deg2rad(0.01))
# Body vibration (an assumed road-vehicle level, not fitted to any drive): angular-rate RMS per axis
# (roll, pitch, yaw) at 15 m/s, band-limited to VIBRATION_BAND; angles stay ~0.01 deg.
VIBRATION_RATE_RMS = np.deg2rad([0.6, 0.6, 0.2])   # rad/s
VIBRATION_BAND = (4.0, 15.0)                        # Hz
SYNC_JITTER = 0.002       # s, +- on each 10 Hz OXTS stamp around its scan time
GLASS_LOSS = 0.85         # probability that a window pane lets the beam through (no return)
RANGE_AT_10PCT = 50.0     # m: HDL-64E range on 10 % reflectance (pavement); scales with sqrt(reflectance)


@dataclass(frozen=True)
class Realism:
    """The realism switches (defaults: today's simulator, every effect off)."""

    sweep: bool = False
    imu_rate: int = 100
    imu_profile: str = "sim"
    imu_latency: float = 0.0
    imu_extrinsic: bool = False
    degenerate: bool = False
    beams: str = "uniform"
    losses: bool = False
    vibration: bool = False

    def __post_init__(self):
        if self.imu_rate not in IMU_RATES:
            raise UserError(f"--imu-rate {self.imu_rate}: choose 100 (KITTI extract) or 10 (KITTI sync)")
        if self.imu_profile not in IMU_PROFILES:
            raise UserError(f"--imu-profile {self.imu_profile!r}: choose from {', '.join(IMU_PROFILES)}")
        if self.beams not in BEAM_TABLES:
            raise UserError(f"--beams {self.beams!r}: choose from {', '.join(BEAM_TABLES)}")
        if not 0.0 <= self.imu_latency <= 0.05:
            raise UserError(f"--imu-latency {self.imu_latency}: must be 0 .. 0.05 s")

    @classmethod
    def kitti(cls, imu_rate: int = 10) -> "Realism":
        """Every effect on, the IMU as a KITTI sync (10 Hz) or extract (100 Hz) drive gives it."""
        return cls(sweep=True, imu_rate=imu_rate, imu_profile="oxts", imu_latency=0.005, imu_extrinsic=True,
                   degenerate=True, beams="kitti", losses=True, vibration=True)

    @classmethod
    def from_dict(cls, d: dict | None) -> "Realism":
        if not d:
            return cls()
        names = {f.name for f in fields(cls)}
        bad = sorted(set(d) - names)
        if bad:
            raise UserError(f"unknown realism option(s) {bad} (known: {sorted(names)})")
        return cls(**d)

    def is_default(self) -> bool:
        return self == Realism()

    def to_dict(self) -> dict:
        return asdict(self)


# ----------------------------------------------------------------------------- sweep


def sweep_bounds(times: np.ndarray, period: float) -> tuple[np.ndarray, np.ndarray]:
    """(start, end) of each scan's sweep: the scan time faces forward, half-way through."""
    t = np.asarray(times, np.float64)
    return t - 0.5 * period, t + 0.5 * period


def column_times(t_scan: float, columns: int, period: float) -> np.ndarray:
    """(C,) firing time of each column (column c at azimuth pi - 2 pi (c + 0.5) / C, clockwise from behind)."""
    return t_scan - 0.5 * period + period * (np.arange(columns) + 0.5) / columns


def column_poses(traj, t_scan: float, columns: int, period: float) -> np.ndarray:
    """(C, 4, 4) world pose of the sensor when each column fires."""
    return traj.pose(column_times(t_scan, columns, period))


# ----------------------------------------------------------------------------- returns


def extra_losses(t: np.ndarray, albedo: np.ndarray, cosi: np.ndarray, u: np.ndarray, max_range: float) -> np.ndarray:
    """(N,) bool: returns lost to glass (window panes, albedo < 0.08) and to range on dark surfaces.

    The range a surface can be seen at grows with the square root of its apparent reflectance
    ``albedo (0.3 + 0.7 |cos|)`` (50 m at 10 %, the HDL-64E's pavement figure); returns fade out
    between 0.8 and 1.2 times it. ``u`` (N,) are uniform draws.
    """
    rho = np.maximum(albedo * (0.3 + 0.7 * cosi), 1e-4)
    reach = np.minimum(RANGE_AT_10PCT * np.sqrt(rho / 0.1), max_range)
    x = np.clip((np.nan_to_num(t, posinf=1e9) - 0.8 * reach) / (0.4 * reach), 0.0, 1.0)
    p = x * x * (3 - 2 * x)
    p = np.where(albedo < 0.08, np.maximum(p, GLASS_LOSS), p)
    return u < p


# ----------------------------------------------------------------------------- IMU


def imu_noise(profile: str, scale: float) -> ImuNoise | None:
    """The noise levels of a profile scaled by ``scale`` (0: None, the exact IMU)."""
    base = OXTS_NOISE if profile == "oxts" else ImuNoise()
    return base.scaled(scale) if scale > 0 else None


def body_vibration(rng: np.random.Generator, t: np.ndarray, speed: np.ndarray) -> np.ndarray:
    """(N, 3) roll, pitch, yaw offsets (rad) on the uniform time grid ``t`` (s): white noise band-passed to
    :data:`VIBRATION_BAND` in the frequency domain, scaled so that its rate has :data:`VIBRATION_RATE_RMS`
    at 15 m/s, times ``speed / 15`` (none at a standstill)."""
    t = np.asarray(t, np.float64)
    dt = float(t[1] - t[0])
    f = np.fft.rfftfreq(len(t), dt)
    keep = (f >= VIBRATION_BAND[0]) & (f <= VIBRATION_BAND[1])
    spec = np.fft.rfft(rng.standard_normal((3, len(t))), axis=1) * keep
    angle = np.fft.irfft(spec, n=len(t), axis=1)
    rate_spec = spec * (2j * np.pi * f)
    rate_rms = np.sqrt((np.fft.irfft(rate_spec, n=len(t), axis=1) ** 2).mean(1))
    angle *= (VIBRATION_RATE_RMS / np.maximum(rate_rms, 1e-30))[:, None]
    return (angle * (np.clip(speed, 0.0, None) / 15.0)).T


def sync_times(rng: np.random.Generator, scan_times: np.ndarray) -> np.ndarray:
    """KITTI sync: one sample per scan, within +-2 ms of it (the first at or before, the last at or after)."""
    j = rng.uniform(-SYNC_JITTER, SYNC_JITTER, len(scan_times))
    j[0], j[-1] = -abs(j[0]), abs(j[-1])
    return np.asarray(scan_times, np.float64) + j


def imu_extrinsic(on: bool) -> tuple[np.ndarray, np.ndarray]:
    """(R, T) of ``p_velo = R p_imu + T``: KITTI's when on, identity otherwise."""
    if on:
        return KITTI_R_VELO_IMU.copy(), KITTI_T_VELO_IMU.copy()
    return np.eye(3), np.zeros(3)


def simulate_imu_realistic(traj, times: np.ndarray, noise: ImuNoise | None, rng: np.random.Generator,
                           latency: float = 0.0, extrinsic: bool = False) -> np.ndarray:
    """(K, 7) rows ``[t, ax, ay, az, wx, wy, wz]`` in the IMU frame, stamped ``times``.

    The reading stamped t is the state at ``t - latency``. With ``extrinsic`` the IMU sits at
    KITTI's ``calib_imu_to_velo`` pose: rates rotated into its frame, specific force of its own
    point (lever arm ``T``, second derivative by central differences, 1 ms). Noise as
    :func:`transfusionodom.sim.imu.simulate_imu`, white noise of a 100 Hz device whatever the
    sampling (a 10 Hz stream picks samples of the 100 Hz one), bias walk over the real gaps.
    """
    stamps = np.asarray(times, np.float64)
    t = stamps - latency
    R_vi, T_vi = imu_extrinsic(extrinsic)
    w = traj.angular_velocity(t) @ R_vi               # (R_vi^T w)^T rows
    if extrinsic:
        h = 1e-3
        lever = [traj.position(t + d) + traj.rotation(t + d) @ T_vi for d in (-h, 0.0, h)]
        acc = (lever[0] - 2 * lever[1] + lever[2]) / h ** 2
        R_wi = traj.rotation(t) @ R_vi
        f = np.einsum("nji,nj->ni", R_wi, acc - np.array([0.0, 0.0, -9.81]))
    else:
        f = traj.specific_force(t)
    k = len(t)
    e = rng.standard_normal((6, k, 3))
    if noise is not None:
        dt = np.r_[1.0 / RATE_HZ, np.diff(stamps)][:, None]
        ba = noise.accel_bias_init * e[0, 0] + np.cumsum(noise.accel_bias_walk * np.sqrt(dt) * e[1], axis=0)
        bg = noise.gyro_bias_init * e[2, 0] + np.cumsum(noise.gyro_bias_walk * np.sqrt(dt) * e[3], axis=0)
        f = f + ba + noise.accel_noise_density * np.sqrt(RATE_HZ) * e[4]
        w = w + bg + noise.gyro_noise_density * np.sqrt(RATE_HZ) * e[5]
    return np.c_[stamps, f, w]
