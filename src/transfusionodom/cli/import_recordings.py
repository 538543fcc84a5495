"""``tfodom import kitti-raw|bag|clouds``: real recordings -> the KITTI-odometry layout every command reads.

    tfodom import kitti-raw --drive DATE/DATE_drive_NNNN_sync --out DS [--seq NN] [--copy]
    tfodom import bag --bag PATH --lidar-topic T --imu-topic T [--gt-topic T | --gt-tf PARENT CHILD] --out DS
    tfodom import clouds --scans DIR --poses FILE --imu CSV --out DS

The importers are :mod:`transfusionodom.io.importers`. After an import ``tfodom inspect DS`` shows what came in.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from transfusionodom.fsutil import check_name, check_output
from transfusionodom.io.importers.bag import BagTopics, import_bag
from transfusionodom.io.importers.clouds import import_clouds
from transfusionodom.io.importers.kitti_raw import import_kitti_raw

IMPORTERS = ("kitti-raw", "bag", "clouds")


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", type=Path, required=True, help="dataset root to create or add the sequence to")
    p.add_argument("--seq", default="00", help="sequence name in the dataset (default 00)")
    p.add_argument("--force", action="store_true", help="replace the sequence if the dataset already has it")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def add_bag_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--bag", type=Path, required=True, help="a ROS 1 .bag file or a ROS 2 bag folder")
    p.add_argument("--lidar-topic", required=True, help="sensor_msgs/PointCloud2 topic")
    p.add_argument("--imu-topic", required=True, help="sensor_msgs/Imu topic")
    gt = p.add_mutually_exclusive_group()
    gt.add_argument("--gt-topic", help="ground truth: nav_msgs/Odometry, geometry_msgs/PoseStamped, "
                                       "PoseWithCovarianceStamped or TransformStamped (the LiDAR pose)")
    gt.add_argument("--gt-tf", nargs=2, metavar=("PARENT", "CHILD"), help="ground truth from /tf: PARENT -> CHILD")
    p.add_argument("--rgb-topic", help="sensor_msgs/Image colour topic (optional)")
    p.add_argument("--depth-topic", help="sensor_msgs/Image depth topic (optional)")
    p.add_argument("--layout", choices=("kitti", "gazebo"), default="kitti", help="output layout (default kitti)")


def add_clouds_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scans", type=Path, required=True, help="folder of .pcd / .ply / .bin scans (name order)")
    p.add_argument("--poses", type=Path, required=True, help="TUM (t tx ty tz qx qy qz qw) or KITTI (12 a line) poses")
    p.add_argument("--imu", type=Path, required=True, help="IMU table: t, ax, ay, az, wx, wy, wz (CSV or spaces)")
    p.add_argument("--times", type=Path, default=None, help="scan times, one a line (default: the file names)")


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="kind", required=True, metavar="KIND", help=", ".join(IMPORTERS))
    k = sub.add_parser("kitti-raw", help="a KITTI raw drive (sync or extract) as KITTI ships it")
    k.add_argument("--drive", type=Path, required=True,
                   help="the drive folder, e.g. 2011_09_26/2011_09_26_drive_0048_sync (calib_*.txt beside it)")
    k.add_argument("--copy", action="store_true", help="copy the scans (default: symbolic links to them)")
    _common(k)
    add_bag_arguments(sub.add_parser("bag", help="a ROS 1 .bag or a ROS 2 bag folder (.db3 / .mcap)"))
    _common(sub.choices["bag"])
    add_clouds_arguments(sub.add_parser("clouds", help="a folder of .pcd / .ply / .bin scans + poses + IMU CSV"))
    _common(sub.choices["clouds"])


def check_paths(args: argparse.Namespace) -> None:
    """Before anything is read: a plain --seq name, and an --out that is not inside the recording."""
    check_name(args.seq, "--seq")
    source = {"kitti-raw": "drive", "bag": "bag", "clouds": "scans"}[args.kind]
    inputs = [getattr(args, source)]
    if args.kind == "clouds":
        inputs += [args.poses, args.imu] + ([args.times] if args.times else [])
    check_output(args.out, "--out", inputs=inputs)


def run(args: argparse.Namespace) -> int:
    progress = not args.no_progress
    check_paths(args)
    if args.kind == "kitti-raw":
        prov = import_kitti_raw(args.drive, args.out, seq=args.seq, copy=args.copy, force=args.force,
                                progress=progress)
    elif args.kind == "bag":
        topics = BagTopics(args.lidar_topic, args.imu_topic, gt=args.gt_topic, gt_tf=args.gt_tf,
                           rgb=args.rgb_topic, depth=args.depth_topic)
        prov = import_bag(args.bag, args.out, topics, seq=args.seq, layout=args.layout, force=args.force,
                          progress=progress)
    else:
        prov = import_clouds(args.scans, args.poses, args.imu, args.out, times=args.times, seq=args.seq,
                             force=args.force, progress=progress)
    for note in prov.get("notes", []):
        print(f"note: {note}")
    print(f"imported {prov['frames']} frames from {prov['source']} as sequence {args.seq} of {args.out} "
          f"(tfodom inspect {args.out})")
    return 0
