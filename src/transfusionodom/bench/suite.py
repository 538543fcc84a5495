"""``tfodom bench --what model|step|preprocess|simulator|loader|evaluate|all|pipeline``: measured speed.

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

``step`` splits one training step of the demo's recipe (``--configs``' first, default ``demo/fused.yaml``)
into data loading, ICP prior, convolutions, BatchNorm, Transformer, loss, optimiser and Lightning overhead
(:mod:`transfusionodom.bench.step`, ``--repeats`` steps). The other parts call the benchmark of their stage (:data:`OTHERS`); ``gpu`` is the CUDA check
(:mod:`transfusionodom.bench.gpu`); ``pipeline`` times odometry end to end on a recording
(:mod:`transfusionodom.bench.pipeline`, not part of ``all``: it needs ``--data``). Numbers depend on the
machine and on whatever else runs on it; every result records the thread count and the load average at
the start. :func:`run_suite` runs the parts asked for; the command's options live in
:mod:`transfusionodom.cli.bench`.
"""

from __future__ import annotations

import json
import os
from typing import Callable, Sequence

import torch

from transfusionodom import precision as hardware
from transfusionodom.bench.evaluate import bench_evaluate
from transfusionodom.bench.gpu import gpu_check
from transfusionodom.bench.loader import bench_loader
from transfusionodom.bench.model import bench_model, bf16_accuracy, timed_dtypes
from transfusionodom.bench.pipeline import bench_pipeline
from transfusionodom.bench.preprocess import bench_preprocess
from transfusionodom.bench.step import DEFAULT_CONFIG, bench_step
from transfusionodom.fsutil import write_text
from transfusionodom.sim import bench_simulator

PARTS = ("model", "step", "preprocess", "simulator", "loader", "evaluate")      # what ``all`` runs

OTHERS: dict[str, Callable] = {"preprocess": bench_preprocess, "simulator": bench_simulator,
                               "loader": bench_loader, "evaluate": bench_evaluate}


def bench_other(what: str, cache: str = "", log: Callable[[str], None] = print) -> dict:
    """One of :data:`OTHERS`; the loader needs ``cache`` (a pre-processed cache folder)."""
    if what == "loader":
        if not cache:
            log("  loader: skipped (needs --cache DIR, a pre-processed cache)")
            return {"skipped": "no --cache given"}
        result = bench_loader(cache)
    else:
        result = OTHERS[what]()
    log(f"  {what}: {json.dumps(result, default=str)}")
    return result if isinstance(result, dict) else {"result": result}


def run_suite(what: str = "model", *, precision: str = "auto", configs: Sequence[str] | None = None,
              batches: Sequence[int] = (1, 8, 16), train_batch: int = 0, compile_too: bool = False,
              repeats: int = 5, cache: str = "", checkpoint: str = "", data: str = "", seqs: Sequence[str] = (),
              pairs: int = 256, out: str = "") -> int:
    """Run benchmark ``what`` (one of :data:`PARTS`, ``all`` or ``gpu``), print one line per measurement,
    write the results as JSON to ``out`` when given. ``configs``: model configs (default paper and small; none with ``checkpoint``);
    ``checkpoint`` / ``data`` / ``seqs`` / ``pairs``: also bf16 against fp32 on a trained model's predictions."""
    if what == "gpu":
        return gpu_check(out=out or None)
    cpu = hardware.cpu_info()
    print(f"CPU: {cpu.describe()}; {torch.get_num_threads()} threads; load average "
          f"{' '.join(f'{x:.2f}' for x in os.getloadavg())}", flush=True)
    parts = list(PARTS) if what == "all" else [what]
    asked = list(configs or [])           # --configs as given (the model part fills in its defaults)
    results: dict = {"cpu": {"model": cpu.model, "flags": cpu.flags}}
    for part in parts:
        print(f"[{part}]", flush=True)
        log = lambda s: print(s, flush=True)  # noqa: E731
        if part == "step":
            results["step"] = bench_step(asked[0] if asked else DEFAULT_CONFIG, steps=repeats, log=log)
        elif part == "pipeline":
            results["pipeline"] = bench_pipeline(data, checkpoint, seqs, repeats, log, compile=compile_too)
        elif part == "model":
            configs = configs if configs is not None else ([] if checkpoint else ["paper.yaml", "small.yaml"])
            results["model"] = bench_model(configs, batches, train_batch, compile_too, repeats, log,
                                           precision) if configs else {}
            dtypes, skipped = timed_dtypes(precision)
            if checkpoint and dtypes != ("fp32", "bf16"):
                why = skipped.get("bf16") or skipped.get("fp32")
                log(f"  {checkpoint}: bf16 vs fp32 on real pairs skipped: {why}")
                results["model"]["bf16_trained"] = {"skipped": why}
            elif checkpoint:
                results["model"]["bf16_trained"] = bf16_accuracy(checkpoint, data, list(seqs), pairs, log)
        else:
            results[part] = bench_other(part, cache, log)
    if out:
        write_text(out, json.dumps(results, indent=1, default=str))
        print(f"wrote {out}")
    return 0
