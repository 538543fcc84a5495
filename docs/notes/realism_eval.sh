#!/bin/sh
# docs/notes/2026-12-22-simulator-realism.md: each realism effect against the same worlds without it.
# Usage: sh docs/notes/realism_eval.sh WORK_DIR   (2-core CPU: ~25 min in all)
set -e
W=${1:-/tmp/rl}
T=.venv/bin/tfodom
sim() { n=$1; shift; [ -f $W/$n/dataset.json ] || $T simulate --out $W/$n --seqs 00 01 02 --frames 200 --seed 5151 --columns 512 --workers 1 "$@"; }
sim off
sim sweep --sweep
sim degenerate --degenerate
sim beams --beams kitti --losses
for n in off sweep degenerate beams; do
  .venv/bin/python docs/notes/icp_alone.py $W/$n $W/${n}_icp
  $T baseline kiss-icp --data $W/$n --out $W/${n}_kiss --threads 1
  $T evaluate --gt $W/$n/poses --pred icp=$W/${n}_icp --pred kiss=$W/${n}_kiss --out $W/${n}_eval --lengths 50 100 --no-plots
done
.venv/bin/python docs/notes/imu_rate_effect.py
