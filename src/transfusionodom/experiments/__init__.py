"""The paper's experiments as commands: ``tfodom experiment ablation|rotation|modalities``, and
``tfodom experiment learning-curve`` (:mod:`.learning_curve`, not in the paper).

    tfodom experiment ablation   [--budget 2m] [--config small] [--data DIR] [--out DIR] [--cases ...]
    tfodom experiment rotation   ...   (16 rotation combinations x L1/L2 = 32 cases)
    tfodom experiment modalities ...   (the generalisation table; simulated with the camera on)

Each writes into ``--out`` (default ``runs/experiments/<name>``): ``<name>.md`` (our table beside
the paper's numbers, the scale it ran at, versions), ``<name>.json`` (every case's record: status,
exact config and overrides, seed, steps, metrics, loss curves; plus versions and the machine),
``<name>.html`` (the same with figures inline), the figure(s) ``<name>_*.png``, and per case
``cases/<case>/run`` (the training run) and ``cases/<case>/pred`` (predicted trajectories).

Modules: :mod:`.run_context` (stage log, budgets, threads, provenance), :mod:`.splits` (which
worlds train, validate, test), :mod:`.simulate` (the small default dataset), :mod:`.cases` (one
case: config, cache, training, prediction), :mod:`.scoring` (metrics of a case), :mod:`.ablation`,
:mod:`.rotation`, :mod:`.modalities` (case lists, paper numbers, tables, figures), :mod:`.summary`
(writing the outputs).
"""

from __future__ import annotations

import argparse
import importlib
from pathlib import Path

from transfusionodom.errors import UserError

EXPERIMENTS = ("ablation", "rotation", "modalities")     # the paper's tables
LEARNING_CURVE = "learning-curve"


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="name", required=True, metavar="NAME",
                           help=f"which experiment: {', '.join(EXPERIMENTS + (LEARNING_CURVE,))}")
    for name in EXPERIMENTS:
        add_table_arguments(sub.add_parser(name, help=f"the paper's {name} table"))
    add_learning_curve_arguments(sub.add_parser(LEARNING_CURVE, help="how fast each sensor's motion is learned "
                                                "(development-world scores against training minutes)"))


def add_table_arguments(p: argparse.ArgumentParser) -> None:
    """The options of the table experiments (ablation, rotation, modalities)."""
    p.add_argument("--out", type=Path, default=None, help="output folder (default runs/experiments/NAME)")
    p.add_argument("--budget", default="2m",
                   help="training budget per case: 2m (minutes), 90s, 3e (epochs) or 200st (optimiser steps); "
                        "default 2m")
    p.add_argument("--config", default="small",
                   help="base config the cases modify (small, paper, tiny or a YAML path; default small)")
    p.add_argument("--data", type=Path, default=None,
                   help="dataset root (KITTI layout, e.g. tfodom simulate output); default: simulate a small "
                        "one into OUT/data (reused on the next run)")
    p.add_argument("--cases", nargs="+", default=None, help="run only these cases (names as in the table)")
    p.add_argument("--train-seqs", nargs="+", default=None, help="training sequences (default: all but the last 3)")
    p.add_argument("--val-seqs", nargs="*", default=None, help="validation sequences, choose the checkpoint "
                                                               "(default: the third last)")
    p.add_argument("--test-seqs", nargs="+", default=None, help="test sequences (default: the last 2)")
    p.add_argument("--seed", type=int, default=0, help="training seed of every case (default 0)")
    p.add_argument("--frames", type=int, default=None,
                   help="frames per simulated training world (default 200; test worlds get 1.5x)")
    p.add_argument("--sim-seed", type=int, default=11, help="seed of the simulated worlds (default 11)")
    p.add_argument("--columns", type=int, default=512, help="simulated LiDAR columns per revolution (default 512)")
    p.add_argument("--threads", type=int, default=0,
                   help="torch threads (default 0: all cores on an idle machine, 1 when another process keeps a "
                        "core busy)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("overrides", nargs="*", help="config overrides key=value applied to every case")


def add_learning_curve_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``tfodom experiment learning-curve`` (:mod:`.learning_curve`)."""
    p.add_argument("--modalities", nargs="+", choices=["lidar", "imu", "fused"], default=["lidar", "imu", "fused"],
                   help="which models to train (default all three)")
    p.add_argument("--minutes", type=float, default=10.0, help="training minutes per run (default 10)")
    p.add_argument("--points", type=int, default=5, help="development scores per run, evenly spread (default 5)")
    p.add_argument("--seeds", type=int, nargs="+", default=[0], help="training seeds, one run each (default 0)")
    p.add_argument("--dev-seed", type=int, default=5151,
                   help="seed of the development worlds (default 5151; the demo's training and test seeds are "
                        "refused)")
    p.add_argument("--steps", type=int, default=None,
                   help="optimiser steps per run instead of --minutes (repeatable step counts)")
    p.add_argument("--dev-worlds", type=int, default=4, help="development worlds (default 4)")
    p.add_argument("--overfit", action="store_true",
                   help="train on the first training world alone and score that world (the overfit check)")
    p.add_argument("--dev-frames", type=int, default=500, help="frames per development world (default 500)")
    p.add_argument("--config", default="small", help="base config (default small)")
    p.add_argument("--data", type=Path, default=None,
                   help="where the training + development worlds are simulated (default OUT/data; reused when "
                        "an earlier run simulated the same)")
    p.add_argument("--out", type=Path, default=None, help="output folder (default runs/experiments/learning-curve)")
    p.add_argument("--threads", type=int, default=0, help="torch threads (default: the cores other processes leave)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("overrides", nargs="*", help="config overrides key=value for every run")


def run(args: argparse.Namespace) -> int:
    if args.name == LEARNING_CURVE:
        from transfusionodom.experiments import learning_curve

        return learning_curve.run(args)
    from transfusionodom.experiments import run_context, summary
    from transfusionodom.experiments.cases import run_case
    from transfusionodom.experiments.simulate import SimSpec, simulate_dataset
    from transfusionodom.experiments.splits import split_from_args, usable_split

    mod = importlib.import_module(f"transfusionodom.experiments.{args.name}")
    budget = run_context.parse_budget(args.budget)
    out = Path(args.out) if args.out else Path("runs") / "experiments" / args.name
    cases = mod.cases()
    if args.cases:
        known = {c.name for c in cases}
        bad = [c for c in args.cases if c not in known]
        if bad:
            raise UserError(f"unknown case(s) {bad}; {args.name} has {sorted(known)}")
        cases = [c for c in cases if c.name in args.cases]
    for ov in args.overrides:
        if "=" not in ov:
            raise UserError(f"override {ov!r} is not key=value")
    run_context.quiet_lightning()
    threads = run_context.set_threads(args.threads)
    stages = run_context.Stages(f"experiment {args.name}")
    stages.log(f"torch uses {threads} thread(s)")
    progress = not args.no_progress
    spec = None
    if args.data is None:
        frames = args.frames or 200
        spec = SimSpec(n_train=3, n_val=1, n_test=2, frames_train=frames, frames_test=int(frames * 1.5),
                              seed=args.sim_seed, columns=args.columns, camera=mod.NEEDS_CAMERA)
        data, split, reused = stages.run("simulate data", simulate_dataset, out / "data", spec, progress)
        if reused:
            stages.log(f"reused the simulated dataset in {data} (same spec)")
    else:
        data = args.data
        if not (Path(data) / "poses").is_dir():
            raise UserError("not a dataset root with poses/ (KITTI layout)", data)
        split = split_from_args(data, args.train_seqs, args.val_seqs, args.test_seqs)
    split = usable_split(Path(data), split, log=stages.log)
    prov = run_context.provenance()
    stages.log(f"{len(cases)} case(s), budget {budget} each, base config {args.config}; "
               f"train {split.train} val {split.val} test {split.test}")
    records = []
    for k, case in enumerate(cases, 1):
        stages.log(f"case {k}/{len(cases)}: {case.name} ...")
        rec = run_case(case, args.config, Path(data), split, budget, out / "cases",
                              eval_train=mod.EVAL_TRAIN, seed=args.seed, extra_overrides=args.overrides,
                              progress=progress, keep_frames=mod.KEEP_FRAMES)
        records.append(rec)
        msg = rec["status"]
        if rec["status"] == "ok":
            a = rec["test"]["all"]
            msg += (f": test t_rel {a['t_rel']:.2f} % r_rel {a['r_rel']:.2f} deg/100m ATE {a['ate_rmse']:.2f} m, "
                    f"{rec['train']['steps']} steps")
        else:
            msg += f": {rec.get('error')}"
        stages.log(f"case {k}/{len(cases)}: {case.name} {msg} ({rec['seconds']:.0f} s)")
        # keep what is done so far (a killed experiment still has its finished rows)
        summary.write_json(out, args.name, records, prov, budget, args.config, data, split, spec, stages)
    paths = stages.run("write tables and figures", summary.write_all, mod, out, records, prov, budget,
                       args.config, Path(data), split, spec, stages)
    failed = [r["case"] for r in records if r["status"] != "ok"]
    print(f"wrote {', '.join(str(p) for p in paths)}")
    if failed:
        print(f"{len(failed)} case(s) failed: {', '.join(failed)} (see {out / (args.name + '.json')})")
    return 0


__all__ = ["EXPERIMENTS", "LEARNING_CURVE", "add_arguments", "run"]
