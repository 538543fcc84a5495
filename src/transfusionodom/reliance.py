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
RMS errors per variant and axis, pooled over the sequences).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from transfusionodom.errors import UserError
from transfusionodom.fsutil import write_text

AXES = ("x", "y", "z", "roll", "pitch", "yaw")
UNITS = ("m", "m", "m", "deg", "deg", "deg")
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
    from transfusionodom.geometry import matrix_to_euler

    e = matrix_to_euler(torch.from_numpy(np.asarray(T[:, :3, :3], np.float64))).numpy()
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


def predict_variant(module, pairs, change: Callable | None, batch_size: int = 64) -> tuple[np.ndarray, np.ndarray]:
    """(predicted, ground-truth) relative poses (N, 4, 4) of one SequencePairs with ``change`` applied to the inputs."""
    from torch.utils.data import DataLoader

    from transfusionodom.data.windows import collate_windows
    from transfusionodom.train import flatten_inputs

    P, G = [], []
    loader = DataLoader(pairs, batch_size=batch_size, shuffle=False, collate_fn=collate_windows)
    with torch.no_grad():
        for batch in loader:
            inputs = flatten_inputs(batch["inputs"])
            if change is not None:
                inputs = change(inputs)
            T, _ = module.pairs_from_output(module.model(inputs))
            P.append(T.double().numpy())
            G.append(batch["f2f"].flatten(0, 1).double().numpy())
    return np.concatenate(P), np.concatenate(G)


def analyse(module, pairs_by_seq: dict, batch_size: int = 64) -> dict:
    """{"pairs", "sequences", "variants": {name: {axis: {slope, rmse}}}, "forward": {name: mean predicted x}}."""
    names = variants(module.cfg.data.modalities)
    res: dict = {"sequences": list(pairs_by_seq), "variants": {}, "forward_mean": {}}
    for name, change in names.items():
        preds, gts = [], []
        for pairs in pairs_by_seq.values():
            P, G = predict_variant(module, pairs, change, batch_size)
            ok = np.isfinite(G).all(axis=(1, 2))
            preds.append(axis_values(P[ok]))
            gts.append(axis_values(G[ok]))
        pred, gt = np.concatenate(preds), np.concatenate(gts)
        if not len(gt):
            raise UserError("no pair with ground truth to compare with", ", ".join(pairs_by_seq))
        res["pairs"] = int(len(gt))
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
    return ("\n".join(rows) + f"\n\n{res['pairs']} pairs of {', '.join(res['sequences'])}; slope of the predicted "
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


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", required=True, type=Path, help="a train.py checkpoint (best.ckpt / last.ckpt)")
    p.add_argument("--data", required=True, type=Path, help="dataset root (KITTI layout, with poses)")
    p.add_argument("--seqs", required=True, nargs="+", help="sequences, e.g. 09 10")
    p.add_argument("--out", required=True, type=Path, help="output folder for reliance.json / reliance.md")
    p.add_argument("--cache", type=Path, default=None, help="pre-processed cache (default: the config's)")


def run(args: argparse.Namespace) -> int:
    from transfusionodom import predict

    module = predict.load_module(args.checkpoint)
    pairs = predict.sequence_pairs(module.cfg, dict(module.hparams.get("norm_stats") or {}), args.data, args.seqs,
                                   str(args.cache) if args.cache else None, progress=False)
    res = analyse(module, pairs)
    text = markdown(res)
    args.out.mkdir(parents=True, exist_ok=True)
    write_text(args.out / "reliance.json", json.dumps(res, indent=2) + "\n")
    write_text(args.out / "reliance.md", text)
    print(text + "\n".join(summary_lines(res)))
    return 0
