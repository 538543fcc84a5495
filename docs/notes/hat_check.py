"""Does the three-cornered hat recover a known reference noise? (notes/2026-12-22-reference-noise-and-compiled-stream.md)

    .venv/bin/python docs/notes/hat_check.py [RUN_DIR]

RUN_DIR (default /work/dev_vib, the dev run `tfodom demo --seed 6363`) holds data/ and pred/{lidar_only_prior,
kiss-icp}/ of test worlds 17 and 18. Prints the reference share per axis against the exact poses and against
them with white noise (0.01 m, 0.03 deg per pose) added.
"""
import sys

import numpy as np
import torch
from pathlib import Path
from transfusionodom.io.formats import read_poses, read_calib
from transfusionodom.geometry import velo_from_cam, euler_to_matrix
from transfusionodom.uncertainty.poses import relative_poses
from transfusionodom.uncertainty.reference_noise import hat_sd, hat_variances
RUN = Path(sys.argv[1] if len(sys.argv) > 1 else "/work/dev_vib")
D, P = RUN / "data", RUN / "pred"
rng = np.random.default_rng(0)
deg = np.array([1, 1, 1, 57.2958, 57.2958, 57.2958])
for seq in ("17", "18"):
    Tr = read_calib(D / "sequences" / seq / "calib.txt")["Tr"]
    G = velo_from_cam(read_poses(D / "poses" / f"{seq}.txt")[0], Tr)
    A = relative_poses(velo_from_cam(read_poses(P / "lidar_only_prior" / f"{seq}.txt")[0], Tr))
    B = relative_poses(velo_from_cam(read_poses(P / "kiss-icp" / f"{seq}.txt")[0], Tr))
    clean = hat_sd(hat_variances(A, B, relative_poses(G)))
    sd = np.array([0.01, 0.01, 0.01, np.radians(0.03), np.radians(0.03), np.radians(0.03)])  # per pose, white
    n = np.tile(np.eye(4), (len(G), 1, 1)); c = rng.normal(0, 1, (len(G), 6)) * sd
    n[:, :3, :3] = euler_to_matrix(torch.as_tensor(c[:, 3:])).numpy(); n[:, :3, 3] = c[:, :3]
    noisy = hat_sd(hat_variances(A, B, relative_poses(G @ n)))
    print(seq, "reference sd, clean GT:", np.round(clean[2] * deg, 4))
    print(seq, "reference sd, GT + white noise (expect sqrt2 x [0.01 m, 0.03 deg] = 0.0141 m, 0.0424 deg):", np.round(noisy[2] * deg, 4))
    print(seq, "ICP sd clean / noisy:", np.round(clean[0] * deg, 4), np.round(noisy[0] * deg, 4))
