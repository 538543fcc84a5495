"""Per-pair rotation error of the integrated gyro under the simulator's IMU realism options.

    .venv/bin/python docs/notes/imu_rate_effect.py

Development worlds 00-02 of seed 5151, 200 frames. Between two scans the gyro is integrated
(midpoint rule over the samples inside, the ends linearly interpolated onto the scan times, as
tests/test_sim.py does) and compared with the ground-truth relative rotation of the LiDAR. The
integrator takes the readings as LiDAR-frame rates (it does not know the latency or the
extrinsic), which is what a model trained on the default simulator assumes.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from transfusionodom.sim import Realism, ground_truth
from transfusionodom.sim.realism import imu_noise


def gyro_rotation(imu: np.ndarray, t0: float, t1: float) -> np.ndarray:
    inside = imu[(imu[:, 0] > t0) & (imu[:, 0] < t1)]
    ends = [np.r_[t, [np.interp(t, imu[:, 0], imu[:, c]) for c in range(4, 7)]] for t in (t0, t1)]
    rows = np.vstack([ends[0], inside[:, [0, 4, 5, 6]], ends[1]])
    R = Rotation.identity()
    for a, b in zip(rows[:-1], rows[1:]):
        R = R * Rotation.from_rotvec(0.5 * (a[1:] + b[1:]) * (b[0] - a[0]))
    return R.as_matrix()


def rotation_rmse(realism: Realism, seqs=("00", "01", "02"), frames: int = 200, seed: int = 5151) -> float:
    errs = []
    for s in seqs:
        sc = ground_truth(s, frames, seed, realism=realism)
        imu = sc.imu(imu_noise(realism.imu_profile, 1.0), np.random.default_rng(1))
        P = sc.poses()
        for i in range(frames - 1):
            R_gt = P[i, :3, :3].T @ P[i + 1, :3, :3]
            R = gyro_rotation(imu, sc.times[i], sc.times[i + 1])
            errs.append(np.degrees(np.linalg.norm(Rotation.from_matrix(R_gt.T @ R).as_rotvec())))
    return float(np.sqrt(np.mean(np.square(errs))))


if __name__ == "__main__":
    cases = {"default (100 Hz, sim noise)": Realism(),
             "100 Hz, OXTS noise": Realism(imu_profile="oxts"),
             "10 Hz (sync), sim noise": Realism(imu_rate=10),
             "10 Hz, OXTS noise": Realism(imu_rate=10, imu_profile="oxts"),
             "100 Hz, latency 5 ms": Realism(imu_latency=0.005),
             "100 Hz, KITTI extrinsic (integrated as if LiDAR frame)": Realism(imu_extrinsic=True),
             "all (10 Hz, OXTS, 5 ms, extrinsic)": Realism(imu_rate=10, imu_profile="oxts", imu_latency=0.005,
                                                           imu_extrinsic=True)}
    print("| IMU | gyro-only rotation RMSE, deg per frame |\n|---|---:|")
    for name, r in cases.items():
        print(f"| {name} | {rotation_rmse(r):.4f} |")
