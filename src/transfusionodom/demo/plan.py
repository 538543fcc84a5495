"""What the demo runs and in how much time: the methods, the time plan.

- :data:`LEARNED` / :data:`GEOMETRIC` / :data:`LABELS`: the methods and their names in the report (the
  learned models' configs: :mod:`transfusionodom.experiments.recipe`, ``configs/demo/*.yaml``);
  :data:`PRIOR_ROWS` / :data:`REAL_PRIOR_ROWS`: the learned models predicted with their fitted priors alone.
- :class:`Plan` / :func:`plan_budget`: seconds (wall clock) for the fused model's training and the
  uni-modal caps; :func:`reserve_seconds`: what is kept for what follows training;
  :func:`slow_machine_shift`: more of it on a slower machine.
- :func:`lane_threads`: torch threads of the two training lanes.
- :func:`reliance_every`: how many test pairs the input-reliance table can afford.
- :data:`VALIDATIONS`, :data:`CHECKPOINT`: how the learned models are validated and which checkpoint predicts.

The constants below were measured on 2-core CPUs; the runs behind them are in
docs/notes/2026-12-17-demo-runs-15-36.md (and the earlier demo-run notes there).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from transfusionodom.experiments.recipe import LEARNED  # noqa: F401  (the learned methods, beside GEOMETRIC)

GEOMETRIC = ("kiss-icp", "imu", "zero", "constant-velocity")
LABELS = {"fused": "TransFusionOdom (fused)", "lidar_only": "LiDAR-only (learned)", "imu_only": "IMU-only (learned)",
          "kiss-icp": "KISS-ICP", "imu": "IMU strapdown", "zero": "zero motion", "constant-velocity": "constant velocity"}
SHORT_LABELS = {"fused": "fused", "lidar_only": "LiDAR-only", "imu_only": "IMU-only"}
PRIOR_ROWS = {"fused": "fused_priors", "lidar_only": "lidar_only_prior"}
"""The rows of the test worlds predicted with the decoders' correction switched off (``tfodom predict
--priors-only``): the reference the learned models are measured against."""
REAL_PRIOR_ROWS = {**PRIOR_ROWS, "imu_only": "imu_only_prior"}
"""The same on the real drive, for every learned model with a prior."""
LABELS.update({"fused_priors": "fused: priors alone", "lidar_only_prior": "LiDAR-only: ICP prior alone",
               "imu_only_prior": "IMU-only: gyro prior alone"})
LABELS.update({f"{n}_shipped": f"{SHORT_LABELS[n]}: shipped weights" for n in LEARNED})
"""The rows of the shipped weights (``demo.weights``), ``<model>_shipped``."""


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
    ~0.7 of a fused step and IMU-only ~0.3, with time caps as a safety net.

    - ``lanes=1`` (one after another): the fused model gets 48 % of what is left, the caps are
      36 % and 16 %.
    - ``lanes=2`` (the uni-modal models in a second process beside the fused one, one thread each:
      on a 2-core CPU one thread trains ``small`` about as fast as two): the fused model gets 92 % of
      the time left, the caps are 70 % and 30 %, and IMU-only, the last, gets what is left of the
      lane's time, so the second lane also ends inside the budget.
    """
    left = max(total_s - elapsed_s - reserve_s, 0.1 * total_s)
    if lanes == 2:
        return Plan(total_s, reserve_s, 0.92 * left, {"lidar_only": 0.70 * left, "imu_only": 0.30 * left}, 2)
    return Plan(total_s, reserve_s, 0.48 * left, {"lidar_only": 0.36 * left, "imu_only": 0.16 * left}, 1)


REFERENCE_STEP_S = 0.73
"""The fused step (s) of the machine :func:`reserve_seconds` was measured on."""


def slow_machine_shift(plan: Plan, step_s: float) -> float:
    """Seconds to move from training into the reserve when the probed fused step ``step_s`` is slower
    than :data:`REFERENCE_STEP_S`: what follows training (the ICP in every prediction, KISS-ICP) slows
    down with the machine too. ``reserve * (step_s / reference - 1)``, at most 60 % of the fused time; 0
    on a machine as fast or faster."""
    return min(plan.reserve_s * max(0.0, step_s / REFERENCE_STEP_S - 1.0), 0.6 * plan.fused_s)


RELIANCE_MAX_EVERY = 4
REPORT_S = 5.0
"""Seconds kept after the input reliance for the demo's report (HTML, Markdown)."""


def reliance_every(pass_s: float, left_s: float, passes: int = 2) -> int:
    """The input-reliance table's ``every`` (one pair in k) that fits ``passes`` passes of the fused model
    over the test worlds, each as long as its prediction took (``pass_s``), into the ``left_s`` seconds
    the demo has left for it: 1 (every pair) when they fit, at most :data:`RELIANCE_MAX_EVERY` (a
    quarter of the pairs still pools both worlds' turns; a demo that has less time left ends late rather
    than drop the table)."""
    if left_s <= 0:
        return RELIANCE_MAX_EVERY
    return int(min(RELIANCE_MAX_EVERY, max(1, math.ceil(passes * pass_s / left_s))))


def lane_threads(total: int) -> tuple[int, int]:
    """torch threads of the two lanes (fused, uni-modal) out of ``total``."""
    first = max(1, total // 2)
    return first, max(1, total - first)


REAL_BASE_S, REAL_FRAME_S = 20.0, 0.8
"""The real drive's section (:mod:`.real`): import, pre-processing and the models' loading (base), and per
frame the HDL-64 scan's projection, three predictions with their ICP (the priors alone from the same
passes), KISS-ICP and the evaluation."""


SHIPPED_FRAME_S = 0.008
"""Seconds a test frame (and a real scan) for each shipped model the demo predicts (``demo.weights``;
measured: 0.007 s a frame for the fused model's prediction, its ICP included, on a 2-core AMD EPYC)."""


def reserve_seconds(test_frames: int, attention_pairs: int, total_s: float, real_frames: int = 0,
                    shipped: int = 0) -> float:
    """Time kept for what follows training: 30 s + 0.10 s per test frame (the predictions with their ICP,
    KISS-ICP, the input reliance, the evaluation; the priors-alone rows come from the models' own prediction
    passes) + 0.25 s per attention pair, at most 40 % of the whole budget; about 40 % more than measured, for a
    loaded machine. With ``real_frames`` (the real drive's scans) also :data:`REAL_BASE_S` +
    :data:`REAL_FRAME_S` a scan, outside the 40 % cap (a fixed cost of a few seconds a scan); with ``shipped``
    models to predict too, :data:`SHIPPED_FRAME_S` a frame each, outside the cap."""
    real = REAL_BASE_S + REAL_FRAME_S * real_frames if real_frames else 0.0
    extra = SHIPPED_FRAME_S * (test_frames + real_frames) * int(shipped)
    return min(0.4 * total_s, 30.0 + 0.10 * test_frames + 0.25 * attention_pairs) + real + extra


VALIDATIONS = 4
"""Validation epochs of each demo training (``tfodom train``'s step budgets: 8). The demo predicts with
the last checkpoint, so they only draw the validation curves, and each costs a pass over the
validation world that training could use."""


CHECKPOINT = "last"
"""The demo predicts with each model's last checkpoint (the end of its cosine schedule), not the
lowest validation t_rel: the single validation world is short and has no sharp corner, so its
t_rel is a noisy choice."""
