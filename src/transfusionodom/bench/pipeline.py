"""End-to-end odometry speed on one recording (``tfodom bench --what pipeline --data DIR``).

Three ways to turn a recording into poses, each timed from the scans on disk to the poses in memory or
on disk, on the same CPU in the same run:

- ``tfodom predict``: load the checkpoint, pre-process every scan into a fresh cache (projection,
  normals, IMU windows), predict every pair in batches (the ICP prior included) and write the files;
- the streaming :class:`~transfusionodom.inference.stream.Predictor`: read each scan and the IMU
  rows since the previous one and call ``step`` (pre-processing, ICP and network at batch 1);
- the same Predictor on the model exported to ONNX Runtime (``tfodom export``'s graph, exported
  untimed; skipped without the onnx extra);
- with ``compile``, the same Predictor with its network through ``torch.compile``: built and run over the
  recording once untimed (the graph is built on the first pair; ``compile_s`` says how long that pass took),
  then timed from :meth:`~transfusionodom.inference.stream.Predictor.reset` on, as a robot that compiled at
  start-up runs (the like-for-like figures of the other two streaming lines are their ``from_reset_fps``);
- KISS-ICP (its default threads: every core), reading the same scans.

The two streaming lines above are also timed as a robot runs them after start-up: one Predictor loaded once,
warmed by one pass, then timed from :meth:`~transfusionodom.inference.stream.Predictor.reset`
(``from_reset_fps``, printed on a line of its own below the method's).

``DIR`` is a KITTI raw drive as KITTI ships it (imported first, untimed: ``tfodom import kitti-raw``
with its scans linked) or a dataset root (the first of ``seqs``, default its first sequence).
Without a checkpoint the model is the demo's fused one freshly built (``demo/fused.yaml``: its speed,
not its accuracy). Each method runs ``repeats`` times (at most 3); the median counts. Every line gives
frames/s and its ratio to KISS-ICP as ``N.Nx KISS-ICP``; the header names the fp32 matrix-product
figure of the same run (GFLOP/s, 4096^2), the yardstick of every other ``tfodom bench`` speed.
"""

from __future__ import annotations

import shutil
import statistics
import tempfile
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch

from transfusionodom import precision as hardware
from transfusionodom.bench.timing import time_calls
from transfusionodom.config import load_config
from transfusionodom.evaluation.baselines import detect_sensor, kiss_icp, kiss_options
from transfusionodom.errors import UserError
from transfusionodom.inference.checkpoint import load_module
from transfusionodom.inference.export import export
from transfusionodom.inference.onnx import require_onnx
from transfusionodom.inference.predict import predict_dataset
from transfusionodom.inference.runner import model_pair_fn
from transfusionodom.inference.stream import Predictor
from transfusionodom.io.importers.kitti_raw import import_kitti_raw
from transfusionodom.io.sources import list_sequences, open_sequence
from transfusionodom.preprocess import ProjectionParams, scan_maps
from transfusionodom.training.module import OdometryModule

DEFAULT_MODEL = "demo/fused.yaml"
METHODS = ("tfodom predict", "streaming Predictor", "streaming Predictor, ONNX Runtime",
           "streaming Predictor, torch.compile", "KISS-ICP")


def ratio_text(fps: float, kiss_fps: float) -> str:
    """``N.Nx KISS-ICP``."""
    return f"{fps / kiss_fps:.1f}x KISS-ICP"


def _recording(data: Path, seqs: Sequence[str], work: Path) -> tuple[Path, str, str]:
    """(dataset root, sequence, what it is) in ``work``: a dataset root's entries linked there (not its
    cache: nothing is written into the dataset), a KITTI raw drive imported there."""
    if (data / "sequences").is_dir():
        names = list(seqs) or list_sequences("kitti", data)
        (work / "data").mkdir()
        for entry in data.iterdir():
            if entry.name != "cache":
                (work / "data" / entry.name).symlink_to(entry.resolve())
        return work / "data", names[0], f"sequence {names[0]} of {data}"
    prov = import_kitti_raw(data, work / "data", progress=False)     # not a drive: one line, exit 2
    return work / "data", "00", f"KITTI raw drive {prov['drive']}_{prov['kind']}"


def _module(checkpoint: str):
    if checkpoint:
        return load_module(checkpoint), checkpoint
    torch.manual_seed(0)
    return OdometryModule(load_config(DEFAULT_MODEL)).eval(), f"{DEFAULT_MODEL}, freshly built (speed only)"


def _onnx_model(module, checkpoint: str, root: Path, seq: str, work: Path) -> Path | str:
    """The model exported to ONNX in ``work`` (checked by the export against PyTorch), or why not."""
    try:
        require_onnx()
    except UserError as exc:
        return str(exc)
    if not checkpoint:
        checkpoint = str(work / "fresh.ckpt")
        torch.save({"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams)}, checkpoint)
    export(checkpoint, work / "onnx", data=str(root), seq=seq, n_pairs=4, batch_size=2, log=lambda line: None)
    return work / "onnx" / "model.onnx"


def bench_pipeline(data: str | Path, checkpoint: str = "", seqs: Sequence[str] = (), repeats: int = 3,
                   log: Callable[[str], None] = print, compile: bool = False) -> dict:
    """Frames/s of :data:`METHODS` on one recording (module docstring; the torch.compile line only with
    ``compile``); returns ``{"recording", "model", "frames", "threads", "methods": {name: {"seconds", "fps",
    "x_kiss"}}}`` (``from_reset_fps`` / ``from_reset_x_kiss`` too on the streaming lines, ``compile_s`` on the
    compiled one; a skipped method ``{"skipped": why}``)."""
    data, runs_each = Path(data), max(1, min(int(repeats), 3))
    with tempfile.TemporaryDirectory(prefix="tfodom-bench-") as tmp:
        work = Path(tmp)
        root, seq_name, what = _recording(data, seqs, work)
        module, model_name = _module(checkpoint)
        cfg, stats = module.cfg, module.hparams.get("norm_stats") or {}
        imu_source = cfg.data.imu_source if "imu" in cfg.data.modalities else "none"
        seq = open_sequence("kitti", root, seq_name, imu_source=imu_source)
        n = len(seq)
        scan_maps(seq.scan(0), ProjectionParams.from_config(cfg.preprocess))   # compile / load the projection
        secs = {}

        def kiss():
            kiss_icp((seq.scan(i) for i in range(n)), kiss_options(detect_sensor(root)))

        def loaded():   # the model as a fresh start would have it: loaded again from its checkpoint
            return load_module(checkpoint) if checkpoint else module

        def predict():
            run = Path(tempfile.mkdtemp(dir=work))
            m = loaded()
            predict_dataset(m.cfg, stats, root, [seq_name], run / "pred", model_pair_fn(m), cache=str(run / "cache"),
                            progress=False, calibration=getattr(m, "calibration", None))
            shutil.rmtree(run)

        def stream(onnx: Path | None = None, p: Predictor | None = None):
            if p is not None:
                p.reset()
            else:
                p = Predictor.from_onnx(onnx) if onnx else Predictor(loaded())
            for i in range(n):
                t_prev = seq.times[i - 1] if i else -np.inf
                imu = None if seq.imu is None else seq.imu[(seq.imu[:, 0] > t_prev) & (seq.imu[:, 0] <= seq.times[i])]
                p.step(seq.scan(i), imu, seq.times[i])

        onnx = _onnx_model(module, checkpoint, root, seq_name, work)
        runs = {"tfodom predict": predict, "streaming Predictor": stream, "KISS-ICP": kiss}
        if isinstance(onnx, Path):
            runs["streaming Predictor, ONNX Runtime"] = lambda: stream(onnx)
        for name in METHODS:
            if name in runs:
                secs[name] = statistics.median(time_calls(runs[name], runs_each))
        # the streaming lines again, loaded once and warmed, timed from reset (as a robot runs after start-up)
        persistent = {"streaming Predictor": lambda: Predictor(loaded())}
        if isinstance(onnx, Path):
            persistent["streaming Predictor, ONNX Runtime"] = lambda: Predictor.from_onnx(onnx)
        reset_s = {}
        for name, make in persistent.items():
            p = make()
            stream(p=p)
            reset_s[name] = statistics.median(time_calls(lambda p=p: stream(p=p), runs_each))
        compile_s = None
        if compile:   # last, once every eager line is timed: the compiled kernels' threads linger afterwards
            compiled = Predictor(loaded(), compile=True)
            compile_s = time_calls(lambda: stream(p=compiled), 1)[0]      # builds the graph: untimed
            secs["streaming Predictor, torch.compile"] = statistics.median(
                time_calls(lambda: stream(p=compiled), runs_each))
    kiss_fps = n / secs["KISS-ICP"]
    out = {"recording": what, "model": model_name, "frames": n, "threads": torch.get_num_threads(),
           "repeats": runs_each, "matmul_fp32_gflops": round(hardware.matmul_gflops(torch.float32, 4096, runs_each), 1),
           "methods": {}}
    log(f"  {what}, {n} frames; model {model_name}; torch {out['threads']} threads (fp32 matmul "
        f"{out['matmul_fp32_gflops']} GFLOP/s), KISS-ICP every core; median of {out['repeats']} runs each")
    for name in METHODS:
        if name not in secs:
            why = "not asked (tfodom bench --compile)" if name.endswith("torch.compile") else onnx
            out["methods"][name] = {"skipped": why}
            log(f"  {name}: skipped ({why})")
            continue
        fps = n / secs[name]
        out["methods"][name] = {"seconds": secs[name], "fps": fps, "x_kiss": fps / kiss_fps}
        built = ""
        if name.endswith("torch.compile"):
            out["methods"][name]["compile_s"] = compile_s
            built = f"; loaded once, timed from reset after its compiling pass ({compile_s:.1f} s, untimed)"
        log(f"  {name}: {fps:.1f} frames/s, {secs[name]:.2f} s ({ratio_text(fps, kiss_fps)}){built}")
        if name in reset_s:
            warm = n / reset_s[name]
            out["methods"][name].update(from_reset_fps=warm, from_reset_x_kiss=warm / kiss_fps)
            log(f"    loaded once, timed from reset: {warm:.1f} frames/s ({ratio_text(warm, kiss_fps)})")
    return out
