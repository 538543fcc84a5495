"""``tfodom import bag``: a ROS 1 ``.bag`` or a ROS 2 bag folder (``.db3`` / ``.mcap``) -> a dataset.

Read with ``rosbags`` (pure Python, no ROS install). Topics:

- ``--lidar-topic``: sensor_msgs/PointCloud2 with x, y, z (any order, any numeric type,
  either byte order, row padding) and optionally intensity / reflectance / i; non-finite
  points are dropped. The scan time is the header stamp (the bag time when it is 0).
- ``--imu-topic``: sensor_msgs/Imu (linear_acceleration, angular_velocity; the orientation,
  when given, fills roll / pitch / yaw of the OXTS records).
- ground truth: ``--gt-topic`` (nav_msgs/Odometry, geometry_msgs/PoseStamped,
  PoseWithCovarianceStamped or TransformStamped) or ``--gt-tf PARENT CHILD`` (one edge of
  /tf). It is taken as the LiDAR pose, interpolated at the scan times (linear + slerp).
- ``--rgb-topic`` / ``--depth-topic``: sensor_msgs/Image (rgb8, bgr8, rgba8, bgra8, mono8;
  depth 16UC1/mono16 in mm or 32FC1 in m), the nearest image to each scan.

Scans outside the IMU's (and ground truth's) time span are dropped, and said in one line.
``--layout kitti`` (default) writes the KITTI-odometry layout with ``Tr`` = identity (the
LiDAR is "cam0") and the IMU as OXTS records; ``--layout gazebo`` the paper's Gazebo layout.
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation
from tqdm import tqdm

from transfusionodom.errors import UserError
from transfusionodom.io.formats import read_bin, write_bin
from transfusionodom.io.gazebo import interpolate_tum
from transfusionodom.io.importers.layout import oxts_lines_from_imu, stamp_line, staged
from transfusionodom.io.writers import GazeboSequenceWriter, write_png

# sensor_msgs/PointField datatype -> numpy kind and size
_FIELD_TYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
_GT_TYPES = ("Odometry", "PoseStamped", "PoseWithCovarianceStamped", "TransformStamped")
IMAGE_TOLERANCE_S = 0.05


@dataclass
class BagTopics:
    """The topics of a bag import: ``gt`` a ground-truth topic or ``gt_tf`` one (PARENT, CHILD) edge of /tf."""

    lidar: str
    imu: str
    gt: str | None = None
    gt_tf: tuple[str, str] | None = None
    rgb: str | None = None
    depth: str | None = None


# --------------------------------------------------------------------------- messages -> arrays

def _stamp_ns(msg, bag_ns: int) -> int:
    st = msg.header.stamp
    ns = int(st.sec) * 10 ** 9 + int(st.nanosec)
    return ns if ns > 0 else int(bag_ns)


def cloud_points(msg, topic: str) -> np.ndarray:
    """sensor_msgs/PointCloud2 -> (N, 4) float32 x y z intensity (finite points only)."""
    fields = {f.name: f for f in msg.fields}
    missing = [k for k in "xyz" if k not in fields]
    if missing:
        raise UserError(f"topic {topic}: PointCloud2 has no {'/'.join(missing)} field "
                        f"(fields: {', '.join(fields) or 'none'})")
    end = ">" if msg.is_bigendian else "<"
    inten = next((k for k in ("intensity", "reflectance", "i") if k in fields), None)
    names = ["x", "y", "z"] + ([inten] if inten else [])
    for k in names:
        if fields[k].datatype not in _FIELD_TYPES:
            raise UserError(f"topic {topic}: PointCloud2 field {k!r} has unknown datatype {fields[k].datatype}")
    dt = np.dtype({"names": names, "formats": [end + _FIELD_TYPES[fields[k].datatype] for k in names],
                   "offsets": [fields[k].offset for k in names], "itemsize": msg.point_step})
    w, h = int(msg.width), int(msg.height)
    data = np.frombuffer(bytes(msg.data), dtype=np.uint8)
    if msg.row_step * h > data.size or msg.point_step * w > msg.row_step:
        raise UserError(f"topic {topic}: PointCloud2 data ({data.size} bytes) is shorter than "
                        f"height x row_step ({h} x {msg.row_step})")
    rows = data[: msg.row_step * h].reshape(h, msg.row_step)[:, : msg.point_step * w]
    rec = np.ascontiguousarray(rows).view(dt).reshape(-1)
    pts = np.column_stack([rec["x"], rec["y"], rec["z"],
                           rec[inten] if inten else np.zeros(len(rec))]).astype(np.float32)
    return pts[np.isfinite(pts).all(axis=1)]


def _pose_row(ns: int, p, q) -> tuple[int, list[float]]:
    return ns, [p.x, p.y, p.z, q.x, q.y, q.z, q.w]


def gt_row(msg, msgtype: str, ns: int) -> tuple[int, list[float]]:
    """(stamp ns, [tx, ty, tz, qx, qy, qz, qw]) of a ground-truth message (integer ns: float64 s loses 0.2 us)."""
    kind = msgtype.rsplit("/", 1)[-1]
    if kind == "Odometry" or kind == "PoseWithCovarianceStamped":
        return _pose_row(ns, msg.pose.pose.position, msg.pose.pose.orientation)
    if kind == "PoseStamped":
        return _pose_row(ns, msg.pose.position, msg.pose.orientation)
    return _pose_row(ns, msg.transform.translation, msg.transform.rotation)


def image_array(msg, topic: str, depth: bool) -> np.ndarray:
    """sensor_msgs/Image -> (H, W, 3) uint8 RGB, or (H, W) uint16 depth in mm."""
    enc, h, w = msg.encoding.lower(), int(msg.height), int(msg.width)
    data = np.frombuffer(bytes(msg.data), dtype=np.uint8)
    rows = data[: msg.step * h].reshape(h, msg.step)
    big = ">" if msg.is_bigendian else "<"
    if depth:
        if enc in ("16uc1", "mono16"):
            return np.ascontiguousarray(rows[:, : 2 * w]).view(big + "u2").reshape(h, w).astype(np.uint16)
        if enc == "32fc1":
            m = np.ascontiguousarray(rows[:, : 4 * w]).view(big + "f4").reshape(h, w)
            return np.where(np.isfinite(m) & (m > 0), np.round(m * 1000.0), 0).clip(0, 65535).astype(np.uint16)
    else:
        ch = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1}.get(enc)
        if ch is not None:
            px = rows[:, : ch * w].reshape(h, w, ch)
            if enc == "mono8":
                return np.repeat(px, 3, axis=2)
            return np.ascontiguousarray(px[..., [2, 1, 0]] if enc.startswith("bgr") else px[..., :3])
    raise UserError(f"topic {topic}: image encoding {msg.encoding!r} not supported "
                    + ("(16UC1, mono16, 32FC1)" if depth else "(rgb8, bgr8, rgba8, bgra8, mono8)"))


def _increasing(ns: list[int], topic: str, what: str) -> None:
    d = np.diff(np.asarray(ns, dtype=np.int64))
    if (d <= 0).any():
        k = int(np.nonzero(d <= 0)[0][0])
        raise UserError(f"topic {topic}: {what} timestamps go backwards or repeat at message {k + 2} "
                        f"({ns[k] / 1e9:.6f} s then {ns[k + 1] / 1e9:.6f} s)")


# --------------------------------------------------------------------------- the import

def _connections(reader, bag: Path, topics: dict[str, str]) -> dict[str, list]:
    have = {c.topic: c.msgtype for c in reader.connections}
    out = {}
    for role, topic in topics.items():
        if topic not in have:
            listing = ", ".join(f"{t} ({m.rsplit('/', 1)[-1]})" for t, m in sorted(have.items()))
            raise UserError(f"no topic {topic} ({role}); the bag has: {listing}", bag)
        out[role] = [c for c in reader.connections if c.topic == topic]
    return out


_ROLE_TYPES = {"lidar": ("PointCloud2", "--lidar-topic"), "imu": ("Imu", "--imu-topic"),
               "rgb": ("Image", "--rgb-topic"), "depth": ("Image", "--depth-topic"), "tf": ("TFMessage", "--gt-tf")}


def _check_types(conns: dict[str, list]) -> None:
    """Refuse a topic of the wrong message type for its role (a cloud topic given as --imu-topic)."""
    for role, (kind, flag) in _ROLE_TYPES.items():
        for c in conns.get(role, []):
            if c.msgtype.rsplit("/", 1)[-1] != kind:
                raise UserError(f"{flag} {c.topic} is {c.msgtype}, it needs sensor_msgs/{kind}"
                                if kind != "TFMessage" else f"{c.topic} is {c.msgtype}, --gt-tf needs tf2_msgs/TFMessage")


def _finite_imu(imu_ns: np.ndarray, imu: np.ndarray, rpy: np.ndarray, topic: str, notes: list[str]):
    """Drop the IMU messages with a non-finite value (they become IMU holes of the sequence), said in a note."""
    ok = np.isfinite(imu).all(axis=1)
    if ok.all():
        return imu_ns, imu, rpy
    first = int(np.nonzero(~ok)[0][0])
    notes.append(f"topic {topic}: {int((~ok).sum())} IMU messages with a NaN or inf value dropped (first: message "
                 f"{first + 1}): gaps in the IMU stream, interpolated when shorter than 0.1 s, else IMU holes")
    if ok.sum() < 2:
        raise UserError(f"topic {topic}: fewer than 2 IMU messages with finite values")
    return imu_ns[ok], imu[ok], rpy[ok]


def _finite_gt(rows: list, topic: str) -> None:
    """Refuse a ground-truth message with a non-finite position or orientation, naming it."""
    a = np.array([r[1] for r in rows], dtype=np.float64)
    for cols, what in ((slice(0, 3), "position"), (slice(3, 7), "orientation")):
        bad = np.nonzero(~np.isfinite(a[:, cols]).all(axis=1))[0]
        if bad.size:
            raise UserError(f"topic {topic}: ground-truth message {int(bad[0]) + 1} (stamp {rows[bad[0]][0] / 1e9:.6f} s) "
                            f"has a non-finite {what} {np.round(a[bad[0], cols], 6).tolist()}")


def read_bag(bag: Path, topics: BagTopics, scan_dir: Path, progress: bool = True) -> dict:
    """One pass over the bag: scans written to ``scan_dir/<k>.bin``; stamps, IMU, GT and images in memory."""
    from rosbags.highlevel import AnyReader, AnyReaderError
    from rosbags.typesys import Stores, get_typestore

    if not bag.exists():
        raise UserError("bag not found", bag)
    roles = {"lidar": topics.lidar, "imu": topics.imu}
    if topics.gt:
        roles["gt"] = topics.gt
    if topics.gt_tf:
        roles["tf"] = "/tf"
    for role in ("rgb", "depth"):
        if getattr(topics, role):
            roles[role] = getattr(topics, role)
    parent, child = (topics.gt_tf[0].strip("/"), topics.gt_tf[1].strip("/")) if topics.gt_tf else (None, None)
    got: dict = {"scan_ns": [], "imu": [], "imu_rpy": [], "gt": [], "rgb": [], "depth": []}
    try:
        reader = AnyReader([bag], default_typestore=get_typestore(Stores.LATEST))
        reader.open()
    except (AnyReaderError, OSError, ValueError) as exc:
        why = " ".join(" ".join(str(exc).split()).split())[:160]
        raise UserError(f"not a readable ROS bag ({why})", bag) from None
    try:
        conns = _connections(reader, bag, roles)
        _check_types(conns)
        role_of = {id(c): r for r, cs in conns.items() for c in cs}
        for role in ("gt",):
            for c in conns.get(role, []):
                if c.msgtype.rsplit("/", 1)[-1] not in _GT_TYPES:
                    raise UserError(f"topic {c.topic} is {c.msgtype}, ground truth needs one of {', '.join(_GT_TYPES)}")
        total = sum(c.msgcount for cs in conns.values() for c in cs)
        msgs = reader.messages(connections=[c for cs in conns.values() for c in cs])
        for conn, bag_ns, raw in tqdm(msgs, total=total, desc=f"reading {bag.name}", unit="msg",
                                      disable=not progress, leave=False):
            role = role_of[id(conn)]
            msg = reader.deserialize(raw, conn.msgtype)
            if role == "lidar":
                write_bin(scan_dir / f"{len(got['scan_ns'])}.bin", cloud_points(msg, conn.topic))
                got["scan_ns"].append(_stamp_ns(msg, bag_ns))
            elif role == "imu":
                a, w, q = msg.linear_acceleration, msg.angular_velocity, msg.orientation
                got["imu"].append([_stamp_ns(msg, bag_ns), a.x, a.y, a.z, w.x, w.y, w.z])
                got["imu_rpy"].append([q.x, q.y, q.z, q.w] if msg.orientation_covariance[0] != -1 else [0, 0, 0, 0])
            elif role == "gt":
                got["gt"].append(gt_row(msg, conn.msgtype, _stamp_ns(msg, bag_ns)))
            elif role == "tf":
                for tr in msg.transforms:
                    if tr.header.frame_id.strip("/") == parent and tr.child_frame_id.strip("/") == child:
                        got["gt"].append(gt_row(tr, "TransformStamped", _stamp_ns(tr, bag_ns)))
            else:
                got[role].append((_stamp_ns(msg, bag_ns), image_array(msg, conn.topic, role == "depth")))
    finally:
        reader.close()
    if len(got["scan_ns"]) < 2:
        raise UserError(f"topic {topics.lidar}: {len(got['scan_ns'])} point clouds, at least 2 needed", bag)
    if len(got["imu"]) < 2:
        raise UserError(f"topic {topics.imu}: {len(got['imu'])} IMU messages, at least 2 needed", bag)
    _increasing(got["scan_ns"], topics.lidar, "point cloud")
    _increasing([r[0] for r in got["imu"]], topics.imu, "IMU")
    if roles.keys() & {"gt", "tf"}:
        if not got["gt"]:
            raise UserError(f"no ground truth found ({'/tf ' + parent + ' -> ' + child if parent else topics.gt})",
                            bag)
        got["gt"].sort(key=lambda r: r[0])
        _finite_gt(got["gt"], topics.gt or f"/tf {parent} -> {child}")
    return got


def _keep_span(scan_s: np.ndarray, spans: dict[str, tuple[float, float]]) -> tuple[np.ndarray, list[str]]:
    keep = np.ones(len(scan_s), dtype=bool)
    notes = []
    for what, (a, b) in spans.items():
        inside = (scan_s >= a - 1e-6) & (scan_s <= b + 1e-6)
        if (keep & ~inside).any():
            notes.append(f"{int((keep & ~inside).sum())} scans outside the {what} ({a:.3f}..{b:.3f} s) dropped")
        keep &= inside
    return keep, notes


def _nearest(stamps_s: np.ndarray, t: np.ndarray, topic: str) -> np.ndarray:
    k = np.abs(stamps_s[None, :] - t[:, None]).argmin(axis=1)
    far = np.abs(stamps_s[k] - t)
    if far.max() > IMAGE_TOLERANCE_S:
        i = int(far.argmax())
        raise UserError(f"topic {topic}: no image within {IMAGE_TOLERANCE_S * 1e3:.0f} ms of scan {i} "
                        f"(nearest {far[i] * 1e3:.0f} ms away)")
    return k


def import_bag(bag: str | Path, out: str | Path, topics: BagTopics, seq: str = "00", layout: str = "kitti",
               force: bool = False, progress: bool = True) -> dict:
    """Import the bag ``bag`` as sequence ``seq`` of the dataset ``out`` (module docstring); returns the
    provenance written beside it. An existing sequence ``seq`` is refused unless ``force``."""
    bag, out = Path(bag), Path(out)
    with staged(out, seq, f"bag_{seq}") as st:
        scan_dir = st.root / "scans"
        scan_dir.mkdir()
        got = read_bag(bag, topics, scan_dir, progress)
        ns = np.asarray(got["scan_ns"], dtype=np.int64)
        imu_ns = np.asarray([r[0] for r in got["imu"]], dtype=np.int64)
        imu = np.asarray([r[1:] for r in got["imu"]], dtype=np.float64)
        notes: list[str] = []
        q = np.asarray(got["imu_rpy"], dtype=np.float64).reshape(-1, 4)
        imu_ns, imu, q = _finite_imu(imu_ns, imu, q, topics.imu, notes)
        imu = np.column_stack([(imu_ns - int(ns[0])) / 1e9, imu])
        t0 = int(ns[0])
        scan_s = (ns - t0) / 1e9
        spans = {"IMU stream": (imu[0, 0], imu[-1, 0])}
        gt = None
        if got["gt"]:
            gt = np.column_stack([(np.array([r[0] for r in got["gt"]], dtype=np.int64) - t0) / 1e9,
                                  np.array([r[1] for r in got["gt"]], dtype=np.float64)])
            spans["ground truth"] = (gt[0, 0], gt[-1, 0])
        keep, span_notes = _keep_span(scan_s, spans)
        notes += span_notes
        if keep.sum() < 2:
            raise UserError(f"{int(keep.sum())} scans inside the IMU and ground-truth time spans, at least 2 needed", bag)
        idx = np.nonzero(keep)[0]
        times = scan_s[idx]
        T = interpolate_tum(gt, times, bag) if gt is not None else None
        q = np.where(np.isfinite(q).all(axis=1, keepdims=True), q, 0.0)
        has_q = np.linalg.norm(q, axis=1) > 0.5
        rpy = np.zeros((len(q), 3))
        if has_q.any():
            rpy[has_q] = Rotation.from_quat(q[has_q]).as_euler("xyz")
        images = {}
        for role in ("rgb", "depth"):
            if got[role]:
                st_s = (np.asarray([s for s, _ in got[role]], dtype=np.int64) - t0) / 1e9
                images[role] = [got[role][j][1] for j in _nearest(st_s, times, getattr(topics, role))]
        if layout == "gazebo":
            _write_gazebo(st, idx, times + t0 / 1e9, T, imu, images, t0)
        else:
            _write_kitti(st, idx, times, ns[idx], T, imu, imu_ns, rpy, images)
        prov = {"importer": "bag", "source": str(bag.resolve()), "frames": int(len(idx)), "layout": layout,
                "topics": {"lidar": topics.lidar, "imu": topics.imu, "gt": topics.gt,
                           "gt_tf": topics.gt_tf, "rgb": topics.rgb, "depth": topics.depth},
                "poses": "ground truth taken as the LiDAR pose, interpolated at the scan header stamps"
                         if T is not None else "none",
                "imu": f"{len(imu)} samples" + (", orientation as roll/pitch/yaw" if has_q.any() else ""),
                "notes": notes}
        if layout == "gazebo":
            _install_gazebo(st.root / "gazebo", out, seq, force, prov)
        else:
            shutil.rmtree(scan_dir)                  # the scans not kept; the kept ones moved already
            st.install(out, prov, force=force)
    return prov


def _write_kitti(st, idx, times, scan_ns, T, imu, imu_ns, rpy, images) -> None:
    for i, k in enumerate(idx):
        os.replace(st.root / "scans" / f"{k}.bin", st.scan_path(i))
    poses = None if T is None else np.linalg.inv(T[0]) @ T
    st.write_frames(times, np.eye(4), poses)
    st.write_oxts([stamp_line(n) for n in imu_ns], oxts_lines_from_imu(imu, rpy), [stamp_line(n) for n in scan_ns])
    for role, folder in (("rgb", "image_2"), ("depth", "depth")):
        if role in images:
            (st.seq_dir / folder).mkdir()
            for i, img in enumerate(images[role]):
                write_png(st.seq_dir / folder / f"{i:06d}.png", img)


def _write_gazebo(st, idx, stamps_s, T, imu, images, t0) -> None:
    if T is None:
        raise UserError("--layout gazebo needs ground truth (--gt-topic or --gt-tf)")
    w = GazeboSequenceWriter(st.root / "gazebo", st.seq, camera=bool(images))
    if images and set(images) != {"rgb", "depth"}:
        raise UserError("--layout gazebo writes RGB and depth together: give both --rgb-topic and --depth-topic")
    for i, k in enumerate(idx):
        w.frame(i, float(stamps_s[i]), read_bin(st.root / "scans" / f"{k}.bin"),
                images["rgb"][i] if images else None, images["depth"][i] if images else None)
    raw = imu.copy()
    raw[:, 0] += t0 / 1e9
    w.finish(stamps_s, T, raw, {"source": "tfodom import bag"})


def _install_gazebo(tmp_root: Path, out: Path, seq: str, force: bool, prov: dict) -> None:
    """Gazebo layout: one folder per sequence under ``out``; refuse a clash unless --force."""
    dst = out / seq
    if dst.exists():
        if not force:
            raise UserError(f"already holds sequence folder {seq} (another --seq, or --force)", out)
        shutil.rmtree(dst)
    out.mkdir(parents=True, exist_ok=True)
    (tmp_root / seq / "import.json").write_text(json.dumps(prov, indent=2, sort_keys=True) + "\n")
    os.replace(tmp_root / seq, dst)
