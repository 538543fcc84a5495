"""What the demo runs and in how much time: the methods, the time plan, the default worlds.

- :data:`LEARNED` / :data:`GEOMETRIC` / :data:`LABELS`: the methods and their names in the report.
- :class:`Plan` / :func:`plan_budget`: seconds (wall clock) for the fused model's training and the
  uni-modal caps; :func:`reserve_seconds`: what is kept for what follows training.
- :func:`lane_threads`: torch threads of the two training lanes.
- :func:`default_spec`: the demo's simulated worlds (16 training, 1 validation, 2 long test worlds).
- :data:`DEMO_OVERRIDES`, :data:`CHECKPOINT`: the fixed recipe of the learned models.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from transfusionodom.experiments.simulate import SimSpec

LEARNED = ("fused", "lidar_only", "imu_only")
GEOMETRIC = ("kiss-icp", "imu", "zero", "constant-velocity")
UNIMODAL_YAML = {"lidar_only": "lidar_only.yaml", "imu_only": "imu_only.yaml"}
LABELS = {"fused": "TransFusionOdom (fused)", "lidar_only": "LiDAR-only (learned)", "imu_only": "IMU-only (learned)",
          "kiss-icp": "KISS-ICP", "imu": "IMU strapdown", "zero": "zero motion", "constant-velocity": "constant velocity"}


@dataclass
class Plan:
    """Seconds given to the fused model's training and the cap of each uni-modal run.

    ``lanes`` = 2: the fused model trains in this process while a second process trains the
    uni-modal models one after the other (each lane with half the cores); 1: all in turn.
    """

    total_s: float
    reserve_s: float
    fused_s: float
    unimodal_cap_s: dict
    lanes: int = 1

    def describe(self) -> str:
        caps = ", ".join(f"{k} <= {v:.0f} s" for k, v in self.unimodal_cap_s.items())
        how = ("in a second process at the same time" if self.lanes == 2 else "after it")
        return (f"budget {self.total_s:.0f} s; fused model trains {self.fused_s:.0f} s, uni-modal runs the same "
                f"number of steps {how} ({caps}); {self.reserve_s:.0f} s kept for prediction, baselines, "
                "evaluation, figures and the report")


def plan_budget(total_s: float, elapsed_s: float, reserve_s: float, lanes: int = 1) -> Plan:
    """Split the training time left after data preparation and the reserve.

    The fused model's seconds are converted to a step count by a 4-step probe (so the cosine
    schedule spans the run); the uni-modal models train that number of steps, LiDAR-only costing
    ~0.7 of a fused step and IMU-only ~0.33, with time caps as a safety net.

    - ``lanes=1`` (one after another): the fused model gets 48 % of what is left, the caps are
      36 % and 16 %.
    - ``lanes=2`` (the uni-modal models in a second process beside the fused one): the fused model
      gets 92 % of the time left (the uni-modal chain costs ~1.01 fused steps a step, and two data
      builds, validations and calibrations more), the caps are 70 % and 30 % (LiDAR-only: 0.71-0.74
      of a fused step, IMU-only 0.23-0.27, demo runs 15-18), and IMU-only, the last, gets what is
      left of the lane's time, so the second lane also ends inside the budget. On this 2-core machine one
      thread trains ``small`` as fast as two (0.426 vs 0.558 s a 32-pair step, ``tfodom bench
      --threads 1`` / ``2``) and two 1-thread runs side by side keep that speed (0.43 s a step
      each), so two lanes give the fused model 1.9x the steps of one.
    """
    left = max(total_s - elapsed_s - reserve_s, 0.1 * total_s)
    if lanes == 2:
        return Plan(total_s, reserve_s, 0.92 * left, {"lidar_only": 0.70 * left, "imu_only": 0.30 * left}, 2)
    return Plan(total_s, reserve_s, 0.48 * left, {"lidar_only": 0.36 * left, "imu_only": 0.16 * left}, 1)


REFERENCE_STEP_S = 0.73
"""The fused step (s) of the machine :func:`reserve_seconds` was measured on (AMD EPYC, demo runs 12-14:
0.726-0.749 s)."""


def slow_machine_shift(plan: Plan, step_s: float) -> float:
    """Seconds to move from training into the reserve when the probed fused step ``step_s`` is slower
    than :data:`REFERENCE_STEP_S`: what follows training (the ICP in every prediction, KISS-ICP) slows
    down with the machine too. ``reserve * (step_s / reference - 1)``, at most 60 % of the fused time; 0
    on a machine as fast or faster. (Demo runs 15-17 on a slower day: probes 1.12-1.26 s, and after
    training 307 s of work for 274 s kept in run 15.)"""
    return min(plan.reserve_s * max(0.0, step_s / REFERENCE_STEP_S - 1.0), 0.6 * plan.fused_s)


RELIANCE_MAX_EVERY = 4
REPORT_S = 5.0
"""Seconds kept after the input reliance for the demo's report (HTML, Markdown: ~1 s measured)."""


def reliance_every(pass_s: float, left_s: float, passes: int = 2) -> int:
    """The input-reliance table's ``every`` (one pair in k) that fits ``passes`` passes of the fused model
    over the test worlds, each as long as its prediction took (``pass_s``), into the ``left_s`` seconds
    the demo has left for it: 1 (every pair) when they fit, at most :data:`RELIANCE_MAX_EVERY` (a
    table over 650 of the 2,600 pairs still pools both worlds' turns; a demo that has less time left
    ends late rather than drop the table)."""
    if left_s <= 0:
        return RELIANCE_MAX_EVERY
    return int(min(RELIANCE_MAX_EVERY, max(1, math.ceil(passes * pass_s / left_s))))


def lane_threads(total: int) -> tuple[int, int]:
    """torch threads of the two lanes (fused, uni-modal) out of ``total``."""
    first = max(1, total // 2)
    return first, max(1, total - first)


def reserve_seconds(test_frames: int, attention_pairs: int, total_s: float) -> float:
    """Time kept for what follows training. Measured on this 2-core machine: KISS-ICP 20-22 ms per
    test frame (1100-frame worlds), the three predictions 15 ms, the input-reliance table (3 float32
    passes of the fused model) 12 ms, evaluation 2-3 ms: ~0.05 s per test frame; attention figures
    0.17 s per pair; uncertainty figures and the report ~10 s. Kept, with ~40 % margin for a loaded
    machine: 30 s + 0.10 s per test frame + 0.25 s per attention pair, at most 40 % of the whole
    budget. (0.15 s per frame kept 160 s for 75 s of work in demo run 6 and left 168 s unused; with
    the LiDAR prior, whose ICP runs in every prediction and reliance pass, 0.07 s kept 222 s for 255 s
    of work in demo run 12: predictions 64 s, baselines 106 s, input reliance 52 s. On a slower day's
    machine, demo run 15, 0.09 s kept 274 s for 307 s: predictions 74 s, baselines 128 s, input
    reliance 75 s; the reliance now reads the fused predictions for its as-recorded row, and 0.10 s is
    kept. Running KISS-ICP in a second process beside the predictions was tried in run 16: on one
    thread under load it took 113 ms a frame against 43 alone, and the demo ran longer.)"""
    return min(0.4 * total_s, 30.0 + 0.10 * test_frames + 0.25 * attention_pairs)



# The demo trains a few hundred steps, not 250 epochs: log every 2 steps (the configs: 10) and a
# short-run learning rate. lr 1e-3 (warm-up 20 steps) was chosen over the configs' 1e-4 on the
# *validation* world (72 steps of `small` each, same seed): f2f_t 0.097 vs 0.130, f2g_t 2.44 vs
# 3.22, f2g_r 0.013 vs 0.025, val r_rel 272 vs 317 deg/100 m, val t_rel 80 vs 79 %.
# loss.nll_beta=1 (beta-NLL, see loss.beta_weight) instead of eq. 19-21 as written: chosen on
# four separately simulated development worlds (`tfodom simulate --seed 4242`, not the demo's
# test worlds) after 602 steps on the demo's 16 training worlds: pooled t_rel 23.4 % / r_rel
# 5.7 deg/100 m (beta 1), 26.3 / 7.5 (beta 0.5), 33.5 / 17.6 (beta 0: the model gave the sharp
# turns a large sigma instead of fitting them). An EMA of the weights (optim.ema_decay 0.99)
# did not help there (36-40 %).
DEMO_OVERRIDES = ("trainer.log_every_n_steps=2", "optim.lr=1e-3", "optim.warmup_steps=20", "loss.nll_beta=1.0",
                  "calibration.fit_on=train+val", "calibration.bin_quantile=0.9545", "calibration.checkpoints=[last]")
# The calibration: fitted on the 16 training worlds and the validation world (5,200 pairs) rather than
# the validation world alone, each bin's sigma from its 95.45 % quantile of |error| (half of it), and
# only the checkpoint the demo predicts with (last, :data:`CHECKPOINT`). On the development worlds of seed 5151
# (a 300-step fused model, calibration world one of 16-20; docs/interpretability.md "Fitted on the
# training worlds too"): every band of every axis held on a pair of unseen 500-frame worlds in 22 of 30
# cases (16 of 30 with the validation world and the RMS), and on two 1300-frame worlds of another seed
# (6363, as the demo's test split) in 4 of 5 (1 of 5); x's 1 sigma went from 59-64 % to 64-67 % there.
# The model fits its training worlds little better than new ones at this length (x RMS error 2.8-4.5 mm
# a pair on the training worlds, 3.2-3.6 on the dev worlds); a long training need not.
LIDAR_OVERRIDES = ("model.lidar_prior=point_to_plane",)
"""For the models with a LiDAR (fused, LiDAR-only): the pose head adds and reads a projective
point-to-plane ICP estimate of each pair (``model/lidar_prior.py``; not in the paper, and off in
``paper.yaml``). docs/training.md "The LiDAR prior" has the measured learning curves with and
without it. (The demo calibrates on the training worlds too, :data:`DEMO_OVERRIDES`: 4,800 more pairs
predicted once, for the last checkpoint only; the 4-step probe does not calibrate.)"""


IMU_OVERRIDES = ("model.imu_prior=gyro",)
"""For the models with an IMU (fused, IMU-only): the pose head also adds and reads the pair's rotation
integrated from the gyroscope, read off the IMU input (``model/imu_prior.py``; not in the paper, and
off in ``paper.yaml``). docs/training.md "The gyro prior" has the measured effect."""


def recipe(name: str) -> tuple[str, ...]:
    """The demo's overrides of learned model ``name`` (:data:`DEMO_OVERRIDES`, plus
    :data:`LIDAR_OVERRIDES` for the models that read the LiDAR and :data:`IMU_OVERRIDES` for those
    that read the IMU)."""
    return (DEMO_OVERRIDES + (LIDAR_OVERRIDES if name in ("fused", "lidar_only") else ())
            + (IMU_OVERRIDES if name in ("fused", "imu_only") else ()))


VALIDATIONS = 4
"""Validation epochs of each demo training (``tfodom train``'s step budgets: 8). The demo predicts with
the last checkpoint, so they only draw the validation curves; each costs a forward pass over the
validation world (~9 s for the fused model on one thread of a slow AMD EPYC, 1.09 s a step), and
4 fewer gave the fused model ~30 more steps."""


CHECKPOINT = "last"
"""The demo predicts with each model's last checkpoint (the end of its cosine schedule), not the
lowest validation t_rel: the single validation world is short and has no sharp corner, and its
t_rel jumps between validations (18.6-45.9 % in one run). Measured on four development worlds
(``tfodom simulate --seed 4242``, not the demo's test worlds), the fused model of a 616-step demo
run: last 20.9 % t_rel / 6.1 deg/100 m, best-on-validation (step 320) 23.4 / 10.3."""



# The test worlds are as long as a short KITTI sequence (06, 07: 1101 frames) and longer than
# 800 m: the devkit's t_rel averages segments of 100, 200, ..., 800 m, and a world shorter than
# 800 m has none of the longer ones (400 frames, 250-350 m, gave only 100-300 m segments). At 1300
# frames the town worlds drive 790-1310 m (seeds 1, 7, 1007, 4242; 7 worlds each). Validation
# stays at 400 frames: it is predicted every epoch to watch the training.
TEST_FRAMES = 1300
VAL_FRAMES = 400


def default_spec() -> SimSpec:
    """The demo's worlds: 16 training worlds of 300 frames, one validation world, two unseen test worlds."""
    return SimSpec(n_train=16, n_val=1, n_test=2, frames_train=300, frames_test=TEST_FRAMES,
                   frames_val=VAL_FRAMES, seed=7, columns=512)

