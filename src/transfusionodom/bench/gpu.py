"""The GPU check: ``make gpu-check`` = ``tfodom bench --what gpu [--out FILE]``.

One prepared script for the day a CUDA machine is lent (about 3-5 minutes on one GPU). It checks

1. the paper config's forward + backward under ``bf16-mixed`` (where the GPU has bf16) and
   ``16-mixed`` (fp16 autocast with a GradScaler): finite loss and gradients, outputs close to
   float32, pairs/s of a training step;
2. a 50-step ``tfodom train --config paper.yaml`` with DDP over every visible GPU on a short
   simulated dataset (``trainer.precision=auto``), and its training pairs/s from the logged steps;
3. that the trained checkpoint predicts on the GPU (float32, TF32 off) what it predicts on the
   CPU, within :data:`POSE_TOLERANCE`, and the GPU's inference pairs/s with ``--precision auto``.

Without CUDA it prints one line saying so and exits 0. Exit 1 when a check fails.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Callable, Optional

import torch
from torch.utils.data import Subset

from transfusionodom import geometry
from transfusionodom import precision as hardware
from transfusionodom.bench.timing import time_calls, upper_median
from transfusionodom.config import load_config
from transfusionodom.fsutil import write_text
from transfusionodom.inference import predict
from transfusionodom.model.info import example_inputs
from transfusionodom.model.network import model_from_config
from transfusionodom.sim.simulate import simulate

POSE_TOLERANCE = {"translation_m": 1e-3, "rotation_rad": 1e-4}   # GPU fp32 vs CPU fp32, per pair
SIM = {"seqs": ("00", "01"), "frames": 60}                        # the short dataset trained on
TRAIN_BATCH = 2                                                    # windows of 8 pairs per GPU and step


def no_cuda_line() -> Optional[str]:
    """The one line printed where there is no CUDA device, or None where there is one."""
    if torch.cuda.is_available():
        return None
    built = torch.version.cuda or "none (a CPU build)"
    return (f"gpu-check: no CUDA device here (torch {torch.__version__}, CUDA build {built}); nothing to check. "
            f"On a GPU machine install the CUDA build of torch first (README, Dependencies).")


def forward_backward(cfg, device: str, precision: str, batch: int = 8, repeats: int = 3) -> dict:
    """One training step's forward + backward of ``cfg``'s network on random inputs.

    ``precision``: ``32-true``, ``bf16-mixed`` or ``16-mixed`` (fp16 autocast + GradScaler).
    Returns finiteness of loss and gradients, the relative error of the outputs against the same
    forward in float32, and pairs/s of forward + backward (median of ``repeats``).
    """
    torch.manual_seed(0)
    model = model_from_config(cfg).to(device).train()
    x = {k: v.to(device) for k, v in example_inputs(cfg, batch).items()}   # (batch, C, H, W)
    dtype = {"bf16-mixed": torch.bfloat16, "16-mixed": torch.float16}.get(precision)
    scaler = torch.amp.GradScaler(device, enabled=dtype is torch.float16)
    keys = ("translation", "rotation", "log_var")
    last = {}

    def step():
        model.zero_grad(set_to_none=True)
        with torch.autocast(device_type=torch.device(device).type, dtype=dtype or torch.float32,
                            enabled=dtype is not None):
            out = model(x)
            loss = sum(out[k].float().square().mean() for k in keys)
        scaler.scale(loss).backward()
        _sync(device)
        last["loss"] = loss

    with torch.no_grad():
        model.eval()
        ref = model(x)
        with torch.autocast(device_type=torch.device(device).type, dtype=dtype or torch.float32,
                            enabled=dtype is not None):
            low = model(x)
        model.train()
    num = sum(float((low[k].float() - ref[k]).norm()) for k in keys)
    den = sum(float(ref[k].norm()) for k in keys)
    _sync(device)
    times = time_calls(step, repeats + 1)          # the first call warms up
    grads = [p.grad for p in model.parameters() if p.grad is not None]
    finite_grads = all(bool(torch.isfinite(g).all()) for g in grads)
    s = upper_median(times[1:])
    return {"precision": precision, "batch_pairs": batch, "loss_finite": bool(torch.isfinite(last["loss"])),
            "grads_finite": finite_grads, "parameters_with_grad": len(grads),
            "relative_error_vs_fp32": num / max(den, 1e-30), "pairs_per_s": round(batch / s, 2)}


def _sync(device: str) -> None:
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize()


def train_command(data: Path, run_dir: Path, devices: int, steps: int = 50,
                  batch_size: int = TRAIN_BATCH) -> list[str]:
    """The ``tfodom train`` command of check 2 (paper config, DDP over ``devices`` GPUs);
    ``batch_size`` windows per GPU (``optim.batch_size`` is the global batch: x devices)."""
    return [sys.executable, "-m", "transfusionodom", "train", "--config", "paper.yaml", "--out", str(run_dir),
            f"data.root={data}", f"data.train_seqs=[{SIM['seqs'][0]}]", f"data.val_seqs=[{SIM['seqs'][1]}]",
            "trainer.accelerator=gpu", f"trainer.devices={devices}", "trainer.strategy=ddp",
            "trainer.precision=auto", f"trainer.max_steps={steps}", "trainer.log_every_n_steps=1",
            f"optim.batch_size={batch_size * devices}", "trainer.checkpoint_every_n_steps=1000000"]


def step_seconds(run_dir: str | Path, tag: str = "train/loss_step") -> list[float]:
    """Seconds between consecutive logged training steps (TensorBoard wall times of ``tag``,
    logged every step with ``trainer.log_every_n_steps=1``)."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(Path(run_dir) / "tensorboard"))
    acc.Reload()
    if tag not in acc.Tags().get("scalars", []):
        return []
    wall = [e.wall_time for e in acc.Scalars(tag)]
    return [b - a for a, b in zip(wall, wall[1:])]


def pose_difference(a: torch.Tensor, b: torch.Tensor) -> dict[str, float]:
    """Largest per-pair difference of two sets of relative poses (N, 4, 4): translation (m) and
    rotation angle (rad)."""
    a, b = a.double(), b.double()
    dt = (a[:, :3, 3] - b[:, :3, 3]).norm(dim=1).max()
    dr = geometry.so3_log(a[:, :3, :3].transpose(1, 2) @ b[:, :3, :3]).norm(dim=1).max()
    return {"translation_m": float(dt), "rotation_rad": float(dr)}


def within(diff: dict[str, float], tolerance: dict[str, float] = POSE_TOLERANCE) -> bool:
    return all(diff[k] <= tolerance[k] for k in tolerance)


def compare_devices(checkpoint: Path, data: Path, seq: str, pairs: int = 32, batch_size: int = 16) -> dict:
    """Check 3: the checkpoint's relative poses on CPU fp32 vs GPU fp32 (TF32 off), and GPU pairs/s
    with ``precision=auto``."""
    cpu_module = predict.load_module(checkpoint)
    ds = predict.sequence_pairs(cpu_module.cfg, cpu_module.hparams.get("norm_stats") or {}, data, [seq],
                                progress=False)[seq]
    ds = Subset(ds, range(min(pairs, len(ds))))
    torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = False
    on_cpu, _ = predict.predict_pairs(ds, predict.model_pair_fn(cpu_module), batch_size, progress=False)
    gpu_module = predict.load_module(checkpoint, "cuda")
    on_gpu, _ = predict.predict_pairs(ds, predict.model_pair_fn(gpu_module, "cuda"), batch_size, progress=False)
    diff = pose_difference(torch.from_numpy(on_gpu), torch.from_numpy(on_cpu))
    fast = predict.model_pair_fn(gpu_module, "cuda", "auto")
    predict.predict_pairs(ds, fast, batch_size, progress=False)          # warm-up (cuDNN autotuning)
    torch.cuda.synchronize()
    t0 = time.perf_counter()
    auto, _ = predict.predict_pairs(ds, fast, batch_size, progress=False)
    torch.cuda.synchronize()
    return {"pairs": len(ds), "gpu_fp32_vs_cpu_fp32": diff, "within_tolerance": within(diff),
            "tolerance": POSE_TOLERANCE, "gpu_auto_vs_cpu_fp32": pose_difference(torch.from_numpy(auto),
                                                                                torch.from_numpy(on_cpu)),
            "inference_pairs_per_s_auto": round(len(ds) / (time.perf_counter() - t0), 2)}


def gpu_check(out: Optional[str] = None, steps: int = 50, log: Callable[[str], None] = print) -> int:
    """Run the three checks (see the module docstring); 0 when all pass or there is no CUDA."""
    line = no_cuda_line()
    if line:
        log(line)
        return 0
    name, bf16 = hardware.cuda_status()
    devices = torch.cuda.device_count()
    log(f"gpu-check: {devices} x {name} (bf16: {'yes' if bf16 else 'no'}), torch {torch.__version__}, "
        f"CUDA {torch.version.cuda}")
    res: dict = {"gpu": name, "devices": devices, "bf16_supported": bf16, "checks": {}}
    t_start = time.perf_counter()
    cfg = load_config("paper.yaml")
    res["checks"]["forward_backward"] = []
    for precision in (["bf16-mixed"] if bf16 else []) + ["16-mixed"]:
        r = forward_backward(cfg, "cuda", precision)
        res["checks"]["forward_backward"].append(r)
        log(f"  paper.yaml {precision:<10} forward+backward b{r['batch_pairs']}: loss finite {r['loss_finite']}, "
            f"grads finite {r['grads_finite']}, vs fp32 {r['relative_error_vs_fp32']:.2e}, {r['pairs_per_s']} pairs/s")
    ok = all(r["loss_finite"] and r["grads_finite"] for r in res["checks"]["forward_backward"])

    with tempfile.TemporaryDirectory(prefix="tfodom-gpu-check-") as tmp:
        data, run_dir = Path(tmp) / "sim", Path(tmp) / "run"
        simulate(data, seqs=SIM["seqs"], frames=SIM["frames"], seed=0,
                 workers=min(len(SIM["seqs"]), os.cpu_count() or 1))
        cmd = train_command(data, run_dir, devices, steps)
        log(f"  train: {' '.join(cmd[1:])}")
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True)
        train = {"returncode": proc.returncode, "seconds": round(time.perf_counter() - t0, 1)}
        if proc.returncode == 0:
            dts = step_seconds(run_dir)[5:] or step_seconds(run_dir)     # past the first (warm-up) steps
            per_step = sorted(dts)[len(dts) // 2] if dts else float("nan")
            pairs = TRAIN_BATCH * cfg.data.window * devices
            train.update({"steps": steps, "pairs_per_step": pairs, "median_s_per_step": round(per_step, 4),
                          "train_pairs_per_s": round(pairs / per_step, 2)})
            log(f"  train: {steps} steps DDP x{devices} in {train['seconds']} s, {train['train_pairs_per_s']} pairs/s")
            ckpt = run_dir / "checkpoints" / "last.ckpt"
            cmp = compare_devices(ckpt, data, SIM["seqs"][1])
            res["checks"]["cpu_vs_gpu"] = cmp
            d = cmp["gpu_fp32_vs_cpu_fp32"]
            log(f"  predict: GPU fp32 vs CPU fp32 on {cmp['pairs']} pairs: {d['translation_m']:.2e} m, "
                f"{d['rotation_rad']:.2e} rad (within tolerance: {cmp['within_tolerance']}); "
                f"GPU auto {cmp['inference_pairs_per_s_auto']} pairs/s")
            ok = ok and cmp["within_tolerance"]
        else:
            train["stderr_tail"] = proc.stderr[-4000:]
            log(f"  train failed (exit {proc.returncode}):\n{proc.stderr[-2000:]}")
            ok = False
        res["checks"]["train_ddp"] = train
    res["seconds"] = round(time.perf_counter() - t_start, 1)
    res["passed"] = ok
    log(f"gpu-check: {'passed' if ok else 'FAILED'} in {res['seconds']} s")
    if out:
        write_text(out, json.dumps(res, indent=1) + "\n")
        log(f"wrote {out}")
    return 0 if ok else 1
