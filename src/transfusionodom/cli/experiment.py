"""``tfodom experiment NAME``: the options of the table experiments
(:func:`transfusionodom.experiments.table.run_table`) and of the learning curve
(:func:`transfusionodom.experiments.learning_curve.run_learning_curve`)."""

from __future__ import annotations

import argparse
from pathlib import Path

from transfusionodom.cli.demo import check_config
from transfusionodom.errors import UserError
from transfusionodom.experiments import EXPERIMENTS, LEARNING_CURVE
from transfusionodom.fsutil import check_output


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="name", required=True, metavar="NAME",
                           help=f"which experiment: {', '.join(EXPERIMENTS + (LEARNING_CURVE,))}")
    for name in EXPERIMENTS:
        add_table_arguments(sub.add_parser(name, help=f"the paper's {name} table"))
    add_learning_curve_arguments(sub.add_parser(LEARNING_CURVE, help="how fast each sensor's motion is learned "
                                                "(development-world scores against training minutes)"))


def add_table_arguments(p: argparse.ArgumentParser) -> None:
    """The options of the table experiments (ablation, rotation, modalities)."""
    p.add_argument("--out", type=Path, default=None, help="output folder (default runs/experiments/NAME)")
    p.add_argument("--budget", default="2m",
                   help="training budget per case: 2m (minutes), 90s, 3e (epochs) or 200st (optimiser steps); "
                        "default 2m")
    p.add_argument("--config", default="small",
                   help="base config the cases modify (small, paper, tiny or a YAML path; default small)")
    p.add_argument("--data", type=Path, default=None,
                   help="dataset root (KITTI layout, e.g. tfodom simulate output); default: simulate a small "
                        "one into OUT/data (reused on the next run)")
    p.add_argument("--cases", nargs="+", default=None, help="run only these cases (names as in the table)")
    p.add_argument("--train-seqs", nargs="+", default=None, help="training sequences (default: all but the last 3)")
    p.add_argument("--val-seqs", nargs="*", default=None, help="validation sequences, choose the checkpoint "
                                                               "(default: the third last)")
    p.add_argument("--test-seqs", nargs="+", default=None, help="test sequences (default: the last 2)")
    p.add_argument("--seed", type=int, default=0, help="training seed of every case (default 0)")
    p.add_argument("--frames", type=int, default=None,
                   help="frames per simulated training world (default 200; test worlds get 1.5x)")
    p.add_argument("--sim-seed", type=int, default=11, help="seed of the simulated worlds (default 11)")
    p.add_argument("--columns", type=int, default=512, help="simulated LiDAR columns per revolution (default 512)")
    p.add_argument("--threads", type=int, default=0,
                   help="torch threads (default 0: all cores on an idle machine, 1 when another process keeps a "
                        "core busy)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("overrides", nargs="*", help="config overrides key=value applied to every case")


def add_learning_curve_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``tfodom experiment learning-curve`` (:mod:`.learning_curve`)."""
    p.add_argument("--modalities", nargs="+", choices=["lidar", "imu", "fused"], default=["lidar", "imu", "fused"],
                   help="which models to train (default all three)")
    p.add_argument("--minutes", type=float, default=10.0, help="training minutes per run (default 10)")
    p.add_argument("--points", type=int, default=5, help="development scores per run, evenly spread (default 5)")
    p.add_argument("--seeds", type=int, nargs="+", default=[0], help="training seeds, one run each (default 0)")
    p.add_argument("--dev-seed", type=int, default=5151,
                   help="seed of the development worlds (default 5151; the demo's training and test seeds are "
                        "refused)")
    p.add_argument("--steps", type=int, default=None,
                   help="optimiser steps per run instead of --minutes (repeatable step counts)")
    p.add_argument("--dev-worlds", type=int, default=4, help="development worlds (default 4)")
    p.add_argument("--overfit", action="store_true",
                   help="train on the first training world alone and score that world (the overfit check)")
    p.add_argument("--dev-frames", type=int, default=500, help="frames per development world (default 500)")
    p.add_argument("--config", default="small", help="base config (default small)")
    p.add_argument("--data", type=Path, default=None,
                   help="where the training + development worlds are simulated (default OUT/data; reused when "
                        "an earlier run simulated the same)")
    p.add_argument("--out", type=Path, default=None, help="output folder (default runs/experiments/learning-curve)")
    p.add_argument("--threads", type=int, default=0, help="torch threads (default: the cores other processes leave)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("overrides", nargs="*", help="config overrides key=value for every run")


def check_arguments(args: argparse.Namespace) -> None:
    """Everything that can be checked before the first simulation: seeds, the config with the overrides, the
    output and data paths."""
    for ov in args.overrides:
        if "=" not in ov:
            raise UserError(f"override {ov!r} is not key=value")
    seeds = list(getattr(args, "seeds", [])) + [getattr(args, k) for k in ("dev_seed", "seed", "sim_seed")
                                                if getattr(args, k, None) is not None]
    if any(s < 0 for s in seeds):
        raise UserError(f"seed {min(seeds)} is negative; seeds are >= 0")
    check_config(args.config, args.overrides)
    check_output(args.out or Path("runs") / "experiments" / args.name)
    if args.data is not None:
        check_output(args.data, "--data")


def run(args: argparse.Namespace) -> int:
    check_arguments(args)                    # before torch and lightning are even imported
    from transfusionodom.experiments import learning_curve, table   # torch and lightning: not for `--help`

    progress = not args.no_progress
    if args.name == LEARNING_CURVE:
        out = Path(args.out or Path("runs") / "experiments" / LEARNING_CURVE)
        js, png = learning_curve.run_learning_curve(
            out, modalities=args.modalities, minutes=args.minutes, points=args.points, seeds=args.seeds,
            dev_seed=args.dev_seed, steps=args.steps, dev_worlds=args.dev_worlds, overfit=args.overfit,
            dev_frames=args.dev_frames, config=args.config, data=args.data, threads=args.threads, progress=progress,
            overrides=args.overrides)
        print(f"wrote {js}, {png}")
        return 0
    out = Path(args.out) if args.out else Path("runs") / "experiments" / args.name
    paths, failed = table.run_table(
        args.name, out, budget=args.budget, config=args.config, data=args.data, case_names=args.cases,
        train_seqs=args.train_seqs, val_seqs=args.val_seqs, test_seqs=args.test_seqs, seed=args.seed,
        frames=args.frames, sim_seed=args.sim_seed, columns=args.columns, threads=args.threads, progress=progress,
        overrides=args.overrides)
    print(f"wrote {', '.join(str(p) for p in paths)}")
    if failed:
        print(f"{len(failed)} case(s) failed: {', '.join(failed)} (see {out / (args.name + '.json')})")
    return 0
