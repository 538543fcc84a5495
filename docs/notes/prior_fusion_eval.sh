#!/bin/sh
# docs/notes/2026-12-22-prior-fusion.md: the demo fused model's priors alone with model.prior_fusion=gain
# against inverse_variance, and the LiDAR-only model's ICP alone, on dev worlds of seed 5151 (never the
# demo's test worlds): once with the simulator's defaults (100 Hz IMU), once with --realism kitti-sync
# (sweep distortion, degenerate stretches, KITTI beams and losses, a 10 Hz OXTS-like IMU with latency
# and an extrinsic rotation). The gains / variances are fitted on 00-01 (one training step: the priors
# alone do not depend on it), scored on 02-03.
# Usage: sh docs/notes/prior_fusion_eval.sh WORK_DIR   (2-core CPU: ~20 min in all)
set -e
W=${1:-/tmp/pf}
T=.venv/bin/tfodom
sim() { n=$1; shift; [ -f $W/$n/dataset.json ] || $T simulate --out $W/$n --seqs 00 01 02 03 --frames 300 --seed 5151 --workers 2 "$@"; }
sim plain
sim sync --realism kitti-sync
for d in plain sync; do
  for case in fused:gain fused:inverse_variance lidar_only:gain; do
    cfg=${case%%:*}; fusion=${case##*:}; run=$W/run_${d}_${cfg}_${fusion}
    [ -f $run/checkpoints/last.ckpt ] || $T train --config configs/demo/$cfg.yaml --out $run data.root=$W/$d \
        "data.train_seqs=[00,01]" "data.val_seqs=[02]" model.prior_fusion=$fusion trainer.max_steps=1 \
        > $run.log 2>&1
    $T predict --checkpoint $run/checkpoints/last.ckpt --data $W/$d --seqs 02 03 --priors-only \
        --out $W/pred_${d}_${cfg}_${fusion} --force > /dev/null 2>&1
  done
  $T baseline kiss-icp --data $W/$d --out $W/kiss_$d --seqs 02 03 --threads 1 > /dev/null 2>&1 || true
  $T evaluate --gt $W/$d/poses --seqs 02 03 --no-plots --lengths 50 100 150 --out $W/eval_$d \
      --pred "gain=$W/pred_${d}_fused_gain" --pred "inverse_variance=$W/pred_${d}_fused_inverse_variance" \
      --pred "icp_alone=$W/pred_${d}_lidar_only_gain" --pred "kiss_icp=$W/kiss_$d"
done
