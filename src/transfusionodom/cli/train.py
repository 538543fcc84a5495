"""``tfodom train --config CFG [key=value ...] [--out RUN] [--resume | --init CKPT [--keep-prior-gains]]``: train a
model from a config (:func:`transfusionodom.training.trainer.fit`), then calibrate its sigmas on the validation pairs
(:func:`transfusionodom.inference.calibrate.calibrate_after_fit`).

It talks in a log file: a line per validation (step, val t_rel, elapsed, time left), the calibration with its
result, and a last line with the checkpoint, its val t_rel and the next command."""

from __future__ import annotations

import argparse
from pathlib import Path

from transfusionodom import config as config_mod
from transfusionodom.data.loaders import build_data
from transfusionodom.errors import UserError
from transfusionodom.fsutil import check_output
from transfusionodom.inference.calibrate import calibrate_after_fit
from transfusionodom.inference.imu_rate import RATE_KEY, dataset_imu_rate
from transfusionodom.training.checkpoints import check_same_config, check_same_model, newest_checkpoint, read_checkpoint
from transfusionodom.training.trainer import fit
from transfusionodom.uncertainty.calibration import Calibration, describe


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", help="YAML config (a path, or a packaged name: small.yaml, paper.yaml); "
                                         "with --resume defaults to RUN_DIR/config.yaml")
    parser.add_argument("overrides", nargs="*", help="key=value overrides, e.g. trainer.max_epochs=5")
    parser.add_argument("--out", help="run directory (default runs/<config name>)")
    parser.add_argument("--resume", action="store_true",
                        help="continue from the run's newest checkpoint (RUN_DIR/checkpoints/last.ckpt, or best.ckpt "
                             "when newer): optimiser, scheduler, RNG, data position")
    parser.add_argument("--init", metavar="CKPT",
                        help="start a new run from this checkpoint's weights (fine-tuning: fresh optimiser and "
                             "schedule, the checkpoint's IMU normalisation); its network must match the config's "
                             "model keys; the priors' gains are refitted on the new training data")
    parser.add_argument("--keep-prior-gains", action="store_true",
                        help="with --init: keep the checkpoint's prior gains instead of refitting them")
    parser.add_argument("--rebuild-cache", action="store_true",
                        help="rebuild a pre-processing cache made with another config or from changed inputs "
                             "(default: refuse it); every sequence it held is rebuilt")


def run(args: argparse.Namespace) -> int:
    if args.init and args.resume:
        raise UserError("--init starts a new run and --resume continues one: give one of them", "tfodom train")
    if args.keep_prior_gains and not args.init:
        raise UserError("--keep-prior-gains goes with --init CKPT", "tfodom train")
    if args.config is None and not args.resume:
        raise UserError("--config is required (or --resume with --out RUN_DIR)", "tfodom train")
    if args.config is None:
        if not args.out:
            raise UserError("--resume without --config needs --out RUN_DIR", "tfodom train")
        cfg_path = Path(args.out) / "config.yaml"
    else:
        cfg_path = Path(args.config)
    cfg = config_mod.load_config(cfg_path, args.overrides)
    run_dir = check_output(args.out if args.out else Path("runs") / Path(cfg_path).stem)
    if not args.resume and any((run_dir / "checkpoints").glob("*.ckpt")):
        raise UserError("run directory already holds checkpoints; use --resume or another --out", run_dir)
    stats = None
    if args.resume:  # check the checkpoint first, then normalise the data exactly as the interrupted run did
        ckpt_path = newest_checkpoint(run_dir)
        ckpt = read_checkpoint(ckpt_path)
        check_same_config(ckpt["hyper_parameters"]["config"], config_mod.to_dict(cfg), ckpt_path)
        stats = ckpt["hyper_parameters"].get("norm_stats") or None
        del ckpt
    init = None
    if args.init:   # the network must match; the inputs are normalised as the checkpoint's were
        ckpt = read_checkpoint(args.init)
        check_same_model(ckpt["hyper_parameters"]["config"], config_mod.to_dict(cfg), args.init)
        stats = ckpt["hyper_parameters"].get("norm_stats") or None
        init = (ckpt["state_dict"], Path(args.init))
        del ckpt
    data, norm_stats = build_data(cfg, norm_stats=stats, rebuild_cache=args.rebuild_cache)
    if norm_stats is not None and not norm_stats.get(RATE_KEY):   # predict warns when its data's rate differs
        rate = dataset_imu_rate(cfg, cfg.data.root, cfg.data.train_seqs)
        norm_stats = {**norm_stats, RATE_KEY: rate} if rate else norm_stats
    module, trainer = fit(cfg, run_dir, data, norm_stats, resume=args.resume, log=say,
                          after_fit=announced_calibration, init=init, refit_prior_gains=not args.keep_prior_gains)
    if trainer.is_global_zero:
        say(final_line(cfg, run_dir, trainer))
    return 0


def say(line: str) -> None:
    print(line, flush=True)


def announced_calibration(cfg, run_dir, data, trainer) -> dict:
    """:func:`calibrate_after_fit`, announced before and with its result after (first process only)."""
    c = cfg.calibration
    if trainer.is_global_zero:
        say(f"calibrating the sigmas of {', '.join(n + '.ckpt' for n in c.checkpoints)} ({c.method}, fitted on {c.fit_on} pairs) ...")
    done = calibrate_after_fit(cfg, run_dir, data, trainer)
    if trainer.is_global_zero:
        for name, d in done.items():
            say(f"calibration of {name}: {describe(Calibration.from_dict(d))}")
        if not done:
            say("calibration: none (no validation pairs, or validation switched off): the sigmas stay raw")
    return done


def final_line(cfg, run_dir: Path, trainer) -> str:
    """The run's last line: the checkpoint to use (best.ckpt where it exists and the end of training
    calibrates it, else last.ckpt), its val t_rel, the next command."""
    ckpts = run_dir / "checkpoints"
    best, score = ckpts / "best.ckpt", None
    for cb in trainer.callbacks:
        if getattr(cb, "monitor", None) == "val/t_rel" and getattr(cb, "best_model_score", None) is not None:
            score = float(cb.best_model_score)
    use_best = best.is_file() and "best" in cfg.calibration.checkpoints
    ckpt = best if use_best else ckpts / "last.ckpt"
    if ckpt.name == "last.ckpt" or score is None:
        v = trainer.callback_metrics.get("val/t_rel")
        score = float(v) if v is not None else None
    t_rel = f"val t_rel {score:.2f} %" if score is not None else "no validation"
    data = cfg.data.root
    return (f"done: {ckpt} ({t_rel}, step {trainer.global_step}). Next: tfodom predict --checkpoint {ckpt} "
            f"--data {data} --out {run_dir / 'pred'}  then  tfodom evaluate --gt {Path(data) / 'poses'} "
            f"--pred {run_dir / 'pred'} --out {run_dir / 'eval'}")
