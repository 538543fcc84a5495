"""The demo's real section (``tfodom demo --real DRIVE_DIR``): the run's models on a real KITTI raw drive.

:func:`run_real` imports the drive as KITTI ships it (``tfodom import kitti-raw``, into ``OUT/real/data``),
predicts it with every learned model of the run, with each model's fitted priors alone (the decoders'
correction switched off: ``tfodom predict --priors-only``) and with KISS-ICP, evaluates ATE and the
frame-to-frame RPE (a short drive has no KITTI devkit segment) and the fused model's calibrated sigmas
there, and returns what the report needs for ``demo.json``. The same predictions are also evaluated against
the devkit poses re-timed to the scans' clock (:mod:`transfusionodom.evaluation.gt_clock`: a sync drive's OXTS
stamps are 90-120 ms apart, its scans evenly spaced), reported beside the devkit figures, which stay the ones
the acceptance lines use. Nothing is fitted or chosen on the drive.

:func:`real_table` and :func:`real_checks` turn that entry into the report's table and the issue's
acceptance lines (computed, each held or not); :func:`default_drive` is the drive ``tfodom demo`` takes
when none is named. Both this section and the test worlds predict with
:func:`transfusionodom.experiments.cases.predict_case`.
"""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import numpy as np

from transfusionodom.axes import AXES
from transfusionodom.demo.findings import word
from transfusionodom.demo.plan import LABELS, REAL_PRIOR_ROWS
from transfusionodom.evaluation.baselines import write_baseline
from transfusionodom.evaluation.evaluate import evaluate_dirs
from transfusionodom.evaluation.gt_clock import FITTED, write_retimed
from transfusionodom.evaluation.report import fmt, markdown_table
from transfusionodom.inference.checkpoint import load_module
from transfusionodom.experiments.cases import predict_case
from transfusionodom.inference.outputs import read_sigmas
from transfusionodom.inference.runner import has_priors
from transfusionodom.interpret import uncertainty
from transfusionodom.io.formats import read_calib
from transfusionodom.io.importers.kitti_raw import import_kitti_raw
from transfusionodom.io.kitti_raw import read_raw_drive
from transfusionodom.uncertainty.reference_noise import who_errs, with_reference

SEQ = "00"
SHARED_DRIVES = Path(__file__).resolve().parents[3].parent / "shared" / "data" / "kitti-raw"
"""Where ``tfodom demo`` looks for a drive when ``--real`` names none: ``../shared/data/kitti-raw`` beside
the repository (a source checkout)."""
SLACK = 1.01
"""The issue's 1 % slack on the real drive's comparisons with the learned models and the priors."""
COVERAGE_1SIGMA, COVERAGE_2SIGMA = (0.45, 0.85), 0.85
"""The real drive's calibrated-coverage acceptance: 45-85 % of the errors inside 1 sigma, >= 85 % inside 2."""
HAT = ("lidar_only_prior", "kiss-icp")
"""The two odometries of the three-cornered hat beside the ground truth: the ICP alone and KISS-ICP."""


def default_drive(root: Path = SHARED_DRIVES) -> Path | None:
    """The first KITTI raw drive (``DATE/DATE_drive_NNNN_sync``) under ``root``, None when there is none."""
    root = Path(root)
    if not root.is_dir():
        return None
    drives = sorted(p for p in root.glob("*/*_drive_*_sync") if (p / "velodyne_points").is_dir())
    return drives[0] if drives else None


def drive_scans(drive: Path) -> int:
    """The scans of ``drive``, read as a KITTI raw drive (scans, OXTS, calibration): checked before the
    demo runs for minutes, and what the time plan reserves for.

    Raises:
        UserError: not a KITTI raw drive (:func:`transfusionodom.io.kitti_raw.read_raw_drive`).
    """
    return len(read_raw_drive(Path(drive)).scan_files)


def run_real(drive: Path, out: Path, checkpoints: dict[str, Path], log=print) -> dict:
    """The real section into ``out/real``: import, predict (models, priors alone, KISS-ICP), evaluate.

    Returns the ``demo.json`` entry: ``drive``, ``frames``, ``path_length_m``, ``methods`` ({name: ATE,
    RPE translation / rotation}), ``coverage`` (the fused model's sigmas on the drive), ``figures``,
    ``failures`` (a method that failed is named there and left out), and ``scan_clock`` (when the drive
    has raw stamps: :func:`transfusionodom.evaluation.gt_clock.write_retimed`'s summary with the same
    ``methods`` and ``coverage`` against the devkit poses re-timed to the scans' clock).
    """
    out = Path(out)
    root = out / "real"
    shutil.rmtree(root, ignore_errors=True)
    data = root / "data"
    prov = import_kitti_raw(Path(drive), data, seq=SEQ, progress=False)
    entry: dict = {"drive": str(Path(drive).resolve()), "name": f"{prov['drive']}_{prov['kind']}",
                   "frames": int(prov["frames"]), "failures": [], "coverage": None, "figures": []}
    preds: dict[str, Path] = {}
    for name, ck in checkpoints.items():
        try:
            module = load_module(ck)
            row = REAL_PRIOR_ROWS.get(name) if has_priors(module) else None   # its priors alone, in the same pass
            preds[name] = predict_case(ck, data, [SEQ], root / "pred" / name, module=module,
                                       priors_out=None if row is None else root / "pred" / row)
            if row is not None:
                preds[row] = root / "pred" / row
        except Exception as exc:   # one model failing must not lose the others
            entry["failures"].append(f"{name}: {exc.__class__.__name__}: {exc}"[:300])
            log(f"real drive: {name} FAILED: {exc}")
    try:
        write_baseline("kiss-icp", data, [SEQ], root / "pred" / "kiss-icp", log=log)
        preds["kiss-icp"] = root / "pred" / "kiss-icp"
    except Exception as exc:
        entry["failures"].append(f"kiss-icp: {exc.__class__.__name__}: {exc}"[:300])
    if not preds:
        return entry
    res = evaluate_dirs(data / "poses", preds, [SEQ], root / "eval")
    entry["path_length_m"] = float(res["path_length_m"][SEQ])
    entry["methods"] = _methods(res)
    plots = root / "eval" / "plots"   # the report's figures, relative to ``out`` (a moved run still finds them)
    entry["figures"] = [str(p.relative_to(out)) for p in (plots / f"{SEQ}_trajectory.png", plots / f"{SEQ}_rpe.png")
                        if p.is_file()]
    entry["coverage"] = _coverage(preds, data / "poses", root / "uncertainty", entry["failures"])
    entry["who_errs"] = _who_errs(preds, data, data / "poses", entry["failures"])
    _add_reference_coverage(entry["coverage"], entry["who_errs"], root / "uncertainty")
    clock = write_retimed(data, SEQ, data / "poses_scan_clock")
    if clock is not None:   # the same predictions against the devkit poses re-timed to the scans' clock
        res = evaluate_dirs(data / "poses_scan_clock", preds, [SEQ], root / "eval_scan_clock", plots=False)
        entry["scan_clock"] = sc = {**clock, "methods": _methods(res),
                                    "coverage": _coverage(preds, data / "poses_scan_clock",
                                                          root / "uncertainty_scan_clock", entry["failures"]),
                                    "who_errs": _who_errs(preds, data, data / "poses_scan_clock", entry["failures"])}
        _add_reference_coverage(sc["coverage"], sc["who_errs"], root / "uncertainty_scan_clock")
    return entry


UNITS = np.r_[1.0, 1.0, 1.0, np.degrees(np.ones(3))]
"""m, and rad -> deg: the hat's table is in m and degrees."""


def _add_reference_coverage(cov: dict | None, who: dict | None, unc_dir: Path) -> None:
    """``cov["with_reference"]``: the fused model's calibrated coverage once the ground truth's own per-pair
    noise (the hat's ``reference`` row, from the ICP alone and KISS-ICP: not from the fused model) is added
    to its sigmas in quadrature (:func:`~transfusionodom.uncertainty.reference_noise.with_reference`); for
    reading beside the acceptance line, which takes the sigmas alone."""
    if not cov or not who or "reference" not in who:
        return
    d = np.load(unc_dir / f"{SEQ}_uncertainty.npz")
    ref = np.array([np.nan if v is None else v for v in who["reference"]], dtype=np.float64) / UNITS
    cal = uncertainty.calibration(d["errors"], with_reference(d["sigmas"], ref))
    cov["with_reference"] = {"inside": cal["inside"], "nll": cal["nll"]["all"]}


def _who_errs(preds: dict, data: Path, gt_dir: Path, failures: list) -> dict | None:
    """The three-cornered hat of :data:`HAT` and ``gt_dir`` (per-pair sd per axis of each, m / deg) and the
    fused model's median calibrated sigma per axis beside it; None without both odometries."""
    if not all(n in preds for n in HAT):
        return None
    try:
        Tr = read_calib(data / "sequences" / SEQ / "calib.txt")["Tr"]
        sd = who_errs(gt_dir / f"{SEQ}.txt", *(preds[n] / f"{SEQ}.txt" for n in HAT), Tr)
        sigma = read_sigmas(preds["fused"] / f"{SEQ}_sigma.txt") if "fused" in preds else None
    except Exception as exc:
        failures.append(f"three-cornered hat: {exc.__class__.__name__}: {exc}"[:300])
        return None
    rows = {name: (r * UNITS).tolist() for name, r in zip((*HAT, "reference"), sd)}
    if sigma is not None:
        rows["fused_sigma"] = (np.median(sigma, axis=0) * UNITS).tolist()
    return rows


def _methods(res: dict) -> dict:
    return {n: {k: float(m["sequences"][SEQ][k])
                for k in ("ate_rmse", "ate_rmse_aligned", "rpe_trans_rmse", "rpe_rot_rmse_deg")}
            for n, m in res["methods"].items()}


def _coverage(preds: dict, gt_dir: Path, out: Path, failures: list) -> dict | None:
    """The fused model's calibrated (and raw) coverage against ``gt_dir``; None without a fused prediction."""
    if "fused" not in preds:
        return None
    try:
        cal = uncertainty.evaluate_sequence(preds["fused"], gt_dir, SEQ, out)
    except Exception as exc:
        failures.append(f"coverage: {exc.__class__.__name__}: {exc}"[:300])
        return None
    return {"n": int(cal["n"]), "inside": cal["inside"], "nll": cal["nll"]["all"],
            "raw_inside": (cal.get("raw") or {}).get("inside")}


def _value(real: dict, name: str, key: str) -> float:
    v = (real.get("methods") or {}).get(name, {}).get(key)
    return float(v) if v is not None and math.isfinite(float(v)) else float("nan")


def real_table(real: dict) -> str:
    """ATE and RPE per method on the drive (markdown)."""
    rows = [[LABELS.get(n, n), fmt(m["ate_rmse"], "{:.3f}"), fmt(m["ate_rmse_aligned"], "{:.3f}"),
             fmt(m["rpe_trans_rmse"], "{:.4f}"), fmt(m["rpe_rot_rmse_deg"], "{:.3f}")]
            for n, m in (real.get("methods") or {}).items()]
    return markdown_table(["method", "ATE m", "ATE aligned m", "RPE m / frame", "RPE ° / frame"], rows)


def coverage_table(cov: dict) -> str:
    """The fused model's calibrated (and raw) coverage at 1 / 2 / 3 sigma per axis and pooled (markdown)."""
    def cell(inside, a):
        ok = isinstance(inside, dict) and isinstance(inside.get(a), dict)
        return " / ".join(f"{100 * inside[a][k]:.0f}" for k in ("1", "2", "3")) if ok else "-"

    ref = (cov.get("with_reference") or {}).get("inside")
    rows = [[a, cell(cov.get("raw_inside"), a), cell(cov["inside"], a), *([cell(ref, a)] if ref else [])]
            for a in (*AXES, "all")]
    return markdown_table(["axis", "raw inside 1/2/3 σ %", "calibrated inside 1/2/3 σ %",
                           *(["calibrated + the ground truth's own noise %"] if ref else [])], rows)


def real_checks(real: dict) -> list[str]:
    """The issue's real-drive acceptance lines, computed: each states its figures and whether it holds
    (RPE = frame-to-frame RMSE; 1 % slack on comparisons with the learned models and the priors)."""
    def need(*names) -> str | None:
        gone = [LABELS.get(n, n) for n in names if n not in (real.get("methods") or {})]
        return f"not computed (no {', '.join(gone)} on the drive)" if gone else None

    ft, fr = _value(real, "fused", "rpe_trans_rmse"), _value(real, "fused", "rpe_rot_rmse_deg")
    lt, lr = _value(real, "lidar_only", "rpe_trans_rmse"), _value(real, "lidar_only", "rpe_rot_rmse_deg")
    kt = _value(real, "kiss-icp", "rpe_trans_rmse")
    pt, pr = _value(real, "fused_priors", "rpe_trans_rmse"), _value(real, "fused_priors", "rpe_rot_rmse_deg")
    checks = [  # (the line's claim, the methods it needs, its figures and verdict once they exist)
        ("fused RPE translation <= 1.01 x LiDAR-only's", ("fused", "lidar_only"),
         lambda: f"{ft:.4f} m vs {lt:.4f} m — {word(ft <= SLACK * lt)}"),
        ("fused RPE translation <= 0.9 x KISS-ICP's", ("fused", "kiss-icp"),
         lambda: f"{ft:.4f} m vs {0.9 * kt:.4f} m (KISS-ICP {kt:.4f} m) — {word(ft <= 0.9 * kt)}"),
        ("fused RPE rotation <= 1.01 x LiDAR-only's", ("fused", "lidar_only"),
         lambda: f"{fr:.3f}° vs {lr:.3f}° — {word(fr <= SLACK * lr)}"),
        ("fused no worse than its priors alone (1.01 x, translation and rotation)", ("fused", "fused_priors"),
         lambda: f"{ft:.4f} m vs {pt:.4f} m, {fr:.3f}° vs {pr:.3f}° — {word(ft <= SLACK * pt and fr <= SLACK * pr)}"),
    ]
    lines = [f"- {claim}: " + (need(*names) or text()) for claim, names, text in checks]
    cov = real.get("coverage")
    if not cov:
        lines.append("- calibrated coverage: not computed (no fused prediction with sigmas on the drive)")
        return lines
    c1, c2 = cov["inside"]["all"]["1"], cov["inside"]["all"]["2"]
    lo, hi = COVERAGE_1SIGMA
    lines.append(f"- calibrated coverage of the fused model's pairs (all axes, {cov['n']} pairs) at 1 σ in "
                 f"{100 * lo:.0f}-{100 * hi:.0f} %: {100 * c1:.1f} % — {word(lo <= c1 <= hi)}")
    lines.append(f"- ... at 2 σ >= {100 * COVERAGE_2SIGMA:.0f} %: {100 * c2:.1f} % — {word(c2 >= COVERAGE_2SIGMA)}")
    ref = (cov.get("with_reference") or {}).get("inside")
    if ref:
        lines.append(f"- for reading, not an acceptance line: the same sigmas with the ground truth's own per-pair "
                     f"noise (the three-cornered hat's, from the ICP alone and KISS-ICP) added: {100 * ref['all']['1']:.1f} % "
                     f"at 1 σ, {100 * ref['all']['2']:.1f} % at 2 σ")
    return lines


WHO_LABELS = {"lidar_only_prior": "ICP prior alone", "kiss-icp": "KISS-ICP", "reference": "the ground truth itself",
              "fused_sigma": "fused model's calibrated σ (median)"}


def who_errs_table(who: dict) -> str:
    """The three-cornered hat's per-pair sd per axis (markdown; "—" where the drive cannot resolve it)."""
    def cell(v: float | None, a: int) -> str:   # None: demo.json's form of NaN
        return "—" if v is None or not math.isfinite(v) else (f"{v:.4f}" if a < 3 else f"{v:.3f}")
    rows = [[WHO_LABELS.get(n, n), *(cell(v, a) for a, v in enumerate(vals))] for n, vals in who.items()]
    return markdown_table(["per-pair sd", *(f"{a} {'m' if i < 3 else '°'}" for i, a in enumerate(AXES))], rows)


WHO_TEXT = ("\n**Who carries the error** (three-cornered hat: the mean squares of the per-pair differences of the ICP "
            "alone, KISS-ICP and the ground truth give each one's own; `transfusionodom.uncertainty.reference_noise`). "
            "An error the two LiDAR odometries share (the scans' own distortion) is counted as the ground truth's; "
            "\"—\": smaller than this short drive resolves.\n\n")


def real_text(real: dict) -> str:
    """The real section's body (markdown): what ran, the table, the coverage and the acceptance lines."""
    if not real.get("methods"):
        return ("Nothing could be predicted on the drive `" + real.get("drive", "?") + "`: "
                + "; ".join(real.get("failures") or ["no method ran"]))
    head = (f"KITTI raw drive `{real['name']}` ({real['frames']} scans, {real.get('path_length_m', float('nan')):.1f} m; "
            "ground truth: the OXTS poses of the raw devkit; a sync drive's OXTS IMU gives one or two samples a "
            "pair, not the 100 Hz the models were trained on), imported as KITTI ships it (`tfodom import "
            "kitti-raw`). Every model of this run, trained on simulated worlds only, predicts it as is (a fused "
            "model with its sparse-IMU gains, fitted on its training pairs cut to one IMU sample a scan); "
            "\"priors alone\" is the same model with its decoders' motion correction switched off (`tfodom predict "
            "--priors-only`). The drive is too short for a KITTI devkit segment: ATE (RMSE, m, without and with "
            "alignment) and the frame-to-frame RPE (RMSE per frame). Nothing is fitted or chosen on it.\n\n")
    body = head + real_table(real)
    cov = real.get("coverage")
    if cov:
        body += (f"\nThe fused model's sigmas on the drive ({cov['n']} pairs; NLL {cov['nll']:.2f}): share of "
                 "the f2f errors inside 1 / 2 / 3 σ (Gaussian 68 / 95 / 99.7):\n\n" + coverage_table(cov))
    if real.get("who_errs"):
        body += WHO_TEXT + who_errs_table(real["who_errs"]) + "\n"
    body += "\nThe issue's acceptance lines on the real drive, computed:\n\n" + "\n".join(real_checks(real))
    if real.get("scan_clock"):
        body += "\n\n" + scan_clock_text(real["scan_clock"])
    if real.get("failures"):
        body += "\n\nFailed on the drive: " + "; ".join(real["failures"])
    return body


def scan_clock_text(sc: dict) -> str:
    """The drive against the devkit poses re-timed to the scans' clock (markdown): why, the table, the lines."""
    lo, med, hi = sc["intervals_ms"]
    scans = "evenly spaced, as a spinning LiDAR's are" if sc["source"] == FITTED else "on their own stamps"
    text = (f"**Against the ground truth re-timed to the scans' clock.** The OXTS records of this drive are "
            f"{lo:.0f}-{hi:.0f} ms apart (median {med:.0f} ms), its scans {scans}; the devkit takes record k as the "
            f"pose of scan k, so its frame-to-frame motion carries the car's speed times the mismatch (RMS "
            f"{sc['offset_ms']:.1f} ms here). The same predictions against the devkit poses interpolated at the "
            f"scans' clock ({sc['source']}; `transfusionodom.evaluation.gt_clock`), for reading only — the "
            "acceptance lines above use the devkit's poses:\n\n" + real_table(sc))
    if sc.get("coverage"):
        text += ("\nThe fused model's sigmas against it (share inside 1 / 2 / 3 σ):\n\n"
                 + coverage_table(sc["coverage"]))
    if sc.get("who_errs"):
        text += "\n" + WHO_TEXT + who_errs_table(sc["who_errs"])
    return text + "\n\nThe same lines against it:\n\n" + "\n".join(real_checks(sc))
