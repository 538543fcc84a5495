"""The end-to-end demo: ``tfodom demo [--out runs/demo] [--minutes 15] [--fresh]``.

On a machine with nothing but the package: simulate a small multi-sequence dataset (training and
validation worlds from one seed, two long unseen test worlds from another: 1300 frames, so that
every segment length of the KITTI devkit, 100 to 800 m, is in them), pre-process it into
the cache, train the fused model (``small``) and the learned uni-modal baselines (LiDAR-only,
IMU-only, the same small scale, the same number of optimiser steps as the fused model), predict
the test worlds, run the geometric and trivial baselines (KISS-ICP, IMU strapdown, zero motion,
constant velocity), evaluate everything with the project's evaluator and write
``OUT/report.md`` + ``OUT/report.html`` (images inline) with the metrics table, the
trajectories, the training curves, the uncertainty and attention figures, and plain statements
of where the fused model does not beat a baseline.

Time: the whole demo (simulation included) is planned to finish inside ``--minutes``; each stage
is timed and the plan is printed. A second run reuses the simulated data (``OUT/data/spec.json``
equal) and the cache (manifest fresh) unless ``--fresh``; training always runs again.

Nothing is chosen on the test worlds: the configs are fixed before the run and each model predicts with
its last checkpoint (:data:`.plan.CHECKPOINT`). With two or more threads the uni-modal models train in a
second process beside the fused model (:func:`.lanes.train_two_lanes`).

``tfodom demo --report-only RUN_DIR`` rewrites ``RUN_DIR/report.md`` / ``report.html`` from the
run's ``demo.json`` and ``eval/metrics.json`` alone, without running anything again.

The learned models' configs are ``configs/demo/*.yaml`` (:mod:`transfusionodom.experiments.recipe`,
with the default worlds). Modules: :mod:`.plan` (what runs: methods, the time plan), :mod:`.lanes`
(training the learned models, in one or two processes), :mod:`.pipeline` (the run, writing
``demo.json``), :mod:`.report` (the report, a function of the results JSON), :mod:`.findings` (its
computed tables and statements) and :mod:`.real` (the real KITTI drive's section, ``--real``); the command's
options live in :mod:`transfusionodom.cli.demo`.

Every learned model with a prior is also predicted with its fitted priors alone (``tfodom predict
--priors-only``: rows "fused: priors alone" and "LiDAR-only: ICP prior alone"), the reference the report's
acceptance lines measure the learned part against.
"""
