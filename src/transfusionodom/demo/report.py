"""The demo's report: ``OUT/report.md`` + ``OUT/report.html``, a function of the results JSON alone.

:func:`build_report` takes the run's ``demo.json`` document (with the evaluation of
``eval/metrics.json`` under ``"evaluation"``) and reads nothing else but the figures it embeds;
:func:`load_results` reads both files back, so :func:`rebuild_report` (``tfodom demo
--report-only RUN_DIR``) writes the report a finished run wrote, without running anything again.
Also here: the computed statements of where the fused model does or does not beat a baseline
(:func:`comparisons`), the per-length table and the calibration words.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from transfusionodom.demo.plan import LABELS
from transfusionodom.errors import UserError
from transfusionodom.experiments.run_context import machine_line
from transfusionodom.evaluation.report import Section, fmt, markdown_table, write_report


def mean_ate(result: dict, name: str) -> float:
    """A method's ATE RMSE (m) averaged over the test worlds; NaN when the method is absent."""
    m = result["methods"].get(name)
    return float(np.mean([m["sequences"][s]["ate_rmse"] for s in result["sequences"]])) if m else float("nan")


def comparisons(result: dict, fused: str = "fused") -> list[str]:
    """Statements 'fused beats / does not beat X' on pooled t_rel and mean ATE over the test worlds."""
    methods = result["methods"]
    if fused not in methods:
        return ["The fused model has no prediction (its training or prediction failed)."]
    out = []
    f_all = methods[fused]["all"]
    f_ate = mean_ate(result, fused)
    for name, m in methods.items():
        if name == fused:
            continue
        ate = mean_ate(result, name)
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


def lidar_checks(result: dict, rel: dict | None) -> list[str]:
    """The checks of "the LiDAR must carry the motion", computed from this run: each line says the
    figures and whether it holds (pooled t_rel and mean ATE over the test worlds; the reliance slopes)."""
    methods = result["methods"]

    def t(name):
        v = methods.get(name, {}).get("all", {}).get("t_rel")
        return float(v) if v is not None and math.isfinite(float(v)) else float("nan")

    def word(ok: bool) -> str:
        return "**holds**" if ok else "**does not hold**"

    lines = []
    lo, io, fu = t("lidar_only"), t("imu_only"), t("fused")
    lines.append(f"- learned LiDAR-only t_rel <= 10 %: {lo:.2f} % — {word(lo <= 10.0)}")
    best_uni = min(lo, io)
    lines.append(f"- fused t_rel < 0.8 x min(LiDAR-only, IMU-only) = {0.8 * best_uni:.2f} %: {fu:.2f} % — "
                 f"{word(fu < 0.8 * best_uni)}")
    beaten = [n for n in ("zero", "constant-velocity", "imu") if n in methods]
    ok = all(fu < t(n) and mean_ate(result, "fused") < mean_ate(result, n) for n in beaten)
    lines.append(f"- fused beats {', '.join(LABELS.get(n, n) for n in beaten)} on t_rel and ATE — {word(ok)}")
    if rel and "LiDAR still" in rel.get("variants", {}):
        a, b = rel["variants"]["as recorded"]["x"]["slope"], rel["variants"]["LiDAR still"]["x"]["slope"]
        cut = 1.0 - b / a if a else float("nan")
        lines.append(f"- holding the LiDAR still cuts the fused forward-motion slope by >= 50 %: {a:.2f} -> {b:.2f} "
                     f"({100 * cut:.0f} %) — {word(cut >= 0.5)}")
    if "kiss-icp" in methods:
        k = t("kiss-icp")
        lines.append(f"- stretch: fused t_rel <= 3 x KISS-ICP's ({3 * k:.2f} %): {fu:.2f} % — {word(fu <= 3 * k)}")
    return lines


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


def pooled_uncertainty(unc: dict, kind: str) -> dict | None:
    """Coverage and NLL per axis pooled over the test worlds (weighted by their pairs) from the
    demo's ``uncertainty`` entries; ``kind`` is ``calibrated`` or ``raw``; None when absent."""
    from transfusionodom.interpret.uncertainty import AXES

    entries = [v for v in unc.values() if v.get(kind)]
    if not entries or len(entries) != len(unc):
        return None
    n = np.array([v["n"] for v in entries], dtype=np.float64)
    w = n / n.sum()
    out = {"n": int(n.sum()), "inside": {}, "nll": {}}
    for a in AXES:
        out["inside"][a] = {k: float(sum(wi * v[kind]["inside"][a][k] for wi, v in zip(w, entries)))
                            for k in ("1", "2", "3")}
        out["nll"][a] = float(sum(wi * v[kind]["nll"][a] for wi, v in zip(w, entries)))
    return out


def uncertainty_table(unc: dict) -> tuple[str, list[str]]:
    """The raw vs calibrated coverage and NLL table per axis (pooled over the test worlds) and the
    computed statements of the issue's acceptance check (coverage ranges, NLL lower)."""
    from transfusionodom.interpret.uncertainty import AXES, COVERAGE_RANGES

    cal, raw = pooled_uncertainty(unc, "calibrated"), pooled_uncertainty(unc, "raw")
    if cal is None:
        return "", []

    def cov(c, a):
        return " / ".join(f"{100 * c['inside'][a][k]:.1f}" for k in ("1", "2", "3"))

    rows = [[a, cov(raw, a) if raw else "-", cov(cal, a), fmt(raw["nll"][a], "{:.3f}") if raw else "-",
             fmt(cal["nll"][a], "{:.3f}")] for a in AXES]
    table = markdown_table(["axis", "raw inside 1/2/3 σ %", "calibrated inside 1/2/3 σ %", "raw NLL", "calibrated NLL"],
                           rows)
    lines = []
    ranges = ", ".join(f"{100 * lo:g}-{100 * hi:g}" for lo, hi in COVERAGE_RANGES.values())
    bad = [f"{a} {k}σ {100 * cal['inside'][a][k]:.1f} %" for a in AXES for k, (lo, hi) in COVERAGE_RANGES.items()
           if not lo <= cal["inside"][a][k] <= hi]
    lines.append(f"Calibrated 1 / 2 / 3 σ coverage within {ranges} % on every axis: "
                 + ("**yes**" if not bad else f"**no** (outside: {', '.join(bad)})") + f" ({cal['n']} test pairs).")
    if raw:
        worse = [a for a in AXES if not cal["nll"][a] < raw["nll"][a]]
        lines.append("Calibrated NLL lower than the raw one on every axis: "
                     + ("**yes**" if not worse else f"**no** (not on {', '.join(worse)})") + ".")
    else:
        lines.append("No raw sigmas (NN_sigma_raw.txt) in the predictions: the raw vs calibrated comparison is missing.")
    return table, lines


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


def calibration_fit_text(overrides) -> str:
    """Where the demo's calibration was fitted and how its bins are set, from its ``calibration.*`` overrides."""
    kv = dict(o.split("=", 1) for o in overrides if str(o).startswith("calibration.") and "=" in str(o))
    q = float(kv.get("calibration.bin_quantile", 0.0))
    where = ("every pair of the training and validation worlds (`calibration.fit_on=train+val`)"
             if kv.get("calibration.fit_on") == "train+val" else "the validation world's pairs")
    how = (f"each bin of the map set by its {100 * q:.2f} % quantile of |error| (`calibration.bin_quantile`), so "
           "that the few pairs where the model fails do not widen it for the rest" if q > 0
           else "each bin of the map set by its RMS error")
    return f", here on {where}, {how}."


def build_report(out: Path, state: dict) -> tuple[Path, Path]:
    """Write ``out/report.md`` and ``out/report.html`` from ``state``: the ``demo.json`` document
    with the evaluation (``eval/metrics.json``) under ``"evaluation"`` (:func:`load_results`)."""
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
                                + "\n".join(comparisons(res))
                                + "\n\nDoes the LiDAR carry the motion? The project's acceptance checks, computed "
                                  "from this run:\n\n" + "\n".join(lidar_checks(res, state.get("reliance")))))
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
        from transfusionodom.interpret import reliance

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
    if "metrics_all" in state:
        res = read(run_dir / "eval" / "metrics.json")
        res["methods"] = _nan_for_null(res.get("methods", {}))
        state["evaluation"] = res
    return state


def rebuild_report(run_dir: Path) -> tuple[Path, Path]:
    """``tfodom demo --report-only RUN_DIR``: rewrite the report of a finished run from its JSON."""
    return build_report(Path(run_dir), load_results(run_dir))
