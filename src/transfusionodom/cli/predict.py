"""``tfodom predict --checkpoint CKPT --data DIR --seqs 09 10 --out PRED_DIR [--batch-size B]``: predict
trajectories (KITTI format) with sigmas and covariances (:func:`transfusionodom.inference.predict.predict_dataset`;
``--onnx`` runs a model of ``tfodom export`` instead)."""

from __future__ import annotations

import argparse

import torch

from transfusionodom.errors import UserError
from transfusionodom.inference.checkpoint import load_module
from transfusionodom.inference.onnx import OnnxModel
from transfusionodom.inference.predict import predict_dataset
from transfusionodom.inference.runner import model_pair_fn


def add_arguments(parser: argparse.ArgumentParser) -> None:
    model = parser.add_mutually_exclusive_group(required=True)
    model.add_argument("--checkpoint", help="a checkpoint of tfodom train (last.ckpt, best.ckpt)")
    model.add_argument("--onnx", help="a model.onnx written by tfodom export (ONNX Runtime, CPU, float32)")
    parser.add_argument("--data", required=True, help="dataset folder (KITTI layout or the Gazebo layout)")
    parser.add_argument("--seqs", nargs="+", required=True, help="sequences to predict, e.g. 09 10")
    parser.add_argument("--out", required=True, help="folder for NN.txt, NN_sigma.txt (calibrated), NN_sigma_raw.txt, "
                                                     "NN_cov.txt, NN_traj_cov.txt, NN_traj_sigma.txt")
    parser.add_argument("--batch-size", type=int, default=32, help="pairs per forward pass (default 32)")
    parser.add_argument("--cache", default=None, help="pre-processing cache folder (default DATA/cache/<key>)")
    parser.add_argument("--rebuild-cache", action="store_true",
                        help="rebuild a cache made with another pre-processing config or from changed inputs "
                             "(default: refuse it); every sequence it held is rebuilt")
    parser.add_argument("--device", default="cpu", help="cpu | cuda | cuda:N")
    parser.add_argument("--workers", type=int, default=1, help="processes for pre-processing")
    parser.add_argument("--precision", choices=("auto", "fp32", "bf16", "fp16"), default="auto",
                        help="auto (default: bf16 where the CPU/GPU runs it natively, fp16 on older GPUs, else "
                             "fp32), fp32 (as trained), bf16 / fp16 (BatchNorm folded, channels-last, autocast)")
    parser.add_argument("--compile", action="store_true", help="torch.compile the network (slow first batch)")


def run(args: argparse.Namespace) -> int:
    if args.batch_size < 1:
        raise UserError("--batch-size must be >= 1", "tfodom predict")
    try:
        torch.device(args.device)
    except (RuntimeError, ValueError):
        raise UserError(f"--device {args.device!r} is not a device: cpu, cuda or cuda:N", "tfodom predict") from None
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        raise UserError(f"--device {args.device}: no CUDA device here", "tfodom predict")
    if args.onnx:
        if args.device != "cpu":
            raise UserError(f"--device {args.device}: --onnx runs on the CPU", args.onnx)
        module = OnnxModel(args.onnx)
        fn = module.pair_fn()
    else:
        module = load_module(args.checkpoint, args.device)
        fn = model_pair_fn(module, args.device, args.precision, args.compile)
    seqs = [s.zfill(2) if s.isdigit() else s for s in args.seqs]
    cal = getattr(module, "calibration", None)
    written = predict_dataset(module.cfg, module.hparams.get("norm_stats") or {}, args.data, seqs, args.out,
                              fn, args.batch_size, args.cache, args.workers, calibration=cal,
                              rebuild_cache=args.rebuild_cache)
    state = "uncalibrated sigmas" if cal is None or cal.is_identity else "calibrated sigmas"
    for seq, path in written.items():
        print(f"{seq}: {path}, {path.with_name(f'{seq}_sigma.txt')} ({state}) and the covariance files")
    return 0
