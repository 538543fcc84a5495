"""The end-to-end demo: ``tfodom demo [--out runs/demo] [--minutes 15] [--fresh]``.

On a machine with nothing but the package: simulate a small multi-sequence dataset (training and
validation worlds from one seed, two longer unseen test worlds from another), pre-process it into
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

Nothing is chosen on the test worlds: the checkpoint is picked on the validation world (lowest
``val/t_rel``), the configs are fixed before the run.
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from transfusionodom.errors import UserError
from transfusionodom.experiments import common
from transfusionodom.fsutil import write_text
from transfusionodom.report import Section, fmt, markdown_table, plot_curves, read_scalars, write_report

LEARNED = ("fused", "lidar_only", "imu_only")
GEOMETRIC = ("kiss-icp", "imu", "zero", "constant-velocity")
UNIMODAL_YAML = {"lidar_only": "lidar_only.yaml", "imu_only": "imu_only.yaml"}
LABELS = {"fused": "TransFusionOdom (fused)", "lidar_only": "LiDAR-only (learned)", "imu_only": "IMU-only (learned)",
          "kiss-icp": "KISS-ICP", "imu": "IMU strapdown", "zero": "zero motion", "constant-velocity": "constant velocity"}


@dataclass
class Plan:
    """Seconds given to the fused model's training and the cap of each uni-modal run."""

    total_s: float
    reserve_s: float
    fused_s: float
    unimodal_cap_s: dict

    def describe(self) -> str:
        caps = ", ".join(f"{k} <= {v:.0f} s" for k, v in self.unimodal_cap_s.items())
        return (f"budget {self.total_s:.0f} s; fused model trains {self.fused_s:.0f} s, uni-modal runs the same "
                f"number of steps ({caps}); {self.reserve_s:.0f} s kept for prediction, baselines, evaluation, "
                "figures and the report")


def plan_budget(total_s: float, elapsed_s: float, reserve_s: float) -> Plan:
    """Split the training time left after data preparation and the reserve.

    The fused model gets 48 % (converted to a step count by a 4-step probe, so the cosine schedule
    spans the run); the uni-modal models train the fused model's number of steps, with
    caps of 36 % (LiDAR-only, ~0.7 of the fused model's step cost) and 16 % (IMU-only, ~0.33) as a
    safety net. When they finish early the demo ends early.
    """
    left = max(total_s - elapsed_s - reserve_s, 0.1 * total_s)
    return Plan(total_s, reserve_s, 0.48 * left, {"lidar_only": 0.36 * left, "imu_only": 0.16 * left})


def reserve_seconds(test_frames: int, attention_pairs: int, total_s: float) -> float:
    """Time kept for what follows training: 3 predictions + KISS-ICP (together 0.09 s per test frame
    measured on this 2-core machine alone: 11 s + 64 s for 800 frames), attention figures
    (0.17 s/pair), evaluation, uncertainty and the report (~10 s), with ~60 % margin for a
    loaded machine: 30 s + 0.12 s per test frame + 0.25 s per attention pair, at most 40 % of
    the whole budget. (The earlier 40 + 0.3 / frame + 0.65 / pair, measured under heavy load,
    kept 306 s for 80 s of work and ended the demo 5 minutes early.)"""
    return min(0.4 * total_s, 30.0 + 0.12 * test_frames + 0.25 * attention_pairs)


# --------------------------------------------------------------------------- stages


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
DEMO_OVERRIDES = ("trainer.log_every_n_steps=2", "optim.lr=1e-3", "optim.warmup_steps=20", "loss.nll_beta=1.0")


def learned_config(name: str, base: str, split, data: Path, extra=()):
    yaml = UNIMODAL_YAML.get(name)
    return common.case_config(base, yaml, split, data, [*common.cpu_overrides(), *DEMO_OVERRIDES, *extra])


def run_baselines(data: Path, seqs, pred_root: Path, names=GEOMETRIC, log=print) -> dict:
    """``tfodom baseline NAME`` for each name into ``pred_root/<name>/``; a failing one is recorded."""
    from transfusionodom.baselines import write_baseline

    info = {}
    for name in names:
        try:
            summary = write_baseline(name, data, list(seqs), pred_root / name, log=log)
            info[name] = {"status": "ok", "sequences": summary.get("sequences", {}), "options": summary.get("options")}
        except Exception as exc:  # one baseline failing must not lose the others
            info[name] = {"status": "failed", "error": f"{exc.__class__.__name__}: {exc}"[:300]}
            log(f"baseline {name} failed: {info[name]['error']}")
    return info


def uncertainty_figures(pred_dir: Path, data: Path, seqs, out: Path) -> dict:
    from transfusionodom import uncertainty

    res = {}
    for s in seqs:
        cal = uncertainty.evaluate_sequence(pred_dir, Path(data) / "poses", s, out)
        res[s] = {"inside": cal["inside"]["all"], "nll": cal["nll"]["all"], "n": cal["n"],
                  "figures": cal.get("figures", [])}
    return res


def attention_figures(checkpoint: Path, data: Path, seq: str, out: Path, pairs: int = 80) -> dict:
    from transfusionodom import interpret

    model, cfg, norm = interpret.load_model(checkpoint)
    it = interpret.sequence_pairs(cfg, norm, Path(data), seq, f"0:{pairs}")
    res = interpret.analyse(model, it)
    # two query rules at T1 and T4 (of the four): the report shows four overlays
    return interpret.write_outputs(res, out, queries=["max_gyro", "lidar_corner"], title=f"seq {seq}: ")


# --------------------------------------------------------------------------- report


def comparisons(result: dict, fused: str = "fused") -> list[str]:
    """Statements 'fused beats / does not beat X' on pooled t_rel and mean ATE over the test worlds."""
    methods = result["methods"]
    if fused not in methods:
        return ["The fused model has no prediction (its training or prediction failed)."]
    out = []
    f_all = methods[fused]["all"]
    f_ate = float(np.mean([methods[fused]["sequences"][s]["ate_rmse"] for s in result["sequences"]]))
    for name, m in methods.items():
        if name == fused:
            continue
        ate = float(np.mean([m["sequences"][s]["ate_rmse"] for s in result["sequences"]]))
        t_f, t_b = f_all["t_rel"], m["all"]["t_rel"]
        parts = []
        if t_f is not None and t_b is not None and math.isfinite(t_f) and math.isfinite(t_b):
            parts.append(f"t_rel {'beats' if t_f < t_b else 'does NOT beat'} ({t_f:.2f} vs {t_b:.2f} %)")
        parts.append(f"ATE {'beats' if f_ate < ate else 'does NOT beat'} ({f_ate:.2f} vs {ate:.2f} m)")
        out.append(f"- fused vs **{LABELS.get(name, name)}**: " + "; ".join(parts))
    return out


def calibration_word(inside_1sigma: float) -> str:
    """Plain words for the share of errors inside the predicted 1 sigma (Gaussian: 68 %)."""
    if inside_1sigma > 0.85:
        return "the predicted sigmas are too large (over-conservative)"
    if inside_1sigma < 0.5:
        return "the predicted sigmas are too small (over-confident)"
    return "roughly calibrated at 1 sigma"


def metrics_tables(result: dict) -> str:
    seqs = result["sequences"]
    names = list(result["methods"])
    header = ["method", *[f"{s} {k}" for s in seqs for k in ("t_rel %", "r_rel °/100m", "ATE m", "RPE m", "RPE °")],
              "all t_rel %", "all r_rel"]
    rows = []
    for n in names:
        m = result["methods"][n]
        row = [LABELS.get(n, n)]
        for s in seqs:
            e = m["sequences"][s]
            row += [fmt(e["t_rel"], "{:.2f}"), fmt(e["r_rel"], "{:.2f}"), fmt(e["ate_rmse"], "{:.2f}"),
                    fmt(e["rpe_trans_rmse"], "{:.3f}"), fmt(e["rpe_rot_rmse_deg"], "{:.3f}")]
        row += [fmt(m["all"]["t_rel"], "{:.2f}"), fmt(m["all"]["r_rel"], "{:.2f}")]
        rows.append(row)
    return markdown_table(header, rows)


def _rel(p: Path, base: Path) -> str:
    try:
        return str(Path(p).resolve().relative_to(base.resolve()))
    except ValueError:
        return str(p)


def build_report(out: Path, state: dict) -> tuple[Path, Path]:
    sections = []
    res = state.get("evaluation")
    prov = state["provenance"]
    if res:
        seg = {s: res["methods"][next(iter(res["methods"]))]["sequences"][s]["segments"] for s in res["sequences"]}
        sections.append(Section("Metrics on the unseen test worlds", (
            "t_rel (%) and r_rel (deg/100 m): KITTI devkit over 100-800 m segments (KITTI segments per "
            f"sequence: {', '.join(f'{s}: {n}' for s, n in seg.items())}); ATE: RMSE (m) without alignment; "
            "RPE: frame-to-frame RMSE (m, deg). Computed by `tfodom evaluate` (full tables: "
            f"`{_rel(out / 'eval' / 'metrics.md', out)}`).\n\n" + metrics_tables(res))))
        sections.append(Section("Where the fused model stands",
                                "Pooled over the test worlds (computed, not written by hand):\n\n"
                                + "\n".join(comparisons(res))))
        traj = [(out / "eval" / "plots" / f"{s}_trajectory.png", f"Sequence {s}: every method against ground truth")
                for s in res["sequences"]]
        traj.append((out / "eval" / "plots" / "all_errors_vs_length.png", "Errors against segment length, pooled"))
        sections.append(Section("Trajectories", "", traj))
    if state.get("curves"):
        sections.append(Section("Training curves", "Loss per optimiser step (train, smoothed) and per epoch "
                                "(validation world); right: validation t_rel (checkpoint choice).",
                                [(state["curves"], "Training and validation curves")]))
    unc = state.get("uncertainty") or {}
    if unc:
        lines = [f"- {s}: {v['n']} pairs, errors inside 1/2/3 sigma: {100 * v['inside']['1']:.0f} / "
                 f"{100 * v['inside']['2']:.0f} / {100 * v['inside']['3']:.0f} % (Gaussian 68 / 95 / 99.7), "
                 f"NLL {v['nll']:.2f}; {calibration_word(v['inside']['1'])}" for s, v in unc.items()]
        imgs = []
        for s in unc:
            imgs += [(out / "uncertainty" / f"{s}_uncertainty.png", f"Sequence {s}: f2f error and predicted ±1σ"),
                     (out / "uncertainty" / f"{s}_calibration.png", f"Sequence {s}: calibration")]
        sections.append(Section("Uncertainty of the fused model", "\n".join(lines), imgs))
    att = state.get("attention")
    if att:
        adir = out / "attention"
        imgs = [(adir / "attention_matrices.png", "Attention matrices T1..T4 (paper Fig. 10)"),
                (adir / "cross_attention.png", "Cross-attention statistics (paper's table)"),
                (adir / "smaf.png", "SMAF masks against the frame (paper Fig. 8a)")]
        imgs += [(p, f"Attention overlay {p.stem[8:]} (paper Fig. 11)") for p in sorted(adir.glob("overlay_*.png"))[:4]]
        table = adir / "cross_attention.md"
        body = table.read_text().split("\n", 1)[1].strip() if table.is_file() else ""
        txt = (f"Pairs {att['frames'][0]}-{att['frames'][1]} of test world {state['attention_seq']}, by "
               f"`tfodom attention`. Cross-attention statistics (the paper's table):\n\n{body}")
        sections.append(Section("Attention inside the fusion", txt, imgs))
    # training and scale
    tr = state.get("training", {})
    rows = [[LABELS[k], v.get("status", "?"), str(v.get("steps", "")), v.get("budget_run", ""),
             str(v.get("epochs", "")), fmt(v.get("seconds"), "{:.0f}"), fmt(v.get("step_seconds"), "{:.3f}"),
             v.get("checkpoint_kind", "")] for k, v in tr.items()]
    scale = [f"- Data: {state['data_text']}",
             f"- Configs: fused `{state['base']}`; LiDAR-only / IMU-only: `{state['base']}` with "
             "`data.modalities` of configs/lidar_only.yaml / imu_only.yaml (same widths, images, window, batch, "
             "optimiser, seed). The uni-modal models train for the same number of optimiser steps as the fused "
             "model (the fairest equal budget); a cap on their time may stop them earlier (see steps).",
             f"- {state['config_text']} Demo overrides: `{' '.join(state.get('overrides', []))}`.",
             f"- Machine: {common.machine_line(prov)}. Timings are wall-clock on a shared machine.",
             "- The paper trained 250 epochs on KITTI with a GV100; this is a CPU-minutes demo on simulated worlds: "
             "the numbers show the pipeline and the relative standing of the methods, not the paper's accuracy."]
    sections.append(Section("Scale, training and timings", "\n".join(scale) + "\n\n"
                            + markdown_table(["model", "status", "steps", "step budget", "epochs", "train s", "s/step",
                                              "checkpoint"], rows)
                            + "\n" + markdown_table(["stage", "seconds"],
                                                    [[k, f"{v:.1f}"] for k, v in state["stages"].items()])
                            + f"\nTotal wall time: {state['total_s']:.0f} s (budget {state['budget_s']:.0f} s). "
                            + state.get("plan", "")))
    failures = state.get("failures") or []
    if failures:
        sections.append(Section("What failed", "\n".join(f"- {f}" for f in failures)))
    intro = ("TransFusionOdom end to end on simulated LiDAR + IMU worlds: simulate, pre-process, train, predict, "
             "baselines, evaluate. Produced by `tfodom demo`; numbers are recomputed on every run.")
    return write_report(out, "TransFusionOdom demo report", sections, intro)


# --------------------------------------------------------------------------- main


def demo(out: Path, minutes: float = 15.0, fresh: bool = False, base: str = "small", spec: common.SimSpec | None = None,
         progress: bool = True, attention_pairs: int = 40, extra_overrides=(), threads: int | None = None) -> dict:
    """Run the demo into ``out``; returns the state written to ``out/demo.json``."""
    out = Path(out)
    budget_s = float(minutes) * 60.0
    spec = spec or common.SimSpec(n_train=16, n_val=1, n_test=2, frames_train=300, frames_test=400, seed=7,
                                  columns=512)
    common.quiet_lightning()
    n_threads = common.set_threads(threads)
    st = common.Stages("demo")
    st.log(f"torch uses {n_threads} thread(s)")
    prov = common.provenance()
    state: dict = {"provenance": prov, "base": base, "budget_s": budget_s, "failures": [], "training": {}}
    if fresh:
        for sub in ("data", "runs", "pred", "eval", "uncertainty", "attention"):
            shutil.rmtree(out / sub, ignore_errors=True)

    data, split, reused = st.run("simulate worlds", common.simulate_dataset, out / "data", spec, progress)
    if reused:
        st.log(f"reused the simulated dataset in {data} (spec.json matches; --fresh re-simulates)")
    meta = json.loads((Path(data) / "dataset.json").read_text())
    lengths = {s: meta["sequences"][s].get("path_length_m") for s in split.all() if s in meta["sequences"]}
    state["data_text"] = (f"simulated town worlds (`{data}`), LiDAR {spec.lidar} with {spec.columns} columns + "
                          f"100 Hz IMU; train {', '.join(split.train)} ({spec.frames_train} frames each) and "
                          f"validation {', '.join(split.val)} ({spec.frames_test} frames), seed {spec.seed}; unseen test {', '.join(split.test)} "
                          f"({spec.frames_test} frames, seed {spec.seed + 1000}); path lengths "
                          + ", ".join(f"{s}: {v:.0f} m" for s, v in lengths.items() if v is not None) + ".")
    st.log(state["data_text"])
    split = common.usable_split(data, split, log=st.log)

    cfg_f, _ = learned_config("fused", base, split, data, extra_overrides)
    state["overrides"] = [*common.cpu_overrides(), *DEMO_OVERRIDES, *extra_overrides]
    st.run("pre-process (cache)", common.ensure_cache, cfg_f, split.all(), progress)
    reserve = reserve_seconds(spec.n_test * spec.frames_test, attention_pairs, budget_s)
    plan = plan_budget(budget_s, st.elapsed(), reserve)
    state["plan"] = "Plan: " + plan.describe() + "."
    st.log(state["plan"])
    p, m = cfg_f.preprocess, cfg_f.model
    state["config_text"] = (f"Scale: inputs {p.height} x {p.width}, widths {m.widths}, blocks {m.lidar_layers} / "
                            f"{m.imu_layers}, window {cfg_f.data.window}, batch {cfg_f.optim.batch_size}, "
                            f"lr {cfg_f.optim.lr}, precision {cfg_f.trainer.precision}, seed {cfg_f.seed}.")

    # learned models
    ckpts: dict[str, Path] = {}
    runs: dict[str, Path] = {}
    fused_steps = None
    for name in LEARNED:
        cfg, ovs = learned_config(name, base, split, data, extra_overrides)
        run_dir = out / "runs" / name
        shutil.rmtree(run_dir, ignore_errors=True)
        if name == "fused":
            budget = common.Budget("seconds", plan.fused_s)
        elif fused_steps:
            budget = common.Budget("steps", fused_steps, cap_s=plan.unimodal_cap_s[name])
        else:
            budget = common.Budget("seconds", plan.unimodal_cap_s[name])
        try:
            tr = st.run(f"train {name} ({budget})", common.train_case, cfg, run_dir, budget, progress)
            ckpts[name], runs[name] = tr.checkpoint, run_dir
            if name == "fused":
                fused_steps = tr.steps
            state["training"][name] = {"status": "ok", "steps": tr.steps, "epochs": tr.epochs,
                                       "seconds": tr.seconds, "step_seconds": tr.step_seconds,
                                       "checkpoint": str(tr.checkpoint), "checkpoint_kind": tr.checkpoint.stem,
                                       "budget_run": tr.budget, "stopped_by": tr.stopped_by, "overrides": ovs}
            st.log(f"{name}: {tr.steps} steps ({tr.budget}; stopped by {tr.stopped_by}) in {tr.seconds:.0f} s "
                   f"({tr.step_seconds:.3f} s/step), checkpoint {tr.checkpoint.name}")
        except Exception as exc:
            state["training"][name] = {"status": "failed", "error": f"{exc.__class__.__name__}: {exc}"[:300]}
            state["failures"].append(f"training {name}: {state['training'][name]['error']}")
            st.log(f"training {name} FAILED: {state['training'][name]['error']}")

    # predictions
    pred_root = out / "pred"
    pred_dirs: dict[str, Path] = {}
    for name, ck in ckpts.items():
        try:
            st.run(f"predict {name}", common.predict_case, ck, data, split.test, pred_root / name, progress)
            pred_dirs[name] = pred_root / name
        except Exception as exc:
            state["failures"].append(f"prediction {name}: {exc.__class__.__name__}: {exc}"[:300])
            st.log(f"prediction {name} FAILED: {exc}")
    base_info = st.run("baselines", run_baselines, data, split.test, pred_root, GEOMETRIC, st.log)
    state["baselines"] = base_info
    for name, inf in base_info.items():
        if inf["status"] == "ok":
            pred_dirs[name] = pred_root / name
        else:
            state["failures"].append(f"baseline {name}: {inf['error']}")

    # evaluation and figures
    if pred_dirs:
        from transfusionodom.evaluate import evaluate_dirs

        res = st.run("evaluate", evaluate_dirs, Path(data) / "poses", pred_dirs, split.test, out / "eval")
        state["evaluation"] = res
        for line in comparisons(res):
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
    if "fused" in ckpts:
        try:
            state["attention_seq"] = split.test[0]
            state["attention"] = st.run("attention figures", attention_figures, ckpts["fused"], data, split.test[0],
                                        out / "attention", attention_pairs)
        except Exception as exc:
            state["failures"].append(f"attention: {exc.__class__.__name__}: {exc}"[:300])
    state["stages"] = {k: round(v, 1) for k, v in st.durations.items()}
    state["total_s"] = st.elapsed()
    md, html = build_report(out, state)
    state["stages"] = {k: round(v, 1) for k, v in st.durations.items()}
    state["total_s"] = st.elapsed()
    doc = {k: v for k, v in state.items() if k != "evaluation"}
    doc["split"] = split.to_dict()
    doc["spec"] = spec.to_dict()
    if state.get("evaluation"):
        doc["metrics_all"] = {n: m["all"] for n, m in state["evaluation"]["methods"].items()}
    from transfusionodom.experiments.summary import _safe

    write_text(out / "demo.json", json.dumps(_safe(doc), indent=1, default=str) + "\n")
    st.log(f"report: {md} and {html} ({st.elapsed():.0f} s of {budget_s:.0f} s)")
    return state


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", type=Path, default=Path("runs/demo"), help="output folder (default runs/demo)")
    p.add_argument("--minutes", type=float, default=15.0,
                   help="wall-clock budget of the whole demo incl. simulation (default 15)")
    p.add_argument("--fresh", action="store_true", help="simulate and pre-process again instead of reusing")
    p.add_argument("--config", default="small", help="config of the fused model (default small)")
    p.add_argument("--train-worlds", type=int, default=16, help="training worlds (default 16; +1 validation). More worlds, not more steps, is what lets the small model generalise: 16 worlds gave 19 %% validation t_rel where 4 gave 30-44 %%")
    p.add_argument("--frames", type=int, default=300, help="frames per training/validation world (default 300)")
    p.add_argument("--test-frames", type=int, default=400,
                   help="frames per test and validation world (default 400, about 250-350 m)")
    p.add_argument("--columns", type=int, default=512,
                   help="simulated LiDAR columns per revolution (default 512: 2 points per pixel column of "
                        "the small config's 256-wide image; KITTI's HDL-64 has ~2000)")
    p.add_argument("--seed", type=int, default=7, help="seed of the training worlds (test worlds: seed + 1000)")
    p.add_argument("--attention-pairs", type=int, default=40, help="pairs analysed for the attention figures")
    p.add_argument("--threads", type=int, default=0,
                   help="torch threads (default 0: all cores on an idle machine, 1 when another process keeps a "
                        "core busy)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars (stage lines only)")
    p.add_argument("overrides", nargs="*", help="config overrides key=value for the learned models")


def run(args: argparse.Namespace) -> int:
    if args.minutes <= 0:
        raise UserError(f"--minutes {args.minutes} must be positive")
    if args.train_worlds < 1 or args.frames < 12 or args.test_frames < 12:
        raise UserError("--train-worlds >= 1, --frames and --test-frames >= 12 are needed")
    for ov in args.overrides:
        if "=" not in ov:
            raise UserError(f"override {ov!r} is not key=value")
    spec = common.SimSpec(n_train=args.train_worlds, n_val=1, n_test=2, frames_train=args.frames,
                          frames_test=args.test_frames, seed=args.seed, columns=args.columns)
    state = demo(args.out, args.minutes, args.fresh, args.config, spec, not args.no_progress,
                 args.attention_pairs, args.overrides, args.threads)
    return 0 if "fused" in state.get("training", {}) and state["training"]["fused"]["status"] == "ok" else 1
