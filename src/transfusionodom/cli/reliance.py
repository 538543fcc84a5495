"""``tfodom reliance``: its options; the analysis is :func:`transfusionodom.interpret.reliance.reliance_report`."""

from __future__ import annotations

import argparse
from pathlib import Path

from transfusionodom.fsutil import check_name, check_output, dataset_parts


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", required=True, type=Path, help="a tfodom train checkpoint (best.ckpt / last.ckpt)")
    p.add_argument("--data", required=True, type=Path, help="dataset root (KITTI layout, with poses)")
    p.add_argument("--seqs", required=True, nargs="+", help="sequences, e.g. 09 10")
    p.add_argument("--out", required=True, type=Path, help="output folder for reliance.json / reliance.md")
    p.add_argument("--cache", type=Path, default=None, help="pre-processed cache (default: the config's)")
    p.add_argument("--every", type=int, default=1, help="every K-th pair of each sequence (default 1: all)")


def run(args: argparse.Namespace) -> int:
    from transfusionodom.interpret import reliance   # torch and the model: not for `--help`

    for s in args.seqs:
        check_name(s, "--seqs")
    check_output(args.out, inputs=[args.data], protected=dataset_parts(args.data))

    res = reliance.reliance_report(args.checkpoint, args.data, args.seqs, args.out, args.cache, every=args.every)
    print(reliance.markdown(res) + "\n".join(reliance.summary_lines(res)))
    return 0
