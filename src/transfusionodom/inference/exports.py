"""What robotics tools read, made from a prediction folder: a map, a ROS 2 bag (and a Rerun recording,
:mod:`transfusionodom.inference.rerun_export`). ``tfodom predict --map / --bag-out / --rerun``
(:mod:`transfusionodom.inference.extra_outputs`).

Everything starts from what ``tfodom predict`` wrote (``PRED/NN.txt`` in cam0, ``NN_traj_cov.txt``,
``NN_cov.txt``) and the dataset's scans, so it works on any prediction folder:

- :func:`load_run`: one sequence's predicted LiDAR poses (frame 0 = identity), trajectory covariances,
  per-pair covariances, times, scans and ground truth (:class:`PredictedRun`);
- :func:`accumulate_map` / :func:`voxel_downsample`: every ``every``-th scan moved along the predicted
  trajectory into the LiDAR frame of frame 0, one point per ``voxel`` metre cube (the mean of the points merged into it);
  :func:`write_map_ply`: a binary little-endian .ply (x y z float32, intensity float32) with plyfile;
- :func:`world_pose_cov`: a trajectory covariance (right perturbation, body frame) in the ROS convention
  (position and rotation perturbations in the parent frame);
- :func:`write_bag`: ``nav_msgs/msg/Odometry`` with pose and twist covariance for every frame,
  ``tf2_msgs/msg/TFMessage`` (odom -> velodyne) and the whole ``nav_msgs/msg/Path`` once at the end,
  as a ROS 2 bag (rosbags, sqlite3 storage), which Foxglove, RViz and ``ros2 bag`` read.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np
from scipy.spatial.transform import Rotation

from transfusionodom.errors import UserError
from transfusionodom.fsutil import atomic_dir, atomic_path
from transfusionodom.geometry import velo_from_cam
from transfusionodom.io.formats import read_poses
from transfusionodom.io.sources import Sequence, open_sequence
from transfusionodom.preprocess.manifest import source_options
from transfusionodom.uncertainty.covariance import read_pair_cov, read_traj_cov

PARENT_FRAME, CHILD_FRAME = "odom", "velodyne"


@dataclass
class PredictedRun:
    """One predicted sequence, LiDAR frame: ``poses`` (N, 4, 4) of frames ``index`` (N,) in frame 0's frame,
    ``traj_cov`` (N, 6, 6) or None, ``pair_cov`` (N-1, 6, 6) or None, ``times`` (N,) s, ``gt`` (N, 4, 4) or None."""

    seq: str
    sequence: Sequence
    index: np.ndarray
    poses: np.ndarray
    times: np.ndarray
    traj_cov: Optional[np.ndarray] = None
    pair_cov: Optional[np.ndarray] = None
    gt: Optional[np.ndarray] = None


def load_run(cfg, data: str | Path, pred_dir: str | Path, seq: str) -> PredictedRun:
    """The prediction of ``seq`` in ``pred_dir`` with the dataset's sequence (read as ``cfg.data`` says)."""
    pred_dir = Path(pred_dir)
    sequence = open_sequence(cfg.data.source, data, seq, **source_options(cfg))
    path = pred_dir / f"{seq}.txt"
    if not path.is_file():
        raise UserError("no prediction of this sequence", path)
    P, idx = read_poses(path)
    idx = np.arange(len(P)) if idx is None else np.asarray(idx)
    if len(idx) and idx.max() >= len(sequence):
        raise UserError(f"prediction has frame {idx.max()}, the sequence {len(sequence)} frames", path)
    poses = velo_from_cam(P, sequence.Tr)
    traj = pair = None
    if (pred_dir / f"{seq}_traj_cov.txt").is_file():
        traj = read_traj_cov(pred_dir / f"{seq}_traj_cov.txt")
        traj = traj if len(traj) == len(poses) else None
    if (pred_dir / f"{seq}_cov.txt").is_file():
        pair = read_pair_cov(pred_dir / f"{seq}_cov.txt")
        pair = pair if len(pair) == len(poses) - 1 else None
    gt = None
    if sequence.poses is not None:
        G = sequence.poses[idx]
        gt = np.linalg.solve(G[0], G) if len(G) else G
    return PredictedRun(seq, sequence, idx, poses, sequence.times[idx], traj, pair, gt)


# --------------------------------------------------------------------------- map


def voxel_downsample(points: np.ndarray, voxel: float) -> np.ndarray:
    """(K, C) points -> one per ``voxel`` metre cube (the mean of its rows); columns 0-2 are x y z."""
    pts = np.asarray(points, dtype=np.float64)
    if voxel <= 0 or len(pts) == 0:
        return pts
    keys = np.floor(pts[:, :3] / voxel).astype(np.int64) + (1 << 20)     # 21 bits an axis: +-2^20 voxels
    if keys.min() < 0 or keys.max() >= (1 << 21):
        raise UserError(f"the map spans more than {voxel * (1 << 20):.0f} m from frame 0 at voxel {voxel} m: "
                        "use a larger --map-voxel")
    key = (keys[:, 0] << 42) | (keys[:, 1] << 21) | keys[:, 2]
    _, inv, counts = np.unique(key, return_inverse=True, return_counts=True)
    out = np.stack([np.bincount(inv, weights=pts[:, j], minlength=len(counts)) for j in range(pts.shape[1])], 1)
    return out / counts[:, None]


def accumulate_map(run: PredictedRun, voxel: float = 0.2, every: int = 1, max_range: float = 0.0) -> np.ndarray:
    """(K, 4) x y z intensity: every ``every``-th scan moved by its predicted pose into frame 0's LiDAR
    frame, non-finite points and (``max_range`` > 0) farther points dropped, voxel-downsampled as it grows."""
    acc, pending = np.zeros((0, 4)), []
    for k in range(0, len(run.index), max(int(every), 1)):
        s = np.asarray(run.sequence.scan(int(run.index[k])), dtype=np.float64)
        if s.ndim != 2 or not len(s):
            continue
        s = s[np.all(np.isfinite(s[:, :3]), axis=1)]
        if max_range > 0:
            s = s[np.linalg.norm(s[:, :3], axis=1) <= max_range]
        inten = s[:, 3] if s.shape[1] > 3 else np.zeros(len(s))
        T = run.poses[k]
        w = s[:, :3] @ T[:3, :3].T + T[:3, 3]
        pending.append(voxel_downsample(np.c_[w, inten], voxel))
        if sum(len(p) for p in pending) > 2 * len(acc) + 500_000:    # merge now and then, not every scan
            acc, pending = voxel_downsample(np.vstack([acc, *pending]), voxel), []
    return voxel_downsample(np.vstack([acc, *pending]), voxel) if pending else acc


def write_map_ply(path: str | Path, points: np.ndarray) -> Path:
    """Binary little-endian .ply, vertex x y z intensity (float32), written atomically."""
    from plyfile import PlyData, PlyElement

    pts = np.asarray(points)
    rec = np.zeros(len(pts), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4")])
    for j, k in enumerate(("x", "y", "z", "intensity")):
        rec[k] = pts[:, j] if pts.shape[1] > j else 0.0
    path = Path(path)
    with atomic_path(path) as tmp:
        PlyData([PlyElement.describe(rec, "vertex")], text=False, byte_order="<").write(str(tmp))
    return path


# --------------------------------------------------------------------------- ROS 2 bag


def world_pose_cov(T: np.ndarray, P: np.ndarray) -> np.ndarray:
    """(6, 6) right-perturbation covariance (body frame, [rho phi]) of pose ``T`` -> the ROS pose covariance
    (x y z, then rotation about the parent's x y z axes): ``B P B^T``, ``B = blockdiag(R, R)`` (first order)."""
    B = np.zeros((6, 6))
    B[:3, :3] = B[3:, 3:] = T[:3, :3]
    C = B @ P @ B.T
    return 0.5 * (C + C.T)


def _stamp(types, t: float):
    sec = int(np.floor(t))
    return types["builtin_interfaces/msg/Time"](sec=sec, nanosec=int(round((t - sec) * 1e9)) % 1_000_000_000)


def _pose_msg(types, T):
    q = Rotation.from_matrix(T[:3, :3]).as_quat()
    return types["geometry_msgs/msg/Pose"](
        position=types["geometry_msgs/msg/Point"](x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
        orientation=types["geometry_msgs/msg/Quaternion"](x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])))


def bag_messages(run: PredictedRun, types, prefix: str = "", t0: float = 0.0) -> list[tuple]:
    """``(topic, msgtype, timestamp ns, message)`` of one sequence: Odometry and TF for every frame, the Path
    at the end. Times are the sequence's, plus ``t0`` s (a dataset clock starting at 0 is kept)."""
    V3, Hdr = types["geometry_msgs/msg/Vector3"], types["std_msgs/msg/Header"]
    out, path_poses = [], []
    for k, T in enumerate(run.poses):
        t = float(run.times[k]) + t0
        ns = int(round(t * 1e9))
        hdr = Hdr(stamp=_stamp(types, t), frame_id=PARENT_FRAME)
        pose_cov = world_pose_cov(T, run.traj_cov[k]) if run.traj_cov is not None else np.zeros((6, 6))
        lin = ang = np.zeros(3)
        twist_cov = np.zeros((6, 6))
        if k > 0:   # the pair that ended at this frame, in the child (body) frame
            dt = max(float(run.times[k] - run.times[k - 1]), 1e-6)
            rel = np.linalg.solve(run.poses[k - 1], T)
            lin, ang = rel[:3, 3] / dt, Rotation.from_matrix(rel[:3, :3]).as_rotvec() / dt
            if run.pair_cov is not None:
                twist_cov = run.pair_cov[k - 1] / dt ** 2
        odom = types["nav_msgs/msg/Odometry"](
            header=hdr, child_frame_id=CHILD_FRAME,
            pose=types["geometry_msgs/msg/PoseWithCovariance"](pose=_pose_msg(types, T),
                                                                covariance=pose_cov.reshape(-1).astype(np.float64)),
            twist=types["geometry_msgs/msg/TwistWithCovariance"](
                twist=types["geometry_msgs/msg/Twist"](linear=V3(x=float(lin[0]), y=float(lin[1]), z=float(lin[2])),
                                                       angular=V3(x=float(ang[0]), y=float(ang[1]), z=float(ang[2]))),
                covariance=twist_cov.reshape(-1).astype(np.float64)))
        out.append((f"{prefix}/odometry", "nav_msgs/msg/Odometry", ns, odom))
        q = Rotation.from_matrix(T[:3, :3]).as_quat()
        tf = types["geometry_msgs/msg/TransformStamped"](
            header=hdr, child_frame_id=CHILD_FRAME + (prefix.replace("/", "_") if prefix else ""),
            transform=types["geometry_msgs/msg/Transform"](
                translation=V3(x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
                rotation=types["geometry_msgs/msg/Quaternion"](x=float(q[0]), y=float(q[1]), z=float(q[2]),
                                                               w=float(q[3]))))
        out.append(("/tf", "tf2_msgs/msg/TFMessage", ns, types["tf2_msgs/msg/TFMessage"](transforms=[tf])))
        path_poses.append(types["geometry_msgs/msg/PoseStamped"](header=hdr, pose=_pose_msg(types, T)))
    if path_poses:
        last = out[-1][2]
        path = types["nav_msgs/msg/Path"](header=Hdr(stamp=path_poses[-1].header.stamp, frame_id=PARENT_FRAME),
                                          poses=path_poses)
        out.append((f"{prefix}/path", "nav_msgs/msg/Path", last, path))
    return out


def write_bag(out_dir: str | Path, runs: list[PredictedRun], t0: float = 0.0) -> Path:
    """A ROS 2 bag folder (sqlite3) of every run: topics ``/tfodom/odometry``, ``/tfodom/path`` and ``/tf``
    (``/tfodom/NN/...`` when there are several sequences). Written atomically; an existing folder is refused."""
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore

    out_dir = Path(out_dir)
    if out_dir.exists():
        raise UserError("--bag-out folder exists already (a ROS 2 bag is written into a new folder)", out_dir)
    ts = get_typestore(Stores.ROS2_HUMBLE)
    msgs = []
    for run in runs:
        prefix = "/tfodom" + (f"/{run.seq}" if len(runs) > 1 else "")
        msgs += bag_messages(run, ts.types, prefix, t0)
    msgs.sort(key=lambda m: m[2])
    with atomic_dir(out_dir) as tmp:
        inner = tmp / out_dir.name           # rosbags creates the bag folder and names its files after it
        w = Writer(inner, version=9)
        w.open()
        conns = {topic: w.add_connection(topic, typ, typestore=ts)
                 for topic, typ in sorted({(m[0], m[1]) for m in msgs})}
        for topic, typ, ns, msg in msgs:
            w.write(conns[topic], ns, ts.serialize_cdr(msg, typ))
        w.close()
        for f in inner.iterdir():            # metadata.yaml names its files relative to the folder
            f.rename(tmp / f.name)
        inner.rmdir()
    return out_dir

