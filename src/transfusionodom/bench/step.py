"""Where a training step's time goes (``tfodom bench --what step``), for a config as the demo trains it.

On a small simulated world (one 80-frame town, HDL-64 at 512 columns as the demo's) pre-processed into a
temporary cache, with the config's own data module, batch size, optimiser and training precision
(``trainer.precision``, resolved for this CPU), one training step is split into:

- **data loading**: the next batch from the training loader (``data.num_workers`` as configured);
- **ICP prior**: the priors the head adds (the point-to-plane ICP and the gyro's rotation), no gradient,
  computed as in a run's first epoch (with ``trainer.reuse_icp`` later epochs reuse it: the time of that
  hand-over is given beside);
- **forward** and **backward** of the network (the priors passed in), split by a profiled pass into
  **convolutions**, **BatchNorm**, **Transformer** (matrix products, softmax, LayerNorm and their
  gradients) and **other network** (elementwise, pooling, copies), in the shares of their self CPU times;
- **loss** (forward; its gradient is in backward) and **optimiser** (``zero_grad`` + ``step``);
- **Lightning overhead**: the median step of a Lightning ``fit`` of the same module and data (logging, the
  step's checkpoint writes, hooks) minus the median of the manual step above.

Medians over ``steps`` steps after ``warmup``; with ``trainer.reuse_icp`` also the step of the later epochs
(``later_epochs``: the ICP handed over instead of computed). The step's FLOPs (3x the forward's of ``model-info``,
whose forward includes the ICP prior's) over its time give GFLOP/s and % of the fp32 (or bf16, where training runs bf16)
matrix product timed in the same run. Beside it, the step's measured roofline (:mod:`transfusionodom.bench.roofline`:
every ATen operation of one step timed at max(FLOPs / matmul figure, bytes / memory bandwidth), both measured in
this run), per phase and in all, and the step's time as a percentage of it.
"""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path
from typing import Callable

import torch

from transfusionodom.bench.model import matmul_figures, percent_of
from transfusionodom.bench.roofline import OpLedger, roofline, stream_bandwidth
from transfusionodom.config import load_config
from transfusionodom.data.loaders import build_data
from transfusionodom.model.info import model_info
from transfusionodom.sim import simulate
from transfusionodom.training.icp_memo import IcpMemo
from transfusionodom.training.module import OdometryModule, flatten_inputs
from transfusionodom.training.trainer import StepTimer, build_trainer, resolve_precision

DEFAULT_CONFIG = "demo/fused.yaml"
PHASES = ("data loading", "ICP prior", "convolutions", "BatchNorm", "Transformer", "other network", "loss",
          "optimiser", "Lightning overhead")
TRANSFORMER_OPS = ("addmm", "bmm", "aten::mm", "matmul", "softmax", "layer_norm", "scaled_dot_product", "linear")


def op_category(name: str) -> str:
    """A profiler op (or autograd node) name -> convolutions | BatchNorm | Transformer | other network."""
    low = name.lower()
    if "conv" in low:
        return "convolutions"
    if "batch_norm" in low or "batchnorm" in low:
        return "BatchNorm"
    if any(k in low for k in TRANSFORMER_OPS) or "mmbackward" in low:
        return "Transformer"
    return "other network"


def bench_step(config: str = DEFAULT_CONFIG, steps: int = 8, warmup: int = 2, frames: int = 80,
               log: Callable[[str], None] = print, overrides: tuple[str, ...] = ()) -> dict:
    """The breakdown of one training step of ``config`` (module docstring): ``{"config", "batch_pairs",
    "precision", "step_s", "lightning_step_s", "phases": {phase: seconds}, "percent": {phase: %},
    "gflops", "percent_of_matmul", "matmul"}``."""
    steps, warmup = max(1, int(steps)), max(1, int(warmup))
    with tempfile.TemporaryDirectory(prefix="tfodom-step-") as tmp:
        tmp = Path(tmp)
        simulate(tmp / "data", seqs=("00",), frames=frames, seed=0, columns=512)
        cfg = load_config(config, [f"data.root={tmp / 'data'}", "data.train_seqs=[00]", "data.val_seqs=[]",
                                   f"data.cache={tmp / 'cache'}", "trainer.accelerator=cpu", "trainer.devices=1",
                                   *overrides])
        precision = resolve_precision(cfg.trainer.precision, "cpu")
        low = "bf16" in str(precision)
        data, stats = build_data(cfg)[:2]
        torch.manual_seed(0)
        module = OdometryModule(cfg, stats).train()
        module.on_fit_start()                          # trainer.channels_last, as in training
        net, opt = module.model, module.optimizer()   # without the schedule: it only sets the rate
        loader = data.train_dataloader()
        it = iter(loader)

        def next_batch():
            nonlocal it
            try:
                return next(it)
            except StopIteration:
                it = iter(loader)
                return next(it)

        def one(profile=None, ledger=None, batch=None) -> dict:
            secs = dict.fromkeys(("data loading", "ICP prior", "forward", "loss", "backward", "optimiser"), 0.0)
            t = [time.perf_counter()]

            def lap(phase):               # the time (and the ledger's operations) since the last lap go to ``phase``
                t.append(time.perf_counter())
                secs[phase] += t[-1] - t[-2]
                if ledger is not None:
                    ledger.close(phase)

            batch = next_batch() if batch is None else batch
            lap("data loading")
            inputs = module.memory_layout(flatten_inputs(batch["inputs"]))
            with torch.no_grad():
                inputs.update(net.motion_priors(inputs))
            lap("ICP prior")
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=low):
                if profile is not None:
                    profile.__enter__()
                out = net(inputs)
                lap("forward")
                loss = module.criterion(out, batch["f2f"], batch["f2g"], batch.get("valid"))["loss"]
            lap("loss")
            opt.zero_grad(set_to_none=True)
            lap("optimiser")
            loss.backward()
            lap("backward")
            if profile is not None:
                profile.__exit__(None, None, None)
            opt.step()
            lap("optimiser")
            return secs

        for _ in range(warmup):
            one()
        timed = [one() for _ in range(steps)]
        shares: dict[str, float] = {}
        for _ in range(min(steps, 3)):                 # the forward + backward's split by op
            prof = torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU])
            one(prof)
            for evt in prof.key_averages():
                cat = op_category(evt.key)
                shares[cat] = shares.get(cat, 0.0) + float(evt.self_cpu_time_total)
        batch = next_batch()                           # every batch has this size (the loader drops a short last one)
        pairs = int(batch["f2f"].shape[0]) * int(batch["f2f"].shape[1])
        with OpLedger() as ledger:                     # one step's operations, for the roofline
            one(ledger=ledger, batch=batch)
        med = {k: statistics.median(s[k] for s in timed) for k in timed[0]}
        reused_s = None
        if IcpMemo.applies(cfg, net):                  # trainer.reuse_icp: the ICP from the second epoch on
            memo, batch = IcpMemo(), next_batch()
            inputs = module.memory_layout(flatten_inputs(batch["inputs"]))
            memo.priors(net, batch, inputs)
            t0 = time.perf_counter()
            memo.priors(net, batch, inputs)
            reused_s = time.perf_counter() - t0
        manual_step = statistics.median(sum(s.values()) for s in timed)

        clock = StepTimer()
        torch.manual_seed(0)
        lit = OdometryModule(cfg, stats)
        lit.icp_memo = None                            # the ICP computed at every step, as in the manual loop
        trainer = build_trainer(cfg, tmp / "run", callbacks=[clock], logger=False, validate_trajectory=False,
                                max_steps=warmup + steps + 1, max_epochs=-1, limit_val_batches=0,
                                enable_progress_bar=False)
        trainer.fit(lit, datamodule=data)
        gaps = [b - a for a, b in zip(clock.starts, clock.starts[1:])][warmup:]
        lightning_step = statistics.median(gaps) if gaps else float("nan")

    net_s = med["forward"] + med["backward"]
    total_share = sum(shares.values()) or 1.0
    phases = {"data loading": med["data loading"], "ICP prior": med["ICP prior"]}
    for cat in ("convolutions", "BatchNorm", "Transformer", "other network"):
        phases[cat] = net_s * shares.get(cat, 0.0) / total_share
    phases.update({"loss": med["loss"], "optimiser": med["optimiser"],
                   "Lightning overhead": max(lightning_step - manual_step, 0.0)})
    step_s = sum(phases.values())
    dtype = "bf16" if low else "fp32"
    matmul = matmul_figures(3)
    gflops = 3 * model_info(cfg)["gflops_per_pair"] * pairs / step_s
    roof = _roofline(ledger.phases, matmul["gflops"][dtype] * 1e9, stream_bandwidth(), step_s)
    res = {"config": config, "batch_pairs": pairs, "precision": str(precision), "threads": torch.get_num_threads(),
           "steps": steps, "step_s": step_s, "lightning_step_s": lightning_step, "manual_step_s": manual_step,
           "phases": phases, "percent": {k: 100.0 * v / step_s for k, v in phases.items()},
           "gflops": gflops, "percent_of_matmul": percent_of(gflops, matmul, dtype), "matmul": matmul,
           "matmul_dtype": dtype, "icp_reused_s": reused_s, "roofline": roof}
    log(f"  {config}: {pairs} pairs a step, {precision}, {res['threads']} threads: {step_s:.3f} s a step "
        f"(Lightning's own {lightning_step:.3f} s), {gflops:.1f} GFLOP/s = {res['percent_of_matmul']} % of the "
        f"{dtype} matmul ({matmul['gflops'][dtype]} GFLOP/s, same run)")
    log(f"    roofline: {1e3 * roof['step_s']:.1f} ms a step at {roof['bandwidth_gbs']:.1f} GB/s (c = a + s b) and "
        f"{matmul['gflops'][dtype]} GFLOP/s, same run; {roof['memory_bound_percent']:.0f} % of it in memory-bound "
        f"operations; the step runs at {roof['percent_of_roofline']:.1f} % of its roofline")
    for k in PHASES:
        log(f"    {k:<20} {1e3 * phases[k]:8.1f} ms  {res['percent'][k]:5.1f} %   roofline "
            f"{1e3 * roof['phases'].get(k, 0.0):7.1f} ms")
    if reused_s is not None:
        later = step_s - phases["ICP prior"] + reused_s
        later_roof = roof["step_s"] - roof["phases"]["ICP prior"]
        res["later_epochs"] = {"step_s": later, "percent_of_matmul": percent_of(gflops * step_s / later, matmul, dtype),
                               "percent_of_roofline": round(100.0 * later_roof / later, 1)}
        log(f"    (the ICP prior as computed in a run's first epoch; trainer.reuse_icp hands it over from the "
            f"second on in {1e3 * reused_s:.1f} ms: {later:.3f} s a step, "
            f"{res['later_epochs']['percent_of_matmul']} % of the {dtype} matmul, "
            f"{res['later_epochs']['percent_of_roofline']} % of its roofline)")
    return res


def _roofline(ledger_phases: dict, peak_flops: float, bandwidth: float, step_s: float) -> dict:
    """The step's roofline from one step's ledger: per table phase (forward and backward split by
    :func:`op_category`), in all, its memory-bound share, and ``step_s`` as a percentage of it."""
    by_phase: dict[str, list] = {}
    for phase, ops in ledger_phases.items():
        for op in ops:
            key = op_category("aten::" + op[0]) if phase in ("forward", "backward") else phase
            by_phase.setdefault(key, []).append(op)
    parts = {k: roofline(v, peak_flops, bandwidth) for k, v in by_phase.items()}
    total = roofline([op for v in by_phase.values() for op in v], peak_flops, bandwidth)
    return {"step_s": total["s"], "phases": {k: v["s"] for k, v in parts.items()},
            "memory_bound_percent": 100.0 * total["memory_bound_s"] / max(total["s"], 1e-12),
            "percent_of_roofline": round(100.0 * total["s"] / step_s, 1), "bandwidth_gbs": bandwidth / 1e9,
            "gflop": total["flops"] / 1e9, "gbytes": total["bytes"] / 1e9,
            "gflop_by_part": {k: sum(op[1] for op in v) / 1e9 for k, v in ledger_phases.items()}}
