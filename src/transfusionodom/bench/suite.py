"""``tfodom bench --what model|preprocess|simulator|loader|evaluate|all``: measured speed.

The model part (:mod:`transfusionodom.bench.model`) times, per config (paper and small by default):

- forward pairs/s at batch 1, 8 and 16 (eval mode; one "pair" = one network input),
- training pairs/s (forward + backward + AdamW step, train mode),
- in float32 (NCHW, as built), float32 channels-last with BatchNorm folded, and bfloat16
  autocast channels-last with BatchNorm folded (training keeps BatchNorm, channels-last),
  optionally torch.compile (``--compile``; 30-40 s of compilation per graph),
- the achieved GFLOP/s (FLOPs per pair from torch's flop counter x pairs/s), also as % of a
  matrix product of the same number format timed in the same run (fp32: 4096^2; bf16: 4096^2
  where the CPU has AMX / AVX512-BF16, else 512^2 so that the emulated product takes < 1 s),
- ``--precision auto`` (default) times the bf16 modes only where the CPU runs bf16 natively and
  says in one line per mode why it skips the others (``all``: time them anyway, ``fp32``, ``bf16``),
- the relative error of bf16 outputs against fp32 (target: below 1 %), on freshly built
  weights and, with ``--checkpoint CKPT --data DIR --seqs ...``, on a trained model's
  predictions of real pairs (:func:`bf16_accuracy`).

The other parts call the functions their modules provide (imported only when asked for).
Numbers depend on the machine and on whatever else runs on it; every result records the
thread count and the load average at the start.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import time
from pathlib import Path
from typing import Callable

# On a machine shared with other jobs, OpenMP's default spin-waiting turns every parallel
# region into a wait for a descheduled thread: a paper-config forward took 3.9 s with 2 threads
# instead of 0.18 s. Passive waiting avoids that (set before torch loads OpenMP).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import torch  # noqa: E402

from transfusionodom.bench.model import bench_model, bf16_accuracy, timed_dtypes  # noqa: E402

WHAT = ("model", "preprocess", "simulator", "loader", "evaluate", "all", "gpu")
BENCH_PRECISIONS = ("auto", "all", "fp32", "bf16")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--what", choices=WHAT, default="model",
                        help="which benchmark (default: model; all = every CPU part; gpu = the CUDA check)")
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
    parser.add_argument("--data", default="", help="dataset root for --checkpoint")
    parser.add_argument("--seqs", nargs="+", default=[], help="sequences for --checkpoint")
    parser.add_argument("--pairs", type=int, default=256, help="pairs per sequence for --checkpoint (default 256)")
    parser.add_argument("--out", default="", help="also write the results as JSON to this file")


# --------------------------------------------------------------------------- timing helpers

# what -> candidate (module, function) pairs, first importable one wins
OTHERS: dict[str, tuple[tuple[str, str], ...]] = {
    "preprocess": (("transfusionodom.preprocess", "bench_preprocess"),
                   ("transfusionodom.preprocess.projection", "bench_preprocess"),
                   ("transfusionodom.bench.preprocess", "bench_preprocess")),
    "simulator": (("transfusionodom.sim", "bench_simulator"), ("transfusionodom.sim.bench", "bench_simulator"),
                  ("transfusionodom.sim.writer", "bench_simulator")),
    "loader": (("transfusionodom.data.windows", "bench_loader"), ("transfusionodom.bench.loader", "bench_loader"),
               ("transfusionodom.data", "bench_loader")),
    "evaluate": (("transfusionodom.evaluation.evaluate", "bench_evaluate"),),
}


def _find(what: str) -> Callable | None:
    for module, attr in OTHERS[what]:
        try:
            fn = getattr(importlib.import_module(module), attr, None)
        except ImportError:
            continue
        if fn is not None:
            return fn
    return None


def bench_other(what: str, args: argparse.Namespace, log: Callable[[str], None] = print) -> dict:
    fn = _find(what)
    if fn is None:
        where = " or ".join(f"{m}.{a}" for m, a in OTHERS[what])
        log(f"  {what}: not available ({where} is missing)")
        return {"skipped": f"{where} not found"}
    if what == "loader":
        if not args.cache:
            log("  loader: skipped (needs --cache DIR, a pre-processed cache)")
            return {"skipped": "no --cache given"}
        result = fn(args.cache)
    else:
        result = fn()
    log(f"  {what}: {json.dumps(result, default=str)}")
    return result if isinstance(result, dict) else {"result": result}


def run(args: argparse.Namespace) -> int:
    from transfusionodom.errors import UserError

    if args.threads:
        torch.set_num_threads(args.threads)
    if args.cache and not Path(args.cache).is_dir():
        raise UserError("cache folder not found", args.cache)
    if args.checkpoint:
        if not Path(args.checkpoint).is_file():
            raise UserError("checkpoint not found", args.checkpoint)
        if not args.data or not args.seqs:
            raise UserError("--checkpoint needs --data DIR and --seqs NN ...", args.checkpoint)
    if args.what == "gpu":
        from transfusionodom.bench.gpu import gpu_check

        return gpu_check(out=args.out or None)
    from transfusionodom.precision import cpu_info

    cpu = cpu_info()
    print(f"CPU: {cpu.describe()}; {torch.get_num_threads()} threads; load average "
          f"{' '.join(f'{x:.2f}' for x in os.getloadavg())}", flush=True)
    parts = ["model", "preprocess", "simulator", "loader", "evaluate"] if args.what == "all" else [args.what]
    results: dict = {"cpu": {"model": cpu.model, "flags": cpu.flags}}
    for part in parts:
        print(f"[{part}]", flush=True)
        log = lambda s: print(s, flush=True)  # noqa: E731
        if part == "model":
            configs = args.configs if args.configs is not None else \
                ([] if args.checkpoint else ["paper.yaml", "small.yaml"])
            results["model"] = bench_model(configs, args.batches, args.train_batch, args.compile,
                                           args.repeats, log, args.precision) if configs else {}
            dtypes, skipped = timed_dtypes(args.precision)
            if args.checkpoint and dtypes != ("fp32", "bf16"):
                why = skipped.get("bf16") or skipped.get("fp32")
                log(f"  {args.checkpoint}: bf16 vs fp32 on real pairs skipped: {why}")
                results["model"]["bf16_trained"] = {"skipped": why}
            elif args.checkpoint:
                results["model"]["bf16_trained"] = bf16_accuracy(args.checkpoint, args.data, args.seqs,
                                                                 args.pairs, log)
        else:
            results[part] = bench_other(part, args, log)
    if args.out:
        from transfusionodom.fsutil import write_text

        write_text(args.out, json.dumps(results, indent=1, default=str))
        print(f"wrote {args.out}")
    return 0
