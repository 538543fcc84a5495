"""Per-pair rotation error of the integrated gyro with and without the simulator's body vibration.

    cd docs/notes && ../../.venv/bin/python vibration_gyro.py

Development worlds 00-01 of seed 8181, 200 frames, OXTS noise. Prints RMS roll / pitch / yaw errors (deg) of
the gyro's rotation between two scans against the truth, for a 100 Hz stream (raw and Savitzky-Golay
filtered, integrated over every sample), a 10 Hz sync stream, and the filtered 100 Hz stream's two scan-time
samples alone (what the sparse-IMU fit sees).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from imu_rate_effect import gyro_rotation
from transfusionodom.preprocess.imu_image import savgol_filter_stream
from transfusionodom.sim import Realism, ground_truth
from transfusionodom.sim.realism import imu_noise


def errors(realism: Realism, filtered: bool, endpoints: bool, seqs=("00", "01"), frames=200, seed=8181):
    out = []
    for s in seqs:
        sc = ground_truth(s, frames, seed, realism=realism)
        imu = sc.imu(imu_noise(realism.imu_profile, 1.0), np.random.default_rng(1))
        if filtered:
            imu = savgol_filter_stream(imu)
        w = np.stack([np.interp(sc.times, imu[:, 0], imu[:, c]) for c in (4, 5, 6)], 1)
        P = sc.poses()
        for i in range(frames - 1):
            R_gt = Rotation.from_matrix(P[i, :3, :3].T @ P[i + 1, :3, :3])
            if endpoints:
                R = Rotation.from_rotvec(0.5 * (w[i] + w[i + 1]) * (sc.times[i + 1] - sc.times[i]))
            else:
                R = Rotation.from_matrix(gyro_rotation(imu, sc.times[i], sc.times[i + 1]))
            out.append(np.degrees((R_gt.inv() * R).as_rotvec()))
    return np.sqrt(np.mean(np.square(out), 0))


if __name__ == "__main__":
    cases = {"100 Hz, unfiltered": (100, False, False), "100 Hz, filtered": (100, True, False),
             "10 Hz": (10, False, False), "100 Hz filtered, scan-time samples only": (100, True, True)}
    print("| IMU | without vibration | with vibration |\n|---|---:|---:|")
    for name, (rate, filt, ends) in cases.items():
        cells = [" / ".join(f"{v:.4f}" for v in errors(Realism(imu_rate=rate, imu_profile="oxts", vibration=vib),
                                                        filt, ends)) for vib in (False, True)]
        print(f"| {name} | {cells[0]} | {cells[1]} |", flush=True)
