# The demo's fused model (`tfodom demo`): the small scale, trained a few hundred steps on a CPU.
# `tfodom train --config configs/demo/fused.yaml data.root=DIR ...` trains it on its own; the runs
# behind each setting are in docs/notes/ (2026-12-15-small-model-training.md, 2026-12-17-demo-runs-15-36.md).
base: ../small.yaml
trainer:
  log_every_n_steps: 2            # a short run: a loss point every 2 steps
optim:
  lr: 0.001                       # a short run needs a larger rate than the configs' 1e-4
  warmup_steps: 20
loss:
  nll_beta: 1.0                   # beta-NLL: sharp turns are fitted rather than given a large sigma
calibration:
  fit_on: train+val               # enough pairs for the quantile of every bin
  train_worlds: 4                 # ... from 4 of the training worlds (1200 pairs + validation: ~200 a bin), not all 16
  bin_quantile: 0.9545            # a bin's sigma from its 2-sigma quantile: a few failed pairs do not widen it
  checkpoints: [last]             # only the checkpoint the demo predicts with
model:
  lidar_prior: point_to_plane     # the pose head adds and reads a point-to-plane ICP estimate of each pair
  imu_prior: gyro                 # ... and the rotation integrated from the gyroscope
