"""Which input carries which part of the motion: ``tfodom reliance``.

``tfodom reliance --checkpoint CKPT --data DIR --seqs NN [NN ...] --out DIR``

A fused model can reach a low training loss while ignoring one of its inputs. This command asks
the trained model directly: it predicts every pair of the sequences three ways

- ``as recorded``;
- ``LiDAR still``: each image modality's second frame replaced by its first (the stacked
  ``[frame_i; frame_i+1]`` becomes ``[frame_i; frame_i]``), so the LiDAR (and camera) say "no motion"
  while keeping their appearance;
- ``IMU at mean``: the IMU image set to zeros, which after normalisation is the training split's
  mean signal (roughly: driving straight at constant speed),

and regresses each predicted axis on the ground truth (LiDAR frame; x forward, y left, z up; roll,
pitch, yaw of ``R = Rz Ry Rx``): the slope (1 = follows the truth, 0 = does not move with it) and
the RMS error. When holding one input still leaves an axis' slope where it was, the model does not
read that axis from that input. Output: ``reliance.json`` and ``reliance.md`` (one table, slopes and
RMS errors per variant and axis, pooled over the sequences). The command's options live in
:mod:`transfusionodom.cli.reliance`.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from torch.utils.data import Subset

from transfusionodom import geometry
from transfusionodom.axes import AXES
from transfusionodom.errors import UserError
from transfusionodom.fsutil import write_text
from transfusionodom.inference import predict
from transfusionodom.io.formats import read_calib, read_poses

IMAGE_MODALITIES = ("vertex", "normal", "rgb", "depth")


def still_images(inputs: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Every image modality's second frame (channels C/2..C of ``[frame_i; frame_i+1]``) := its first."""
    out = dict(inputs)
    for m in IMAGE_MODALITIES:
        if m in out:
            x = out[m].clone()
            c = x.shape[-3] // 2
            x[..., c:, :, :] = x[..., :c, :, :]
            out[m] = x
    return out


def mean_imu(inputs: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The IMU image at zero = the training mean after normalisation."""
    return dict(inputs, imu=torch.zeros_like(inputs["imu"])) if "imu" in inputs else dict(inputs)


def variants(modalities) -> dict[str, Callable | None]:
    """The input variants that make sense for a model of these modalities (a LiDAR-only model has no IMU to hold)."""
    mods = set(modalities)
    out: dict[str, Callable | None] = {"as recorded": None}
    if mods & set(IMAGE_MODALITIES):
        out["LiDAR still" if mods & {"vertex", "normal"} else "camera still"] = still_images
    if "imu" in mods:
        out["IMU at mean"] = mean_imu
    return out


def axis_values(T: np.ndarray) -> np.ndarray:
    """Relative poses (N, 4, 4) -> (N, 6): x, y, z (m) and roll, pitch, yaw (deg)."""
    e = geometry.matrix_to_euler(torch.from_numpy(np.asarray(T[:, :3, :3], np.float64))).numpy()
    return np.c_[T[:, :3, 3], np.degrees(e)]


def fit(pred: np.ndarray, gt: np.ndarray) -> dict[str, dict[str, float]]:
    """Per axis: least-squares slope of pred on gt (NaN when gt does not vary) and RMS error."""
    out = {}
    for k, name in enumerate(AXES):
        g, p = gt[:, k], pred[:, k]
        gc = g - g.mean()
        var = float(gc @ gc)
        slope = float(gc @ (p - p.mean()) / var) if var > 1e-12 * len(g) else float("nan")
        out[name] = {"slope": slope, "rmse": float(np.sqrt(np.mean((p - g) ** 2)))}
    return out


def predict_variant(fn, pairs, change: Callable | None, batch_size: int = 64) -> np.ndarray:
    """Predicted relative poses (N, 4, 4) of one SequencePairs by ``fn`` (``predict.model_pair_fn``)
    with ``change`` applied to every batch's inputs."""
    changed = fn if change is None else (lambda batch: fn(dict(batch, inputs=change(batch["inputs"]))))
    return predict.predict_pairs(pairs, changed, batch_size=batch_size, progress=False)[0]


def ground_truth(pairs) -> np.ndarray | None:
    """The true f2f (N, 4, 4) of a SequencePairs, None when its sequence has no poses."""
    if any(s.poses is None for s in pairs.seqs.values()):
        return None
    return pairs.f2f_targets()[:, 0]


def analyse(module, pairs_by_seq: dict, batch_size: int = 64, recorded: dict | None = None, every: int = 1) -> dict:
    """{"pairs", "every", "sequences", "variants": {name: {axis: {slope, rmse}}}, "forward_mean": {name: mean predicted x}}.

    Sequences without ground-truth poses are left out. ``recorded``: the as-recorded predictions
    {seq: (N, 4, 4)} when the caller already has them (they are not predicted again). ``every``:
    every k-th pair of each sequence (1: all)."""
    if every < 1:
        raise UserError(f"--every {every}: must be >= 1 (1 = every pair)")
    fn = predict.model_pair_fn(module)
    truth = {seq: ground_truth(pairs) for seq, pairs in pairs_by_seq.items()}
    truth = {seq: G[::every] for seq, G in truth.items() if G is not None and len(G)}
    if not truth:
        raise UserError("no pair with ground truth to compare with", ", ".join(pairs_by_seq))
    picked = {seq: pairs_by_seq[seq] if every == 1 else Subset(pairs_by_seq[seq], range(0, len(pairs_by_seq[seq]), every))
              for seq in truth}
    gt = np.concatenate([axis_values(G) for G in truth.values()])
    res: dict = {"sequences": list(truth), "pairs": int(len(gt)), "every": int(every), "variants": {},
                 "forward_mean": {}}
    for name, change in variants(module.cfg.data.modalities).items():
        pred = np.concatenate([axis_values(recorded[seq][::every] if change is None and recorded is not None
                                           else predict_variant(fn, picked[seq], change, batch_size))
                               for seq in truth])
        res["variants"][name] = fit(pred, gt)
        res["forward_mean"][name] = float(pred[:, 0].mean())
    res["forward_mean"]["ground truth"] = float(gt[:, 0].mean())
    return res


def markdown(res: dict) -> str:
    head = "| input | " + " | ".join(f"{a} slope" for a in AXES) + " | x RMSE m | yaw RMSE deg | mean x m |"
    rows = [head, "|" + "---|" * (len(AXES) + 4)]
    for name, axes in res["variants"].items():
        cells = [("-" if not np.isfinite(axes[a]["slope"]) else f"{axes[a]['slope']:.2f}") for a in AXES]
        rows.append(f"| {name} | " + " | ".join(cells)
                    + f" | {axes['x']['rmse']:.3f} | {axes['yaw']['rmse']:.3f} | {res['forward_mean'][name]:.3f} |")
    gt = res["forward_mean"]["ground truth"]
    which = f" (one pair in {res['every']})" if res.get("every", 1) > 1 else ""
    return ("\n".join(rows) + f"\n\n{res['pairs']} pairs of {', '.join(res['sequences'])}{which}; slope of the predicted "
            f"axis on the true one (1 = follows it, 0 = ignores it); true mean x {gt:.3f} m a pair.\n")


def summary_lines(res: dict) -> list[str]:
    """Plain statements computed from the table: which input the forward motion and the yaw follow."""
    v = res["variants"]
    base = v["as recorded"]
    lines = []
    for name in [n for n in v if n != "as recorded"]:
        for axis, what in (("x", "forward motion"), ("yaw", "yaw")):
            a, b = base[axis]["slope"], v[name][axis]["slope"]
            if not (np.isfinite(a) and np.isfinite(b)):
                continue
            kept = b / a if abs(a) > 1e-6 else float("nan")
            lines.append(f"{name}: the {what} slope goes from {a:.2f} to {b:.2f}"
                         + (f" ({int(round(100 * kept))} % of it kept)" if np.isfinite(kept) else ""))
    return lines


def recorded_from_predictions(pred_dir: Path, data: Path, seqs) -> dict:
    """{seq: (N-1, 4, 4) LiDAR-frame relative poses} of the trajectories ``pred_dir/NN.txt`` that
    ``tfodom predict`` wrote with the same checkpoint (in cam0 where ``data`` has a calib.txt, which is
    undone): the as-recorded row without predicting the pairs again."""
    out = {}
    for seq in seqs:
        P, _ = read_poses(Path(pred_dir) / f"{seq}.txt")
        calib = Path(data) / "sequences" / seq / "calib.txt"
        if calib.is_file():
            P = geometry.velo_from_cam(P, read_calib(calib)["Tr"])
        out[seq] = np.linalg.solve(P[:-1], P[1:])          # P_i^-1 P_i+1
    return out


def reliance_report(checkpoint: Path, data: Path, seqs, out: Path, cache: Path | None = None,
                    recorded_dir: Path | None = None, every: int = 1) -> dict:
    """Load ``checkpoint``, :func:`analyse` ``seqs`` of ``data`` (cache built where missing or stale)
    on every ``every``-th pair, write ``out/reliance.json`` and ``out/reliance.md``; returns the
    analysis. ``recorded_dir``: the checkpoint's own ``tfodom predict`` output, read for the
    as-recorded row (the demo: one pass of the model over the test worlds fewer)."""
    module = predict.load_module(checkpoint)
    pairs = predict.sequence_pairs(module.cfg, dict(module.hparams.get("norm_stats") or {}), data, list(seqs),
                                   str(cache) if cache else None, progress=False)
    recorded = recorded_from_predictions(recorded_dir, data, list(pairs)) if recorded_dir is not None else None
    res = analyse(module, pairs, recorded=recorded, every=every)
    Path(out).mkdir(parents=True, exist_ok=True)
    write_text(Path(out) / "reliance.json", json.dumps(res, indent=2) + "\n")
    write_text(Path(out) / "reliance.md", markdown(res))
    return res
