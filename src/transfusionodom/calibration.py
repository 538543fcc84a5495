"""Post-hoc calibration of the predicted sigmas (one variance scale per axis), stored in checkpoints.

The network is trained by eq. 19-21, where one log-variance per axis weighs the pair's f2f
error *and* its window-accumulated f2g error, so ``exp(s)`` estimates their sum and is several
times wider than the f2f error alone. After training, one variance scale ``k_a`` per axis
(x, y, z, roll, pitch, yaw) is fitted on the validation sequences by maximum likelihood of the
f2f errors (:func:`fit_variance_scales`), and the calibrated sigma is ``sqrt(k_a) * sigma_a``
(i.e. ``s_a + log k_a``).

Where it lives: ``checkpoint["calibration"]`` (a top-level key of plain Python numbers, so
``torch.load(weights_only=True)`` reads it)::

    {"method": "variance_scale", "family": "gaussian", "axes": ["x", ..., "yaw"],
     "variance_scale": [k_x, ..., k_yaw], "pairs": N, "sequences": ["08", ...]}

A checkpoint without the key is uncalibrated (every scale 1, :data:`IDENTITY`). It is written
by :func:`transfusionodom.train.trainer.fit` at the end of training into ``best.ckpt`` and
``last.ckpt`` (each fitted with its own weights) when validation sequences exist, and by
``tfodom calibrate`` for any checkpoint::

    tfodom calibrate --checkpoint CKPT --data DIR --seqs 08 [--out CALIBRATED.ckpt]

(default ``--out``: ``CKPT`` itself, replaced atomically; the raw sigmas stay recoverable since
only the scales are stored). Checkpoints Lightning writes during training carry no calibration:
a calibration is valid for the weights it was fitted with only.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np

from transfusionodom.errors import UserError

AXES = ("x", "y", "z", "roll", "pitch", "yaw")
FAMILIES = ("gaussian", "laplace")


def fit_variance_scales(errors: np.ndarray, sigmas: np.ndarray, family: str = "gaussian") -> np.ndarray:
    """Maximum-likelihood variance scale per axis for errors ``e`` and predicted std devs ``sigma``.

    The model is ``e_ia ~ D(0, k_a * sigma_ia^2)`` with one unknown ``k_a`` per axis ``a`` and a
    zero-mean family ``D`` parameterised by its variance:

    - ``gaussian``: the NLL ``0.5 log(k sigma^2) + e^2 / (2 k sigma^2)`` is minimal at
      ``k_a = mean_i(e_ia^2 / sigma_ia^2)``;
    - ``laplace`` (scale ``b = sigma / sqrt 2``): minimal at ``sqrt(k_a) = sqrt(2) * mean_i(|e_ia| / sigma_ia)``.

    Args:
        errors: (N, D) prediction minus ground truth (any units).
        sigmas: (N, D) predicted standard deviations, same units, > 0.
        family: ``gaussian`` or ``laplace``.

    Returns:
        (D,) variance scales (dimensionless; 1 = the sigmas were right). Rows with a non-finite
        value or a sigma <= 0 are ignored; an axis with no usable row gets 1.
    """
    e = np.asarray(errors, dtype=np.float64)
    s = np.asarray(sigmas, dtype=np.float64)
    if e.ndim != 2 or e.shape != s.shape:
        raise ValueError(f"errors {e.shape} and sigmas {s.shape} must both be (N, D)")
    if family not in FAMILIES:
        raise ValueError(f"family must be one of {FAMILIES}, got {family!r}")
    ok = np.isfinite(e) & np.isfinite(s) & (s > 0)
    z = np.where(ok, np.abs(e) / np.where(ok, s, 1.0), 0.0)
    n = ok.sum(0)
    if family == "gaussian":
        k = (z**2).sum(0) / np.maximum(n, 1)
    else:
        k = 2.0 * ((z.sum(0) / np.maximum(n, 1)) ** 2)
    k = np.where(n > 0, k, 1.0)
    return np.maximum(k, 1e-12)


@dataclass
class Calibration:
    """Per-axis variance scales applied to predicted log-variances: ``s + log(scale)``."""

    variance_scale: np.ndarray = field(default_factory=lambda: np.ones(6))   # (6,) x, y, z, roll, pitch, yaw
    family: str = "gaussian"
    pairs: int = 0
    sequences: list = field(default_factory=list)

    @property
    def is_identity(self) -> bool:
        return bool(np.all(self.variance_scale == 1.0))

    def apply_log_var(self, s):
        """Bounded log-variances (..., 6) (numpy or torch) -> calibrated ones, same type."""
        shift = np.log(self.variance_scale)
        try:
            import torch

            if isinstance(s, torch.Tensor):
                return s + torch.as_tensor(shift, dtype=s.dtype, device=s.device)
        except ImportError:  # pragma: no cover
            pass
        return np.asarray(s) + shift

    def to_dict(self) -> dict:
        """Plain-Python form stored as ``checkpoint["calibration"]`` (weights_only safe)."""
        return {"method": "variance_scale", "family": self.family, "axes": list(AXES),
                "variance_scale": [float(v) for v in self.variance_scale], "pairs": int(self.pairs),
                "sequences": [str(x) for x in self.sequences]}

    @classmethod
    def from_dict(cls, d: Optional[dict]) -> "Calibration":
        """``checkpoint.get("calibration")`` -> Calibration; None / missing = identity (scale 1)."""
        if not d:
            return cls()
        k = np.asarray(d["variance_scale"], dtype=np.float64)
        if k.shape != (6,) or not np.all(np.isfinite(k) & (k > 0)):
            raise ValueError(f"calibration variance_scale must be 6 positive numbers, got {d['variance_scale']!r}")
        return cls(k, d.get("family", "gaussian"), int(d.get("pairs", 0)), list(d.get("sequences", [])))


IDENTITY = Calibration()


def checkpoint_calibration(ckpt: dict) -> Calibration:
    """The calibration stored in a checkpoint dict (identity when it has none)."""
    return Calibration.from_dict(ckpt.get("calibration"))


def pair_errors_and_sigmas(module, pairs, batch_size: int = 32, device: str = "cpu") -> tuple[np.ndarray, np.ndarray]:
    """Raw f2f errors (N, 6) and raw sigmas (N, 6) of a model on a dataset of pairs.

    ``pairs``: a dataset of window-of-1 dicts with ``inputs`` and ``f2f`` (a
    :class:`~transfusionodom.data.windows.SequencePairs` or the trainer's ``val_pairs``).
    Errors as :func:`transfusionodom.interpret.uncertainty.pair_errors` (m, rad; LiDAR frame).
    """
    from transfusionodom.interpret.uncertainty import pair_errors
    from transfusionodom.predict import model_pair_fn, predict_pairs

    if not len(pairs):
        return np.zeros((0, 6)), np.zeros((0, 6))
    fn = model_pair_fn(module.eval().to(device), device)
    truth = []

    def with_truth(batch: dict):   # the project's prediction path, keeping each batch's true f2f
        truth.append(batch["f2f"].flatten(0, 1).double().numpy())
        return fn(batch)

    T, s = predict_pairs(pairs, with_truth, batch_size=batch_size, progress=False)
    return pair_errors(T, np.concatenate(truth)), np.exp(0.5 * s.astype(np.float64))


def calibrate_module(module, pairs, sequences=(), family: Optional[str] = None, batch_size: int = 32) -> Calibration:
    """Fit a :class:`Calibration` of ``module`` on ``pairs`` (see :func:`pair_errors_and_sigmas`).

    ``family`` defaults to the loss' distance: ``gaussian`` for ``l2``, ``laplace`` for ``l1``."""
    if family is None:
        family = "laplace" if module.cfg.loss.distance == "l1" else "gaussian"
    e, sig = pair_errors_and_sigmas(module, pairs, batch_size)
    if not len(e):
        raise UserError("no pairs to calibrate on", ", ".join(map(str, sequences)) or "validation")
    return Calibration(fit_variance_scales(e, sig, family), family, len(e), [str(s) for s in sequences])


def write_calibrated(ckpt_path: str | Path, calibration: Calibration, out: str | Path | None = None) -> Path:
    """Store ``calibration`` in the checkpoint at ``ckpt_path``, written atomically to ``out``
    (default: replace ``ckpt_path``). Returns the path written."""
    import torch

    from transfusionodom.fsutil import atomic_path
    from transfusionodom.train.checkpoints import read_checkpoint

    ckpt = read_checkpoint(ckpt_path)
    ckpt["calibration"] = calibration.to_dict()
    target = Path(out) if out else Path(ckpt_path)
    with atomic_path(target) as tmp:
        torch.save(ckpt, tmp)
    return target


def calibrate_checkpoint(checkpoint: str | Path, data: str | Path, seqs: list[str], out: str | Path | None = None,
                         cache: str | None = None, family: Optional[str] = None, progress: bool = True) -> Calibration:
    """``tfodom calibrate``: fit on ``seqs`` of dataset ``data`` and write the calibrated checkpoint."""
    from transfusionodom.predict import load_module, sequence_pairs

    module = load_module(checkpoint)
    all_pairs = sequence_pairs(module.cfg, module.hparams.get("norm_stats") or {}, data, list(seqs), cache,
                               progress=progress)
    from torch.utils.data import ConcatDataset

    cal = calibrate_module(module, ConcatDataset([all_pairs[s] for s in seqs]), seqs, family)
    write_calibrated(checkpoint, cal, out)
    return cal


def describe(cal: Calibration) -> str:
    """One line: the sigma factors sqrt(k) per axis."""
    return "sigma x " + ", ".join(f"{a} {np.sqrt(k):.3g}" for a, k in zip(AXES, cal.variance_scale)) + \
        f" ({cal.family}, {cal.pairs} pairs of {', '.join(cal.sequences) or '?'})"


# --------------------------------------------------------------------------- CLI


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", required=True, help="a checkpoint of tfodom train")
    p.add_argument("--data", required=True, help="dataset folder holding the calibration sequences")
    p.add_argument("--seqs", nargs="+", required=True, help="held-out sequences to fit on (not the test ones)")
    p.add_argument("--out", default=None, help="calibrated checkpoint to write (default: replace --checkpoint)")
    p.add_argument("--family", choices=FAMILIES, default=None,
                   help="error distribution (default: gaussian for loss.distance=l2, laplace for l1)")
    p.add_argument("--cache", default=None, help="pre-processing cache folder (default DATA/cache/<key>)")


def run(args: argparse.Namespace) -> int:
    seqs = [s.zfill(2) if s.isdigit() else s for s in args.seqs]
    cal = calibrate_checkpoint(args.checkpoint, args.data, seqs, args.out, args.cache, args.family)
    print(f"{args.out or args.checkpoint}: calibrated, {describe(cal)}")
    return 0
