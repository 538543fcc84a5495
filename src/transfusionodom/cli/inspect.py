"""``tfodom inspect DS``: one screen on a dataset (:func:`transfusionodom.io.dataset_info.inspect_dataset`)."""

from __future__ import annotations

import argparse
from pathlib import Path

from transfusionodom.io.dataset_info import inspect_dataset


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("data", type=Path, help="dataset root (KITTI odometry layout, or the Gazebo layout)")
    p.add_argument("--source", choices=("kitti", "gazebo"), default=None,
                   help="layout (default: kitti when DS/sequences exists, else gazebo)")
    p.add_argument("--seqs", nargs="+", default=None, help="only these sequences")


def run(args: argparse.Namespace) -> int:
    for line in inspect_dataset(args.data, args.source, args.seqs):
        print(line)
    return 0
