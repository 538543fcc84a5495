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
    "import": ("transfusionodom.cli.import_recordings", "bring real recordings in: a KITTI raw drive, a ROS bag, a point-cloud folder"),
    "inspect": ("transfusionodom.cli.inspect", "one screen on a dataset: frames, duration, path, scans, IMU, ground truth"),
    "simulate": ("transfusionodom.cli.simulate", "simulate LiDAR/IMU/camera sequences in KITTI layout"),
    "scan": ("transfusionodom.cli.scan", "project one scan (.bin, .pcd, .ply) to vertex/range/normal maps"),
    "preprocess": ("transfusionodom.cli.preprocess", "pre-process a dataset into a cache"),
    "model-info": ("transfusionodom.cli.model_info", "parameters, FLOPs, shapes and tokens of a config"),
    "train": ("transfusionodom.cli.train", "train a model from a config"),
    "calibrate": ("transfusionodom.cli.calibrate", "fit a checkpoint's per-axis sigma calibration on held-out sequences"),
    "predict": ("transfusionodom.cli.predict", "predict trajectories (KITTI format) with sigmas and covariances"),
    "export": ("transfusionodom.cli.export", "export a checkpoint to ONNX (model.onnx + accuracy/speed vs PyTorch)"),
    "baseline": ("transfusionodom.cli.baseline", "run a baseline (kiss-icp, imu, zero, constant-velocity)"),
    "evaluate": ("transfusionodom.cli.evaluate", "KITTI odometry metrics, ATE, RPE and plots"),
    "attention": ("transfusionodom.cli.attention", "attention matrices, cross-attention stats, overlays, SMAF"),
    "reliance": ("transfusionodom.cli.reliance", "which input each predicted axis follows (LiDAR held still, IMU at its mean)"),
    "uncertainty": ("transfusionodom.cli.uncertainty", "per-axis error vs predicted sigma and calibration"),
    "experiment": ("transfusionodom.cli.experiment", "the paper's experiments (ablation, rotation, modalities) and learning-curve"),
    "demo": ("transfusionodom.cli.demo", "the end-to-end demo: simulate, train, predict, evaluate, report"),
    "weights": ("transfusionodom.cli.weights", "the shipped weights of a finished demo run (make weights)"),
    "bench": ("transfusionodom.cli.bench", "speed benchmarks (model, preprocess, simulator, loader)"),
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
    from transfusionodom.errors import Terminated, on_terminate

    on_terminate()   # SIGTERM unwinds like Ctrl-C: workers stopped, temporary folders removed
    try:
        return int(module.run(args) or 0)
    except UserError as exc:
        return _fail(name, str(exc))
    except OSError as exc:
        from transfusionodom.errors import os_error_line

        line = os_error_line(exc)
        if line is None:
            return _bug(name, exc)
        return _fail(name, line)
    except Terminated:
        _close_bars()
        print(f"tfodom {name}: terminated (SIGTERM); nothing half-written was left", file=sys.stderr)
        return 143
    except KeyboardInterrupt:
        _close_bars()
        print(f"tfodom {name}: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # a bug, not the user's mistake
        return _bug(name, exc)


def _close_bars() -> None:
    """Finish every open tqdm bar, so that the next line starts on a line of its own."""
    tqdm = sys.modules.get("tqdm")
    if tqdm is not None:
        for bar in list(getattr(tqdm.tqdm, "_instances", ())):
            bar.close()


def _fail(name: str, message: str) -> int:
    """``tfodom NAME: error: MESSAGE`` (the prefix once, even when the message starts with it), exit 2."""
    prefix = f"tfodom {name}: "
    while message.startswith(prefix):
        message = message[len(prefix):]
    _close_bars()
    print(f"{prefix}error: {message}", file=sys.stderr)
    return 2


def _bug(name: str, exc: BaseException) -> int:
    """One line saying it is a bug and where its full traceback was written, exit 1."""
    from transfusionodom.errors import first_line, write_traceback

    _close_bars()
    path = write_traceback(exc, ["tfodom", name, *sys.argv[2:]])
    where = f"full traceback in {path}" if path else "the traceback could not be written"
    print(f"tfodom {name}: bug: {first_line(exc)} ({where}; please report it)", file=sys.stderr)
    return 1


if __name__ == "__main__":
    raise SystemExit(main())
