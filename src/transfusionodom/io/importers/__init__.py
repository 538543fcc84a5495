"""``tfodom import kitti-raw|bag|clouds``: real recordings -> the KITTI-odometry layout every command reads.

    tfodom import kitti-raw --drive DATE/DATE_drive_NNNN_sync --out DS [--seq NN] [--copy]
    tfodom import bag --bag PATH --lidar-topic T --imu-topic T [--gt-topic T | --gt-tf PARENT CHILD] --out DS
    tfodom import clouds --scans DIR --poses FILE --imu CSV --out DS

Modules: :mod:`.layout` (the staged, all-or-nothing writing of one sequence), :mod:`.kitti_raw`,
:mod:`.bag`, :mod:`.clouds`. After an import ``tfodom inspect DS`` shows what came in.
"""

from __future__ import annotations

import argparse
from pathlib import Path

IMPORTERS = ("kitti-raw", "bag", "clouds")


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", type=Path, required=True, help="dataset root to create or add the sequence to")
    p.add_argument("--seq", default="00", help="sequence name in the dataset (default 00)")
    p.add_argument("--force", action="store_true", help="replace the sequence if the dataset already has it")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="kind", required=True, metavar="KIND", help=", ".join(IMPORTERS))
    k = sub.add_parser("kitti-raw", help="a KITTI raw drive (sync or extract) as KITTI ships it")
    k.add_argument("--drive", type=Path, required=True,
                   help="the drive folder, e.g. 2011_09_26/2011_09_26_drive_0048_sync (calib_*.txt beside it)")
    k.add_argument("--copy", action="store_true", help="copy the scans (default: symbolic links to them)")
    _common(k)
    from transfusionodom.io.importers.bag import add_bag_arguments
    from transfusionodom.io.importers.clouds import add_clouds_arguments

    add_bag_arguments(sub.add_parser("bag", help="a ROS 1 .bag or a ROS 2 bag folder (.db3 / .mcap)"))
    _common(sub.choices["bag"])
    add_clouds_arguments(sub.add_parser("clouds", help="a folder of .pcd / .ply / .bin scans + poses + IMU CSV"))
    _common(sub.choices["clouds"])


def run(args: argparse.Namespace) -> int:
    if args.kind == "kitti-raw":
        from transfusionodom.io.importers.kitti_raw import import_kitti_raw

        prov = import_kitti_raw(args.drive, args.out, seq=args.seq, copy=args.copy, force=args.force,
                                progress=not args.no_progress)
    elif args.kind == "bag":
        from transfusionodom.io.importers.bag import run_bag

        prov = run_bag(args)
    else:
        from transfusionodom.io.importers.clouds import run_clouds

        prov = run_clouds(args)
    for note in prov.get("notes", []):
        print(f"note: {note}")
    print(f"imported {prov['frames']} frames from {prov['source']} as sequence {args.seq} of {args.out} "
          f"(tfodom inspect {args.out})")
    return 0
