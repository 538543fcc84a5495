"""``tfodom calibrate``: fit a checkpoint's per-axis sigma calibration on held-out sequences
(:func:`transfusionodom.inference.calibrate.calibrate_checkpoint`)::

    tfodom calibrate --checkpoint CKPT --data DIR --seqs 08 [--method isotonic|variance_scale] [--out CALIBRATED.ckpt]

The default ``--out`` is ``CKPT`` itself, replaced atomically (the raw sigmas stay recoverable: only the
map is stored)."""

from __future__ import annotations

import argparse

from transfusionodom.errors import UserError
from transfusionodom.fsutil import check_name, check_output, dataset_parts
from transfusionodom.inference.calibrate import calibrate_checkpoint
from transfusionodom.uncertainty.calibration import FAMILIES, METHODS, check_quantile, describe


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", required=True, help="a checkpoint of tfodom train")
    p.add_argument("--data", required=True, help="dataset folder holding the calibration sequences")
    p.add_argument("--seqs", nargs="+", required=True, help="held-out sequences to fit on (not the test ones)")
    p.add_argument("--out", default=None, help="calibrated checkpoint to write (default: replace --checkpoint)")
    p.add_argument("--method", choices=METHODS, default=None,
                   help="isotonic (monotone map raw -> calibrated sigma) or variance_scale (one factor per "
                        "axis); default: the checkpoint's calibration.method")
    p.add_argument("--bins", type=int, default=None, help="isotonic: raw-sigma bins per axis (default: "
                                                           "the checkpoint's calibration.bins)")
    p.add_argument("--bin-quantile", type=float, default=None,
                   help="isotonic: set each bin's sigma from this quantile of |error| (0.9545: half of it) instead "
                        "of its RMS; 0 = the RMS (default: the checkpoint's calibration.bin_quantile). Wants bins "
                        "of some hundred pairs: --seqs with the training sequences too")
    p.add_argument("--family", choices=FAMILIES, default=None,
                   help="variance_scale: error distribution (default: gaussian for loss.distance=l2, laplace for l1)")
    p.add_argument("--cache", default=None, help="pre-processing cache folder (default DATA/cache/<key>)")
    p.add_argument("--offset-seqs", nargs="+", default=None,
                   help="a model with both priors: sequences on which the ICP's rotation offset of the gyro-bias "
                        "estimate is measured (default --seqs; tfodom train uses every training and validation one)")
    p.add_argument("--turn-seqs", nargs="+", default=None,
                   help="sequences with turns (training ones will do) on which the turn term is fitted: the "
                        "rotation sigmas' growth with the pair's yaw (default: none, no turn term; tfodom train "
                        "uses the training sequences that turn most)")


def run(args: argparse.Namespace) -> int:
    seqs = [check_name(s.zfill(2) if s.isdigit() else s, "--seqs") for s in args.seqs]
    check_output(args.out or args.checkpoint, "--out", kind="file",
                 protected=dataset_parts(args.data))
    if args.bins is not None and args.bins < 1:
        raise UserError("--bins must be >= 1", "tfodom calibrate")
    if args.bin_quantile is not None:
        try:
            check_quantile(args.bin_quantile)
        except ValueError:
            raise UserError(f"--bin-quantile {args.bin_quantile} must be 0 or in (0, 1)", "tfodom calibrate") from None
    offset_seqs = [s.zfill(2) if s.isdigit() else s for s in args.offset_seqs] if args.offset_seqs else None
    turn_seqs = [s.zfill(2) if s.isdigit() else s for s in args.turn_seqs] if args.turn_seqs else None
    cal = calibrate_checkpoint(args.checkpoint, args.data, seqs, args.out, args.cache, args.family,
                               method=args.method, bins=args.bins, offset_seqs=offset_seqs, turn_seqs=turn_seqs,
                               bin_quantile=args.bin_quantile)
    print(f"{args.out or args.checkpoint}: calibrated, {describe(cal)}")
    return 0
