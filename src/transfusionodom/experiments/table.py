"""One of the paper's table experiments (``tfodom experiment ablation|rotation|modalities``), end to end.

:func:`run_table` simulates (or reuses) the small dataset, runs every case of the experiment's module
(:mod:`.ablation`, :mod:`.rotation`, :mod:`.modalities`: case list, paper numbers, table, figures) with
:func:`.cases.run_case`, and writes the outputs (:mod:`.summary`), keeping the finished rows of a run that
is stopped.
"""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import Sequence

from transfusionodom.errors import UserError
from transfusionodom.experiments import EXPERIMENTS, run_context, summary
from transfusionodom.experiments.cases import run_case
from transfusionodom.experiments.simulate import SimSpec, simulate_dataset
from transfusionodom.experiments.splits import split_from_args, usable_split

__all__ = ["EXPERIMENTS", "run_table"]


def run_table(name: str, out: Path, *, budget: str = "2m", config: str = "small", data: Path | None = None,
              case_names: Sequence[str] | None = None, train_seqs=None, val_seqs=None, test_seqs=None,
              seed: int = 0, frames: int | None = None, sim_seed: int = 11, columns: int = 512, threads: int = 0,
              progress: bool = True, overrides: Sequence[str] = ()) -> tuple[list[Path], list[str]]:
    """Run experiment ``name`` (:data:`EXPERIMENTS`) into ``out``; returns (files written, failed cases).

    ``budget``: training per case (``2m``, ``90s``, ``3e``, ``200st``); ``config``: the base config the
    cases modify; ``data``: a dataset root, else a small one is simulated into ``out/data`` (``frames``
    per training world, 1.5x that per test world, ``sim_seed``, ``columns``) and reused next time;
    ``case_names``: only these cases; ``overrides``: ``key=value`` for every case.
    """
    mod = importlib.import_module(f"transfusionodom.experiments.{name}")
    budget = run_context.parse_budget(budget)
    out = Path(out)
    cases = mod.cases()
    if case_names:
        known = {c.name for c in cases}
        bad = [c for c in case_names if c not in known]
        if bad:
            raise UserError(f"unknown case(s) {bad}; {name} has {sorted(known)}")
        cases = [c for c in cases if c.name in case_names]
    for ov in overrides:
        if "=" not in ov:
            raise UserError(f"override {ov!r} is not key=value")
    run_context.quiet_lightning()
    threads = run_context.set_threads(threads)
    stages = run_context.Stages(f"experiment {name}")
    stages.log(f"torch uses {threads} thread(s)")
    spec = None
    if data is None:
        frames = frames or 200
        spec = SimSpec(n_train=3, n_val=1, n_test=2, frames_train=frames, frames_test=int(frames * 1.5),
                       seed=sim_seed, columns=columns, camera=mod.NEEDS_CAMERA)
        data, split, reused = stages.run("simulate data", simulate_dataset, out / "data", spec, progress)
        if reused:
            stages.log(f"reused the simulated dataset in {data} (same spec)")
    else:
        if not (Path(data) / "poses").is_dir():
            raise UserError("not a dataset root with poses/ (KITTI layout)", data)
        split = split_from_args(data, train_seqs, val_seqs, test_seqs)
    split = usable_split(Path(data), split, log=stages.log)
    prov = run_context.provenance()
    stages.log(f"{len(cases)} case(s), budget {budget} each, base config {config}; "
               f"train {split.train} val {split.val} test {split.test}")
    records = []
    for k, case in enumerate(cases, 1):
        stages.log(f"case {k}/{len(cases)}: {case.name} ...")
        rec = run_case(case, config, Path(data), split, budget, out / "cases", eval_train=mod.EVAL_TRAIN, seed=seed,
                       extra_overrides=overrides, progress=progress, keep_frames=mod.KEEP_FRAMES)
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
        summary.write_json(out, name, records, prov, budget, config, data, split, spec, stages)
    paths = stages.run("write tables and figures", summary.write_all, mod, out, records, prov, budget,
                       config, Path(data), split, spec, stages)
    return paths, [r["case"] for r in records if r["status"] != "ok"]
