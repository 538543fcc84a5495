"""``tfodom simulate``: write simulated LiDAR / IMU / camera sequences (docs/simulator.md)."""

from __future__ import annotations

import argparse

from transfusionodom.fsutil import check_name, check_output
from transfusionodom.sim.realism import Realism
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
    g = p.add_argument_group("realism (docs/simulator.md; all off by default)")
    g.add_argument("--realism", choices=["kitti-sync", "kitti-extract"], default=None,
                   help="every effect below on, the IMU at 10 Hz (sync) or 100 Hz (extract); flags below add to it")
    g.add_argument("--sweep", action="store_true", help="rotating-sweep motion distortion (KITTI raw, not deskewed)")
    g.add_argument("--imu-rate", type=int, default=None, help="100 (KITTI extract, default) | 10 (KITTI sync)")
    g.add_argument("--imu-profile", default=None, help="sim (default) | oxts (OXTS RT3000-class noise and bias)")
    g.add_argument("--imu-latency", type=float, default=None, help="IMU latency, s (default 0)")
    g.add_argument("--imu-extrinsic", action="store_true", help="IMU at KITTI's calib_imu_to_velo pose")
    g.add_argument("--degenerate", action="store_true", help="tunnels, featureless walls and open fields")
    g.add_argument("--beams", default=None, help="uniform (default) | kitti (HDL-64E S2 two-block table)")
    g.add_argument("--losses", action="store_true", help="returns lost to glass and range")
    g.add_argument("--vibration", action="store_true", help="road-excited body vibration, 4-15 Hz (town preset)")


def realism_from_args(args: argparse.Namespace) -> Realism:
    """The --realism preset (or none) with the single switches applied on top."""
    base = Realism.kitti(10 if args.realism == "kitti-sync" else 100) if args.realism else Realism()
    d = base.to_dict()
    for flag in ("sweep", "imu_extrinsic", "degenerate", "losses", "vibration"):
        d[flag] = d[flag] or bool(getattr(args, flag))
    for opt in ("imu_rate", "imu_profile", "imu_latency", "beams"):
        if getattr(args, opt) is not None:
            d[opt] = getattr(args, opt)
    return Realism(**d)


def run(args: argparse.Namespace) -> int:
    for s in args.seqs:
        check_name(s, "--seqs")
    check_output(args.out, inputs=[args.kitti_root] if args.kitti_root else [])
    meta = simulate(args.out, seqs=args.seqs, frames=args.frames, seed=args.seed, preset=args.preset,
                    lidar=args.lidar, camera=args.camera, workers=args.workers, overwrite=args.overwrite,
                    layout=args.layout, real_imu=args.real_imu, imu_noise=args.imu_noise, columns=args.columns,
                    image_size=tuple(args.image_size), kitti_root=args.kitti_root, progress=True,
                    realism=realism_from_args(args))
    pts = ", ".join(f"{s}: {v['points_per_scan_mean']:.0f} pts/scan, {v['path_length_m']:.0f} m"
                    for s, v in meta["sequences"].items())
    print(f"wrote {len(meta['sequences'])} sequence(s) x {meta['frames']} frames to {args.out} "
          f"in {meta['elapsed_s']:.1f} s ({pts})")
    return 0
