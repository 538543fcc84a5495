"""What every experiment (and the demo) does with one case: build its config, train under a budget, predict.

- :func:`case_config`: a base config (``small``) plus the *differences* a case YAML makes to the
  paper config (``configs/ablation/case2.yaml`` without its ``base:``) plus overrides, so a case
  defined against the paper's scale runs at any scale.
- :func:`time_to_steps`: a time budget as a step budget (a probe of the step time, s).
- :func:`train_case`, :func:`predict_case`: training (with the sigma calibration of ``tfodom train``)
  and prediction into KITTI files.
- :func:`run_case`: all of it; returns a record (dict) and never raises: a case that fails is
  recorded with ``status: "failed"`` and its error, so the other cases go on.
"""

from __future__ import annotations

import json
import math
import shutil
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import torch
import yaml

from transfusionodom.config import load_config, resolve_config_path, to_dict
from transfusionodom.data.loaders import build_data
from transfusionodom.evaluation.report import read_scalars
from transfusionodom.experiments.run_context import Budget
from transfusionodom.experiments.scoring import load_gt, load_pred, per_frame_rotation_error_deg, summarize
from transfusionodom.experiments.splits import Split, usable_split
from transfusionodom.inference import predict
from transfusionodom.inference.calibrate import calibrate_after_fit, turn_pairs_of
from transfusionodom.inference.imu_rate import use_imu_regime
from transfusionodom.preprocess.cache import ensure_cache
from transfusionodom.training.trainer import StepTimer, fit
from transfusionodom.uncertainty.calibration import bias_axes_of

# --------------------------------------------------------------------------- configs


def flatten(node: dict, prefix: str = "") -> list[tuple[str, object]]:
    """``[(dotted key, value), ...]`` of the leaves of a nested dict (a config section tree)."""
    out = []
    for k, v in node.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out += flatten(v, key + ".")
        else:
            out.append((key, v))
    return out


def yaml_overrides(path: str | Path, within: str | Path | None = None) -> list[str]:
    """The keys a config YAML sets itself (its ``base:`` left out) as ``key=value`` overrides.

    ``within``: a folder; the YAMLs of the ``base:`` chain inside it count as the YAML's own (their keys
    first), up to the first base outside it (``configs/demo/lidar_only.yaml`` -> ``fused.yaml`` -> ``small``).
    """
    p = resolve_config_path(path)
    layers = []
    while True:
        node = yaml.safe_load(p.read_text()) or {}
        base = node.pop("base", None)
        layers.insert(0, node)
        nxt = p.parent / base if base else None
        if nxt is None or within is None or not nxt.is_file() or nxt.resolve().parent != Path(within).resolve():
            break
        p = nxt
    return [f"{k}={json.dumps(v)}" for node in layers for k, v in flatten(node)]


def resolve_base(name: str) -> str:
    """``small`` -> ``small.yaml``; paths as given."""
    return name if name.endswith((".yaml", ".yml")) else f"{name}.yaml"


def case_config(base: str, case_yaml: str | Path | None, split: Split, data: Path, overrides: Sequence[str] = (),
                seed: int | None = None):
    """``base`` config + the case YAML's own keys + data/split + ``overrides`` -> (Config, overrides used)."""
    ovs = list(yaml_overrides(case_yaml)) if case_yaml else []
    ovs += [f"data.root={json.dumps(str(Path(data).resolve()))}", "data.source=kitti",
            f"data.train_seqs={json.dumps(split.train)}", f"data.val_seqs={json.dumps(split.val)}"]
    if seed is not None:
        ovs.append(f"seed={int(seed)}")
    ovs += list(overrides)
    return load_config(resolve_base(base), ovs), ovs


def cpu_overrides() -> list[str]:
    """Trainer settings for a machine without a GPU (none when one is there); the precision is left
    to the base config (``small.yaml``: fp32, ``paper.yaml``: ``auto``)."""
    try:
        if torch.cuda.is_available():
            return []
    except Exception:
        pass
    return ["trainer.accelerator=cpu", "trainer.devices=1"]


# --------------------------------------------------------------------------- training


@dataclass
class TrainResult:
    run_dir: Path
    checkpoint: Path
    steps: int
    epochs: int
    seconds: float
    step_seconds: float                 # median wall time of an optimiser step
    stopped_by: str
    budget: str = ""                    # the step budget actually run (time budgets are converted)


VALIDATIONS = 8
"""Validation epochs of a step budget (:func:`train_case`), evenly spread."""
SETUP_S = 10.0
"""Lightning's set-up, the head's start at the prior and the final checkpoint (s)."""


ICP_PASS_STEPS = 0.2
"""The ICP alone on one pair, in training steps of one pair (docs/notes/2026-12-17-uncertainty-calibration.md)."""


def validation_cost_s(data, step_s: float, pairs_per_step: int, validations: int, calibrated: int = 2,
                      icp: bool = False, turn_pairs: int = 0, with_training: bool = False) -> float:
    """Seconds ``validations`` validation epochs of ``data`` (its validation windows and pairs) and the
    calibration of ``calibrated`` checkpoints on the validation pairs take, at a forward pass of a
    third of a training step per pair. ``icp``: a model with both priors, whose calibration also runs
    the ICP over every training and validation pair once (:data:`ICP_PASS_STEPS` of a step a pair).
    ``turn_pairs``: the training pairs each calibration also predicts for its turn term
    (:func:`transfusionodom.inference.calibrate.turn_pairs_of`); ``with_training``: the calibration is
    also fitted on every training pair (``calibration.fit_on=train+val``)."""
    val = getattr(data, "val", None)
    pairs = getattr(data, "val_pairs", None)
    n_win = len(val) * int(getattr(val, "window", 0) or 0) if val is not None else 0
    n_pairs = len(pairs) if pairs is not None else 0
    train = getattr(data, "train_pairs", None)
    # with the training pairs the turn term's are among them (calibration.rows_within), else predicted apart
    n_cal = n_pairs + (len(train) if with_training and train is not None else int(turn_pairs))
    forwards = validations * (n_win + n_pairs) + (calibrated * n_cal if validations else 0)
    # the ICP's rotation offsets (transfusionodom.inference.calibrate.icp_offsets); with the training
    # pairs in the calibration its own pass measures them: no separate ICP pass
    icp_pairs = ((len(train) if train is not None else 0) + n_pairs) \
        if calibrated and validations and icp and not with_training else 0
    return (forwards / 3.0 + ICP_PASS_STEPS * icp_pairs) * step_s / max(1, pairs_per_step)


def time_to_steps(cfg, run_dir: Path, seconds: float, probe_steps: int = 4,
                  data=None, norm_stats: Optional[dict] = None, validations: int = VALIDATIONS,
                  calibrated: Optional[int] = None) -> tuple[Budget, float]:
    """A time budget as a step budget: time ``probe_steps`` steps, then fit the rest of ``seconds``.

    The cosine schedule of the training module needs the run's step count; a bare Lightning ``max_time``
    leaves it none (the rate would fall to 0 after the first step). The probe trains into
    ``run_dir/probe`` (removed afterwards) and is paid from the budget; so are :data:`SETUP_S` and
    the ``validations`` epochs with the calibration of ``calibrated`` checkpoints after them
    (:func:`validation_cost_s`). Returns the step budget (capped at the remaining seconds) and the
    measured seconds per step. ``data`` / ``norm_stats``: the data module to probe with (built from
    ``cfg`` when not given).
    """
    t0 = time.perf_counter()
    timer = StepTimer()
    if data is None:
        data, norm_stats = build_case_data(cfg)
    probe = Path(run_dir) / "probe"
    module, _ = fit(cfg, probe, data, norm_stats, callbacks=[timer], logger=False, max_steps=probe_steps,
                    max_epochs=-1, max_time=None, enable_progress_bar=False)   # no after_fit: checkpoints thrown away
    shutil.rmtree(probe, ignore_errors=True)
    step_s = float(np.median(timer.times[1:] or timer.times)) if timer.times else 1.0
    left = float(seconds) - (time.perf_counter() - t0)
    pairs_per_step = int(cfg.optim.batch_size) * int(cfg.data.window)
    icp = bool(bias_axes_of(cfg))     # the calibration measures the ICP's offset
    turn = turn_pairs_of(cfg, data) if data is not None else None
    if calibrated is None:
        calibrated = len(cfg.calibration.checkpoints)
    fixed = min(SETUP_S, 0.25 * left) + validation_cost_s(data, step_s, pairs_per_step, validations, calibrated, icp,
                                                          len(turn) if turn is not None else 0,
                                                          cfg.calibration.fit_on == "train+val")
    train_s = 0.97 * (left - fixed)                           # 3 % for steps slower than the probe's
    memo = getattr(module, "icp_memo", None)                  # trainer.reuse_icp: the ICP only in epoch 1
    icp_s = min(memo.seconds_per_batch(), 0.9 * step_s) if memo is not None else 0.0
    steps = steps_within(train_s, step_s, icp_s, epoch_steps(data, cfg))
    return Budget("steps", steps, cap_s=max(left, 1.0)), step_s


def epoch_steps(data, cfg) -> int:
    """Optimiser steps of one training epoch of ``data`` (its training windows over ``optim.batch_size``)."""
    n = len(getattr(data, "train", None) or [])
    return max(1, math.ceil(n / max(1, int(cfg.optim.batch_size))))


def steps_within(seconds: float, step_s: float, icp_s: float = 0.0, epoch: int = 1) -> int:
    """Steps that fit in ``seconds`` when a step takes ``step_s``, of which ``icp_s`` is the ICP prior that
    only the first epoch's ``epoch`` steps compute (``trainer.reuse_icp``; 0: every step pays it all)."""
    if icp_s <= 0 or seconds <= epoch * step_s:
        return max(1, int(seconds / step_s))
    return max(1, int(epoch + (seconds - epoch * step_s) / (step_s - icp_s)))


def train_case(cfg, run_dir: Path, budget: Budget, progress: bool = True, checkpoint: str = "best",
               data=None, norm_stats: Optional[dict] = None, validations: int = VALIDATIONS) -> TrainResult:
    """Train ``cfg`` into ``run_dir`` within ``budget``; the checkpoint to predict with.

    A time budget is turned into a step count first (:func:`time_to_steps`) so the learning-rate
    schedule spans the run. A step budget validates ``validations`` times, evenly spread
    (an epoch over many worlds can be longer than the whole run). ``checkpoint="best"``:
    ``best.ckpt`` (lowest ``val/t_rel`` on the validation worlds) when one was written, else
    ``last.ckpt``; ``"last"``: always ``last.ckpt`` (the end of the cosine schedule). ``data`` /
    ``norm_stats``: an already built data module to train with (built from ``cfg`` when not given).
    The checkpoints of ``calibration.checkpoints`` are calibrated at the end, as by ``tfodom train``.
    """
    if checkpoint not in ("best", "last"):
        raise ValueError(f"checkpoint must be 'best' or 'last', got {checkpoint!r}")
    run_dir = Path(run_dir)
    t0 = time.perf_counter()
    if data is None:
        data, norm_stats = build_case_data(cfg)
    if budget.kind == "seconds":
        budget, _ = time_to_steps(cfg, run_dir, budget.value, data=data, norm_stats=norm_stats,
                                  validations=validations)
    timer = StepTimer()
    kw = budget.trainer_overrides()
    kw["enable_progress_bar"] = progress
    if budget.kind == "steps":
        kw.update(val_check_interval=max(1, math.ceil(budget.value / validations)), check_val_every_n_epoch=None)
    module, trainer = fit(cfg, run_dir, data, norm_stats, callbacks=[timer], after_fit=calibrate_after_fit, **kw)
    secs = time.perf_counter() - t0
    ckdir = run_dir / "checkpoints"
    best, last = ckdir / "best.ckpt", ckdir / "last.ckpt"
    if not last.is_file():   # the last checkpoint is written every N steps; make sure one exists at the end
        trainer.save_checkpoint(str(last))
    ckpt = best if checkpoint == "best" and best.is_file() else last
    steps = int(trainer.global_step)
    if budget.kind == "steps":
        stopped = "steps" if steps >= budget.value else "time cap"
    else:
        stopped = budget.kind
    return TrainResult(run_dir, ckpt, steps, int(trainer.current_epoch), secs,
                       float(np.median(timer.times)) if timer.times else float("nan"), stopped, str(budget))


def build_case_data(cfg):
    """(data module, IMU normalisation stats) for ``cfg`` (``data.loaders.build_data``; builds the cache if needed)."""
    data, norm_stats = build_data(cfg)[:2]
    return data, norm_stats


# --------------------------------------------------------------------------- prediction


def predict_case(checkpoint: Path, data: Path, seqs: Sequence[str], out: Path, progress: bool = False,
                 priors_only: bool = False, module=None, priors_out: Optional[Path] = None) -> Path:
    """``tfodom predict [--priors-only]``'s work for ``checkpoint`` (or the loaded ``module``), fp32 with the
    checkpoint's calibration: ``out/NN.txt`` (cam0, chained from the identity), the (calibrated) sigma and
    covariance files; ``priors_out``: the priors alone of the same pass there too."""
    module = module or predict.load_module(checkpoint)
    use_imu_regime(module, data, list(seqs), quiet=True)     # its sparse-IMU gains on a 10 Hz IMU
    predict.predict_dataset(module.cfg, module.hparams.get("norm_stats") or {}, data, list(seqs), out,
                            predict.model_pair_fn(module, priors_only=priors_only,
                                                  with_priors_only=priors_out is not None),
                            progress=progress, calibration=module.calibration, priors_out=priors_out)
    return Path(out)


# --------------------------------------------------------------------------- one case


@dataclass
class Case:
    """One row of an experiment: a name, the case YAML (or None) and extra overrides."""

    name: str
    yaml: Optional[str] = None
    overrides: list[str] = field(default_factory=list)
    paper: dict = field(default_factory=dict)          # the paper's numbers for this row
    label: str = ""


def run_case(case: Case, base: str, data: Path, split: Split, budget: Budget, out: Path,
             eval_train: bool = False, seed: int = 0, extra_overrides: Sequence[str] = (),
             progress: bool = False, keep_frames: bool = False) -> dict:
    """Train, predict and evaluate one case into ``out/<case.name>``; a record, ``status`` ok|failed.

    ``eval_train`` also predicts and scores the training worlds (the ablation's train columns).
    ``keep_frames`` keeps the per-frame rotation errors of the test worlds (rotation box plot).
    """
    rec: dict = {"case": case.name, "label": case.label or case.name, "yaml": case.yaml,
                 "paper": case.paper, "status": "failed", "seed": seed}
    t0 = time.perf_counter()
    case_dir = Path(out) / case.name
    try:
        split = usable_split(data, split, log=lambda m: None)
        cfg, ovs = case_config(base, case.yaml, split, data,
                               [*cpu_overrides(), "trainer.log_every_n_steps=2", *extra_overrides, *case.overrides],
                               seed=seed)
        rec["overrides"] = ovs
        rec["config"] = to_dict(cfg)
        run_dir = case_dir / "run"
        if run_dir.exists():
            shutil.rmtree(run_dir)     # a case re-run starts afresh (no stale checkpoints)
        ensure_cache(cfg, split.all(), progress=progress, rebuild=True)   # the experiment owns its cache
        tr = train_case(cfg, run_dir, budget, progress=progress)
        rec["train"] = {"steps": tr.steps, "epochs": tr.epochs, "seconds": round(tr.seconds, 2),
                        "step_seconds": tr.step_seconds, "checkpoint": str(tr.checkpoint), "stopped_by": tr.stopped_by,
                        "budget_run": tr.budget}
        pred_dir = case_dir / "pred"
        seqs = list(split.test) + (list(split.train) if eval_train else [])
        predict_case(tr.checkpoint, data, seqs, pred_dir, progress=progress)
        gts = load_gt(data, seqs)
        preds = load_pred(pred_dir, seqs)
        rec["test"] = summarize({s: gts[s] for s in split.test}, {s: preds[s] for s in split.test})
        if eval_train:
            rec["train_metrics"] = summarize({s: gts[s] for s in split.train}, {s: preds[s] for s in split.train})
        if keep_frames:
            rec["rot_err_deg"] = per_frame_rotation_error_deg({s: gts[s] for s in split.test},
                                                              {s: preds[s] for s in split.test}).tolist()
        sc = read_scalars(run_dir)
        rec["curves"] = {k: sc[k] for k in ("train/loss_step", "train/loss_epoch", "val/loss", "val/loss_epoch",
                                            "val/t_rel") if k in sc}
        finite = all(np.isfinite(v) for v in (rec["test"]["all"]["ate_rmse"], rec["test"]["all"]["attitude_rmse_deg"]))
        rec["status"] = "ok" if finite else "failed"
        if not finite:
            rec["error"] = "non-finite metrics"
    except KeyboardInterrupt:
        raise
    except BaseException as exc:   # a failing case is recorded and the experiment goes on
        rec["error"] = f"{exc.__class__.__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"[:500]
        rec["traceback"] = traceback.format_exc(limit=8)
    rec["seconds"] = round(time.perf_counter() - t0, 2)
    return rec
