"""``tfodom preprocess``: pre-process a dataset into a cache (:func:`transfusionodom.preprocess.cache.preprocess`)."""

from __future__ import annotations

import os
import warnings
from pathlib import Path

from transfusionodom.config import load_config
from transfusionodom.errors import UserError
from transfusionodom.preprocess.cache import format_warning, preprocess
from transfusionodom.preprocess.manifest import VERTEX_DTYPES, cache_dir_for


def add_arguments(p) -> None:
    p.add_argument("--data", required=True, help="dataset root (KITTI odometry layout, or Gazebo layout with --source gazebo)")
    p.add_argument("--out", default=None, help="cache folder (default: data.cache, else DATA/cache/<config key>)")
    p.add_argument("--config", default=None, help="YAML config (its preprocess and data sections are used)")
    p.add_argument("--seqs", nargs="+", default=None, help="sequences to pre-process (default: all found)")
    p.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1), help="parallel processes")
    p.add_argument("--source", choices=("kitti", "gazebo"), default=None, help="override data.source")
    p.add_argument("--imu-source", choices=("oxts", "mat", "none"), default=None, help="override data.imu_source")
    p.add_argument("--imu-root", default=None, help="override data.imu_root (OXTS drives or NN.mat files)")
    p.add_argument("--vertex-dtype", choices=VERTEX_DTYPES, default="float16",
                   help="storage of the vertex map (float16: <= 3.1 cm error at 64-120 m; see docs/data.md)")
    p.add_argument("--force", "--rebuild-cache", dest="force", action="store_true",
                   help="rebuild every sequence (those --seqs names and those the cache already holds), even those "
                        "still up to date; without it a cache made with another config or from changed inputs "
                        "is refused")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("overrides", nargs="*", help="config overrides key=value (e.g. preprocess.height=60)")


def run(args) -> int:
    warnings.formatwarning = format_warning
    overrides = list(args.overrides) + [f"data.root={args.data}"]
    if args.source:
        overrides.append(f"data.source={args.source}")
    if args.imu_source:
        overrides.append(f"data.imu_source={args.imu_source}")
    if args.imu_root:
        overrides.append(f"data.imu_root={args.imu_root}")
    cfg = load_config(args.config, overrides)
    if not Path(args.data).is_dir():
        raise UserError("data folder not found", args.data)
    if args.workers < 1:
        raise UserError(f"--workers must be >= 1, got {args.workers}")
    if args.seqs and any("=" in v for v in args.seqs):
        raise UserError(f"--seqs {' '.join(args.seqs)}: put key=value overrides before --seqs")
    out = Path(args.out) if args.out else cache_dir_for(cfg)
    rep = preprocess(cfg, out, args.seqs, args.workers, args.vertex_dtype,
                     progress=not args.no_progress, force=args.force)
    if rep.up_to_date:
        print(f"{out}: up to date ({', '.join(rep.reused)}); --force rebuilds it")
        return 0
    msg = f"{out}: built {', '.join(rep.built)} ({rep.frames} frames, {rep.seconds:.1f} s, " \
          f"{rep.frames / max(rep.seconds, 1e-9):.1f} frames/s)"
    if rep.reused:
        msg += f"; kept {', '.join(rep.reused)}"
    if rep.skipped:
        msg += f"; skipped {', '.join(rep.skipped)} (no IMU)"
    print(msg)
    return 0
