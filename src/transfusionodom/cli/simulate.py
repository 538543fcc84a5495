"""``tfodom simulate``: write simulated LiDAR / IMU / camera sequences (docs/simulator.md)."""

from __future__ import annotations

import argparse

from transfusionodom.sim.simulate import simulate


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", required=True, help="dataset folder to create")
    p.add_argument("--preset", default="town", help="town (procedural drive) | kitti-replay (real KITTI path)")
    p.add_argument("--seqs", nargs="+", default=["00"], help="sequence names (kitti-replay: 00-10)")
    p.add_argument("--frames", type=int, default=300, help="scans per sequence (>= 2)")
    p.add_argument("--seed", type=int, default=0, help="same seed -> byte-identical output")
    p.add_argument("--lidar", default=None, help="hdl64 | vlp16 (default: hdl64, vlp16 for --layout gazebo)")
    p.add_argument("--columns", type=int, default=None, help="LiDAR columns per revolution (default: model's)")
    p.add_argument("--camera", action="store_true", help="also render RGB and depth images")
    p.add_argument("--image-size", type=int, nargs=2, default=[96, 320], metavar=("H", "W"))
    p.add_argument("--workers", type=int, default=2, help="sequences simulated in parallel")
    p.add_argument("--overwrite", action="store_true", help="replace an existing dataset at --out")
    p.add_argument("--layout", default="kitti", help="kitti (odometry + raw OXTS) | gazebo (the paper's layout)")
    p.add_argument("--real-imu", action="store_true", help="kitti-replay: use the real aligned KITTI IMU")
    p.add_argument("--imu-noise", type=float, default=1.0, help="scale of every IMU noise level (0 = noiseless)")
    p.add_argument("--kitti-root", default=None, help="real KITTI samples (default ../shared/data/kitti)")


def run(args: argparse.Namespace) -> int:
    meta = simulate(args.out, seqs=args.seqs, frames=args.frames, seed=args.seed, preset=args.preset,
                    lidar=args.lidar, camera=args.camera, workers=args.workers, overwrite=args.overwrite,
                    layout=args.layout, real_imu=args.real_imu, imu_noise=args.imu_noise, columns=args.columns,
                    image_size=tuple(args.image_size), kitti_root=args.kitti_root, progress=True)
    pts = ", ".join(f"{s}: {v['points_per_scan_mean']:.0f} pts/scan, {v['path_length_m']:.0f} m"
                    for s, v in meta["sequences"].items())
    print(f"wrote {len(meta['sequences'])} sequence(s) x {meta['frames']} frames to {args.out} "
          f"in {meta['elapsed_s']:.1f} s ({pts})")
    return 0
