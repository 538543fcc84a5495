"""How fast each sensor's motion is learned: ``tfodom experiment learning-curve``.

    tfodom experiment learning-curve [--modalities lidar imu fused] [--minutes 10] [--points 5]
                                     [--seeds 0 1] [--dev-seed 5151] [--out DIR] [key=value ...]

(options: :mod:`transfusionodom.cli.experiment`)

Trains one model per modality set and training seed (the demo's models,
:mod:`transfusionodom.experiments.recipe`) on the demo's simulated training worlds
(:func:`~transfusionodom.experiments.simulate.default_spec`: 16 worlds of seed 7) and, at
``--points`` evenly spaced moments of its training time, predicts a set of *development* worlds simulated with a seed of
their own (``--dev-seed``; the demo's test seed is refused, so nothing is ever chosen on the test
worlds). At each point it records

- t_rel (%) and r_rel (deg/100 m) of the chained development trajectories (KITTI devkit segments,
  LiDAR frame; 10-80 m segments for worlds shorter than 100 m),
- the input-reliance slopes of forward motion (x) and yaw (``tfodom reliance``: the prediction
  regressed on the truth as recorded, with the LiDAR held still and with the IMU at its mean),

against the minutes of training (evaluation time not counted). The time budget becomes a step
budget first (a probe times a few steps) so that the learning-rate schedule spans the run, as in
every experiment. Outputs: ``learning_curve.json`` (every point of every run, the settings, the
machine) and ``learning_curve.png`` (t_rel, and the forward-motion slopes, against minutes; one
line per run, so runs of different seeds show the spread).
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path
from typing import Sequence

import lightning as L
import numpy as np
import torch

from transfusionodom.data.loaders import build_data
from transfusionodom.errors import UserError
from transfusionodom.experiments import LEARNING_CURVE, recipe, run_context, simulate
from transfusionodom.experiments.cases import time_to_steps
from transfusionodom.experiments.splits import Split
from transfusionodom.fsutil import atomic_path, write_text
from transfusionodom.inference.predict import model_pair_fn, predict_pairs
from transfusionodom.interpret import reliance
from transfusionodom.preprocess.cache import ensure_cache
from transfusionodom.training.module import trajectory_metrics
from transfusionodom.training.trainer import fit

NAME = LEARNING_CURVE
# modality set -> the demo's name for its learned model (experiments.recipe.CONFIGS holds the YAMLs)
MODALITIES = {"lidar": "lidar_only", "imu": "imu_only", "fused": "fused"}


def dataset(out: Path, dev_seed: int, dev_worlds: int, dev_frames: int, progress: bool = True):
    """The demo's training (+ validation) worlds and ``dev_worlds`` worlds of ``dev_seed`` in one root
    (reused when an earlier run simulated the same). Returns (root, Split with the development worlds
    as ``test``)."""
    spec = simulate.default_spec()
    if dev_seed in (spec.seed, simulate.test_seed(spec)):
        raise UserError(f"--dev-seed {dev_seed} is the seed of the demo's training ({spec.seed}) or test "
                        f"({simulate.test_seed(spec)}) worlds; development worlds need a seed of their own")
    spec.n_test, spec.frames_test, spec.test_seed = int(dev_worlds), int(dev_frames), int(dev_seed)
    root, split, _ = simulate.simulate_dataset(Path(out), spec, progress=progress)
    return root, split


class DevCurve(L.Callback):
    """At the given optimiser steps, score the model on development pairs.

    ``pairs`` maps a world to its :class:`~transfusionodom.data.windows.SequencePairs`; ``points``
    are optimiser steps (step 0, before training, is always scored). Each record: step, training seconds so far (evaluations excluded), t_rel,
    r_rel and the reliance slopes/RMSE of x and yaw per input variant.
    """

    def __init__(self, pairs: dict, points: Sequence[int], log=print):
        self.pairs, self.points, self.say = pairs, sorted(set(int(p) for p in points)), log
        self.records: list[dict] = []
        self._t0 = None
        self._paused = 0.0

    def on_train_start(self, trainer, pl_module) -> None:
        self._t0 = time.perf_counter()
        self._score(0, pl_module)        # the untrained model: the head's prior (mean motion)

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        step = int(trainer.global_step)
        if step in self.points and not any(r["step"] == step for r in self.records):
            self._score(step, pl_module)

    def _score(self, step: int, pl_module) -> None:
        t_eval = time.perf_counter()
        rec = {"step": step, "train_s": round(t_eval - self._t0 - self._paused, 2)}
        was_training = pl_module.training
        pl_module.eval()
        try:
            rec.update(score(pl_module, self.pairs))
        finally:
            pl_module.train(was_training)
        rec["eval_s"] = round(time.perf_counter() - t_eval, 2)
        self._paused += time.perf_counter() - t_eval
        self.records.append(rec)
        self.say(f"  step {step} ({rec['train_s'] / 60:.1f} min): dev t_rel {rec['t_rel']:.2f} % r_rel "
                 f"{rec['r_rel']:.2f}, x slope {fmt_slopes(rec, 'x')}, yaw slope {fmt_slopes(rec, 'yaw')}")


def score(module, pairs: dict) -> dict:
    """t_rel / r_rel (mean over worlds) and reliance slopes of ``module`` on ``pairs``."""
    fn = model_pair_fn(module)
    per_world, recorded = {}, {}
    with torch.no_grad():
        for name, ds in pairs.items():
            recorded[name] = T = predict_pairs(ds, fn, batch_size=64, progress=False)[0]
            G = reliance.ground_truth(ds)
            m = trajectory_metrics(np.zeros(len(T), int), np.arange(len(T)), T, G)[0]
            per_world[name] = {"t_rel": float(m["t_rel"]), "r_rel": float(m["r_rel"])}
        rel = reliance.analyse(module, pairs, recorded=recorded)   # the as-recorded pairs are not predicted again
    return {"t_rel": float(np.mean([v["t_rel"] for v in per_world.values()])),
            "r_rel": float(np.mean([v["r_rel"] for v in per_world.values()])), "worlds": per_world,
            "reliance": {variant: {ax: axes[ax] for ax in ("x", "yaw")} for variant, axes in rel["variants"].items()}}


def fmt_slopes(rec: dict, axis: str) -> str:
    return " / ".join(f"{v[axis]['slope']:.2f}" for v in rec["reliance"].values())


def run_one(modality: str, seed: int, base: str, data: Path, split, minutes: float, points: int, out: Path,
            overrides: Sequence[str], progress: bool, steps: int | None = None, log=print) -> dict:
    """Train one model on ``split.train`` for ``minutes`` (or ``steps``), scoring ``split.test`` at
    ``points`` moments along the way."""
    name = MODALITIES[modality]
    val_split = Split(split.train, list(split.test), [])     # the scored worlds as validation pairs
    cfg, ovs = recipe.learned_config(name, base, val_split, data, [f"seed={int(seed)}", *overrides])
    ensure_cache(cfg, split.all(), progress=progress, rebuild=True)
    dm, norm = build_data(cfg)
    pairs = {next(iter(ds.seqs)): ds for ds in dm.val_pairs.datasets}
    run_dir = Path(out) / "runs" / f"{modality}-seed{seed}"
    if steps:
        total, step_s = int(steps), float("nan")
    else:
        budget, step_s = time_to_steps(cfg, run_dir, minutes * 60.0, data=dm, norm_stats=norm, validations=points,
                                       calibrated=0)   # the scored points predict like validation epochs
        total = int(budget.value)
    at = [max(1, round(total * k / points)) for k in range(1, points + 1)]
    curve = DevCurve(pairs, at, log=log)
    log(f"{name}, seed {seed}: {total} steps ({step_s:.3f} s/step probed), scored at steps {at}")
    if run_dir.exists():
        shutil.rmtree(run_dir)
    _, trainer = fit(cfg, run_dir, dm, norm, callbacks=[curve], logger=False, max_steps=total,
                     max_epochs=-1, max_time=None, limit_val_batches=0, enable_progress_bar=progress)
    return {"modality": modality, "model": name, "seed": int(seed), "steps": int(trainer.global_step),
            "step_s_probe": step_s, "overrides": ovs, "points": curve.records}


def plot(result: dict, path: Path) -> Path:
    """t_rel and the forward-motion slopes against training minutes, one line per run."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(12, 4.2), layout="constrained")
    ax_t, ax_s = fig.subplots(1, 2)
    colours = {m: f"C{k}" for k, m in enumerate(MODALITIES)}
    for run in result["runs"]:
        pts = run["points"]
        if not pts:
            continue
        mins = [p["train_s"] / 60 for p in pts]
        c = colours[run["modality"]]
        ax_t.plot(mins, [p["t_rel"] for p in pts], "o-", color=c, label=f"{run['model']} seed {run['seed']}")
        for variant, style in (("as recorded", "o-"), ("LiDAR still", "s--"), ("IMU at mean", "^:")):
            ys = [p["reliance"].get(variant, {}).get("x", {}).get("slope") for p in pts]
            if all(y is not None for y in ys):
                ax_s.plot(mins, ys, style, color=c, label=f"{run['model']} s{run['seed']}: {variant}")
    scored = (f"training world {result['train_worlds'][0]} (overfit check)" if result.get("overfit")
              else f"development worlds (seed {result['dev_seed']})")
    ax_t.set(xlabel="training minutes", ylabel="t_rel %", yscale="log", title=scored.capitalize())
    ax_s.set(xlabel="training minutes", ylabel="slope of predicted x on true x",
             title="Forward motion: which input carries it")
    ax_s.axhline(1.0, color="0.6", lw=0.8)
    ax_s.axhline(0.0, color="0.6", lw=0.8)
    for ax in (ax_t, ax_s):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6)
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110)
    return path


def run_learning_curve(out: Path, *, modalities: Sequence[str] = tuple(MODALITIES), minutes: float = 10.0,
                       points: int = 5, seeds: Sequence[int] = (0,), dev_seed: int = 5151, steps: int | None = None,
                       dev_worlds: int = 4, overfit: bool = False, dev_frames: int = 500, config: str = "small",
                       data: Path | None = None, threads: int = 0, progress: bool = True,
                       overrides: Sequence[str] = ()) -> tuple[Path, Path]:
    """Simulate (or reuse) the worlds into ``data`` (default ``out/data``), train and score one run per
    modality set and seed; write ``out/learning_curve.json`` and ``out/learning_curve.png`` (both returned).
    ``overfit``: train on the first training world alone and score that world."""
    for ov in overrides:
        if "=" not in ov:
            raise UserError(f"override {ov!r} is not key=value")
    if minutes <= 0 or points < 1 or (steps is not None and steps < 1) or dev_worlds < 1:
        raise UserError("--minutes, --points, --steps and --dev-worlds must be positive")
    out = Path(out)
    run_context.quiet_lightning()
    threads = run_context.set_threads(threads)
    stages = run_context.Stages("experiment learning-curve")
    stages.log(f"torch uses {threads} thread(s)")
    data, split = stages.run("simulate data", dataset, Path(data or out / "data"), dev_seed, dev_worlds, dev_frames,
                             progress)
    if overfit:   # can the model fit one world, and from the motion or from the place?
        split = Split(split.train[:1], [], split.train[:1])
    result = {"experiment": NAME, "dev_seed": dev_seed, "steps": steps, "overfit": overfit,
              "dev_worlds": list(split.test), "train_worlds": list(split.train), "minutes": minutes, "points": points,
              "config": config, "overrides": list(overrides), "provenance": run_context.provenance(),
              "runs": []}
    for modality in modalities:
        for seed in seeds:
            result["runs"].append(run_one(modality, seed, config, data, split, minutes, points, out,
                                          overrides, progress, steps=steps, log=stages.log))
            write_text(out / "learning_curve.json", json.dumps(result, indent=1) + "\n")
    return out / "learning_curve.json", plot(result, out / "learning_curve.png")
