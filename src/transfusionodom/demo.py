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
its last checkpoint (:data:`CHECKPOINT`). With two or more threads the uni-modal models train in a
second process beside the fused model (:func:`train_two_lanes`).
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
from transfusionodom.experiments import cases, run_context
from transfusionodom.experiments.simulate import TEST_SEED_OFFSET, SimSpec, simulate_dataset
from transfusionodom.experiments.splits import usable_split
from transfusionodom.fsutil import write_text
from transfusionodom.report import Section, fmt, markdown_table, plot_curves, read_scalars, write_report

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
      gets 92 % of the time left (the uni-modal chain costs ~1.03 fused runs), the caps are 66 %
      and 34 %, so the second lane also ends inside the budget. On this 2-core machine one
      thread trains ``small`` as fast as two (0.426 vs 0.558 s a 32-pair step, ``tfodom bench
      --threads 1`` / ``2``) and two 1-thread runs side by side keep that speed (0.43 s a step
      each), so two lanes give the fused model 1.9x the steps of one.
    """
    left = max(total_s - elapsed_s - reserve_s, 0.1 * total_s)
    if lanes == 2:
        return Plan(total_s, reserve_s, 0.92 * left, {"lidar_only": 0.66 * left, "imu_only": 0.34 * left}, 2)
    return Plan(total_s, reserve_s, 0.48 * left, {"lidar_only": 0.36 * left, "imu_only": 0.16 * left}, 1)


def lane_threads(total: int) -> tuple[int, int]:
    """torch threads of the two lanes (fused, uni-modal) out of ``total``."""
    first = max(1, total // 2)
    return first, max(1, total - first)


def reserve_seconds(test_frames: int, attention_pairs: int, total_s: float) -> float:
    """Time kept for what follows training. Measured on this 2-core machine: KISS-ICP 20-22 ms per
    test frame (1100-frame worlds), the three predictions 15 ms, the input-reliance table (3 float32
    passes of the fused model) 12 ms, evaluation 2-3 ms: ~0.05 s per test frame; attention figures
    0.17 s per pair; uncertainty figures and the report ~10 s. Kept, with ~40 % margin for a loaded
    machine: 30 s + 0.07 s per test frame + 0.25 s per attention pair, at most 40 % of the whole
    budget. (0.15 s per frame kept 160 s for 75 s of work in demo run 6 and left 168 s unused.)"""
    return min(0.4 * total_s, 30.0 + 0.07 * test_frames + 0.25 * attention_pairs)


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
    return cases.case_config(base, yaml, split, data, [*cases.cpu_overrides(), *DEMO_OVERRIDES, *extra])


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


CHECKPOINT = "last"
"""The demo predicts with each model's last checkpoint (the end of its cosine schedule), not the
lowest validation t_rel: the single validation world is short and has no sharp corner, and its
t_rel jumps between validations (18.6-45.9 % in one run). Measured on four development worlds
(``tfodom simulate --seed 4242``, not the demo's test worlds), the fused model of a 616-step demo
run: last 20.9 % t_rel / 6.1 deg/100 m, best-on-validation (step 320) 23.4 / 10.3."""


def train_learned(job: dict, name: str, budget, st, progress: bool, data=None, norm_stats=None) -> dict:
    """Train one learned model of the demo into ``OUT/runs/<name>``; its ``demo.json`` training entry.

    A failure is recorded in the entry (``status: failed``) instead of raised: one model failing
    must not lose the others.
    """
    cfg, ovs = learned_config(name, job["base"], job["split"], Path(job["data"]), job["extra"])
    run_dir = Path(job["out"]) / "runs" / name
    shutil.rmtree(run_dir, ignore_errors=True)
    try:
        tr = st.run(f"train {name} ({budget})", cases.train_case, cfg, run_dir, budget, progress, CHECKPOINT,
                    data, norm_stats)
    except Exception as exc:
        st.log(f"training {name} FAILED: {exc.__class__.__name__}: {exc}")
        return {"status": "failed", "error": f"{exc.__class__.__name__}: {exc}"[:300]}
    st.log(f"{name}: {tr.steps} steps ({tr.budget}; stopped by {tr.stopped_by}) in {tr.seconds:.0f} s "
           f"({tr.step_seconds:.3f} s/step), checkpoint {tr.checkpoint.name}")
    return {"status": "ok", "steps": tr.steps, "epochs": tr.epochs, "seconds": tr.seconds,
            "step_seconds": tr.step_seconds, "checkpoint": str(tr.checkpoint), "checkpoint_kind": tr.checkpoint.stem,
            "budget_run": tr.budget, "stopped_by": tr.stopped_by, "overrides": ovs}


def unimodal_budget(fused_steps: int | None, cap_s: float):
    """A uni-modal model's budget: the fused model's step count under its time cap, or the cap
    alone when the fused model has no step count (its training failed)."""
    if fused_steps:
        return run_context.Budget("steps", fused_steps, cap_s=cap_s)
    return run_context.Budget("seconds", cap_s)


def _unimodal_lane(job: dict, conn) -> None:
    """The second training lane (a spawned process): the uni-modal models one after the other,
    ``job["steps"]`` steps each under their time caps; sends ``{name: training entry}``."""
    import torch

    torch.set_num_threads(int(job["threads"]))
    run_context.quiet_lightning()
    st = run_context.Stages("demo lane 2")
    st.t0 = job["t0"]                                   # perf_counter is system-wide on Linux / macOS
    entries = {}
    for name in ("lidar_only", "imu_only"):
        entries[name] = train_learned(job, name, unimodal_budget(job["steps"], job["caps"][name]), st, progress=False)
    conn.send(entries)
    conn.close()


def train_two_lanes(job: dict, plan: Plan, n_threads: int, st, progress: bool) -> dict:
    """The fused model here and the uni-modal models in a second process, at the same time.

    The fused model's step count comes from a probe before the second lane starts (both lanes
    then run that many steps). Returns ``{name: training entry}``.
    """
    import multiprocessing
    import time

    import torch

    t_fused, t_lane = lane_threads(n_threads)
    torch.set_num_threads(t_fused)
    st.log(f"two training lanes: fused with {t_fused} thread(s); LiDAR-only then IMU-only beside it with "
           f"{t_lane} thread(s)")
    entries: dict = {}
    cfg_f, _ = learned_config("fused", job["base"], job["split"], Path(job["data"]), job["extra"])
    run_f = Path(job["out"]) / "runs" / "fused"
    shutil.rmtree(run_f, ignore_errors=True)
    steps, data, norm = None, None, None
    try:
        data, norm = cases._build_data(cfg_f)
        budget_f, step_s = st.run("probe the fused step time", cases.time_to_steps, cfg_f, run_f, plan.fused_s,
                                  data=data, norm_stats=norm)
        steps = int(budget_f.value)
        st.log(f"fused step {step_s:.3f} s -> {steps} steps for every model")
    except Exception as exc:   # the uni-modal lane still runs, on its time caps
        entries["fused"] = {"status": "failed", "error": f"{exc.__class__.__name__}: {exc}"[:300]}
        st.log(f"training fused FAILED: {entries['fused']['error']}")
    ctx = multiprocessing.get_context("spawn")
    recv, send = ctx.Pipe(duplex=False)
    lane = dict(job, threads=t_lane, steps=steps, caps=plan.unimodal_cap_s, t0=st.t0)
    proc = ctx.Process(target=_unimodal_lane, args=(lane, send), name="demo-lane-2", daemon=True)
    proc.start()
    send.close()
    if steps:
        entries["fused"] = train_learned(job, "fused", run_context.Budget("steps", steps, cap_s=plan.fused_s * 1.1),
                                         st, progress, data, norm)
    t = time.perf_counter()
    got: dict = {}
    try:   # the pipe also wakes the poll when lane 2 dies without sending (EOF)
        if recv.poll(sum(plan.unimodal_cap_s.values()) + 120.0):
            got = recv.recv()
    except EOFError:
        pass
    if not got:
        proc.terminate()
    proc.join(timeout=30)
    st.durations["wait for lane 2"] = time.perf_counter() - t
    torch.set_num_threads(n_threads)
    for name in ("lidar_only", "imu_only"):
        entries[name] = got.get(name) or {"status": "failed",
                                          "error": f"lane 2 ended without a result (exit code {proc.exitcode})"}
    return entries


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
        both = length_pairs(f_all, m["all"])
        worse = [k for k, (a, b) in both.items() if not a < b]
        if worse and len(worse) < len(both):
            parts.append(f"does NOT beat it on the {', '.join(worse)} m segments")
        out.append(f"- fused vs **{LABELS.get(name, name)}**: " + "; ".join(parts))
    return out


def length_pairs(a: dict, b: dict) -> dict[str, tuple[float, float]]:
    """{length: (t_rel of a, t_rel of b)} over the segment lengths both have (pooled ``all`` entries)."""
    out = {}
    for k, v in (a.get("per_length") or {}).items():
        w = (b.get("per_length") or {}).get(k)
        if w and v["segments"] and w["segments"] and math.isfinite(v["t_rel"]) and math.isfinite(w["t_rel"]):
            out[k] = (v["t_rel"], w["t_rel"])
    return out


def _per_length(method: dict) -> dict:
    """A method's pooled per-length entries {"100": {"t_rel", "r_rel", "segments"}, ...}."""
    return method["all"].get("per_length") or {}


def _first_method(result: dict) -> dict:
    """Every method is scored on the same segments: the first one's counts stand for all."""
    return result["methods"][next(iter(result["methods"]))]


def length_table(result: dict) -> str:
    """Pooled t_rel (%) per devkit segment length, one row per method, and the segment counts."""
    first = _per_length(_first_method(result))
    rows = [[LABELS.get(n, n), *[fmt(_per_length(m)[k]["t_rel"], "{:.2f}") if k in _per_length(m) else "-"
                                 for k in first]] for n, m in result["methods"].items()]
    rows.append(["segments", *[str(v["segments"]) for v in first.values()]])
    return markdown_table(["t_rel % over", *[f"{k} m" for k in first]], rows)


def missing_lengths(result: dict) -> list[str]:
    """Devkit segment lengths with no segment in any test world (the worlds are shorter)."""
    return [k for k, v in _per_length(_first_method(result)).items() if not v["segments"]]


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
        seg = {s: _first_method(res)["sequences"][s]["segments"] for s in res["sequences"]}
        gone = missing_lengths(res)
        absent = "" if not gone else (f" **No test world is long enough for the {', '.join(gone)} m segments**, so "
                                      + ("there is no t_rel." if len(gone) == len(res["lengths"])
                                         else "t_rel averages the shorter ones only."))
        sections.append(Section("Metrics on the unseen test worlds", (
            "t_rel (%) and r_rel (deg/100 m): KITTI devkit over 100-800 m segments (KITTI segments per "
            f"sequence: {', '.join(f'{s}: {n}' for s, n in seg.items())}); ATE: RMSE (m) without alignment; "
            "RPE: frame-to-frame RMSE (m, deg). Computed by `tfodom evaluate` (full tables: "
            f"`{_rel(out / 'eval' / 'metrics.md', out)}`).{absent}\n\n" + metrics_tables(res)
            + "\nBy segment length, pooled over the test worlds: a strapdown integration drifts quadratically "
            "in time, learned frame-to-frame odometry about linearly, so their order can change with the "
            "length.\n\n" + length_table(res))))
        sections.append(Section("Where the fused model stands",
                                "Pooled over the test worlds (computed, not written by hand):\n\n"
                                + "\n".join(comparisons(res))))
        traj = [(out / "eval" / "plots" / f"{s}_trajectory.png", f"Sequence {s}: every method against ground truth")
                for s in res["sequences"]]
        traj.append((out / "eval" / "plots" / "all_errors_vs_length.png", "Errors against segment length, pooled"))
        sections.append(Section("Trajectories", "", traj))
    if state.get("curves"):
        sections.append(Section("Training curves", "Loss per optimiser step (train, smoothed) and per epoch "
                                "(validation world); right: validation t_rel (watched; every model predicts with its last checkpoint).",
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
        why = ("\n\nThe errors are the f2f errors; the network's one log-variance per axis weighs the pair's f2f "
               "error and its window-accumulated f2g error together (paper eq. 19-21), so exp(s) estimates their "
               "sum and is expected to be wider than the f2f error alone.")
        sections.append(Section("Uncertainty of the fused model", "\n".join(lines) + why, imgs))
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
    rel = state.get("reliance")
    if rel:
        from transfusionodom import reliance

        sections.append(Section("Which input the fused model follows", (
            "Every test pair predicted as recorded, with the LiDAR held still (frame i+1's maps replaced by "
            "frame i's) and with the IMU at its training mean; slope of each predicted axis on the true one "
            "(`tfodom reliance`, computed after the fact, nothing chosen on it):\n\n" + reliance.markdown(rel)
            + "\n" + "\n".join(f"- {line}" for line in reliance.summary_lines(rel)))))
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
             f"- Machine: {run_context.machine_line(prov)}. Timings are wall-clock on a shared machine.",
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

# The test worlds are as long as a short KITTI sequence (06, 07: 1101 frames) and longer than
# 800 m: the devkit's t_rel averages segments of 100, 200, ..., 800 m, and a world shorter than
# 800 m has none of the longer ones (400 frames, 250-350 m, gave only 100-300 m segments). At 1300
# frames the town worlds drive 790-1310 m (seeds 1, 7, 1007, 4242; 7 worlds each). Validation
# stays at 400 frames: it is predicted every epoch to watch the training.
TEST_FRAMES = 1300
VAL_FRAMES = 400


def default_spec() -> SimSpec:
    return SimSpec(n_train=16, n_val=1, n_test=2, frames_train=300, frames_test=TEST_FRAMES,
                          frames_val=VAL_FRAMES, seed=7, columns=512)



def demo(out: Path, minutes: float = 15.0, fresh: bool = False, base: str = "small", spec: SimSpec | None = None,
         progress: bool = True, attention_pairs: int = 40, extra_overrides=(), threads: int | None = None,
         lanes: int | None = None) -> dict:
    """Run the demo into ``out``; returns the state written to ``out/demo.json``."""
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
    if fresh:
        for sub in ("data", "runs", "pred", "eval", "uncertainty", "attention"):
            shutil.rmtree(out / sub, ignore_errors=True)

    data, split, reused = st.run("simulate worlds", simulate_dataset, out / "data", spec, progress)
    if reused:
        st.log(f"reused the simulated dataset in {data} (spec.json matches; --fresh re-simulates)")
    meta = json.loads((Path(data) / "dataset.json").read_text())
    lengths = {s: meta["sequences"][s].get("path_length_m") for s in split.all() if s in meta["sequences"]}
    state["data_text"] = (f"simulated town worlds (`{data}`), LiDAR {spec.lidar} with {spec.columns} columns + "
                          f"100 Hz IMU; train {', '.join(split.train)} ({spec.frames_train} frames each) and "
                          f"validation {', '.join(split.val)} ({spec.val_frames()} frames), seed {spec.seed}; unseen test {', '.join(split.test)} "
                          f"({spec.frames_test} frames, seed {spec.seed + TEST_SEED_OFFSET}); path lengths "
                          + ", ".join(f"{s}: {v:.0f} m" for s, v in lengths.items() if v is not None) + ".")
    st.log(state["data_text"])
    split = usable_split(data, split, log=st.log)

    cfg_f, _ = learned_config("fused", base, split, data, extra_overrides)
    state["overrides"] = [*cases.cpu_overrides(), *DEMO_OVERRIDES, *extra_overrides]
    st.run("pre-process (cache)", cases.ensure_cache, cfg_f, split.all(), progress)
    reserve = reserve_seconds(spec.n_test * spec.frames_test, attention_pairs, budget_s)
    plan = plan_budget(budget_s, st.elapsed(), reserve, lanes)
    state["plan"] = "Plan: " + plan.describe() + "."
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

    # predictions
    pred_root = out / "pred"
    pred_dirs: dict[str, Path] = {}
    for name, ck in ckpts.items():
        try:
            st.run(f"predict {name}", cases.predict_case, ck, data, split.test, pred_root / name, progress)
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
    if "fused" in ckpts:
        try:
            from transfusionodom.reliance import reliance_report

            state["reliance"] = st.run("input reliance", reliance_report, ckpts["fused"], data, split.test,
                                       out / "reliance")
        except Exception as exc:
            state["failures"].append(f"reliance: {exc.__class__.__name__}: {exc}"[:300])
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
    p.add_argument("--frames", type=int, default=300, help="frames per training world (default 300)")
    p.add_argument("--val-frames", type=int, default=VAL_FRAMES,
                   help=f"frames of the validation world (default {VAL_FRAMES}, about 250-350 m)")
    p.add_argument("--test-frames", type=int, default=TEST_FRAMES,
                   help=f"frames per test world (default {TEST_FRAMES}, about 800-1300 m: the KITTI devkit's "
                        "longest segment is 800 m)")
    p.add_argument("--columns", type=int, default=512,
                   help="simulated LiDAR columns per revolution (default 512: 2 points per pixel column of "
                        "the small config's 256-wide image; KITTI's HDL-64 has ~2000)")
    p.add_argument("--seed", type=int, default=7, help="seed of the training worlds (test worlds: seed + 1000)")
    p.add_argument("--attention-pairs", type=int, default=40, help="pairs analysed for the attention figures")
    p.add_argument("--threads", type=int, default=0,
                   help="torch threads (default 0: all cores on an idle machine, 1 when another process keeps a "
                        "core busy)")
    p.add_argument("--lanes", type=int, choices=(1, 2), default=None,
                   help="2: train the uni-modal baselines in a second process beside the fused model, half the "
                        "threads each (default when there are >= 2 threads); 1: one model after another")
    p.add_argument("--no-progress", action="store_true", help="no progress bars (stage lines only)")
    p.add_argument("overrides", nargs="*", help="config overrides key=value for the learned models")


def run(args: argparse.Namespace) -> int:
    if args.minutes <= 0:
        raise UserError(f"--minutes {args.minutes} must be positive")
    if args.train_worlds < 1 or min(args.frames, args.val_frames, args.test_frames) < 12:
        raise UserError("--train-worlds >= 1, --frames, --val-frames and --test-frames >= 12 are needed")
    for ov in args.overrides:
        if "=" not in ov:
            raise UserError(f"override {ov!r} is not key=value")
    spec = SimSpec(n_train=args.train_worlds, n_val=1, n_test=2, frames_train=args.frames,
                          frames_test=args.test_frames, frames_val=args.val_frames, seed=args.seed,
                          columns=args.columns)
    state = demo(args.out, args.minutes, args.fresh, args.config, spec, not args.no_progress,
                 args.attention_pairs, args.overrides, args.threads, args.lanes)
    return 0 if "fused" in state.get("training", {}) and state["training"]["fused"]["status"] == "ok" else 1
