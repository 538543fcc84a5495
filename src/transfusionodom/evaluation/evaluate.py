"""``tfodom evaluate``: KITTI odometry metrics, ATE and RPE of trajectory files, with a report.

    tfodom evaluate --gt GT_DIR --pred NAME=PRED_DIR [--pred ...] [--seqs 09 10] --out OUT_DIR

Files are ``GT_DIR/NN.txt`` and ``PRED_DIR/NN.txt`` in KITTI format (12 numbers a line, or 13
with a leading frame index). The metrics themselves live in :mod:`transfusionodom.evaluation.metrics`;
this module reads and checks the files, and writes ``metrics.json``, ``metrics.md`` and the
plots (:mod:`transfusionodom.evaluation.plots`) into OUT_DIR atomically (a refused or failed run writes nothing).

Python API (used by training validation, the demo and the experiments):

- :func:`transfusionodom.evaluation.metrics.evaluate_sequence` (re-exported here) for arrays;
- :func:`evaluate_dirs` for folders and :func:`evaluate_poses` for in-memory trajectories of
  several sequences and methods (both optionally write the report);
- :func:`perturb_poses` to make a drifting copy of a trajectory (docs, tests, benchmarks);
- :func:`format_markdown` (``metrics.md``) and :func:`fmt_value` (a metric for a table or a line).

The command's options live in :mod:`transfusionodom.cli.evaluate`.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np

from transfusionodom.errors import UserError
from transfusionodom.evaluation.metrics import (KITTI_LENGTHS, KITTI_STEP, SequenceErrors, evaluate_sequence,
                                                relative_summary, rpe_summary, sequence_errors, summarize_sequence)
from transfusionodom.evaluation.plots import write_plots
from transfusionodom.fsutil import atomic_dir
from transfusionodom.io.formats import read_poses

__all__ = ["evaluate_sequence", "evaluate_dirs", "evaluate_poses", "perturb_poses", "format_markdown", "fmt_value"]

_SEQ_FILE = re.compile(r"^(\d+)\.txt$")


# --------------------------------------------------------------------------- inputs


def _seq_name(s: str) -> str:
    s = str(s).strip()
    return f"{int(s):02d}" if s.isdigit() else s


def parse_pred(spec: str) -> tuple[str, Path]:
    """``NAME=DIR`` -> (NAME, DIR); a bare ``DIR`` is named after its folder."""
    name, sep, rest = spec.partition("=")
    if sep and name and "/" not in name and rest:
        return name, Path(rest)
    path = Path(spec)
    return (path.resolve().name or str(path)), path


def _line_of_row(path: Path, row: int) -> int:
    """1-based line number of the ``row``-th (0-based) non-blank line of ``path``."""
    k = -1
    with open(path) as fh:
        for n, line in enumerate(fh, start=1):
            if line.strip():
                k += 1
                if k == row:
                    return n
    return n


def _load_gt(path: Path) -> np.ndarray:
    if not path.is_file():
        raise UserError("ground-truth pose file not found", path)
    G, idx = read_poses(path)
    if idx is not None and not np.array_equal(idx, np.arange(len(G))):
        raise UserError("ground truth in the 13-number form must list every frame 0, 1, 2, ...", path)
    return G


def _load_pred(path: Path, n_gt: int, gt_path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    if not path.is_file():
        raise UserError("prediction pose file not found", path)
    P, idx = read_poses(path)
    if idx is None:
        if len(P) < n_gt:
            raise UserError(
                f"has {len(P)} poses but the ground truth {gt_path} has {n_gt}: a prediction needs one "
                "pose per frame (or the 13-number form 'frame r11 ... tz' to leave frames out)", path)
        if len(P) > n_gt:
            raise UserError(f"has {len(P)} poses, more than the {n_gt} of the ground truth {gt_path}", path)
    else:
        bad = np.nonzero(idx >= n_gt)[0]
        if bad.size:
            raise UserError(f"line {_line_of_row(path, int(bad[0]))}: frame index {int(idx[bad[0]])} is "
                            f"beyond the last ground-truth frame {n_gt - 1} of {gt_path}", path)
    return P, idx


def _discover_seqs(preds: dict[str, Path]) -> list[str]:
    seqs: set[str] = set()
    for name, d in preds.items():
        if not d.is_dir():
            raise UserError(f"prediction folder of {name!r} not found", d)
        found = [_seq_name(m.group(1)) for f in d.iterdir() if (m := _SEQ_FILE.match(f.name))]
        if not found:
            raise UserError("no sequence pose files (NN.txt) in this prediction folder", d)
        seqs.update(found)
    return sorted(seqs)


def _check_out_dir(out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise UserError("--out exists and is not a folder", out)
    if out.is_dir() and any(out.iterdir()) and not (out / "metrics.json").is_file():
        raise UserError("--out is a non-empty folder that is not an earlier evaluation "
                        "(no metrics.json); choose a new folder", out)


# --------------------------------------------------------------------------- evaluation


def evaluate_dirs(gt_dir, preds, seqs=None, out_dir=None, lengths=KITTI_LENGTHS,
                  step: int = KITTI_STEP, plots: bool = True) -> dict:
    """Evaluate prediction folders against a ground-truth folder.

    Args:
        gt_dir: folder with ``NN.txt`` ground-truth poses (KITTI cam0 format).
        preds: ``{name: folder}``, or a list of ``"NAME=DIR"`` / ``"DIR"`` strings.
        seqs: sequence names (``"09"``, ``9``); default: every ``NN.txt`` in any prediction folder
            (each method must then have each of them).
        out_dir: if given, write ``metrics.json``, ``metrics.md`` and ``plots/*.png`` there
            (atomically; an existing earlier evaluation there is replaced).
        lengths, step: KITTI segment lengths (m) and start-frame step.
        plots: write the PNG plots (with ``out_dir``).
    Returns:
        The metrics.json dict: ``{"methods": {NAME: {"sequences": {SEQ: {...}}, "all": {...}}},
        "sequences": [...], "lengths": [...], "step": step, ...}`` with NaN where a metric is
        undefined (``null`` in the written JSON).
    Raises:
        UserError: missing or malformed files, a prediction with fewer poses than its ground
            truth (12-number form), non-rigid or NaN poses; nothing is written then.
    """
    gt_dir = Path(gt_dir)
    if isinstance(preds, dict):
        preds = {str(k): Path(v) for k, v in preds.items()}
    else:
        parsed = [parse_pred(p) for p in preds]
        preds = {}
        for name, d in parsed:
            if name in preds:
                raise UserError(f"two predictions are named {name!r}; use NAME=DIR to tell them apart")
            preds[name] = d
    if not preds:
        raise UserError("no prediction given (--pred NAME=DIR)")
    for name in preds:
        if "|" in name or not name.strip():
            raise UserError(f"prediction name {name!r} is empty or contains '|'")
    if not gt_dir.is_dir():
        raise UserError("ground-truth folder not found", gt_dir)
    if out_dir is not None:
        _check_out_dir(Path(out_dir))
    seqs = [_seq_name(s) for s in seqs] if seqs else _discover_seqs(preds)

    # Read and check every file before computing or writing anything.
    gts: dict[str, np.ndarray] = {s: _load_gt(gt_dir / f"{s}.txt") for s in seqs}
    loaded: dict[str, dict[str, tuple[np.ndarray, np.ndarray | None]]] = {}
    for name, d in preds.items():
        if not d.is_dir():
            raise UserError(f"prediction folder of {name!r} not found", d)
        loaded[name] = {s: _load_pred(d / f"{s}.txt", len(gts[s]), gt_dir / f"{s}.txt") for s in seqs}

    return evaluate_poses(gts, loaded, out_dir=out_dir, lengths=lengths, step=step, plots=plots,
                          gt_dir=str(gt_dir), pred_dirs={k: str(v) for k, v in preds.items()})


def evaluate_poses(gts: dict, preds: dict, out_dir=None, lengths=KITTI_LENGTHS, step: int = KITTI_STEP,
                   plots: bool = True, gt_dir: str = "(arrays)", pred_dirs: dict | None = None) -> dict:
    """Like :func:`evaluate_dirs` for trajectories already in memory.

    Args:
        gts: ``{seq: (N, 4, 4)}`` ground truth (cam0 for KITTI).
        preds: ``{name: {seq: (N, 4, 4)}}``, or ``{name: {seq: (poses (M, 4, 4), indices (M,))}}``
            for predictions that leave frames out. Every method needs every sequence of ``gts``.
        out_dir, lengths, step, plots: as for :func:`evaluate_dirs`; ``gt_dir`` and ``pred_dirs``
            only label the report.
    Returns:
        The metrics.json dict.
    """
    gts = {_seq_name(s): np.asarray(G, dtype=np.float64) for s, G in gts.items()}
    seqs = list(gts)
    loaded: dict[str, dict[str, tuple[np.ndarray, np.ndarray | None]]] = {}
    for name, per_seq in preds.items():
        per_seq = {_seq_name(s): v for s, v in per_seq.items()}
        missing = [s for s in seqs if s not in per_seq]
        if missing:
            raise ValueError(f"method {name!r} has no trajectory for sequence(s) {', '.join(missing)}")
        loaded[name] = {s: (tuple(per_seq[s]) if isinstance(per_seq[s], tuple) else (per_seq[s], None))
                        for s in seqs}
    if out_dir is not None:
        _check_out_dir(Path(out_dir))
    errors: dict[str, dict[str, SequenceErrors]] = {}
    methods: dict[str, dict] = {}
    for name in loaded:
        errors[name] = {s: sequence_errors(gts[s], *loaded[name][s], lengths=lengths, step=step) for s in seqs}
        per_seq = {s: summarize_sequence(e) for s, e in errors[name].items()}
        pooled = relative_summary(list(errors[name].values()))
        pooled.update(rpe_summary(list(errors[name].values())))
        methods[name] = {"sequences": per_seq, "all": pooled}
    result = {
        "methods": methods,
        "sequences": seqs,
        "lengths": [float(v) for v in lengths],
        "step": int(step),
        "path_length_m": {s: float(np.linalg.norm(np.diff(gts[s][:, :3, 3], axis=0), axis=1).sum()) for s in seqs},
        "gt_dir": gt_dir,
        "pred_dirs": pred_dirs if pred_dirs is not None else {k: "(arrays)" for k in loaded},
        "units": {"t_rel": "%", "r_rel": "deg/100m", "ate_rmse": "m", "ate_rmse_aligned": "m",
                  "rpe_trans_mean": "m", "rpe_trans_rmse": "m", "rpe_rot_mean_deg": "deg",
                  "rpe_rot_rmse_deg": "deg"},
    }
    if out_dir is not None:
        with atomic_dir(out_dir, overwrite=True) as tmp:
            (tmp / "metrics.json").write_text(json.dumps(_json_safe(result), indent=2) + "\n")
            (tmp / "metrics.md").write_text(format_markdown(result))
            if plots:
                write_plots(tmp / "plots", gts, loaded, errors)
    return result


def _json_safe(x):
    if isinstance(x, dict):
        return {k: _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


# --------------------------------------------------------------------------- report


_TABLES = [
    ("t_rel", "t_rel (%): KITTI average translational error over the 100-800 m segments", "{:.3f}"),
    ("r_rel", "r_rel (deg/100 m): KITTI average rotational error over the same segments", "{:.3f}"),
    ("ate_rmse", "ATE RMSE (m), no alignment (both trajectories start at the identity)", "{:.3f}"),
    ("ate_rmse_aligned", "ATE RMSE (m) after SE(3) Umeyama alignment", "{:.3f}"),
    ("rpe_trans_rmse", "RPE translation RMSE (m), consecutive frames", "{:.4f}"),
    ("rpe_rot_rmse_deg", "RPE rotation RMSE (deg), consecutive frames", "{:.4f}"),
    ("segments", "KITTI segments counted (skipped: ends without a prediction, 13-number form)", None),
]


def fmt_value(v, fmt) -> str:
    """``n/a`` for None / NaN / inf, else ``fmt`` (a format string; None: ``str``)."""
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "n/a"
    return fmt.format(v) if fmt else str(v)


def format_markdown(result: dict) -> str:
    """metrics.md: one table per metric, methods as columns, sequences (and "all") as rows."""
    names = list(result["methods"])
    lines = ["# Odometry evaluation", "",
             f"Ground truth: `{result['gt_dir']}`; sequences {', '.join(result['sequences'])}.",
             "Predictions: " + ", ".join(f"**{n}** = `{d}`" for n, d in result["pred_dirs"].items()) + ".",
             f"Segment lengths {', '.join(f'{v:g}' for v in result['lengths'])} m, a start every "
             f"{result['step']} frames (KITTI devkit). \"all\" pools the segments (and frame pairs) "
             "of every sequence; ATE has no pooled value.", ""]
    for key, title, fmt in _TABLES:
        lines += [f"## {title}", "", "| seq | " + " | ".join(names) + " |",
                  "|---|" + "---:|" * len(names)]
        for s in result["sequences"] + ["all"]:
            cells = []
            for n in names:
                m = result["methods"][n]
                entry = m["all"] if s == "all" else m["sequences"][s]
                if key not in entry:
                    cells.append("")
                    continue
                cell = fmt_value(entry[key], fmt)
                if key == "segments" and entry.get("skipped_segments"):
                    cell += f" (skipped {entry['skipped_segments']})"
                cells.append(cell)
            if s == "all" and not any(cells):
                continue
            lines.append(f"| {s} | " + " | ".join(cells) + " |")
        lines.append("")
    lines += ["## Errors by segment length, all sequences pooled: t_rel (%) / r_rel (deg/100 m)", "",
              "| length (m) | " + " | ".join(names) + " |", "|---|" + "---:|" * len(names)]
    for length in result["lengths"]:
        key = f"{length:g}"
        cells = []
        for n in names:
            e = result["methods"][n]["all"]["per_length"][key]
            cells.append(f"{fmt_value(e['t_rel'], '{:.3f}')} / {fmt_value(e['r_rel'], '{:.3f}')} ({e['segments']})")
        lines.append(f"| {key} | " + " | ".join(cells) + " |")
    lines.append("")
    return "\n".join(lines)


# --------------------------------------------------------------------------- helpers for users


def perturb_poses(poses, seed: int = 0, trans_sigma: float = 0.02, rot_sigma_deg: float = 0.05,
                  scale: float = 1.0) -> np.ndarray:
    """A drifting copy of a trajectory (N, 4, 4), like odometry output.

    Each relative motion ``inv(T_i) T_{i+1}`` has its translation scaled by ``scale`` and gets
    Gaussian noise (``trans_sigma`` m per axis, ``rot_sigma_deg`` deg per axis as a rotation
    vector); the noisy motions are chained again from ``poses[0]``, so errors accumulate.
    """
    from scipy.spatial.transform import Rotation

    from transfusionodom.geometry import chain   # torch: only this helper needs it

    G = np.asarray(poses, dtype=np.float64)
    rng = np.random.default_rng(seed)
    rel = np.linalg.solve(G[:-1], G[1:])                          # (N-1, 4, 4)
    noise = np.tile(np.eye(4), (len(rel), 1, 1))
    noise[:, :3, :3] = Rotation.from_rotvec(rng.normal(0.0, np.radians(rot_sigma_deg), (len(rel), 3))).as_matrix()
    noise[:, :3, 3] = rng.normal(0.0, trans_sigma, (len(rel), 3))
    rel = rel.copy()
    rel[:, :3, 3] *= scale
    return G[0] @ chain(rel @ noise)
