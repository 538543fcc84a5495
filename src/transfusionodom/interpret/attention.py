"""Looking inside the fusion (paper Sec. IV.B): ``tfodom attention``.

``tfodom attention --checkpoint CKPT --data DIR --seq NN [--frames a:b] [--heads 1 4] --out DIR``

Runs a trained model over the frame pairs of one sequence with attention capture and writes:

- ``attention_matrices.png`` (+ ``.npz``): the attention matrices of T1..T4 for every chosen head
  for one pair (``--show-frame``), with the four blocks (LiDAR self, LiDAR->IMU, IMU->LiDAR,
  IMU self) marked from the token counts (paper Fig. 10);
- ``cross_attention.json`` / ``.md`` / ``.png``: per Transformer and head, the percentage of LiDAR
  tokens (L_t) and IMU tokens (I_t) with at least 3 of their top-5 attended tokens in the other
  modality, accumulated over every pair of the range (the paper's table);
- ``overlay_<stage>_<rule>.png`` (+ ``.npz``): attention of one query token over the other
  modality, upsampled onto its image, query boxed in red, own-modality sum (paper Fig. 11);
- ``smaf.png`` (+ ``.npz``): mean vertex / normal SMAF mask per layer against the frame index,
  turns (|GT yaw rate| above ``--turn-threshold`` deg/s) shaded (paper Fig. 8a);
- ``summary.json``: what was run, block masses, file list.

The pure statistics live in :mod:`.cross_attention` and :mod:`.smaf`, the figures in :mod:`.plots`;
the command's options in :mod:`transfusionodom.cli.attention`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np
import torch

from transfusionodom.errors import UserError
from transfusionodom.fsutil import write_text
from transfusionodom.inference import predict
from transfusionodom.interpret import cross_attention as stats
from transfusionodom.interpret import plots, smaf


# ----------------------------------------------------------------------------- model side
@dataclass
class Pair:
    """One frame pair fed to the model: inputs {modality: (1, C, H, W)}, GT f2f (LiDAR frame), duration."""
    frame: int
    inputs: dict
    f2f: np.ndarray | None = None     # (4, 4)
    dt: float = 0.1                   # s


class GridRecorder:
    """Records, through forward pre-hooks, the token grid of every token set of each T_l.

    ``grids[s]`` is a list of (h, w) per token set (LiDAR first) of the s-th reported
    Transformer, matching ``out["attention"][s]`` and ``out["token_counts"][s]``.
    """

    def __init__(self, model):
        self.grids: list[list[tuple[int, int]]] = []
        self.stage_names: list[str] = []              # "T<l>" of each hooked Transformer (layer l)
        self._handles = []
        self._seen: list = []
        for l in getattr(model, "fused_layers", []):
            t = model.stages[f"l{l + 1}"].main_transformer()
            if t is not None:
                self._handles.append(t.register_forward_pre_hook(self._hook(t)))
                self.stage_names.append(f"T{l + 1}")

    def _hook(self, t):
        def fn(module, args):
            xs = args[0]
            if len(self._seen) < len(self._handles):
                self._seen.append([t.token_grid(tuple(x.shape[-2:])) for x in xs])
        return fn

    def start(self) -> None:
        self._seen = []

    def stop(self) -> list[list[tuple[int, int]]]:
        self.grids = [list(g) for g in self._seen]
        return self.grids

    def remove(self) -> None:
        for h in self._handles:
            h.remove()


def lidar_imu_counts(counts: tuple) -> tuple[int, int]:
    """Token counts of a T_l -> (n_lidar, n_imu): the IMU is the last token set, the rest is LiDAR."""
    counts = tuple(int(c) for c in counts)
    if len(counts) < 2:
        raise UserError("the model's Transformers see one token set only (uni-modal model): "
                        "there is no LiDAR-IMU attention to analyse")
    return sum(counts[:-1]), counts[-1]


def lidar_grid(grids: list[tuple[int, int]]) -> tuple[int, int]:
    """(h, w) of the LiDAR tokens: the first set's grid, rows stacked when several LiDAR sets (joint mode)."""
    h, w = grids[0]
    return h * (len(grids) - 1), w


@torch.no_grad()
def forward_both(model, inputs: dict) -> tuple[dict, dict]:
    """(plain output, output with attention) of one eval-mode forward each; for the capture test."""
    model.eval()
    return model(inputs), model(inputs, return_attention=True)


def _np(x) -> np.ndarray:
    return x.detach().float().cpu().numpy()


def range_image(vertex: np.ndarray) -> np.ndarray:
    """Range (H, W) in metres of the first frame of a vertex input (6 or 3, H, W)."""
    return np.linalg.norm(np.asarray(vertex, dtype=np.float64)[:3], axis=0)


@dataclass
class Analysis:
    """What one pass over a sequence gathered (all NumPy)."""
    cross: stats.CrossAttentionStats = field(default_factory=stats.CrossAttentionStats)
    frames: list = field(default_factory=list)
    smaf: list = field(default_factory=list)          # per pair (layers, 2)
    yaw_rate: list = field(default_factory=list)      # per pair rad/s (nan without GT)
    mass: list = field(default_factory=list)          # per pair, per stage dict of block masses
    shown: dict = field(default_factory=dict)         # the pair drawn in Fig. 10 / 11
    token_counts: list = field(default_factory=list)  # per stage (n_lidar, n_imu)
    grids: list = field(default_factory=list)         # per stage [(h, w) per token set]
    outputs: list = field(default_factory=list)       # per pair translation, rotation, log_var
    stage_names: list = field(default_factory=list)   # "T1".."T4" of each reported Transformer (by layer)


@torch.no_grad()
def analyse(model, pairs: Iterable[Pair], show_frame: int | None = None, k: int = 5,
            min_other: int = 3) -> Analysis:
    """Run ``model`` with attention capture over ``pairs`` and gather statistics.

    Cross-attention counts are accumulated over every pair; the attention of every head and
    the model inputs of the pair ``show_frame`` (default: the first) are kept for the figures.
    """
    model.eval()
    rec = GridRecorder(model)
    res = Analysis(cross=stats.CrossAttentionStats(k=k, min_other=min_other), stage_names=list(rec.stage_names))
    try:
        for pair in pairs:
            rec.start()
            out = model(pair.inputs, return_attention=True)
            grids = rec.stop()
            att = [_np(a) for a in out["attention"]]                       # T x (1, heads, M, M)
            counts = [lidar_imu_counts(c) for c in out["token_counts"]]
            if not att:
                raise UserError("the model has no Transformer fusion (heterogeneous_fusion is not "
                                "'transformer'): no attention to analyse")
            res.cross.update(att, counts)
            res.token_counts, res.grids = counts, grids
            res.frames.append(pair.frame)
            if out.get("smaf_masks"):
                res.smaf.append(smaf.smaf_means([(_np(v), _np(n)) for v, n, *_ in out["smaf_masks"]])[0])
            yr = float("nan") if pair.f2f is None else float(smaf.yaw_rates(pair.f2f[None], np.array([pair.dt]))[0])
            res.yaw_rate.append(yr)
            res.mass.append([stats.block_mass(a, *c) for a, c in zip(att, counts)])
            res.outputs.append({key: _np(out[key])[0] for key in ("translation", "rotation", "log_var") if key in out})
            if (show_frame is None and not res.shown) or pair.frame == show_frame:
                res.shown = {"frame": pair.frame, "attention": [a[0] for a in att],
                             "inputs": {m: _np(x)[0] for m, x in pair.inputs.items()}}
    finally:
        rec.remove()
    if not res.frames:
        raise UserError("no frame pairs to analyse (check --frames)")
    if not res.shown:
        raise UserError(f"--show-frame {show_frame} is not among the analysed pairs "
                        f"{min(res.frames)}..{max(res.frames)}")
    return res


# ----------------------------------------------------------------------------- outputs
def parse_query(spec: str) -> tuple[str, str | int]:
    """``max_acc`` | ``min_gyro`` | ``max_gyro`` | ``lidar_corner`` | ``lidar:IDX`` | ``imu:IDX``."""
    if spec in stats.QUERY_RULES:
        return "rule", spec
    mod, _, idx = spec.partition(":")
    if mod in ("lidar", "imu") and idx.isdigit():
        return mod, int(idx)
    raise UserError(f"query {spec!r}: use one of {', '.join(stats.QUERY_RULES)} or lidar:INDEX / imu:INDEX")


def write_outputs(res: Analysis, out: Path, heads: list[int] | None = None, queries: list[str] | None = None,
                  overlay_stages: list[int] | None = None, overlay_head: int | None = None,
                  turn_threshold_deg: float = 5.0, pdf: bool = False, title: str = "") -> dict:
    """Write every figure with its numbers into ``out``; return the summary dict (also saved)."""
    written: list[Path] = []
    att = res.shown["attention"]                      # T x (heads, M, M)
    n_heads = att[0].shape[0]
    heads = list(range(n_heads)) if not heads else [h - 1 for h in heads]
    bad = [h + 1 for h in heads if not 0 <= h < n_heads]
    if bad:
        raise UserError(f"--heads {bad}: the model has heads 1..{n_heads}")
    stage_names = (res.stage_names if len(res.stage_names) == len(att)
                   else [f"T{s + 1}" for s in range(len(att))])
    frame = res.shown["frame"]
    overlays = []
    head = (n_heads - 1) if overlay_head is None else overlay_head - 1
    if not 0 <= head < n_heads:
        raise UserError(f"--overlay-head {overlay_head}: the model has heads 1..{n_heads}")
    if overlay_stages is None:
        stages_ov = [0, len(att) - 1]
    else:
        missing = [s for s in overlay_stages if f"T{s}" not in stage_names]
        if missing:
            raise UserError(f"--overlay-stages {missing}: the model's Transformers are {', '.join(stage_names)}")
        stages_ov = [stage_names.index(f"T{s}") for s in overlay_stages]
    parsed = [(q, parse_query(q)) for q in (queries or list(stats.QUERY_RULES))]   # validate before writing
    for s in stages_ov:
        for q, (kind, val) in parsed:
            if kind != "rule" and val >= res.token_counts[s][0 if kind == "lidar" else 1]:
                raise UserError(f"query {q}: {kind} has {res.token_counts[s][0 if kind == 'lidar' else 1]} "
                                f"tokens in {stage_names[s]}")

    out.mkdir(parents=True, exist_ok=True)

    # Fig. 10: attention matrices
    written += plots.save(plots.attention_matrices(att, res.token_counts, heads,
                                                   f"{title}attention matrices, pair {frame}->{frame + 1}",
                                                   stage_names), out / "attention_matrices.png", pdf)
    written.append(plots.save_npz(out / "attention_matrices.npz", frame=frame, heads=np.array(heads) + 1,
                                  token_counts=np.array(res.token_counts),
                                  **{f"{n}": a for n, a in zip(stage_names, att)}))

    # the paper's table
    table = res.cross.to_dict()
    table["stages"] = stage_names
    table["frames_range"] = [int(min(res.frames)), int(max(res.frames)) + 1]
    write_text(out / "cross_attention.json", json.dumps(table, indent=2) + "\n")
    write_text(out / "cross_attention.md", f"# Cross-attention statistics{(' - ' + title.strip(' :')) if title else ''}\n\n"
               + stats.markdown_table(table))
    written += [out / "cross_attention.json", out / "cross_attention.md"]
    written += plots.save(plots.cross_table_figure(table, f"{title}cross-attention over {table['frames']} pairs"),
                          out / "cross_attention.png", pdf)

    # Fig. 11: overlays
    inputs = res.shown["inputs"]
    images = {}
    if "vertex" in inputs:
        images["lidar"] = range_image(inputs["vertex"])
    if "imu" in inputs:
        images["imu"] = np.asarray(inputs["imu"], dtype=np.float64)[0]
    skipped_overlays = []
    if len(images) == 2:
        for s in sorted(set(stages_ov)):
            if len(res.grids[s]) != 2:      # joint mode: vertex, normal and IMU token sets
                skipped_overlays.append(f"{stage_names[s]}: {len(res.grids[s])} token sets (joint Transformer)")
                continue
            g_l, g_i = lidar_grid(res.grids[s]), res.grids[s][-1]
            nl = res.token_counts[s][0]
            for q, (kind, val) in parsed:
                if kind == "rule":
                    mod, idx = stats.pick_query(val, g_i if val != "lidar_corner" else g_l,
                                                imu_image=images["imu"], range_image=images["lidar"])
                else:
                    mod, idx = kind, val
                ov = stats.overlay(att[s][head], mod, idx, nl, g_l, g_i)
                name = f"overlay_{stage_names[s]}_{q.replace(':', '')}"
                written += plots.save(plots.overlay_figure(
                    ov, images, {"lidar": g_l, "imu": g_i},
                    f"{title}{stage_names[s]} head {head + 1}, query {mod} token {idx} ({q}), pair {frame}->{frame + 1}"),
                    out / f"{name}.png", pdf)
                written.append(plots.save_npz(out / f"{name}.npz", modality=mod, index=idx, stage=stage_names[s], head=head + 1,
                                         other=ov.other, own=ov.own, own_sum=ov.own_sum,
                                         image_lidar=images["lidar"], image_imu=images["imu"]))
                overlays.append({"stage": stage_names[s], "head": head + 1, "query": q, "modality": mod,
                                 "index": idx, "own_sum": ov.own_sum})

    # Fig. 8a: SMAF masks vs frame
    smaf_info = None
    if res.smaf:
        smaf_files, smaf_info = smaf.write_smaf(res.frames, res.smaf, res.yaw_rate, out, turn_threshold_deg, pdf,
                                                title)
        written += smaf_files

    mass = {stage_names[s]: {b: float(np.mean([m[s][b] for m in res.mass])) for b in stats.BLOCKS}
            for s in range(len(att))}
    summary = {"frames": [int(min(res.frames)), int(max(res.frames)) + 1], "pairs": len(res.frames),
               "shown_frame": frame, "heads": [h + 1 for h in heads], "token_counts": res.token_counts,
               "token_grids": [[list(g) for g in gs] for gs in res.grids], "block_mass": mass,
               "cross_attention": {"L_t": table["L_t"], "I_t": table["I_t"]}, "overlays": overlays,
               "overlays_skipped": skipped_overlays,
               "smaf": smaf_info, "turn_threshold_deg": turn_threshold_deg,
               "files": sorted(str(p.name) for p in written)}
    write_text(out / "summary.json", json.dumps(summary, indent=2) + "\n")
    return summary


# ----------------------------------------------------------------------------- inputs
def parse_frames(spec: str | None, n_pairs: int) -> range:
    """``a:b`` (pairs a..b-1, either end optional) -> range, clipped to the sequence."""
    if not spec:
        return range(n_pairs)
    a, sep, b = spec.partition(":")
    try:
        lo = int(a) if a else 0
        hi = int(b) if (sep and b) else (n_pairs if sep else lo + 1)
    except ValueError:
        raise UserError(f"--frames {spec!r} is not a:b") from None
    lo, hi = max(lo, 0), min(hi, n_pairs)
    if hi <= lo:
        raise UserError(f"--frames {spec!r} selects no pair (the sequence has {n_pairs} pairs)")
    return range(lo, hi)


def load_model(checkpoint: Path):
    """(model in eval mode, Config, IMU normalisation statistics) from a tfodom train checkpoint (predict.load_module)."""
    module = predict.load_module(checkpoint)
    return module.model, module.cfg, dict(module.hparams.get("norm_stats") or {})


def open_pairs(cfg, norm_stats: dict, data: Path, seq: str, cache: Path | None = None):
    """The pair dataset of ``seq`` (data.windows.SequencePairs) over the pre-processed cache, as predict builds it.

    The cache is ``--cache`` or the config's default under DATA; a missing or stale one is
    (re)built for this sequence with ``tfodom preprocess``'s code. IMU normalisation: the
    checkpoint's statistics (the training split's).
    """
    ds = predict.sequence_pairs(cfg, norm_stats, data, [seq], str(cache) if cache else None, progress=False)[seq]
    return ds, ds.seqs[seq]


def sequence_pairs(cfg, norm_stats: dict, data: Path, seq: str, frames: str | None,
                   cache: Path | None = None) -> Iterator[Pair]:
    """Model inputs {modality: (1, C, H, W)}, GT f2f and duration of each pair of ``seq`` in ``frames``."""
    ds, cached = open_pairs(cfg, norm_stats, data, seq, cache)
    for i in parse_frames(frames, len(ds)):
        item = ds[i]                                       # a window of one pair: (1, C, H, W) inputs
        f2f = np.asarray(item["f2f"][0], dtype=np.float64)
        yield Pair(frame=i, inputs={m: x for m, x in item["inputs"].items()},
                   f2f=f2f if np.all(np.isfinite(f2f)) else None,
                   dt=float(cached.times[i + 1] - cached.times[i]))
