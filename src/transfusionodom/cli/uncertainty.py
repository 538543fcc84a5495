"""``tfodom uncertainty --pred PRED_DIR --gt GT_DIR --seq NN --out DIR``: per-axis error against the
predicted sigma, calibration and drift figures
(:func:`transfusionodom.interpret.uncertainty.evaluate_sequence`)."""

from __future__ import annotations

import argparse
from pathlib import Path

from transfusionodom.fsutil import check_name, check_output
from transfusionodom.interpret.uncertainty import evaluate_sequence


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--pred", required=True, type=Path, help="prediction folder with NN.txt and NN_sigma.txt")
    p.add_argument("--gt", required=True, type=Path, help="ground-truth pose folder (KITTI cam0 NN.txt), e.g. DATA/poses")
    p.add_argument("--seq", required=True, nargs="+", help="sequence name(s), e.g. 09")
    p.add_argument("--out", required=True, type=Path, help="output folder for figures and numbers")
    p.add_argument("--pdf", action="store_true", help="also write PDF figures")


def run(args: argparse.Namespace) -> int:
    args.seq = [check_name(s, "--seq") for s in args.seq]
    check_output(args.out, inputs=[args.gt, args.pred])
    for seq in args.seq:
        cal = evaluate_sequence(args.pred, args.gt, seq, args.out, args.pdf)
        for label, c in (("raw", cal["raw"]), ("calibrated" if cal["raw"] else "sigmas", cal)):
            if c is None:
                continue
            inside = c["inside"]["all"]
            print(f"{seq} {label}: {c['n']} pairs, inside 1/2/3 sigma = "
                  f"{100 * inside['1']:.1f} / {100 * inside['2']:.1f} / {100 * inside['3']:.1f} % "
                  f"(Gaussian 68.3 / 95.4 / 99.7), NLL {c['nll']['all']:.3f}")
        if cal["drift"]:
            print(f"{seq}: position error inside 1x / 2x the predicted drift envelope on "
                  f"{100 * cal['drift']['inside_1x']:.0f} / {100 * cal['drift']['inside_2x']:.0f} % of frames")
        print(f"{seq}: wrote {args.out}")
    return 0
