"""The demo's report: ``OUT/report.md`` + ``OUT/report.html``, a function of the results JSON alone.

:func:`build_report` takes the run's ``demo.json`` document (with the evaluation of
``eval/metrics.json`` under ``"evaluation"``) and reads nothing else but the figures it embeds;
:func:`load_results` reads both files back, so :func:`rebuild_report` (``tfodom demo
--report-only RUN_DIR``) writes the report a finished run wrote, without running anything again.
The tables and statements in it are computed by :mod:`.findings`.
"""

from __future__ import annotations

import json
from pathlib import Path

from transfusionodom.demo.findings import (calibration_fit_text, calibration_word, coinciding_rows, comparisons, first_method,
                                           gate_lines, length_table, lidar_checks, metrics_tables, missing_lengths,
                                           prior_checks, uncertainty_table)
from transfusionodom.demo.plan import LABELS
from transfusionodom.demo.real import real_text
from transfusionodom.errors import UserError
from transfusionodom.evaluation.report import Section, fmt, markdown_table, write_report
from transfusionodom.experiments.run_context import machine_line
from transfusionodom.interpret import reliance


def gate_text(gates: dict) -> str:
    """The report's lines on how much of each learned correction the held-out gate kept ('' without one)."""
    lines = gate_lines(gates)
    return ("" if not lines else "\n\nHow much of each learned correction is kept: per axis, the least-squares fraction "
            "that explains what the priors alone miss on the validation world, fitted after training "
            "(`calibration.correction_gate`; 0 = the decoders add nothing there, 1 = all of their correction):\n\n"
            + "\n".join(lines))


def _rel(p: Path, base: Path) -> str:
    try:
        return str(Path(p).resolve().relative_to(base.resolve()))
    except ValueError:
        return str(p)


def build_report(out: Path, state: dict) -> tuple[Path, Path]:
    """Write ``out/report.md`` and ``out/report.html`` from ``state``: the ``demo.json`` document
    with the evaluation (``eval/metrics.json``) under ``"evaluation"`` (:func:`load_results`)."""
    sections = []
    res = state.get("evaluation")
    prov = state["provenance"]
    if res:
        seg = {s: first_method(res)["sequences"][s]["segments"] for s in res["sequences"]}
        gone = missing_lengths(res)
        absent = "" if not gone else (f" **No test world is long enough for the {', '.join(gone)} m segments**, so "
                                      + ("there is no t_rel." if len(gone) == len(res["lengths"])
                                         else "t_rel averages the shorter ones only."))
        sections.append(Section("Metrics on the unseen test worlds", (
            "t_rel (%) and r_rel (deg/100 m): KITTI devkit over 100-800 m segments (KITTI segments per "
            f"sequence: {', '.join(f'{s}: {n}' for s, n in seg.items())}); ATE: RMSE (m) without alignment; "
            "RPE: frame-to-frame RMSE (m, deg). Computed by `tfodom evaluate` (full tables: "
            f"`{_rel(out / 'eval' / 'metrics.md', out)}`).{absent}\n\n" + metrics_tables(res)
            + "\n" + coinciding_rows(res) + "\n\nBy segment length, pooled over the test worlds: a strapdown integration drifts quadratically "
            "in time, learned frame-to-frame odometry about linearly, so their order can change with the "
            "length.\n\n" + length_table(res))))
        sections.append(Section("Where the fused model stands",
                                "Pooled over the test worlds (computed, not written by hand):\n\n"
                                + "\n".join(comparisons(res))
                                + "\n\nDoes the LiDAR carry the motion? The project's acceptance checks, computed "
                                  "from this run:\n\n" + "\n".join(lidar_checks(res, state.get("reliance")))
                                + "\n\nDoes the learned part earn its place? Each model against its own fitted "
                                  "priors alone (the same model with its decoders' motion correction switched "
                                  "off, `tfodom predict --priors-only`), computed from this run:\n\n"
                                + "\n".join(prior_checks(res)) + gate_text(state.get("gates") or {})))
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
        lines = [f"- {s}: {v['n']} pairs, errors inside the calibrated 1/2/3 sigma: {100 * v['inside']['1']:.0f} / "
                 f"{100 * v['inside']['2']:.0f} / {100 * v['inside']['3']:.0f} % (Gaussian 68 / 95 / 99.7), "
                 f"NLL {v['nll']:.2f}; {calibration_word(v['inside']['1'])}" for s, v in unc.items()]
        for s, v in unc.items():
            d = v.get("drift")
            if d:
                lines.append(f"- {s}: the chained position error lies inside 1x / 2x the predicted drift envelope "
                             f"on {100 * d['inside_1x']:.0f} / {100 * d['inside_2x']:.0f} % of frames (end: error "
                             f"{d['final_error_m']:.2f} m, envelope {d['final_envelope_m']:.2f} m)")
        for s, v in unc.items():
            off = v.get("offset")
            if off:
                lines.append(f"- {s}: mean f2f error / its RMS (1 = a constant offset): "
                             + ", ".join(f"{a} {x:+.2f}" for a, x in off.items()))
        imgs = []
        for s in unc:
            imgs += [(out / "uncertainty" / f"{s}_uncertainty.png", f"Sequence {s}: f2f error and predicted ±1σ"),
                     (out / "uncertainty" / f"{s}_calibration.png", f"Sequence {s}: calibration"),
                     (out / "uncertainty" / f"{s}_reliability.png", f"Sequence {s}: reliability, raw vs calibrated")]
            if unc[s].get("drift"):
                imgs.append((out / "uncertainty" / f"{s}_drift.png", f"Sequence {s}: error vs predicted drift envelope"))
        table, checks = uncertainty_table(unc)
        why = ("\n\nThe errors are the f2f errors; the network's one log-variance per axis weighs the pair's f2f "
               "error and its window-accumulated f2g error together (paper eq. 19-21), so the raw exp(s) estimates "
               "their sum and is wider than the f2f error alone. The calibrated sigmas map it per axis through the "
               "checkpoint's calibration, fitted after training (`calibration.method`, default a monotone map from "
               "the raw to the calibrated sigma; `tfodom calibrate`, docs/interpretability.md)"
               + calibration_fit_text(state.get("overrides") or []) + " An axis whose mean "
               "error is near +-1 of its RMS errs by an offset that stays through the world (for rotations: the "
               "gyro's bias over the scan interval; the prediction removes a running estimate of it, from the "
               "model's own ICP, on the axes of `calibration.bias_axes`, all three by default; what is left of "
               "an offset is the ICP's own, per world); a per-pair sigma cannot "
               "cover offsets that differ between worlds. Rotation errors grow in sharp turns, which the raw "
               "sigma does not show, so the calibrated "
               "variances of `calibration.turn_axes` (roll, pitch, yaw) also grow with the pair's predicted "
               "yaw, as (kappa yaw)^2 with kappa fitted on the training worlds that turn most. The drift envelope propagates the pair covariances "
               "and, where the calibration has one (`sequence_var`, a model with both priors), an error shared "
               "by all pairs of a world, whose drift grows linearly with the pairs where independent errors' "
               "grows as the square root; its size is the ICP's offsets between the training and validation "
               "worlds.")
        body = "\n".join(lines) + why
        if table:
            body += ("\n\nPer axis, pooled over the test worlds (computed):\n\n" + table + "\n"
                     + "\n".join(f"- {c}" for c in checks))
        sections.append(Section("Uncertainty of the fused model", body, imgs))
    if state.get("real"):
        real = state["real"]
        what = {"trajectory": "every method against the OXTS ground truth", "rpe": "frame-to-frame RPE"}
        imgs = [(out / p, f"Real drive {real.get('name', '')}: "
                          + what.get(Path(p).stem.split("_", 1)[-1], Path(p).stem)) for p in real.get("figures", [])]
        sections.append(Section("Real KITTI drive", real_text(real), imgs))
    att = state.get("attention")
    if att:
        adir = out / "attention"
        imgs = [(adir / "attention_matrices.png", "Attention matrices T1..T4 (paper Fig. 10)"),
                (adir / "cross_attention.png", "Cross-attention statistics (paper's table)"),
                (adir / "smaf.png", "SMAF masks against the frame (paper Fig. 8a)")]
        imgs += [(adir / name, f"Attention overlay {Path(name).stem[8:]} (paper Fig. 11)")
                 for name in state.get("attention_overlays", [])]
        body = state.get("attention_table", "")
        txt = (f"Pairs {att['frames'][0]}-{att['frames'][1]} of test world {state['attention_seq']}, by "
               f"`tfodom attention`. Cross-attention statistics (the paper's table):\n\n{body}")
        sections.append(Section("Attention inside the fusion", txt, imgs))
    rel = state.get("reliance")
    if rel:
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
             f"- Machine: {machine_line(prov)}. Timings are wall-clock on a shared machine.",
             "- The paper trained 250 epochs on KITTI with a GV100; this is a CPU-minutes demo on simulated worlds: "
             "the numbers show the pipeline and the relative standing of the methods, not the paper's accuracy."]
    sections.append(Section("Scale, training and timings", "\n".join(scale) + "\n\n"
                            + markdown_table(["model", "status", "steps", "step budget", "epochs", "train s", "s/step",
                                              "checkpoint"], rows)
                            + "\n" + markdown_table(["stage", "seconds"],
                                                    [[k, f"{v:.1f}"] for k, v in state["stages"].items()])
                            + f"\nTotal wall time: {state.get('report_total_s', state['total_s']):.0f} s "
                            f"(budget {state['budget_s']:.0f} s). "
                            + state.get("plan", "")))
    failures = state.get("failures") or []
    if failures:
        sections.append(Section("What failed", "\n".join(f"- {f}" for f in failures)))
    intro = ("TransFusionOdom end to end on simulated LiDAR + IMU worlds: simulate, pre-process, train, predict, "
             "baselines, evaluate. Produced by `tfodom demo`; numbers are recomputed on every run.")
    return write_report(out, "TransFusionOdom demo report", sections, intro)


def attention_report_parts(adir: Path) -> dict:
    """What the report shows of ``tfodom attention``'s output in ``adir``, for ``demo.json``: the
    cross-attention table (markdown, without its title) and up to four overlay file names."""
    table = adir / "cross_attention.md"
    return {"attention_table": table.read_text().split("\n", 1)[1].strip() if table.is_file() else "",
            "attention_overlays": [p.name for p in sorted(adir.glob("overlay_*.png"))[:4]]}


def _nan_for_null(x):
    """JSON ``null`` back to NaN in a tree of metrics (the JSON writers turn NaN into ``null``)."""
    if isinstance(x, dict):
        return {k: _nan_for_null(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_nan_for_null(v) for v in x]
    return float("nan") if x is None else x


def load_results(run_dir: Path) -> dict:
    """The report's input from a demo run folder: ``demo.json``, with ``eval/metrics.json`` under
    ``"evaluation"`` when the run evaluated anything (``metrics_all`` present).

    Raises:
        UserError: ``run_dir`` is not a folder, or its ``demo.json`` / ``eval/metrics.json`` is
            missing or not JSON.
    """
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise UserError("not a demo run folder (not found)", run_dir)

    def read(path: Path) -> dict:
        if not path.is_file():
            raise UserError("not a finished demo run: no such file", path)
        try:
            doc = json.loads(path.read_text())
        except (ValueError, UnicodeDecodeError) as exc:
            raise UserError(f"not valid JSON ({exc.__class__.__name__})", path) from None
        if not isinstance(doc, dict):
            raise UserError("not a JSON object", path)
        return doc

    state = read(run_dir / "demo.json")
    for key in ("provenance", "budget_s", "total_s", "stages"):
        if key not in state:
            raise UserError(f"demo.json has no {key!r}: not written by tfodom demo", run_dir / "demo.json")
    for key in ("uncertainty", "reliance"):
        if state.get(key):
            state[key] = _nan_for_null(state[key])
    real = state.get("real")
    if isinstance(real, dict):   # its metrics back to NaN, its absent coverage left None
        for part in (real, real.get("scan_clock") or {}):
            for key in ("methods", "coverage"):
                if part.get(key):
                    part[key] = _nan_for_null(part[key])
    if "metrics_all" in state:
        res = read(run_dir / "eval" / "metrics.json")
        res["methods"] = _nan_for_null(res.get("methods", {}))
        state["evaluation"] = res
    return state


def rebuild_report(run_dir: Path) -> tuple[Path, Path]:
    """``tfodom demo --report-only RUN_DIR``: rewrite the report of a finished run from its JSON."""
    return build_report(Path(run_dir), load_results(run_dir))
