"""``tfodom train --config CFG [key=value ...] [--out RUN] [--resume]``: train a model from a config
(:func:`transfusionodom.training.trainer.fit`), then calibrate its sigmas on the validation pairs
(:func:`transfusionodom.inference.calibrate.calibrate_after_fit`)."""

from __future__ import annotations

import argparse
from pathlib import Path

from transfusionodom import config as config_mod
from transfusionodom.data.loaders import build_data
from transfusionodom.errors import UserError
from transfusionodom.inference.calibrate import calibrate_after_fit
from transfusionodom.training.checkpoints import check_same_config, newest_checkpoint, read_checkpoint
from transfusionodom.training.trainer import fit


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", help="YAML config (a path, or a packaged name: small.yaml, paper.yaml); "
                                         "with --resume defaults to RUN_DIR/config.yaml")
    parser.add_argument("overrides", nargs="*", help="key=value overrides, e.g. trainer.max_epochs=5")
    parser.add_argument("--out", help="run directory (default runs/<config name>)")
    parser.add_argument("--resume", action="store_true",
                        help="continue from the run's newest checkpoint (RUN_DIR/checkpoints/last.ckpt, or best.ckpt "
                             "when newer): optimiser, scheduler, RNG, data position")
    parser.add_argument("--rebuild-cache", action="store_true",
                        help="rebuild a pre-processing cache made with another config or from changed inputs "
                             "(default: refuse it); every sequence it held is rebuilt")


def run(args: argparse.Namespace) -> int:
    if args.config is None and not args.resume:
        raise UserError("--config is required (or --resume with --out RUN_DIR)", "tfodom train")
    if args.config is None:
        if not args.out:
            raise UserError("--resume without --config needs --out RUN_DIR", "tfodom train")
        cfg_path = Path(args.out) / "config.yaml"
    else:
        cfg_path = Path(args.config)
    cfg = config_mod.load_config(cfg_path, args.overrides)
    run_dir = Path(args.out) if args.out else Path("runs") / Path(cfg_path).stem
    if not args.resume and any((run_dir / "checkpoints").glob("*.ckpt")):
        raise UserError("run directory already holds checkpoints; use --resume or another --out", run_dir)
    stats = None
    if args.resume:  # check the checkpoint first, then normalise the data exactly as the interrupted run did
        ckpt_path = newest_checkpoint(run_dir)
        ckpt = read_checkpoint(ckpt_path)
        check_same_config(ckpt["hyper_parameters"]["config"], config_mod.to_dict(cfg), ckpt_path)
        stats = ckpt["hyper_parameters"].get("norm_stats") or None
        del ckpt
    data, norm_stats = build_data(cfg, norm_stats=stats, rebuild_cache=args.rebuild_cache)
    module, trainer = fit(cfg, run_dir, data, norm_stats, resume=args.resume, log=print,
                          after_fit=calibrate_after_fit)
    best = run_dir / "checkpoints" / "best.ckpt"
    print(f"run directory: {run_dir}")
    if best.is_file():
        print(f"best checkpoint: {best}")
    return 0
