"""The calibration pass: run a model on held-out pairs and store the fitted sigma calibration.

The maps themselves and their fits on arrays are :mod:`transfusionodom.uncertainty.calibration`; this
module runs the model (and its ICP) to get the errors and raw sigmas they are fitted on:

- :func:`pair_errors_and_sigmas`: a model's f2f errors, raw sigmas, ICP sigmas and predicted yaw on pairs;
- :func:`calibrate_module`: fit a :class:`~transfusionodom.uncertainty.calibration.Calibration` of a model;
- :func:`icp_offsets`: the ICP alone over pairs, its rotation offset and the shared error per sequence;
- :func:`write_calibrated`: store a calibration in a checkpoint (atomically);
- :func:`calibrate_checkpoint`: ``tfodom calibrate``;
- :func:`calibrate_after_fit`: the calibration after training, ``fit(..., after_fit=calibrate_after_fit)``:
  ``best.ckpt`` and ``last.ckpt`` (``calibration.checkpoints``, each with its own weights) are calibrated
  with the configured method on the validation pairs (``calibration.fit_on: train+val``: also on every
  training pair), when the data module has validation pairs and validation ran (:func:`calibrate_run`);
  first, with ``calibration.correction_gate``, the correction gate of a model with a prior is fitted on
  the validation pairs (:func:`transfusionodom.inference.gate.gate_checkpoint`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import numpy as np
import torch
from torch.utils.data import ConcatDataset, DataLoader

from transfusionodom.config import Config
from transfusionodom.data.windows import collate_windows
from transfusionodom.errors import UserError
from transfusionodom.fsutil import atomic_path
from transfusionodom.inference.checkpoint import load_module
from transfusionodom.inference.gate import gate_checkpoint
from transfusionodom.inference.runner import model_pair_fn, predict_pairs, sequence_pairs
from transfusionodom.model.priors.icp import projective_icp
from transfusionodom.training.checkpoints import read_checkpoint
from transfusionodom.training.module import flatten_inputs
from transfusionodom.uncertainty.bias import (RotationBias, add_icp_errors, axis_indices, fit_rotation_bias,
                                              rotation_offset, shared_error_var)
from transfusionodom.uncertainty.calibration import Calibration, bias_axes_of, fit_calibration, turn_axes_of
from transfusionodom.uncertainty.poses import pair_errors
from transfusionodom.uncertainty.turn_rate import fit_turn_scale, pair_yaw, turn_var, turning_pairs


def pair_errors_and_sigmas(module, pairs, batch_size: int = 32, device: str = "cpu",
                           bias_axes=(), lidar_offset: Optional[np.ndarray] = None, icp_stats: Optional[dict] = None
                           ) -> tuple[np.ndarray, np.ndarray, RotationBias, Optional[np.ndarray], np.ndarray,
                                      np.ndarray]:
    """Raw f2f errors (N, 6), raw sigmas (N, 6) of a model on a dataset of pairs, the gyro-bias
    estimate fitted on them (inactive unless ``bias_axes`` and the model has a LiDAR prior), the
    ICP's Gauss-Newton sigmas (N, 6) (None without the prior), (N,) True for the pairs the bias
    estimate has not reached (the first ``warmup`` of each sequence; all False without an estimate)
    and (N,) the predicted yaw (rad; the turn term's feature). ``lidar_offset``: the ICP's rotation
    offset measured elsewhere (:func:`icp_offsets`), else from these pairs.
    ``icp_stats``: a dict that receives the ICP's per-sequence error sums of these pairs
    (:func:`icp_errors_by_sequence`'s, from the ICP the model ran: no second pass).

    ``pairs``: a dataset of window-of-1 dicts with ``inputs``, ``f2f``, ``seq`` and ``start`` (a
    :class:`~transfusionodom.data.windows.SequencePairs`, a concatenation of them, or the trainer's
    ``val_pairs``). Errors as :func:`transfusionodom.uncertainty.poses.pair_errors` (m, rad;
    LiDAR frame), after the bias estimate, which runs along each sequence in order.
    """
    if not len(pairs):
        return np.zeros((0, 6)), np.zeros((0, 6)), RotationBias(), None, np.zeros(0, bool), np.zeros(0)
    fn = model_pair_fn(module.eval().to(device), device)
    truth, keys = [], []

    def with_truth(batch: dict):   # the project's prediction path, keeping each batch's truth and order
        truth.append(batch["f2f"].flatten(0, 1).double().numpy())
        seq = batch.get("seq")
        keys.extend(zip([str(x) for x in seq] if seq is not None else [""] * len(truth[-1]),
                        [int(x) for x in batch["start"]] if "start" in batch else range(len(truth[-1]))))
        return fn(batch)

    T, s, lidar = predict_pairs(pairs, with_truth, batch_size=batch_size, progress=False, with_lidar=True)
    gt = np.concatenate(truth)
    if icp_stats is not None and lidar is not None:
        add_icp_errors(icp_stats, np.concatenate([lidar["t"], lidar["theta"]], 1), gt, [k[0] for k in keys])
    bias = RotationBias()
    warm = np.zeros(len(T), bool)
    if bias_axes and lidar is not None:
        bias = fit_rotation_bias(lidar["theta"], gt, bias_axes, lidar_offset=lidar_offset)
        for seq in dict.fromkeys(k[0] for k in keys):      # each sequence in its own order
            idx = np.array(sorted((i for i, k in enumerate(keys) if k[0] == seq), key=lambda i: keys[i][1]))
            T[idx] = bias.correct(T[idx], lidar["theta"][idx])
            warm[idx] = bias.warm_rows(len(idx))
    return (pair_errors(T, gt), np.exp(0.5 * s.astype(np.float64)), bias, None if lidar is None else lidar["sigma"],
            warm, pair_yaw(T))


def _leaves(ds) -> list:
    """The datasets a (nested) ``ConcatDataset`` concatenates, in order; ``[ds]`` for any other."""
    parts = getattr(ds, "datasets", None)
    return [leaf for d in parts for leaf in _leaves(d)] if parts is not None else [ds]


def rows_within(pairs, subset) -> Optional[np.ndarray]:
    """The row indices of ``subset``'s pairs among ``pairs`` (both datasets of sequences, nested
    ``ConcatDataset`` s of the same sequence datasets), in ``subset``'s order; None unless each of
    ``subset``'s datasets is one of ``pairs``'."""
    starts, at = {}, 0
    for leaf in _leaves(pairs):
        starts.setdefault(id(leaf), at)
        at += len(leaf)
    rows = []
    for leaf in _leaves(subset):
        if id(leaf) not in starts:
            return None
        rows.append(starts[id(leaf)] + np.arange(len(leaf)))
    return np.concatenate(rows) if rows else None


def calibrate_module(module, pairs, sequences=(), family: Optional[str] = None, batch_size: int = 32,
                     method: Optional[str] = None, bins: Optional[int] = None,
                     lidar_offset: Optional[np.ndarray] = None,
                     sequence_var: Optional[np.ndarray] = None, turn_pairs=None,
                     offsets_from_pairs: bool = False) -> Calibration:
    """Fit a :class:`Calibration` of ``module`` on ``pairs`` (see :func:`pair_errors_and_sigmas`).

    ``method`` / ``bins`` default to the module's ``calibration.method`` / ``calibration.bins``;
    ``family`` (variance_scale) to the loss' distance: ``gaussian`` for ``l2``, ``laplace`` for ``l1``.
    ``turn_pairs``: pairs with turns (the trainer's :func:`~transfusionodom.uncertainty.turn_rate.turning_sequences`
    of the training pairs) on which the turn term's ``kappa`` of ``calibration.turn_axes`` is fitted
    against a first map; the map is then refitted with the term's variance taken out. None or empty:
    no turn term. ``offsets_from_pairs``: ``pairs`` are every pair the ICP's offsets are measured on
    (``fit_on=train+val``): the rotation offset of the gyro-bias estimate and ``sequence_var`` come from
    the ICP the model runs on them (as :func:`icp_offsets` would give, without its
    second pass); ``lidar_offset`` and ``sequence_var`` are then ignored."""
    ccfg = module.cfg.calibration
    if family is None:
        family = "laplace" if module.cfg.loss.distance == "l1" else "gaussian"
    stats = {} if offsets_from_pairs else None
    e, sig, bias, icp, warm, yaw = pair_errors_and_sigmas(module, pairs, batch_size, bias_axes=bias_axes_of(module.cfg),
                                                          lidar_offset=None if offsets_from_pairs else lidar_offset,
                                                          icp_stats=stats)
    if stats:
        sequence_var = shared_error_var(stats, axis_indices(bias.axes)) if len(stats) >= 3 else None
    if not len(e):
        raise UserError("no pairs to calibrate on", ", ".join(map(str, sequences)) or "validation")
    icp_used = getattr(ccfg, "icp_feature", False)

    def fit(explained=None):
        return fit_calibration(e, sig, method or ccfg.method, family, int(bins or ccfg.bins), sequences,
                               icp if icp_used else None, warm, bias.axes, explained,
                               quantile=float(getattr(ccfg, "bin_quantile", 0.0)))

    cal = fit()
    axes = turn_axes_of(module.cfg)
    if axes and turn_pairs is not None and len(turn_pairs):
        rows = rows_within(pairs, turn_pairs)
        if rows is not None:            # fit_on=train+val: the turn pairs were among those just predicted
            et, st, it, wt, yt = e[rows], sig[rows], None if icp is None else icp[rows], warm[rows], yaw[rows]
        else:
            c = bias.lidar_offset if bias.active else lidar_offset      # the same estimate as on ``pairs``
            et, st, _, it, wt, yt = pair_errors_and_sigmas(module, turn_pairs, batch_size,
                                                           bias_axes=bias_axes_of(module.cfg), lidar_offset=c)
        map_var = np.exp(cal.apply_log_var(2.0 * np.log(st), it if icp_used else None, wt))
        kappa = fit_turn_scale(et, map_var, yt, axes)
        if np.any(kappa > 0):
            cal = fit(turn_var(kappa, yaw))
            cal.turn_scale = kappa.tolist()
    cal.rotation_bias = bias
    if sequence_var is not None:
        cal.sequence_var = [float(v) for v in sequence_var]
    return cal


def icp_errors_by_sequence(pairs, fov: tuple[float, float], batch_size: int = 64) -> dict[str, tuple]:
    """The ICP alone on a dataset of window-of-1 pairs with ``inputs``, ``f2f`` (and ``seq``): per
    sequence ``(n, sum, sum of squares)`` of its component error ``[t_icp - t_true, theta_icp -
    theta_true]`` (6,) (m, rad). ``fov``: (fov_up, fov_down) of the range images (the model's)."""
    out: dict[str, tuple] = {}
    with torch.no_grad():
        for batch in DataLoader(pairs, batch_size=batch_size, shuffle=False, collate_fn=collate_windows):
            x = flatten_inputs(batch["inputs"])
            motion = projective_icp(x["vertex"], x["normal"], *fov).double().numpy()
            T = batch["f2f"].flatten(0, 1).double().numpy()
            seqs = [str(v) for v in batch["seq"]] if "seq" in batch else [""] * len(T)
            add_icp_errors(out, motion, T, seqs)
    return out


def icp_offsets(pairs, fov: tuple[float, float], bias_axes=()) -> tuple[np.ndarray, Optional[np.ndarray]]:
    """The ICP alone over a dataset of window-of-1 pairs: its mean rotation error
    ``mean(theta_icp - theta_true)`` (3,) (rad; the estimate's ``c``) and the variance of an error
    shared by a sequence's pairs (6,) (:func:`~transfusionodom.uncertainty.bias.shared_error_var`, with ``c``
    removed on ``bias_axes``; None with fewer than 3 sequences): the drift envelope's
    ``Calibration.sequence_var``. The ICP has no learned weight, so the training pairs measure it as well as
    held-out ones do: the calibration after training uses every training and validation pair (with ``calibration.fit_on=train+val`` from its calibration pass instead,
    :func:`~transfusionodom.uncertainty.bias.add_icp_errors`). The spread stands for the model's: a fused
    model that adds the ICP at its head keeps the ICP's per-sequence translation offsets
    (docs/notes/2026-12-17-uncertainty-calibration.md)."""
    stats = icp_errors_by_sequence(pairs, fov)
    spread = shared_error_var(stats, axis_indices(bias_axes)) if len(stats) >= 3 else None
    return rotation_offset(stats)[0], spread


def write_calibrated(ckpt_path: str | Path, calibration: Calibration, out: str | Path | None = None) -> Path:
    """Store ``calibration`` in the checkpoint at ``ckpt_path``, written atomically to ``out``
    (default: replace ``ckpt_path``). Returns the path written."""
    ckpt = read_checkpoint(ckpt_path)
    ckpt["calibration"] = calibration.to_dict()
    target = Path(out) if out else Path(ckpt_path)
    with atomic_path(target) as tmp:
        torch.save(ckpt, tmp)
    return target


def calibrate_checkpoint(checkpoint: str | Path, data: str | Path, seqs: list[str], out: str | Path | None = None,
                         cache: str | None = None, family: Optional[str] = None, progress: bool = True,
                         method: Optional[str] = None, bins: Optional[int] = None,
                         offset_seqs: Optional[list[str]] = None, turn_seqs: Optional[list[str]] = None,
                         bin_quantile: Optional[float] = None) -> Calibration:
    """``tfodom calibrate``: fit on ``seqs`` of dataset ``data`` and write the calibrated checkpoint.
    ``offset_seqs``: where the ICP's rotation offset of the gyro-bias estimate is measured (a model with
    both priors; default ``seqs``; the ICP has no learned weight, so training sequences may be given).
    ``turn_seqs``: sequences with turns (training ones will do) on which the turn term of
    ``calibration.turn_axes`` is fitted, the ``calibration.turn_pairs`` that turn most; none: no turn term.
    ``bin_quantile``: the isotonic bins' quantile (default the checkpoint's ``calibration.bin_quantile``)."""
    module = load_module(checkpoint)
    check_options(module.cfg, method, family, bins, bin_quantile, offset_seqs, turn_seqs, checkpoint)
    if bin_quantile is not None:
        module.cfg.calibration.bin_quantile = float(bin_quantile)

    extra = [s for s in dict.fromkeys((offset_seqs or []) + (turn_seqs or [])) if s not in seqs]
    all_pairs = sequence_pairs(module.cfg, module.hparams.get("norm_stats") or {}, data, list(seqs) + extra, cache,
                               progress=progress)
    blind = [s for s in dict.fromkeys(list(seqs) + extra) if all_pairs[s].seqs[s].poses is None]
    if blind:
        raise UserError(f"sequence {blind[0]} has no ground truth (poses/{blind[0]}.txt): a calibration is fitted on "
                        "the errors against it; give sequences with ground truth", data)
    offset = spread = None
    if offset_seqs and bias_axes_of(module.cfg):
        offset, spread = icp_offsets(ConcatDataset([all_pairs[s] for s in offset_seqs]), module.model.fov,
                                     bias_axes_of(module.cfg))
    turn = turning_pairs(ConcatDataset([all_pairs[s] for s in turn_seqs]),
                         int(module.cfg.calibration.turn_pairs)) if turn_seqs else None
    cal = calibrate_module(module, ConcatDataset([all_pairs[s] for s in seqs]), seqs, family,
                           method=method, bins=bins, lidar_offset=offset, sequence_var=spread, turn_pairs=turn)
    before = getattr(module, "calibration", None)
    if cal.is_identity and before is not None and not before.is_identity:
        raise UserError("the fit on these sequences is the identity (no usable error): the checkpoint's "
                        "calibration is kept", checkpoint)
    write_calibrated(checkpoint, cal, out)
    return cal


def check_options(cfg: Config, method, family, bins, bin_quantile, offset_seqs, turn_seqs, where) -> None:
    """Refuse the options of ``tfodom calibrate`` that cannot apply to this checkpoint's calibration (instead of
    ignoring them): ``--family`` with isotonic, ``--bins`` / ``--bin-quantile`` with variance_scale,
    ``--offset-seqs`` without a gyro-bias estimate, ``--turn-seqs`` without ``calibration.turn_axes``."""
    method = method or cfg.calibration.method
    if family is not None and method != "variance_scale":
        raise UserError(f"--family applies to --method variance_scale, not {method}", where)
    if method != "isotonic":
        for flag, value in (("--bins", bins), ("--bin-quantile", bin_quantile)):
            if value is not None:
                raise UserError(f"{flag} applies to --method isotonic, not {method}", where)
    if offset_seqs and not bias_axes_of(cfg):
        raise UserError("--offset-seqs: this model has no gyro-bias estimate (it needs both priors, "
                        "model.lidar_prior and model.imu_prior=gyro)", where)
    if turn_seqs and not turn_axes_of(cfg):
        raise UserError("--turn-seqs: this model's calibration.turn_axes is empty (no turn term to fit)", where)


def calibration_pairs(cfg: Config, data) -> tuple[object, list[str]]:
    """The pairs the end-of-training calibration is fitted on (``calibration.fit_on``) and their
    sequences: the validation pairs, and for ``train+val`` also every pair of the training
    sequences (``data.train_pairs``, set by :func:`~transfusionodom.data.loaders.build_data`; those of
    ``calibration.train_worlds``)."""
    seqs = list(cfg.data.val_seqs)
    train = getattr(data, "train_pairs", None)
    if cfg.calibration.fit_on == "train+val" and train is not None and len(train):
        return ConcatDataset([train, data.val_pairs]), list(getattr(data, "train_pair_seqs", cfg.data.train_seqs)) + seqs
    return data.val_pairs, seqs


def offset_pairs(data):
    """Every training and validation pair (the ICP's rotation offset of the gyro-bias estimate,
    :func:`icp_offsets`, which no learned weight enters)."""
    parts = [d for d in (getattr(data, "train_pairs", None), getattr(data, "val_pairs", None))
             if d is not None and len(d)]
    return ConcatDataset(parts) if parts else None


def turn_pairs_of(cfg: Config, data):
    """The training pairs the calibration's turn term is fitted on: the training sequences that turn
    most, ``calibration.turn_pairs`` pairs of them (:func:`transfusionodom.uncertainty.turn_rate.turning_pairs`);
    None without a turn term or training pairs."""
    train = getattr(data, "train_pairs", None)
    if not cfg.calibration.turn_axes or train is None or not len(train):
        return None
    return turning_pairs(train, int(cfg.calibration.turn_pairs))


def calibrate_run(run_dir: str | Path, val_pairs, seqs, offset_pairs=None, turn_pairs=None,
                  names=("best.ckpt", "last.ckpt")) -> dict[str, dict]:
    """Fit and store the sigma calibration (the checkpoint's ``calibration.method``) of
    ``run_dir/checkpoints/{best,last}.ckpt`` (``names``: those of ``calibration.checkpoints``; each
    with its own weights) on ``val_pairs``;
    returns ``{checkpoint name: the stored calibration dict}``. ``offset_pairs``: where the ICP's
    rotation offset is measured for a model with both priors (default: ``val_pairs``); ``turn_pairs``:
    where the turn term is fitted (:func:`turn_pairs_of`; None: no turn term)."""
    done, offset, spread = {}, None, None
    # fit_on=train+val: the calibration pairs are the offset pairs, and the first calibration's own pass
    # measures the ICP's offsets (the ICP has no learned weight: the next checkpoint reuses them)
    inside = offset_pairs is not None and len(offset_pairs) == len(val_pairs) \
        and rows_within(val_pairs, offset_pairs) is not None
    for name in names:
        path = Path(run_dir) / "checkpoints" / name
        if path.is_file():
            module = load_module(path)
            first = offset is None and offset_pairs is not None and bool(bias_axes_of(module.cfg))
            if first and not inside:
                offset, spread = icp_offsets(offset_pairs, module.model.fov, bias_axes_of(module.cfg))
            cal = calibrate_module(module, val_pairs, seqs, lidar_offset=offset, sequence_var=spread,
                                   turn_pairs=turn_pairs, offsets_from_pairs=first and inside)
            if first and inside and cal.rotation_bias.active:
                offset = cal.rotation_bias.lidar_offset
                spread = cal.sequence_var
            write_calibrated(path, cal)
            done[name] = cal.to_dict()
    return done


def calibrate_after_fit(cfg: Config, run_dir: str | Path, data, trainer) -> dict[str, dict]:
    """The calibration at the end of training, for ``fit(..., after_fit=calibrate_after_fit)`` (called in
    every training process, after ``trainer.fit``): when the data module has validation pairs and
    validation ran (``limit_val_batches`` not 0), make sure ``last.ckpt`` holds the end of training, then
    (in the first process) fit and store the calibration of ``calibration.checkpoints`` on
    :func:`calibration_pairs` (:func:`calibrate_run`). Returns ``{checkpoint name: the stored calibration
    dict}`` (empty when nothing was calibrated, or in the other processes)."""
    val = getattr(data, "val_pairs", None)
    if val is None or trainer.limit_val_batches == 0 or not len(val):
        return {}
    last = Path(run_dir) / "checkpoints" / "last.ckpt"
    if not last.is_file():   # written every N steps: make sure the end of training has one
        trainer.save_checkpoint(str(last), weights_only=False)
    if not trainer.is_global_zero:
        return {}
    names = [f"{n}.ckpt" for n in cfg.calibration.checkpoints]
    if cfg.calibration.correction_gate:      # on the validation pairs alone: the network trained on the others
        for name in names:
            if (Path(run_dir) / "checkpoints" / name).is_file():
                gate_checkpoint(Path(run_dir) / "checkpoints" / name, val, cfg.data.val_seqs)
    pairs, seqs = calibration_pairs(cfg, data)
    return calibrate_run(run_dir, pairs, seqs, offset_pairs(data), turn_pairs_of(cfg, data), names=names)
