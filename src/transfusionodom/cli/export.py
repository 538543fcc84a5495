"""``tfodom export --checkpoint CKPT --out DIR [--data DIR --seq NN] [--pairs 32] [--batch-size 8]``: export a
checkpoint to ONNX, ``DIR/model.onnx`` and ``DIR/export.json`` (:func:`transfusionodom.inference.export.export`).
Without ``--data`` the comparison runs on a short sequence simulated in a temporary folder (removed again)."""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import tempfile
from pathlib import Path
from typing import Iterator

from transfusionodom.errors import UserError
from transfusionodom.fsutil import check_foreign_predictions, check_output, dataset_parts
from transfusionodom.inference.export import TOLERANCE, export
from transfusionodom.sim.simulate import simulate


def simulated_sequence(frames: int):
    """``export``'s ``sample_data``: a short simulated sequence (town preset, seed 0; with camera images
    when the model reads them) in a temporary folder, removed afterwards."""

    @contextlib.contextmanager
    def sample(cfg) -> Iterator[tuple[Path, str, str]]:
        with tempfile.TemporaryDirectory(prefix="tfodom-export-") as tmp:
            root = Path(tmp) / "sim"
            camera = any(m in cfg.data.modalities for m in ("rgb", "depth"))
            simulate(root, seqs=("00",), frames=frames, seed=0, camera=camera)
            yield root, "00", f"simulated sequence ({frames} frames, town preset, seed 0)"

    return sample


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", required=True, help="a checkpoint of tfodom train")
    parser.add_argument("--out", required=True, help="folder for model.onnx and export.json")
    parser.add_argument("--data", default=None, help="dataset to compare on (default: simulate a short sequence "
                        "in a temporary folder)")
    parser.add_argument("--seq", default=None, help="sequence of --data (default 00)")
    parser.add_argument("--pairs", type=int, default=32, help="pairs compared and timed (default 32)")
    parser.add_argument("--batch-size", type=int, default=8, help="pairs per forward pass (default 8)")
    parser.add_argument("--frames", type=int, default=12, help="frames of the simulated sequence (default 12)")
    parser.add_argument("--force", action="store_true",
                        help="replace the export of another checkpoint in --out (default: refuse it)")


def check_export_folder(out: str, checkpoint: str, data: str | None, force: bool) -> None:
    """Refuse an --out inside the data, another checkpoint's export or a prediction folder (unless ``force``)."""
    check_output(out, inputs=[data] if data else [], protected=dataset_parts(data) if data else [])
    check_foreign_predictions(out, checkpoint, force)
    done = Path(out) / "export.json"
    if done.is_file() and not force:
        try:
            other = json.loads(done.read_text()).get("checkpoint")
        except (ValueError, AttributeError):
            other = "an unknown checkpoint"
        if other and os.path.realpath(other) != os.path.realpath(checkpoint):
            raise UserError(f"--out holds the export of {other}; choose another --out or pass --force to "
                            "replace it", out)


def run(args: argparse.Namespace) -> int:
    if args.pairs < 1 or args.batch_size < 1:
        raise UserError("--pairs and --batch-size must be >= 1", "tfodom export")
    seq = args.seq.zfill(2) if args.seq and args.seq.isdigit() else args.seq
    check_export_folder(args.out, args.checkpoint, args.data, args.force)
    result = export(args.checkpoint, args.out, args.data, seq, args.pairs, args.batch_size,
                    sample_data=simulated_sequence(args.frames))
    if not result["within_tolerance"]:
        print(f"tfodom export: the ONNX outputs differ from PyTorch by more than {TOLERANCE:g} "
              f"(see {Path(args.out) / 'export.json'})")
        return 1
    return 0
