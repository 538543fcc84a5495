"""Small ROS 1 / ROS 2 bags written with rosbags for the import tests (scans from fake_kitti)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from fake_kitti import imu_signal, scan_at, velo_poses

T0_NS = 1_650_000_000 * 10 ** 9 + 123_456_789
IMU_HZ = 100


def _time(ts, ns):
    return ts.types["builtin_interfaces/msg/Time"](sec=ns // 10 ** 9, nanosec=ns % 10 ** 9)


def _header(ts, ns, frame, ros1):
    H = ts.types["std_msgs/msg/Header"]
    return H(seq=0, stamp=_time(ts, ns), frame_id=frame) if ros1 else H(stamp=_time(ts, ns), frame_id=frame)


def cloud_msg(ts, ns, pts, ros1, order=("intensity", "z", "x", "y"), xyz="f8", pad=3):
    """PointCloud2 with fields in ``order``; x y z of type ``xyz``, intensity uint8; ``pad`` bytes per point spare."""
    F = ts.types["sensor_msgs/msg/PointField"]
    code = {"f4": 7, "f8": 8, "u1": 2}
    kinds = {k: ("u1" if k == "intensity" else xyz) for k in order}
    offs, off = {}, 0
    for k in order:
        offs[k] = off
        off += np.dtype(kinds[k]).itemsize
    step = off + pad
    dt = np.dtype({"names": list(order), "formats": ["<" + kinds[k] for k in order],
                   "offsets": [offs[k] for k in order], "itemsize": step})
    rec = np.zeros(len(pts), dtype=dt)
    for j, k in enumerate("xyz"):
        rec[k] = pts[:, j]
    rec["intensity"] = np.clip(pts[:, 3] * 255, 0, 255)
    fields = [F(name=k, offset=offs[k], datatype=code[kinds[k]], count=1) for k in order]
    return ts.types["sensor_msgs/msg/PointCloud2"](
        header=_header(ts, ns, "velodyne", ros1), height=1, width=len(pts), fields=fields, is_bigendian=False,
        point_step=step, row_step=step * len(pts), data=np.frombuffer(rec.tobytes(), np.uint8), is_dense=True)


def imu_msg(ts, ns, v, ros1):
    V3, Q = ts.types["geometry_msgs/msg/Vector3"], ts.types["geometry_msgs/msg/Quaternion"]
    cov = np.zeros(9)
    cov[0] = -1.0                                   # no orientation
    return ts.types["sensor_msgs/msg/Imu"](
        header=_header(ts, ns, "imu", ros1), orientation=Q(x=0.0, y=0.0, z=0.0, w=1.0), orientation_covariance=cov,
        angular_velocity=V3(x=v[3], y=v[4], z=v[5]), angular_velocity_covariance=np.zeros(9),
        linear_acceleration=V3(x=v[0], y=v[1], z=v[2]), linear_acceleration_covariance=np.zeros(9))


def odom_msg(ts, ns, T, ros1):
    g = ts.types
    q = Rotation.from_matrix(T[:3, :3]).as_quat()
    pose = g["geometry_msgs/msg/Pose"](position=g["geometry_msgs/msg/Point"](x=T[0, 3], y=T[1, 3], z=T[2, 3]),
                                       orientation=g["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]))
    return g["nav_msgs/msg/Odometry"](
        header=_header(ts, ns, "map", ros1), child_frame_id="velodyne",
        pose=g["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
        twist=g["geometry_msgs/msg/TwistWithCovariance"](
            twist=g["geometry_msgs/msg/Twist"](linear=g["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
                                               angular=g["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)),
            covariance=np.zeros(36)))


def tf_msg(ts, ns, T, ros1, parent="map", child="velodyne"):
    g = ts.types
    q = Rotation.from_matrix(T[:3, :3]).as_quat()
    tr = g["geometry_msgs/msg/TransformStamped"](
        header=_header(ts, ns, parent, ros1), child_frame_id=child,
        transform=g["geometry_msgs/msg/Transform"](
            translation=g["geometry_msgs/msg/Vector3"](x=T[0, 3], y=T[1, 3], z=T[2, 3]),
            rotation=g["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3])))
    return g["tf2_msgs/msg/TFMessage"](transforms=[tr])


def write_bag(path: Path, ros: int = 1, n: int = 12, gt: str = "odom", imu_order=None, cloud=None, beams=16):
    """Write a bag: /velodyne_points (10 Hz), /imu (100 Hz), /odom or /tf ground truth (20 Hz).

    Returns ``(scan times ns, velodyne poses (n, 4, 4) at the scans, scans (list of (K, 4)), imu (M, 7) s)``.
    ``imu_order`` permutes the IMU messages (to make timestamps go backwards); ``cloud`` overrides
    cloud_msg keyword arguments.
    """
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC if ros == 1 else Stores.LATEST)
    if ros == 1:
        from rosbags.rosbag1 import Writer

        w = Writer(path)
    else:
        from rosbags.rosbag2 import Writer

        w = Writer(path, version=9)
    t_gt = np.arange(-1, 2 * n) * 0.05                # 20 Hz, starting 50 ms before the first scan
    gt_poses = velo_poses(len(t_gt), dt=0.05)
    poses = gt_poses[1::2][:n]                         # the LiDAR at the scans (t = 0.1 k)
    scan_ns = T0_NS + np.arange(n, dtype=np.int64) * 100_000_000
    rng = np.random.default_rng(1)
    scans = [scan_at(T, beams=beams, rng=rng) for T in poses]
    t_imu = np.arange(-0.02, (n - 1) * 0.1 + 0.03, 1 / IMU_HZ)
    imu = np.c_[t_imu, imu_signal(t_imu)]
    ser = ts.serialize_ros1 if ros == 1 else ts.serialize_cdr
    msgs = []
    for k in range(n):
        msgs.append(("/velodyne_points", "sensor_msgs/msg/PointCloud2", int(scan_ns[k]),
                     cloud_msg(ts, int(scan_ns[k]), scans[k], ros == 1, **(cloud or {}))))
    order = np.arange(len(imu)) if imu_order is None else imu_order
    for j, k in enumerate(order):
        ns = T0_NS + int(round(imu[k, 0] * 1e9))
        msgs.append(("/imu", "sensor_msgs/msg/Imu", T0_NS + int(round(imu[j, 0] * 1e9)),
                     imu_msg(ts, ns, imu[k, 1:], ros == 1)))
    for t, T in zip(t_gt, gt_poses):
        ns = T0_NS + int(round(t * 1e9))
        if gt == "odom":
            msgs.append(("/odom", "nav_msgs/msg/Odometry", ns, odom_msg(ts, ns, T, ros == 1)))
        else:
            msgs.append(("/tf", "tf2_msgs/msg/TFMessage", ns, tf_msg(ts, ns, T, ros == 1)))
    w.open()
    conns = {}
    for topic, typ in sorted({(m[0], m[1]) for m in msgs}):
        conns[topic] = w.add_connection(topic, typ, typestore=ts)
    for topic, typ, ns, msg in sorted(msgs, key=lambda m: m[2]):
        w.write(conns[topic], ns, ser(msg, typ))
    w.close()
    return scan_ns, np.linalg.inv(poses[0]) @ poses, scans, imu
