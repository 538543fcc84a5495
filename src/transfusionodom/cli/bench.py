"""``tfodom bench``: its options; the benchmarks are :func:`transfusionodom.bench.suite.run_suite`."""

from __future__ import annotations

import argparse
from pathlib import Path

from transfusionodom.errors import UserError
from transfusionodom.fsutil import check_output

WHAT = ("model", "step", "preprocess", "simulator", "loader", "evaluate", "all", "gpu", "pipeline")
BENCH_PRECISIONS = ("auto", "all", "fp32", "bf16")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--what", choices=WHAT, default="model",
                        help="which benchmark (default: model; step = where a training step of the demo recipe "
                             "goes; all = every CPU part; gpu = the CUDA check; pipeline = end-to-end frames/s of "
                             "tfodom predict, the streaming Predictor and KISS-ICP on --data)")
    parser.add_argument("--precision", choices=BENCH_PRECISIONS, default="auto",
                        help="model modes to time: auto (default: fp32, and bf16 where the CPU runs it natively), "
                             "all (bf16 even where emulated: slow), fp32, bf16")
    parser.add_argument("--configs", nargs="+", default=None,
                        help="model configs to time (default: paper.yaml small.yaml; none with --checkpoint)")
    parser.add_argument("--batches", nargs="+", type=int, default=[1, 8, 16], help="forward batch sizes (pairs)")
    parser.add_argument("--train-batch", type=int, default=0,
                        help="pairs per training step (default: 8 for >= 64x720 inputs, else 4 windows x 8)")
    parser.add_argument("--compile", action="store_true", help="also time torch.compile (slow to compile)")
    parser.add_argument("--repeats", type=int, default=5, help="timed repetitions (median reported)")
    parser.add_argument("--threads", type=int, default=0, help="torch threads (default: as set by OMP_NUM_THREADS)")
    parser.add_argument("--cache", default="", help="pre-processed cache folder for --what loader")
    parser.add_argument("--checkpoint", default="", help="a trained checkpoint: also measure bf16 against fp32 "
                        "on its predictions of --data / --seqs")
    parser.add_argument("--data", default="", help="dataset root for --checkpoint; for --what pipeline a KITTI raw "
                        "drive as KITTI ships it or a dataset root")
    parser.add_argument("--seqs", nargs="+", default=[], help="sequences for --checkpoint")
    parser.add_argument("--pairs", type=int, default=256, help="pairs per sequence for --checkpoint (default 256)")
    parser.add_argument("--out", default="", help="also write the results as JSON to this file")


def run(args: argparse.Namespace) -> int:
    import torch

    from transfusionodom.bench.suite import run_suite   # torch and every stage: not for `--help`

    bad = [f"--batches {b}" for b in args.batches if b < 1] + [f"--{k.replace('_', '-')} {v}" for k, v in
           (("repeats", args.repeats), ("pairs", args.pairs)) if v < 1]
    bad += [f"--{k.replace('_', '-')} {v}" for k, v in (("train_batch", args.train_batch), ("threads", args.threads))
            if v < 0]
    if bad:
        raise UserError(f"{bad[0]}: must be >= 1" if not bad[0].startswith(("--train-batch", "--threads"))
                        else f"{bad[0]}: must be >= 0 (0: the default)", "tfodom bench")
    if args.out:
        check_output(args.out, "--out", kind="file")
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.cache and not Path(args.cache).is_dir():
        raise UserError("cache folder not found", args.cache)
    if args.what == "pipeline":
        if not args.data:
            raise UserError("--what pipeline needs --data DIR (a KITTI raw drive or a dataset root)", "tfodom bench")
        if not Path(args.data).is_dir():
            raise UserError("--data: folder not found", args.data)
    if args.checkpoint:
        if not Path(args.checkpoint).is_file():
            raise UserError("checkpoint not found", args.checkpoint)
        if args.what != "pipeline" and (not args.data or not args.seqs):
            raise UserError("--checkpoint needs --data DIR and --seqs NN ...", args.checkpoint)
    return run_suite(args.what, precision=args.precision, configs=args.configs, batches=args.batches,
                     train_batch=args.train_batch, compile_too=args.compile, repeats=args.repeats, cache=args.cache,
                     checkpoint=args.checkpoint, data=args.data, seqs=args.seqs, pairs=args.pairs, out=args.out)
