"""``tfodom baseline NAME``: its options; the work is :func:`transfusionodom.evaluation.baselines.write_baseline`."""

from __future__ import annotations

import argparse
from pathlib import Path

from transfusionodom.evaluation.baselines import BASELINES, SENSOR_RANGES, write_baseline
from transfusionodom.fsutil import check_name, check_output, dataset_parts


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("name", choices=BASELINES, help="which baseline")
    p.add_argument("--data", required=True, type=Path, help="dataset root (KITTI layout, e.g. tfodom simulate output)")
    p.add_argument("--seqs", nargs="*", default=None, help="sequences (default: all under --data)")
    p.add_argument("--out", required=True, type=Path, help="prediction folder (NN.txt, NN_time.txt)")
    p.add_argument("--source", default="kitti", help="data source (kitti | gazebo)")
    p.add_argument("--sensor", default="auto", choices=("auto", *SENSOR_RANGES),
                   help="LiDAR model for KISS-ICP's range limits (auto: from DIR/dataset.json, else hdl64)")
    p.add_argument("--min-range", type=float, default=None, help="KISS-ICP min range, m (default per sensor)")
    p.add_argument("--max-range", type=float, default=None, help="KISS-ICP max range, m (default per sensor)")
    p.add_argument("--voxel-size", type=float, default=None, help="KISS-ICP voxel size, m (default max_range/100)")
    p.add_argument("--threads", type=int, default=0, help="KISS-ICP registration threads (0: all)")
    p.add_argument("--imu-source", default="oxts", choices=("oxts", "mat"),
                   help="where the imu baseline reads the IMU (kitti source): raw OXTS (DIR/raw) or NN.mat (DIR/imu)")
    p.add_argument("--gravity", default="oxts", choices=("oxts", "z"),
                   help="imu baseline: gravity direction in the first LiDAR frame from the OXTS roll/pitch at the "
                        "first scan (when raw OXTS is there), or straight down -z")
    p.add_argument("--imu-root", default=None, help="folder of the OXTS drives or NN.mat files (default under DIR)")


def run(args: argparse.Namespace) -> int:
    for s in args.seqs or []:
        check_name(s, "--seqs")
    check_output(args.out, inputs=[args.data], protected=dataset_parts(args.data))
    write_baseline(args.name, args.data, args.seqs, args.out, source=args.source, sensor=args.sensor,
                   min_range=args.min_range, max_range=args.max_range, voxel_size=args.voxel_size,
                   threads=args.threads, imu_source=args.imu_source, imu_root=args.imu_root, gravity=args.gravity)
    return 0
