"""The held-out correction gate (``calibration.correction_gate``): how much of the decoders' learned
correction a model with a prior keeps, per axis, fitted on pairs its network did not train on.

Such a model predicts ``m = p + c`` per pair: ``p`` its fitted priors alone (the ICP, the gyro), ``c``
the decoders' correction. On held-out pairs with true motion ``y`` (the validation pairs), each axis
keeps the least-squares fraction of the correction that explains what the priors miss::

    gamma = clip(sum c (y - p) / sum c^2, 0, 1)

so a correction that predicts the priors' error keeps ~1 of itself, one that is noise ~0, and the
model on those pairs is never worse than its priors alone (in the squared error the fit minimises).
Vectors are [t (m), log R (rad)] of the relative poses, the head's axes to first order.
``gamma`` goes into :attr:`PoseHead.correction_kept <transfusionodom.model.heads.PoseHead>` (and, for a model
with sparse-IMU gains, a second gamma fitted on the same pairs with their IMU cut to the two scan-time
samples into ``correction_kept_sparse``, its figures under ``"sparse_imu"``); the sigma
calibration then runs on the gated model. The fit and its figures are stored in the checkpoint
(``ckpt["correction_gate"]``) for the report.

- :func:`fit_gate`: gamma and the RMS errors of the priors, the full and the gated model, on arrays;
- :func:`gate_checkpoint`: predict the pairs with a checkpoint, fit, and store (atomically).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from transfusionodom.data.windows import sparse_imu_view
from transfusionodom.fsutil import atomic_path
from transfusionodom.geometry import so3_log
from transfusionodom.inference.checkpoint import load_module
from transfusionodom.inference.runner import has_priors, model_pair_fn, predict_pairs
from transfusionodom.training.checkpoints import DIGEST_KEY, read_checkpoint, weights_digest

MIN_PAIRS = 20            # fewer held-out pairs than this: the gate is not fitted (all kept)


def pose_vectors(T: np.ndarray) -> np.ndarray:
    """(N, 4, 4) relative poses -> (N, 6) [t, log R]."""
    T = torch.as_tensor(np.asarray(T), dtype=torch.float64)
    return torch.cat([T[:, :3, 3], so3_log(T[:, :3, :3])], dim=1).numpy()


def fit_gate(full: np.ndarray, priors: np.ndarray, truth: np.ndarray) -> dict:
    """(N, 6) vectors of the model, its priors alone and the truth (rows with a non-finite truth are
    dropped) -> ``{"kept": [6], "pairs": n, "rms_priors" / "rms_full" / "rms_gated": [6]}``
    (RMS of the error per axis, m and rad). Fewer than :data:`MIN_PAIRS` usable pairs: all kept."""
    ok = np.isfinite(truth).all(1) & np.isfinite(full).all(1) & np.isfinite(priors).all(1)
    f, p, y = full[ok], priors[ok], truth[ok]
    c, r = f - p, y - p
    cc = (c * c).sum(0)
    kept = np.ones(6)
    if len(f) >= MIN_PAIRS:
        with np.errstate(divide="ignore", invalid="ignore"):
            kept = np.where(cc > 0, np.clip((c * r).sum(0) / cc, 0.0, 1.0), 1.0)
    rms = lambda e: np.sqrt((e * e).mean(0)).tolist() if len(e) else [float("nan")] * 6   # noqa: E731
    return {"kept": kept.tolist(), "pairs": int(len(f)), "rms_priors": rms(r), "rms_full": rms(y - f),
            "rms_gated": rms(y - p - kept * c)}


def gate_vectors(module, pairs, batch_size: int = 32) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(full, priors alone, truth) (N, 6) vectors of ``module`` over a dataset of pairs (one pass)."""
    fn = model_pair_fn(module.eval(), with_priors_only=True)
    truth = []

    def with_truth(batch: dict):
        truth.append(batch["f2f"].flatten(0, 1).double().numpy())
        return fn(batch)

    T, _, extra = predict_pairs(pairs, with_truth, batch_size=batch_size, progress=False, with_lidar=True)
    return pose_vectors(T), pose_vectors(extra["T_priors"]), pose_vectors(np.concatenate(truth))


def gate_checkpoint(path: str | Path, pairs, seqs=()) -> dict:
    """Fit the gate of the checkpoint at ``path`` on ``pairs`` (held out from its training) and store
    it in the checkpoint: the head's ``correction_kept`` (refitted from 1, so a second call gives the
    same) and ``ckpt["correction_gate"]`` (:func:`fit_gate`'s dict and ``seqs``). A model without a
    prior, or no pairs: nothing is written; returns {}."""
    module = load_module(path)
    head = module.model.head
    if not has_priors(module) or pairs is None or not len(pairs):
        return {}
    head.correction_kept.fill_(1.0)
    gate = fit_gate(*gate_vectors(module, pairs))
    gate["seqs"] = [str(s) for s in seqs]
    ckpt = read_checkpoint(path)
    ckpt["state_dict"]["model.head.correction_kept"] = torch.tensor(gate["kept"], dtype=head.correction_kept.dtype)
    if float(getattr(head, "sparse_fitted", 0.0)):   # the same pairs with a one-sample-a-scan IMU, its own gains
        head.correction_kept_sparse.fill_(1.0)
        head.sparse_imu = True
        with sparse_imu_view(pairs):
            gate["sparse_imu"] = fit_gate(*gate_vectors(module, pairs))
        head.sparse_imu = False
        ckpt["state_dict"]["model.head.correction_kept_sparse"] = torch.tensor(gate["sparse_imu"]["kept"],
                                                                               dtype=head.correction_kept.dtype)
    if DIGEST_KEY in ckpt:
        ckpt[DIGEST_KEY] = weights_digest(ckpt["state_dict"])
    ckpt["correction_gate"] = gate
    with atomic_path(Path(path)) as tmp:
        torch.save(ckpt, tmp)
    return gate


def stored_gate(path: str | Path) -> dict | None:
    """The gate stored in the checkpoint at ``path`` (:func:`gate_checkpoint`'s dict), None if it has none."""
    gate = read_checkpoint(path, check_digest=False).get("correction_gate")
    return gate if isinstance(gate, dict) else None
