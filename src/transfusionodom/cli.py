"""The ``tfodom`` command: a thin dispatcher.

Each sub-command lives in the module that does its job; that module exposes
``add_arguments(parser)`` and ``run(args) -> int``. Modules are imported only
when their command runs, so ``tfodom --help`` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

# name -> (module, one-line help). Order is the order of the data flow.
COMMANDS: dict[str, tuple[str, str]] = {
    "import": ("transfusionodom.importers", "bring real recordings in: a KITTI raw drive, a ROS bag, a point-cloud folder"),
    "inspect": ("transfusionodom.inspect", "one screen on a dataset: frames, duration, path, scans, IMU, ground truth"),
    "simulate": ("transfusionodom.sim.cli", "simulate LiDAR/IMU/camera sequences in KITTI layout"),
    "scan": ("transfusionodom.preprocess.cli_scan", "project one scan (.bin, .pcd, .ply) to vertex/range/normal maps"),
    "preprocess": ("transfusionodom.preprocess.cli_preprocess", "pre-process a dataset into a cache"),
    "model-info": ("transfusionodom.model.info", "parameters, FLOPs, shapes and tokens of a config"),
    "train": ("transfusionodom.train.trainer", "train a model from a config"),
    "calibrate": ("transfusionodom.calibration", "fit a checkpoint's per-axis sigma calibration on held-out sequences"),
    "predict": ("transfusionodom.predict", "predict trajectories (KITTI format) with sigmas and covariances"),
    "export": ("transfusionodom.export", "export a checkpoint to ONNX (model.onnx + accuracy/speed vs PyTorch)"),
    "baseline": ("transfusionodom.baselines", "run a baseline (kiss-icp, imu, zero, constant-velocity)"),
    "evaluate": ("transfusionodom.evaluate", "KITTI odometry metrics, ATE, RPE and plots"),
    "attention": ("transfusionodom.interpret.attention", "attention matrices, cross-attention stats, overlays, SMAF"),
    "reliance": ("transfusionodom.interpret.reliance", "which input each predicted axis follows (LiDAR held still, IMU at its mean)"),
    "uncertainty": ("transfusionodom.interpret.uncertainty", "per-axis error vs predicted sigma and calibration"),
    "experiment": ("transfusionodom.experiments", "the paper's experiments (ablation, rotation, modalities) and learning-curve"),
    "demo": ("transfusionodom.demo.cli", "the end-to-end demo: simulate, train, predict, evaluate, report"),
    "bench": ("transfusionodom.bench", "speed benchmarks (model, preprocess, simulator, loader)"),
}


def _top_parser() -> argparse.ArgumentParser:
    lines = "\n".join(f"  {name:<12} {help_}" for name, (_, help_) in COMMANDS.items())
    p = argparse.ArgumentParser(
        prog="tfodom",
        description="TransFusionOdom: LiDAR-inertial odometry with SMAF and multi-scale Transformers.",
        epilog=f"commands:\n{lines}\n\nRun 'tfodom COMMAND --help' for a command's options.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--version", action="store_true", help="print the version and exit")
    p.add_argument("command", nargs="?", help="one of the commands below")
    return p


def main(argv: list[str] | None = None) -> int:
    # OpenMP threads that spin while waiting make a 2-thread forward pass ~20x slower on a
    # machine with any other load (measured: 3.9 s against 0.18 s); let them sleep instead.
    # Must be set before torch starts its thread pool; a value the user set wins.
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    from transfusionodom.errors import UserError

    argv = list(sys.argv[1:] if argv is None else argv)
    top = _top_parser()
    if not argv or argv[0] in ("-h", "--help"):
        top.print_help()
        return 0
    if argv[0] == "--version":
        from transfusionodom import __version__

        print(__version__)
        return 0
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        top.error(f"unknown command {name!r} (choose from {', '.join(COMMANDS)})")
    module = importlib.import_module(COMMANDS[name][0])
    parser = argparse.ArgumentParser(prog=f"tfodom {name}", description=COMMANDS[name][1])
    module.add_arguments(parser)
    args = parser.parse_args(rest)
    try:
        return int(module.run(args) or 0)
    except UserError as exc:
        print(f"tfodom {name}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"tfodom {name}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
