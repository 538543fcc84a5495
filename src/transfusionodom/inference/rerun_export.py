"""``tfodom predict --rerun OUT.rrd``: a Rerun recording (rerun-sdk, the ``viewer`` extra) of predicted runs,
opened with ``rerun OUT.rrd``.

Entities (LiDAR frame of frame 0, z up for the simulator and KITTI's Velodyne), per sequence NN:
``world/NN/predicted`` (the trajectory so far, a line strip), ``world/NN/ground_truth`` (when known),
``world/NN/lidar`` (the pose of the current frame, a transform) with ``world/NN/lidar/scan`` (its scan,
voxel-downsampled) and ``world/NN/sigma`` (the 1-sigma position ellipsoid of the current frame from
``NN_traj_cov.txt``, rotated into the world frame). Timelines: ``frame`` (the index) and ``time`` (s).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from transfusionodom.errors import UserError
from transfusionodom.fsutil import atomic_path
from transfusionodom.inference.exports import PredictedRun, voxel_downsample


def position_ellipsoid(T: np.ndarray, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The 1-sigma position ellipsoid of pose ``T`` with right-perturbation covariance ``P`` (6, 6): half sizes
    (3,) m and the world-frame rotation as a quaternion x y z w (4,)."""
    C = T[:3, :3] @ P[:3, :3] @ T[:3, :3].T
    vals, vecs = np.linalg.eigh(0.5 * (C + C.T))
    if np.linalg.det(vecs) < 0:
        vecs[:, 0] *= -1.0
    return np.sqrt(np.clip(vals, 0.0, None)), Rotation.from_matrix(vecs).as_quat()


def write_rerun(path: str | Path, runs: list[PredictedRun], voxel: float = 0.2, every: int = 1) -> Path:
    """Write the recording of ``runs`` to ``path`` (atomically); every ``every``-th frame gets its scan."""
    try:
        import rerun as rr
    except ImportError:
        raise UserError("--rerun needs rerun-sdk: pip install -e '.[viewer]' (or make install)", path) from None
    path = Path(path)
    with atomic_path(path) as tmp:
        rec = rr.RecordingStream("transfusionodom")
        rec.save(str(tmp))
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        for run in runs:
            base = f"world/{run.seq}"
            xyz = run.poses[:, :3, 3]
            if run.gt is not None:
                rec.log(f"{base}/ground_truth", rr.LineStrips3D([run.gt[:, :3, 3]], colors=[[0, 0, 0]]), static=True)
            for k, T in enumerate(run.poses):
                rec.set_time("frame", sequence=int(run.index[k]))
                rec.set_time("time", duration=float(run.times[k]))
                rec.log(f"{base}/predicted", rr.LineStrips3D([xyz[:k + 1]], colors=[[31, 119, 180]]))
                rec.log(f"{base}/lidar", rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))
                if run.traj_cov is not None:
                    half, q = position_ellipsoid(T, run.traj_cov[k])
                    rec.log(f"{base}/sigma", rr.Ellipsoids3D(centers=[T[:3, 3]], half_sizes=[half],
                                                             quaternions=[rr.Quaternion(xyzw=q)],
                                                             colors=[[255, 127, 14]]))
                if k % max(int(every), 1) == 0:
                    s = np.asarray(run.sequence.scan(int(run.index[k])), dtype=np.float64)
                    s = s[np.all(np.isfinite(s[:, :3]), axis=1)] if s.ndim == 2 and len(s) else np.zeros((0, 3))
                    rec.log(f"{base}/lidar/scan", rr.Points3D(voxel_downsample(s[:, :3], voxel), radii=0.03))
        rec.flush()
        rec.disconnect()
    return path
