"""The demo run: simulate, pre-process, train, predict, baselines, evaluate, figures; ``OUT/demo.json``.

:func:`demo` runs every stage within the planned minutes (:mod:`.plan`), trains the learned
models (:mod:`.lanes`), stores in ``demo.json`` everything the report needs and writes the report
from that document (:mod:`.report`), so ``tfodom demo --report-only`` can write it again.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from transfusionodom.config import load_config, to_dict
from transfusionodom.demo.findings import comparisons, gate_lines, prior_checks
from transfusionodom.demo.lanes import train_learned, train_two_lanes, unimodal_budget
from transfusionodom.demo.plan import (GEOMETRIC, LABELS, LEARNED, PRIOR_ROWS, REPORT_S, SHORT_LABELS, plan_budget,
                                       reliance_every, reserve_seconds)
from transfusionodom.demo.real import drive_scans, run_real
from transfusionodom.demo.report import attention_report_parts, rebuild_report
from transfusionodom.errors import UserError
from transfusionodom.evaluation.baselines import write_baseline
from transfusionodom.evaluation.evaluate import evaluate_dirs
from transfusionodom.evaluation.report import plot_curves, read_scalars
from transfusionodom.experiments import cases, run_context
from transfusionodom.experiments.cases import flatten, resolve_base
from transfusionodom.experiments.recipe import learned_config, recipe_overrides
from transfusionodom.experiments.simulate import SimSpec, default_spec, simulate_dataset, test_seed
from transfusionodom.experiments.splits import usable_split
from transfusionodom.experiments.summary import json_safe
from transfusionodom.fsutil import write_text
from transfusionodom.inference.gate import stored_gate
from transfusionodom.interpret import attention, uncertainty
from transfusionodom.interpret.reliance import reliance_report
from transfusionodom.preprocess.cache import ensure_cache


def run_baselines(data: Path, seqs, pred_root: Path, names=GEOMETRIC, log=print) -> dict:
    """``tfodom baseline NAME`` for each name into ``pred_root/<name>/``; a failing one is recorded."""
    info = {}
    for name in names:
        try:
            # constant velocity lags KISS-ICP's estimate: read it back rather than run KISS-ICP twice
            kiss = pred_root / "kiss-icp" if info.get("kiss-icp", {}).get("status") == "ok" else None
            summary = write_baseline(name, data, list(seqs), pred_root / name, log=log, kiss_dir=kiss)
            info[name] = {"status": "ok", "sequences": summary.get("sequences", {}), "options": summary.get("options")}
        except Exception as exc:  # one baseline failing must not lose the others
            info[name] = {"status": "failed", "error": f"{exc.__class__.__name__}: {exc}"[:300]}
            log(f"baseline {name} failed: {info[name]['error']}")
    return info


def uncertainty_figures(pred_dir: Path, data: Path, seqs, out: Path) -> dict:
    """``tfodom uncertainty``'s figures and numbers of each test world, the parts the report shows."""
    res = {}
    for s in seqs:
        cal = uncertainty.evaluate_sequence(pred_dir, Path(data) / "poses", s, out)
        drift = cal.get("drift") or None
        res[s] = {"inside": cal["inside"]["all"], "nll": cal["nll"]["all"], "n": cal["n"],
                  "figures": cal.get("figures", []),
                  # per axis, calibrated (NN_sigma.txt) and raw (NN_sigma_raw.txt), for the report
                  "calibrated": {"inside": cal["inside"], "nll": cal["nll"]},
                  "raw": {"inside": cal["raw"]["inside"], "nll": cal["raw"]["nll"]} if cal.get("raw") else None,
                  "offset": cal.get("offset"),
                  "drift": {k: drift[k] for k in ("inside_1x", "inside_2x", "final_error_m", "final_envelope_m")}
                  if drift else None}
    return res


def attention_figures(checkpoint: Path, data: Path, seq: str, out: Path, pairs: int = 80) -> dict:
    """``tfodom attention`` on the first ``pairs`` pairs of ``seq``; its summary."""
    model, cfg, norm = attention.load_model(checkpoint)
    it = attention.sequence_pairs(cfg, norm, Path(data), seq, f"0:{pairs}")
    res = attention.analyse(model, it)
    # two query rules at T1 and T4 (of the four): the report shows four overlays
    return attention.write_outputs(res, out, queries=["max_gyro", "lidar_corner"], title=f"seq {seq}: ")


def recipe_text(base: str, extra=()) -> list[str]:
    """The demo's overrides as ``demo.json`` records them for the report: this machine's trainer settings,
    the settings of ``configs/demo/`` every learned model has (where they change ``base``), ``extra``, then
    ``key=value (models)`` for a setting only some of them have (``data.modalities`` left out: the report
    names each model's inputs)."""
    base_values = dict(flatten(to_dict(load_config(resolve_base(base)))))
    keys, values = [], {}
    for name in LEARNED:
        ovs = recipe_overrides(name)
        keys += [o.split("=", 1)[0] for o in ovs]
        values[name] = dict(flatten(to_dict(load_config(resolve_base(base), ovs))))
    shared, partial = [], []
    for key in dict.fromkeys(keys):
        if key == "data.modalities":
            continue
        changed = {name: _text(v[key]) for name, v in values.items() if v[key] != base_values[key]}
        if len(changed) == len(LEARNED) and len(set(changed.values())) == 1:
            shared.append(f"{key}={changed[LEARNED[0]]}")
            continue
        for text in dict.fromkeys(changed.values()):
            names = ", ".join(SHORT_LABELS[n] for n, t in changed.items() if t == text)
            partial.append(f"{key}={text} ({names})")
    return [*cases.cpu_overrides(), *shared, *extra, *partial]


def _text(value) -> str:
    """A config value as written in an override (``[last]``, ``0.001``, ``gyro``)."""
    return "[" + ",".join(str(v) for v in value) + "]" if isinstance(value, list) else str(value)


def realism_text(spec: SimSpec) -> str:
    """The simulator's realism switches of ``spec`` that are on, for the report's data line."""
    on = [k for k, v in (getattr(spec, "realism", None) or {}).items() if v]
    return f" (realism on: {', '.join(on)})" if on else ""


def demo(out: Path, minutes: float = 15.0, fresh: bool = False, base: str = "small", spec: SimSpec | None = None,
         progress: bool = True, attention_pairs: int = 40, extra_overrides=(), threads: int | None = None,
         lanes: int | None = None, real: Path | None = None, shipped: dict[str, Path] | None = None) -> dict:
    """Run the demo into ``out``; returns the state written to ``out/demo.json``. ``real``: a KITTI raw
    drive for the report's real section (:mod:`.real`; None: no such section). ``shipped``: ``{model:
    checkpoint}`` of shipped weights (:mod:`.weights`) predicted beside the trained models, as rows
    ``<model>_shipped``."""
    out = Path(out)
    budget_s = float(minutes) * 60.0
    spec = spec or default_spec()
    run_context.quiet_lightning()
    n_threads = run_context.set_threads(threads)
    if lanes is None:   # two lanes need a core each
        lanes = 2 if n_threads >= 2 else 1
    if lanes not in (1, 2):
        raise UserError(f"--lanes {lanes}: 1 (models in turn) or 2 (uni-modal models beside the fused one)")
    st = run_context.Stages("demo")
    st.log(f"torch uses {n_threads} thread(s); {lanes} training lane(s)")
    prov = run_context.provenance()
    state: dict = {"provenance": prov, "base": base, "budget_s": budget_s, "failures": [], "training": {}}
    real_frames = drive_scans(real) if real is not None else 0   # a bad drive is refused before anything runs
    if fresh:
        for sub in ("data", "runs", "pred", "eval", "uncertainty", "attention", "real"):
            shutil.rmtree(out / sub, ignore_errors=True)

    data, split, reused = st.run("simulate worlds", simulate_dataset, out / "data", spec, progress)
    if reused:
        st.log(f"reused the simulated dataset in {data} (spec.json matches; --fresh re-simulates)")
    meta = json.loads((Path(data) / "dataset.json").read_text())
    lengths = {s: meta["sequences"][s].get("path_length_m") for s in split.all() if s in meta["sequences"]}
    state["data_text"] = (f"simulated town worlds (`{data}`), LiDAR {spec.lidar} with {spec.columns} columns + "
                          f"100 Hz IMU{realism_text(spec)}; train {', '.join(split.train)} ({spec.frames_train} frames each) and "
                          f"validation {', '.join(split.val)} ({spec.val_frames()} frames), seed {spec.seed}; unseen test {', '.join(split.test)} "
                          f"({spec.frames_test} frames, seed {test_seed(spec)}); path lengths "
                          + ", ".join(f"{s}: {v:.0f} m" for s, v in lengths.items() if v is not None) + ".")
    st.log(state["data_text"])
    split = usable_split(data, split, log=st.log)

    cfg_f, _ = learned_config("fused", base, split, data, extra_overrides)
    state["overrides"] = recipe_text(base, extra_overrides)
    st.run("pre-process (cache)", ensure_cache, cfg_f, split.all(), progress=progress, rebuild=True)
    shipped = dict(shipped or {})
    reserve = reserve_seconds(spec.n_test * spec.frames_test, attention_pairs, budget_s, real_frames, len(shipped))
    plan = plan_budget(budget_s, st.elapsed(), reserve, lanes)
    state["plan"] = "Plan: " + plan.describe() + (
        f" (of it {reserve - reserve_seconds(spec.n_test * spec.frames_test, attention_pairs, budget_s, 0, len(shipped)):.0f} s for "
        f"the real drive's {real_frames} scans)" if real_frames else "") + "."
    st.log(state["plan"])
    p, m = cfg_f.preprocess, cfg_f.model
    state["config_text"] = (f"Scale: inputs {p.height} x {p.width}, widths {m.widths}, blocks {m.lidar_layers} / "
                            f"{m.imu_layers}, window {cfg_f.data.window}, batch {cfg_f.optim.batch_size}, "
                            f"lr {cfg_f.optim.lr}, precision {cfg_f.trainer.precision}, seed {cfg_f.seed}.")

    # learned models
    ckpts: dict[str, Path] = {}
    runs: dict[str, Path] = {}
    job = {"base": base, "split": split, "data": str(data), "extra": list(extra_overrides), "out": str(out)}
    if plan.lanes == 2:
        entries = train_two_lanes(job, plan, n_threads, st, progress)
    else:
        entries, fused_steps = {}, None
        for name in LEARNED:
            budget = (run_context.Budget("seconds", plan.fused_s) if name == "fused"
                      else unimodal_budget(fused_steps, plan.unimodal_cap_s[name]))
            entries[name] = train_learned(job, name, budget, st, progress)
            fused_steps = entries["fused"].get("steps") if name == "fused" else fused_steps
    for name in LEARNED:
        entry = entries.get(name) or {"status": "failed", "error": "not trained (its lane ended without a result)"}
        state["training"][name] = entry
        if entry["status"] == "ok":
            ckpts[name], runs[name] = Path(entry["checkpoint"]), out / "runs" / name
        else:
            state["failures"].append(f"training {name}: {entry['error']}")
    state["gates"] = {name: stored_gate(ck) for name, ck in ckpts.items()}
    for line in gate_lines(state["gates"]):
        st.log("correction gate: " + line.lstrip("- "))

    # predictions
    pred_root = out / "pred"
    pred_dirs: dict[str, Path] = {}
    for name, ck in ckpts.items():
        row = PRIOR_ROWS.get(name)   # the reference: the model's fitted priors alone, from the same pass
        try:
            st.run(f"predict {name}" + (f" and {row}" if row else ""), cases.predict_case, ck, data, split.test,
                   pred_root / name, progress, priors_out=None if row is None else pred_root / row)
            pred_dirs[name] = pred_root / name
            if row is not None:
                pred_dirs[row] = pred_root / row
        except Exception as exc:
            state["failures"].append(f"prediction {name}: {exc.__class__.__name__}: {exc}"[:300])
            st.log(f"prediction {name} FAILED: {exc}")
    for name, ck in shipped.items():   # the shipped weights, trained longer on other worlds
        row = f"{name}_shipped"
        try:
            st.run(f"predict {row}", cases.predict_case, ck, data, split.test, pred_root / row, progress)
            pred_dirs[row] = pred_root / row
        except Exception as exc:
            state["failures"].append(f"prediction {row}: {exc.__class__.__name__}: {exc}"[:300])
            st.log(f"prediction {row} FAILED: {exc}")
    base_info = st.run("baselines", run_baselines, data, split.test, pred_root, GEOMETRIC, st.log)
    state["baselines"] = base_info
    for name, inf in base_info.items():
        if inf["status"] == "ok":
            pred_dirs[name] = pred_root / name
        else:
            state["failures"].append(f"baseline {name}: {inf['error']}")

    # evaluation and figures
    if pred_dirs:
        res = st.run("evaluate", evaluate_dirs, Path(data) / "poses", pred_dirs, split.test, out / "eval")
        state["evaluation"] = res
        for line in comparisons(res) + prior_checks(res):
            st.log(line.lstrip("- ").replace("**", ""))
    curves = {LABELS[k]: read_scalars(v) for k, v in runs.items()}
    state["curves"] = plot_curves(curves, out / "training_curves.png", "Training curves", extra=("val/t_rel",)) \
        if curves else None
    if "fused" in pred_dirs:
        try:
            state["uncertainty"] = st.run("uncertainty figures", uncertainty_figures, pred_dirs["fused"], data,
                                          split.test, out / "uncertainty")
        except Exception as exc:
            state["failures"].append(f"uncertainty: {exc.__class__.__name__}: {exc}"[:300])
    if real is not None and ckpts:
        try:
            state["real"] = st.run("real drive", run_real, real, out,
                                   {**ckpts, **{f"{n}_shipped": ck for n, ck in shipped.items()}}, st.log)
            state["failures"] += [f"real drive: {f}" for f in state["real"]["failures"]]
        except Exception as exc:
            state["failures"].append(f"real drive: {exc.__class__.__name__}: {exc}"[:300])
            st.log(f"real drive FAILED: {exc}")
    if "fused" in ckpts:
        try:
            state["attention_seq"] = split.test[0]
            state["attention"] = st.run("attention figures", attention_figures, ckpts["fused"], data, split.test[0],
                                        out / "attention", attention_pairs)
            state.update(attention_report_parts(out / "attention"))     # what the report shows of it
        except Exception as exc:
            state["failures"].append(f"attention: {exc.__class__.__name__}: {exc}"[:300])
    if "fused" in ckpts:
        try:
            # its two passes as long as the fused prediction each, in what is left of the budget
            every = reliance_every(st.durations.get("predict fused", 0.0), budget_s - st.elapsed() - REPORT_S)
            if every > 1:
                st.log(f"input reliance on one pair in {every}: the time left does not hold two passes over "
                       "every test pair")
            state["reliance"] = st.run("input reliance", reliance_report, ckpts["fused"], data, split.test,
                                       out / "reliance", recorded_dir=pred_dirs.get("fused"), every=every)
        except Exception as exc:
            state["failures"].append(f"reliance: {exc.__class__.__name__}: {exc}"[:300])
    state["stages"] = {k: round(v, 1) for k, v in st.durations.items()}
    state["total_s"] = st.elapsed()
    state["report_total_s"] = state["total_s"]          # the wall time the report states
    # the report is written from the results JSON alone (what `tfodom demo --report-only` reads)
    write_results(out, state, split, spec)
    md, html = rebuild_report(out)
    state["stages"] = {k: round(v, 1) for k, v in st.durations.items()}
    state["total_s"] = st.elapsed()
    write_results(out, state, split, spec)
    st.log(f"report: {md} and {html} ({st.elapsed():.0f} s of {budget_s:.0f} s)")
    return state


def write_results(out: Path, state: dict, split, spec: SimSpec) -> Path:
    """``out/demo.json``: ``state`` without the evaluation (that is ``out/eval/metrics.json``; its
    pooled entries are under ``metrics_all``), with the split and the simulated worlds' spec."""
    doc = {k: v for k, v in state.items() if k != "evaluation"}
    doc["split"] = split.to_dict()
    doc["spec"] = spec.to_dict()
    if state.get("evaluation"):
        doc["metrics_all"] = {n: m["all"] for n, m in state["evaluation"]["methods"].items()}
    return write_text(out / "demo.json", json.dumps(json_safe(doc), indent=1, default=str) + "\n")

