"""Timing of the network for ``tfodom bench --what model`` (the command lives in :mod:`.bench`).

Per config: forward pairs/s at several batch sizes (eval mode) and training pairs/s, in float32 (NCHW,
as built), float32 channels-last with BatchNorm folded and bfloat16 autocast channels-last (optionally
torch.compile); GFLOP/s from torch's flop counter, and each figure as % of a matrix product of the same
number format timed in the same run (:func:`matmul_figures`); modes the CPU only emulates are skipped
with the reason (:func:`timed_dtypes`). :func:`bf16_accuracy` compares bf16 with fp32 predictions of a
trained checkpoint on real pairs.
"""

from __future__ import annotations

import copy
import os
import time
from typing import Callable

import torch

from transfusionodom import geometry
from transfusionodom import precision as hardware   # cpu_info looked up at call time (tests replace it)
from transfusionodom.bench.timing import time_calls, upper_median
from transfusionodom.config import load_config
from transfusionodom.data.windows import collate_windows
from transfusionodom.inference import predict
from transfusionodom.model.info import example_inputs, model_info
from transfusionodom.model.network import model_from_config, optimize_for_inference


def _median_s(fn: Callable[[], object], repeats: int, warmup: int = 1, budget_s: float = 15.0) -> float:
    """Median seconds of ``repeats`` calls after ``warmup``, at most ``budget_s`` of them (:func:`time_calls`)."""
    return upper_median(time_calls(fn, repeats, warmup, budget_s))


def matmul_figures(repeats: int = 5) -> dict[str, dict]:
    """GFLOP/s of a matrix product in float32 (4096^2) and bfloat16 (4096^2 where the CPU runs it
    natively, else 512^2 with one repetition: an emulated 4096^2 product takes minutes)."""
    n_bf16, r_bf16 = (4096, repeats) if hardware.cpu_info().native_bf16 else (512, 1)
    return {"gflops": {"fp32": round(hardware.matmul_gflops(torch.float32, 4096, repeats), 1),
                       "bf16": round(hardware.matmul_gflops(torch.bfloat16, n_bf16, r_bf16), 1)},
            "size": {"fp32": 4096, "bf16": n_bf16}}


def timed_dtypes(precision: str = "auto") -> tuple[tuple[str, ...], dict[str, str]]:
    """``--precision`` -> (number formats to time, {format: why it is skipped})."""
    if precision == "all":
        return ("fp32", "bf16"), {}
    if precision in ("fp32", "bf16"):
        other = "bf16" if precision == "fp32" else "fp32"
        return (precision,), {other: f"--precision {precision}"}
    if hardware.cpu_info().native_bf16:
        return ("fp32", "bf16"), {}
    return ("fp32",), {"bf16": "is emulated on this CPU (no AMX or AVX512-BF16); --precision all times it anyway"}


def percent_of(gflops: float, matmul: dict, dtype: str) -> float:
    """Achieved GFLOP/s as % of the matmul figure of the same number format."""
    return round(100.0 * gflops / max(matmul["gflops"][dtype], 1e-9), 1)


def _modes(compile_too: bool) -> list[dict]:
    modes = [
        {"name": "fp32", "channels_last": False, "fold_bn": False, "bf16": False, "compile": False},
        {"name": "fp32_channels_last", "channels_last": True, "fold_bn": True, "bf16": False, "compile": False},
        {"name": "bf16_channels_last", "channels_last": True, "fold_bn": True, "bf16": True, "compile": False},
    ]
    if compile_too:
        modes.append({"name": "bf16_channels_last_compiled", "channels_last": True, "fold_bn": True,
                      "bf16": True, "compile": True})
    return modes


def _autocast(enabled: bool):
    return torch.autocast("cpu", dtype=torch.bfloat16, enabled=enabled)


def _inputs(cfg, batch: int, channels_last: bool) -> dict[str, torch.Tensor]:
    return example_inputs(cfg, batch=batch, channels_last=channels_last)


def _relative_error(a: dict, b: dict) -> float:
    keys = ("translation", "rotation", "log_var")
    x = torch.cat([a[k].flatten().double() for k in keys])
    y = torch.cat([b[k].flatten().double() for k in keys])
    return float((x - y).norm() / y.norm().clamp_min(1e-30))


def calibrate_batchnorm_(model, x: dict, passes: int = 3) -> None:
    """Set every BatchNorm's running statistics to the cumulative mean over ``passes``
    train-mode forwards of ``x`` (no gradients); leaves the model in eval mode. Without it
    a freshly built model normalises nothing in eval mode and its features grow layer by layer."""
    bns = [m for m in model.modules() if isinstance(m, torch.nn.BatchNorm2d)]
    saved = [m.momentum for m in bns]
    for m in bns:
        m.reset_running_stats()
        m.momentum = None
    model.train()
    with torch.no_grad():
        for _ in range(passes):
            model(x)
    for m, mom in zip(bns, saved):
        m.momentum = mom
    model.eval()


def _head_input(model, x: dict) -> torch.Tensor:
    """The head's input ([SMAF_l4; IMU_l4] globally pooled, float32), via a forward pre-hook."""
    seen = {}

    def grab(module, args):   # returns None: the input is not replaced
        seen["f"] = torch.cat([t.float().mean(dim=(2, 3)) for t in args[0]], 1)

    hook = model.head.register_forward_pre_hook(grab)
    try:
        model(x)
    finally:
        hook.remove()
    return seen["f"]


def bench_model_config(name: str, batches=(1, 8, 16), train_batch: int = 0, compile_too: bool = False,
                       repeats: int = 5, log: Callable[[str], None] = print, precision: str = "auto",
                       matmul: dict | None = None) -> dict:
    """All model timings for one config (see the module docstring). ``precision``: as ``--precision``;
    ``matmul``: :func:`matmul_figures` of this run (measured here when not given)."""
    cfg = load_config(name)
    dtypes, skipped = timed_dtypes(precision)
    matmul = matmul or matmul_figures()
    gflop = model_info(cfg)["gflops_per_pair"]
    torch.manual_seed(0)
    base = model_from_config(cfg)
    big = cfg.preprocess.height * cfg.preprocess.width >= 64 * 720
    train_batch = train_batch or (8 if big else 4 * cfg.data.window)
    res = {"config": name, "gflops_per_pair": gflop, "parameters": sum(p.numel() for p in base.parameters()),
           "input": [cfg.preprocess.height, cfg.preprocess.width], "forward": {}, "train": {}, "skipped": {}}
    timing = {"gflop": gflop, "matmul": matmul, "log": log, "name": name}

    # accuracy of bf16 against fp32 (same weights, same inputs, eval mode, BatchNorm statistics
    # of random inputs as a trained model would have its own); the decoders start with tiny
    # weights, so the features they read are compared too
    calibrate_batchnorm_(base, _inputs(cfg, 4, channels_last=False))
    if dtypes == ("fp32", "bf16"):
        x = _inputs(cfg, 4, channels_last=True)
        x32 = {k: v.contiguous() for k, v in x.items()}
        fast = optimize_for_inference(base)
        with torch.inference_mode():
            ref, f32 = base(x32), _head_input(base, x32)
            with _autocast(True):
                low, f16 = fast(x), _head_input(fast, x)
        res["bf16_relative_error_outputs"] = _relative_error(low, ref)
        res["bf16_relative_error_features"] = float((f16 - f32).norm() / f32.norm())
        log(f"  {name}: bf16 vs fp32 relative error: outputs {res['bf16_relative_error_outputs']:.2e}, "
            f"pooled features {res['bf16_relative_error_features']:.2e}")

    def wanted(mode: dict, kind: str) -> bool:
        dtype = "bf16" if mode["bf16"] else "fp32"
        if dtype in dtypes:
            return True
        res["skipped"][f"{kind} {mode['name']}"] = skipped[dtype]
        log(f"  {name} {mode['name']:<28} {kind:<7} skipped: {dtype} {skipped[dtype]}")
        return False

    for mode in _modes(compile_too):
        if not wanted(mode, "forward"):
            continue
        model = optimize_for_inference(base, channels_last=mode["channels_last"]) if mode["fold_bn"] else base.eval()
        if mode["compile"]:
            model = torch.compile(model, dynamic=False)   # one graph per batch size
        try:
            fwd = _bench_forward(model, cfg, mode, batches, repeats, timing)
        except Exception as exc:  # torch.compile failures must not lose the other numbers
            if not mode["compile"]:
                raise
            fwd = {"failed": f"{type(exc).__name__}: {str(exc).splitlines()[0][:200]}"}
            log(f"  {name} {mode['name']}: failed ({type(exc).__name__})")
        res["forward"][mode["name"]] = fwd
    train_modes = [{"name": "fp32", "channels_last": False, "bf16": False, "compile": False},
                   {"name": "bf16", "channels_last": False, "bf16": True, "compile": False},
                   {"name": "bf16_channels_last", "channels_last": True, "bf16": True, "compile": False}]
    if compile_too:
        train_modes.append({"name": "bf16_channels_last_compiled", "channels_last": True, "bf16": True,
                            "compile": True})
    for mode in train_modes:
        if not wanted(mode, "train"):
            continue
        try:
            res["train"][mode["name"]] = _bench_train(cfg, base, mode, train_batch, max(2, repeats // 2), timing)
        except Exception as exc:  # torch.compile failures must not lose the other numbers
            if not mode["compile"]:
                raise
            res["train"][mode["name"]] = {"failed": f"{type(exc).__name__}: {str(exc).splitlines()[0][:200]}"}
            log(f"  {name} {mode['name']}: failed ({type(exc).__name__})")
    return res


def _bench_forward(model, cfg, mode: dict, batches, repeats: int, timing: dict) -> dict:
    gflop, log, name = timing["gflop"], timing["log"], timing["name"]
    dtype = "bf16" if mode["bf16"] else "fp32"
    fwd = {}
    for b in batches:
        xb = _inputs(cfg, b, mode["channels_last"])
        with torch.inference_mode(), _autocast(mode["bf16"]):
            t0 = time.perf_counter()
            model(xb)                                   # warm-up (and compilation)
            first = time.perf_counter() - t0
            reps = repeats if b * gflop < 100 else max(3, repeats // 2)
            s = _median_s(lambda: model(xb), reps, warmup=0)
        pct = percent_of(b * gflop / s, timing["matmul"], dtype)
        fwd[b] = {"pairs_per_s": round(b / s, 2), "ms_per_batch": round(s * 1e3, 2),
                  "gflops_achieved": round(b * gflop / s, 1), "percent_of_matmul": pct}
        if mode["compile"]:
            fwd[b]["first_call_s"] = round(first, 1)
        log(f"  {name} {mode['name']:<28} forward b{b:<3} {b / s:8.2f} pairs/s  {b * gflop / s:7.1f} GFLOP/s"
            f"  {pct:5.1f} % of the {dtype} matmul")
    return fwd


def _bench_train(cfg, base, mode: dict, batch: int, repeats: int, timing: dict) -> dict:
    gflop, log, name = timing["gflop"], timing["log"], timing["name"]
    model = copy.deepcopy(base).train()
    if mode["channels_last"]:
        model = model.to(memory_format=torch.channels_last)
    step_model = torch.compile(model, dynamic=False) if mode["compile"] else model
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    x = _inputs(cfg, batch, mode["channels_last"])

    def step():
        opt.zero_grad(set_to_none=True)
        with _autocast(mode["bf16"]):
            out = step_model(x)
            loss = (out["translation"].square().mean() + out["rotation"].square().mean()
                    + out["log_var"].mean())
        loss.backward()
        opt.step()

    s = _median_s(step, repeats, warmup=1)
    # forward + backward is about 3x the forward FLOPs
    dtype = "bf16" if mode["bf16"] else "fp32"
    pct = percent_of(3 * batch * gflop / s, timing["matmul"], dtype)
    r = {"batch_pairs": batch, "pairs_per_s": round(batch / s, 2), "s_per_step": round(s, 3),
         "gflops_achieved_approx": round(3 * batch * gflop / s, 1), "percent_of_matmul": pct}
    log(f"  {name} {mode['name']:<28} train   b{batch:<3} {batch / s:8.2f} pairs/s  ({s:.3f} s/step)"
        f"  ~{pct:5.1f} % of the {dtype} matmul")
    return r


def bench_model(configs=("paper.yaml", "small.yaml"), batches=(1, 8, 16), train_batch: int = 0,
                compile_too: bool = False, repeats: int = 5, log: Callable[[str], None] = print,
                precision: str = "auto") -> dict:
    out = {"threads": torch.get_num_threads(), "load_average_at_start": list(os.getloadavg()),
           "torch": torch.__version__, "matmul": matmul_figures()}
    m = out["matmul"]
    log(f"  matmul: fp32 {m['gflops']['fp32']} GFLOP/s ({m['size']['fp32']}^2), bf16 {m['gflops']['bf16']} GFLOP/s "
        f"({m['size']['bf16']}^2): bf16 is {m['gflops']['bf16'] / max(m['gflops']['fp32'], 1e-9):.3g}x fp32")
    out["configs"] = [bench_model_config(c, batches, train_batch, compile_too, repeats, log, precision, m)
                      for c in configs]
    out["matmul_after"] = a = matmul_figures()
    log(f"  matmul at the end: fp32 {a['gflops']['fp32']} GFLOP/s, bf16 {a['gflops']['bf16']} GFLOP/s "
        f"(the % above use the figures at the start; other load moves both)")
    return out


# --------------------------------------------------------------------------- other parts

def bf16_accuracy(checkpoint: str, data: str, seqs: list[str], pairs: int = 256,
                  log: Callable[[str], None] = print) -> dict:
    """bf16 (BatchNorm folded, channels-last, autocast) against fp32 on a trained model's predictions.

    For the first ``pairs`` pairs of each sequence: the relative error of the predicted motion,
    ``sum |t_bf16 - t_fp32| / sum |t_fp32|`` for translation and ``sum angle(R_bf16^T R_fp32) /
    sum angle(R_fp32)`` for rotation, and, for scale, the fp32 model's own error against ground
    truth measured the same way.
    """
    module = predict.load_module(checkpoint)
    fp32, bf16 = predict.model_pair_fn(module), predict.model_pair_fn(module, precision="bf16")
    sets = predict.sequence_pairs(module.cfg, module.hparams.get("norm_stats") or {}, data, list(seqs),
                                  progress=False)
    acc = {k: 0.0 for k in ("dt", "t", "dr", "r", "gt_dt", "gt_dr")}
    n = 0
    for seq in seqs:
        ds = sets[seq]
        for start in range(0, min(pairs, len(ds)), 16):
            batch = collate_windows(ds.__getitems__(list(range(start, min(start + 16, pairs, len(ds))))))
            T32, T16 = fp32(batch)[0], bf16(batch)[0]
            gt = batch["f2f"].reshape(-1, 4, 4).double()
            ok = torch.isfinite(gt).all(dim=(1, 2))
            acc["dt"] += float((T16[:, :3, 3] - T32[:, :3, 3]).norm(dim=1).sum())
            acc["t"] += float(T32[:, :3, 3].norm(dim=1).sum())
            acc["dr"] += float(geometry.so3_log(T16[:, :3, :3].transpose(1, 2) @ T32[:, :3, :3]).norm(dim=1).sum())
            acc["r"] += float(geometry.so3_log(T32[:, :3, :3]).norm(dim=1).sum())
            acc["gt_dt"] += float((T32[ok, :3, 3] - gt[ok, :3, 3]).norm(dim=1).sum())
            acc["gt_dr"] += float(geometry.so3_log(T32[ok, :3, :3].transpose(1, 2) @ gt[ok, :3, :3]).norm(dim=1).sum())
            n += T32.shape[0]
    res = {"checkpoint": str(checkpoint), "pairs": n, "seqs": list(seqs),
           "translation_relative_error": acc["dt"] / max(acc["t"], 1e-30),
           "rotation_relative_error": acc["dr"] / max(acc["r"], 1e-30),
           "fp32_translation_error_vs_gt": acc["gt_dt"] / max(acc["t"], 1e-30),
           "fp32_rotation_error_vs_gt": acc["gt_dr"] / max(acc["r"], 1e-30)}
    log(f"  {checkpoint}: bf16 vs fp32 on {n} pairs: translation {res['translation_relative_error']:.2%}, "
        f"rotation {res['rotation_relative_error']:.2%} (the fp32 model's own error vs ground truth: "
        f"{res['fp32_translation_error_vs_gt']:.1%} / {res['fp32_rotation_error_vs_gt']:.1%})")
    return res
