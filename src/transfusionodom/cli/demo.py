"""``tfodom demo``: its options, and ``--report-only RUN_DIR`` to rewrite a finished run's report."""

from __future__ import annotations

import argparse
from pathlib import Path

from transfusionodom.config import load_config
from transfusionodom.errors import UserError
from transfusionodom.fsutil import check_output, no_empty_leftovers
from transfusionodom.experiments.simulate import DEMO_REALISM, TEST_FRAMES, VAL_FRAMES, SimSpec


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", type=Path, default=Path("runs/demo"), help="output folder (default runs/demo)")
    p.add_argument("--minutes", type=float, default=15.0,
                   help="wall-clock budget of the whole demo incl. simulation (default 15)")
    p.add_argument("--fresh", action="store_true", help="simulate and pre-process again instead of reusing")
    p.add_argument("--config", default="small", help="config of the fused model (default small)")
    p.add_argument("--train-worlds", type=int, default=16, help="training worlds (default 16; +1 validation). More worlds, not more steps, is what lets the small model generalise: 16 worlds gave 19 %% validation t_rel where 4 gave 30-44 %%")
    p.add_argument("--frames", type=int, default=300, help="frames per training world (default 300)")
    p.add_argument("--val-frames", type=int, default=VAL_FRAMES,
                   help=f"frames of the validation world (default {VAL_FRAMES}, about 250-350 m)")
    p.add_argument("--test-frames", type=int, default=TEST_FRAMES,
                   help=f"frames per test world (default {TEST_FRAMES}, about 800-1300 m: the KITTI devkit's "
                        "longest segment is 800 m)")
    p.add_argument("--columns", type=int, default=512,
                   help="simulated LiDAR columns per revolution (default 512: 2 points per pixel column of "
                        "the small config's 256-wide image; KITTI's HDL-64 has ~2000)")
    p.add_argument("--seed", type=int, default=7, help="seed of the training worlds (test worlds: seed + 1000)")
    p.add_argument("--attention-pairs", type=int, default=40, help="pairs analysed for the attention figures")
    p.add_argument("--threads", type=int, default=0,
                   help="torch threads (default 0: all cores on an idle machine, 1 when another process keeps a "
                        "core busy)")
    p.add_argument("--lanes", type=int, choices=(1, 2), default=None,
                   help="2: train the uni-modal baselines in a second process beside the fused model, half the "
                        "threads each (default when there are >= 2 threads); 1: one model after another")
    p.add_argument("--no-progress", action="store_true", help="no progress bars (stage lines only)")
    p.add_argument("--real", default=None, metavar="DRIVE_DIR",
                   help="a KITTI raw sync drive as KITTI ships it (DATE/DATE_drive_NNNN_sync, calib_*.txt beside "
                        "it): the report gets a section with every model, its priors alone and KISS-ICP on it "
                        "(ATE, RPE, the fused model's calibrated coverage). Default: the first drive under "
                        "../shared/data/kitti-raw beside the repository when there is one, else none; "
                        "'none': no real section")
    p.add_argument("--weights", default=None, metavar="DIR",
                   help="shipped weights (`make weights`: a manifest.json and <model>.ckpt files) to predict beside "
                        "the models the demo trains, as rows '<model>: shipped weights'. Default: the checkout's "
                        "weights/ when it has a manifest; 'none': no such rows")
    p.add_argument("--report-only", type=Path, default=None, metavar="RUN_DIR",
                   help="run nothing: rewrite RUN_DIR/report.md and report.html from the finished run's "
                        "demo.json and eval/metrics.json")
    p.add_argument("overrides", nargs="*", help="config overrides key=value for the learned models")


def check_config(config: str, overrides) -> None:
    """Load the base config (``small`` -> small.yaml) with the user's overrides: a missing file, an unknown
    key or a bad value is refused now, not after the simulation."""
    load_config(config if config.endswith((".yaml", ".yml")) else f"{config}.yaml", list(overrides))


def run(args: argparse.Namespace) -> int:
    if args.report_only is None:   # before torch and lightning are imported, before any simulation (as train)
        for ov in args.overrides:
            if "=" not in ov:
                raise UserError(f"override {ov!r} is not key=value")
        check_config(args.config, args.overrides)
        check_output(args.out)
    from transfusionodom.demo import pipeline, real, report, weights   # torch and lightning: not for `--help`

    if args.report_only is not None:
        md, html = report.rebuild_report(args.report_only)
        print(f"wrote {md} and {html}")
        return 0
    if args.minutes <= 0:
        raise UserError(f"--minutes {args.minutes} must be positive")
    if args.train_worlds < 1 or min(args.frames, args.val_frames, args.test_frames) < 12:
        raise UserError("--train-worlds >= 1, --frames, --val-frames and --test-frames >= 12 are needed")
    for ov in args.overrides:
        if "=" not in ov:
            raise UserError(f"override {ov!r} is not key=value")
    if args.real is None:
        drive = real.default_drive()
    elif args.real.strip().lower() == "none":
        drive = None
    else:
        drive = Path(args.real)
    if drive is not None:
        real.drive_scans(drive)   # refused now (one line, exit 2), not after the minutes of training
        print(f"real drive for the report: {drive}")
    if args.weights is None:
        ships = weights.shipped()
    elif args.weights.strip().lower() == "none":
        ships = {}
    else:
        ships = weights.shipped(Path(args.weights))
        if not ships:
            raise UserError("no shipped weights there (no manifest.json; make weights writes one)", args.weights)
    for path in ships.values():   # a bad or changed file is refused now, not after the training
        weights.read_checkpoint(path)
    if ships:
        print(f"shipped weights for the report: {', '.join(str(p) for p in ships.values())}")
    spec = SimSpec(n_train=args.train_worlds, n_val=1, n_test=2, frames_train=args.frames,
                   frames_test=args.test_frames, frames_val=args.val_frames, seed=args.seed,
                   columns=args.columns, realism=dict(DEMO_REALISM))
    with no_empty_leftovers(args.out):
        pipeline.demo(args.out, args.minutes, args.fresh, args.config, spec, not args.no_progress,
                      args.attention_pairs, args.overrides, args.threads, args.lanes, drive, ships)
    return 0
