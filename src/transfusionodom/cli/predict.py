"""``tfodom predict --checkpoint CKPT --data DIR [--seqs 09 10] --out PRED_DIR [--batch-size B]``: predict
trajectories (KITTI format) with sigmas and covariances (:func:`transfusionodom.inference.predict.predict_dataset`;
``--onnx`` runs a model of ``tfodom export`` instead; ``--priors-only`` predicts with the model's fitted priors
alone, the decoders' motion correction switched off)."""

from __future__ import annotations

import argparse

import torch

from transfusionodom.errors import UserError
from transfusionodom.fsutil import (check_foreign_predictions, check_name, check_output, dataset_parts,
                                   write_prediction_marker)
from transfusionodom.inference.checkpoint import load_module
from transfusionodom.inference.onnx import OnnxModel
from transfusionodom.inference.predict import predict_dataset
from transfusionodom.inference.extra_outputs import check_exports, write_exports
from transfusionodom.inference.imu_rate import dataset_imu_rate, use_imu_regime, warn_imu_rate
from transfusionodom.inference.runner import check_priors_only, model_pair_fn
from transfusionodom.io.sources import list_sequences


def add_arguments(parser: argparse.ArgumentParser) -> None:
    model = parser.add_mutually_exclusive_group(required=True)
    model.add_argument("--checkpoint", help="a checkpoint of tfodom train (last.ckpt, best.ckpt)")
    model.add_argument("--onnx", help="a model.onnx written by tfodom export (ONNX Runtime, CPU, float32)")
    parser.add_argument("--data", required=True, help="dataset folder (KITTI layout or the Gazebo layout)")
    parser.add_argument("--seqs", nargs="+", help="sequences to predict, e.g. 09 10 (default: every sequence of --data)")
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
    parser.add_argument("--map", metavar="OUT.ply",
                        help="also write the scans accumulated along the predicted trajectory, voxel-downsampled, as a "
                             ".ply (OUT_NN.ply for each of several sequences)")
    parser.add_argument("--map-voxel", type=float, default=0.2, help="--map / --rerun voxel size in metres (0.2)")
    parser.add_argument("--map-every", type=int, default=1, help="--map / --rerun: every N-th scan (1)")
    parser.add_argument("--bag-out", metavar="DIR",
                        help="also write a ROS 2 bag (new folder): nav_msgs/Odometry with covariance, /tf and the "
                             "nav_msgs/Path, for Foxglove, RViz, ros2 bag")
    parser.add_argument("--rerun", metavar="OUT.rrd",
                        help="also write a Rerun recording (trajectory, scans, sigma ellipsoids): `rerun OUT.rrd`; "
                             "needs rerun-sdk (the viewer extra)")
    parser.add_argument("--force", action="store_true",
                        help="write into a folder that holds another model's predictions (default: refuse it)")
    parser.add_argument("--priors-only", action="store_true",
                        help="predict with the decoders' motion correction switched off: the model's fitted priors "
                             "alone (ICP and / or gyro, times their fitted gains, plus the output mean; the gyro-bias "
                             "estimate still applies), the reference the learned part is measured against; the "
                             "sigmas are still the log-variance decoders' (calibrated as usual). A model without a "
                             "prior is refused")


def default_seqs(module, data) -> list[str]:
    """Every sequence of ``data`` (the model's data source), as ``baseline`` and ``evaluate`` do."""
    seqs = list_sequences(module.cfg.data.source, data)
    if not seqs:
        raise UserError("no sequences found (give --seqs)", data)
    return seqs


def check_out(args: argparse.Namespace) -> None:
    """--out: not inside the data, not another model's prediction folder (unless --force), a writable folder."""
    check_output(args.out, inputs=[args.data], protected=dataset_parts(args.data))
    check_foreign_predictions(args.out, args.onnx or args.checkpoint, args.force)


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
        if args.priors_only:
            raise UserError("--priors-only needs --checkpoint: an ONNX model is a fixed graph with its decoders "
                            "in it", args.onnx)
        module = OnnxModel(args.onnx)
        check_out(args)
        fn = module.pair_fn()
    else:
        module = load_module(args.checkpoint, args.device)
        if args.priors_only:
            check_priors_only(module, args.checkpoint)
        check_out(args)
    seqs = [check_name(s.zfill(2) if s.isdigit() else s, "--seqs")
            for s in args.seqs or default_seqs(module, args.data)]
    hz = dataset_imu_rate(module.cfg, args.data, seqs)
    if not args.onnx:   # the sparse-IMU gains on a 10 Hz IMU, before the pair function copies the model
        use_imu_regime(module, args.data, seqs, data_hz=hz)
        fn = model_pair_fn(module, args.device, args.precision, args.compile, priors_only=args.priors_only)
    if args.onnx or not module.model.head.sparse_imu:   # a model on its sparse gains was fitted for that rate
        warn_imu_rate(module.hparams.get("norm_stats"), module.cfg, args.data, seqs, data_hz=hz)
    check_exports(args.map, args.bag_out, args.rerun)
    if args.map_voxel < 0 or args.map_every < 1:
        raise UserError("--map-voxel must be >= 0 and --map-every >= 1", "tfodom predict")
    cal = getattr(module, "calibration", None)
    written = predict_dataset(module.cfg, module.hparams.get("norm_stats") or {}, args.data, seqs, args.out,
                              fn, args.batch_size, args.cache, args.workers, calibration=cal,
                              rebuild_cache=args.rebuild_cache)
    write_prediction_marker(args.out, args.onnx or args.checkpoint, args.data, seqs)
    state = "uncalibrated sigmas" if cal is None or cal.is_identity else "calibrated sigmas"
    for seq, path in written.items():
        print(f"{seq}: {path}, {path.with_name(f'{seq}_sigma.txt')} ({state}) and the covariance files")
    write_exports(module.cfg, args.data, seqs, args.out, args.map, args.bag_out, args.rerun, args.map_voxel,
                  args.map_every)
    return 0
