"""``tfodom attention``: its options; the analysis is :mod:`transfusionodom.interpret.attention`."""

from __future__ import annotations

import argparse
from pathlib import Path

from transfusionodom.fsutil import check_name, check_output, dataset_parts
from transfusionodom.interpret.cross_attention import QUERY_RULES


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", required=True, type=Path, help="a tfodom train checkpoint (best.ckpt / last.ckpt)")
    p.add_argument("--data", required=True, type=Path, help="dataset root (KITTI layout)")
    p.add_argument("--seq", required=True, help="sequence, e.g. 09")
    p.add_argument("--out", required=True, type=Path, help="output folder")
    p.add_argument("--cache", type=Path, default=None, help="pre-processed cache (default: the config's)")
    p.add_argument("--frames", default=None, help="pairs a:b to analyse (default: the whole sequence)")
    p.add_argument("--heads", type=int, nargs="+", default=None, help="heads (1-based) to draw (default: all)")
    p.add_argument("--show-frame", type=int, default=None, help="pair drawn in the matrices/overlays (default: first)")
    p.add_argument("--query", nargs="+", default=None,
                   help=f"overlay queries: {', '.join(QUERY_RULES)}, lidar:IDX, imu:IDX (default: the four rules)")
    p.add_argument("--overlay-stages", type=int, nargs="+", default=None, help="Transformers for overlays (default: 1 and 4)")
    p.add_argument("--overlay-head", type=int, default=None, help="head (1-based) of the overlays (default: the last)")
    p.add_argument("--turn-threshold", type=float, default=5.0, help="|GT yaw rate| (deg/s) that counts as turning")
    p.add_argument("--pdf", action="store_true", help="also write PDF figures")


def run(args: argparse.Namespace) -> int:
    from transfusionodom.interpret import attention   # torch and the model: not for `--help`

    check_name(args.seq, "--seq")
    check_output(args.out, inputs=[args.data], protected=dataset_parts(args.data))

    model, cfg, norm = attention.load_model(args.checkpoint)
    pairs = attention.sequence_pairs(cfg, norm, args.data, args.seq, args.frames, args.cache)
    res = attention.analyse(model, pairs, show_frame=args.show_frame)
    summary = attention.write_outputs(res, args.out, args.heads, args.query, args.overlay_stages, args.overlay_head,
                            args.turn_threshold, args.pdf, title=f"Sequence {args.seq}: ")
    print(f"attention: {summary['pairs']} pairs of sequence {args.seq}; wrote {len(summary['files'])} files to {args.out}")
    print((args.out / "cross_attention.md").read_text())
    return 0
