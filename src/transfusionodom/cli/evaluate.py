"""``tfodom evaluate``: its options; the evaluation is :func:`transfusionodom.evaluation.evaluate.evaluate_dirs`."""

from __future__ import annotations

import argparse
from pathlib import Path

from transfusionodom.errors import UserError
from transfusionodom.evaluation.evaluate import evaluate_dirs, fmt_value
from transfusionodom.evaluation.metrics import KITTI_LENGTHS, KITTI_STEP


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--gt", required=True, type=Path, metavar="GT_DIR",
                        help="folder of ground-truth poses NN.txt (KITTI format, cam0)")
    parser.add_argument("--pred", required=True, action="append", metavar="NAME=DIR",
                        help="a method's folder of predicted poses NN.txt; repeat for several methods "
                             "(a bare DIR is named after its folder)")
    parser.add_argument("--seqs", nargs="+", metavar="SEQ",
                        help="sequences to evaluate (default: every NN.txt in the prediction folders)")
    parser.add_argument("--out", required=True, type=Path, metavar="OUT_DIR",
                        help="output folder for metrics.json, metrics.md and plots/ (replaced if it "
                             "holds an earlier evaluation)")
    parser.add_argument("--lengths", nargs="+", type=float, default=list(KITTI_LENGTHS), metavar="M",
                        help="segment lengths in metres (default: KITTI's 100 200 ... 800)")
    parser.add_argument("--step", type=int, default=KITTI_STEP,
                        help="frames between segment starts (default: 10, like the devkit)")
    parser.add_argument("--no-plots", action="store_true", help="write metrics only")


def run(args: argparse.Namespace) -> int:
    if any(v <= 0 for v in args.lengths):
        raise UserError("--lengths must be positive")
    if args.step < 1:
        raise UserError("--step must be at least 1")
    res = evaluate_dirs(args.gt, args.pred, seqs=args.seqs, out_dir=args.out,
                        lengths=tuple(args.lengths), step=args.step, plots=not args.no_plots)
    for name, m in res["methods"].items():
        a = m["all"]
        print(f"{name}: t_rel {fmt_value(a['t_rel'], '{:.3f}')} %  "
              f"r_rel {fmt_value(a['r_rel'], '{:.3f}')} deg/100m  "
              f"({a['segments']} segments over {', '.join(res['sequences'])}"
              + (f"; {a['skipped_segments']} skipped: ends not predicted" if a["skipped_segments"] else "")
              + ")")
        ate = "  ".join(f"{s} {fmt_value(e['ate_rmse'], '{:.3f}')} m "
                        f"({fmt_value(e['ate_rmse_aligned'], '{:.3f}')} aligned)" for s, e in m["sequences"].items())
        print(f"{name}: ATE RMSE {ate};  RPE per frame {fmt_value(a['rpe_trans_rmse'], '{:.4f}')} m, "
              f"{fmt_value(a['rpe_rot_rmse_deg'], '{:.4f}')} deg RMSE ({a['rpe_pairs']} pairs)")
    if all(m["all"]["segments"] == 0 for m in res["methods"].values()):
        longest = max(res["path_length_m"].values())
        print(f"no {min(args.lengths):g} m segment exists (the longest ground-truth path is {longest:.1f} m): "
              f"t_rel and r_rel are undefined, ATE and RPE above are the measures (--lengths sets shorter segments)")
    print(f"wrote {args.out}/metrics.json, metrics.md" + ("" if args.no_plots else ", plots/"))
    return 0
