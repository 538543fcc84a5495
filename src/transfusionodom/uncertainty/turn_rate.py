"""The calibration's turn term: rotation errors that grow with the pair's yaw.

A sigma map fitted on held-out pairs (:mod:`transfusionodom.uncertainty.calibration`) reads the raw sigma
(and the ICP's), and neither grows in a sharp turn, while the rotation errors do; the validation
sequences a map is fitted on may not turn at all. The term adds a variance proportional to the square
of the pair's predicted yaw ``psi`` (rad) on each axis ``a`` it is fitted for (``calibration.turn_axes``)::

    sigma_a'^2 = sigma_map,a^2 + (kappa_a psi)^2

which is what an error proportional to the rotation rate gives. ``kappa`` is fitted by maximum
likelihood with a free level ``c``, ``e ~ N(0, c sigma_map^2 + kappa^2 psi^2)``, on *training* pairs of
the sequences that turn most (:func:`turning_sequences`, ``calibration.turn_pairs`` of them): they have
the turns, and the ratio of the errors in a turn to the others transfers while their level does not
(``c`` takes it). The map is then fitted on the validation pairs with the term's variance taken out
(``explained`` in :func:`~transfusionodom.uncertainty.calibration.fit_calibration`), so a validation set
with turns does not count them twice.

Measurements: docs/notes/2026-12-17-uncertainty-calibration.md.
"""

from __future__ import annotations

from typing import Optional

import numpy as np
from torch.utils.data import ConcatDataset

from transfusionodom.uncertainty.poses import pose_components, relative_poses


def pair_yaw(rel: np.ndarray) -> np.ndarray:
    """The yaw (rad) of relative poses (..., 4, 4): the Euler angle of the project's pose
    components (:func:`transfusionodom.uncertainty.poses.pose_components`)."""
    return pose_components(np.asarray(rel, dtype=np.float64))[..., 5]


def turn_var(scale, yaw: np.ndarray) -> np.ndarray:
    """The term's variance (..., 6) of pairs with yaw ``yaw`` (...,): ``(kappa_a psi)^2``."""
    k = np.asarray(scale, dtype=np.float64)
    return (k * np.asarray(yaw, dtype=np.float64)[..., None]) ** 2


def fit_turn_scale(errors: np.ndarray, map_var: np.ndarray, yaw: np.ndarray, axes) -> np.ndarray:
    """``kappa`` (6,) (0 off ``axes``, indices 0-5) by maximum likelihood of ``errors`` (N, 6) under
    ``N(0, c_a map_var_a + kappa_a^2 yaw^2)`` with a free level ``c_a`` per axis; ``map_var`` (N, 6): the
    sigma map's variances of the same pairs, ``yaw`` (N,) their predicted yaw (rad). An axis whose
    errors do not grow with the yaw gets about 0."""
    from scipy.optimize import minimize

    e, v, y = (np.asarray(a, dtype=np.float64) for a in (errors, map_var, yaw))
    if not (e.shape == v.shape and e.ndim == 2 and y.shape == e.shape[:1]):
        raise ValueError(f"errors {e.shape}, map variances {v.shape} and yaw {y.shape} must be (N, 6), (N, 6), (N,)")
    kappa = np.zeros(e.shape[1])
    for a in axes:
        a = int(a)
        ok = np.isfinite(e[:, a]) & np.isfinite(v[:, a]) & (v[:, a] > 0) & np.isfinite(y)
        if ok.sum() < 10 or not np.any(y[ok] != 0):
            continue
        e2, va, y2 = e[ok, a] ** 2, v[ok, a], y[ok] ** 2
        ref = np.mean(va) / max(np.mean(y2), 1e-300)       # kappa^2 in units where both terms compare

        def nll(p):   # p = (log c, log(kappa^2 / ref)); the mean Gaussian NLL and its gradient
            c, k2 = np.exp(p[0]), np.exp(p[1]) * ref
            var = c * va + k2 * y2
            g = 0.5 * (1.0 / var - e2 / var ** 2)
            return 0.5 * np.mean(np.log(var) + e2 / var), np.array([np.mean(g * c * va), np.mean(g * k2 * y2)])

        r = minimize(nll, np.array([np.log(max(np.mean(e2 / va), 1e-300)), np.log(1e-3)]), jac=True,
                     method="L-BFGS-B", bounds=[(-30.0, 30.0), (-40.0, 20.0)])
        k2 = float(np.exp(r.x[1]) * ref)
        kappa[a] = np.sqrt(k2) if k2 > 1e-12 * ref else 0.0
    return kappa


def turning_sequences(pairs, max_pairs: int) -> list:
    """From a concatenation of :class:`~transfusionodom.data.windows.SequencePairs` (the trainer's
    ``train_pairs``), the sequences' datasets that turn most (sum of the squared true yaw a pair, from
    their poses), in that order, until ``max_pairs`` pairs are reached (at least one; none without
    poses or for ``max_pairs`` 0)."""
    parts = list(getattr(pairs, "datasets", [pairs])) if pairs is not None else []
    scored = []
    for ds in parts:
        seqs = list(getattr(ds, "seqs", {}).values())
        if len(seqs) != 1 or seqs[0].poses is None or len(ds) == 0:
            continue
        scored.append((float(np.sum(pair_yaw(relative_poses(seqs[0].poses)) ** 2)), ds))
    if max_pairs <= 0:
        return []
    chosen, n = [], 0
    for _, ds in sorted(scored, key=lambda t: -t[0]):
        if n >= max_pairs:
            break
        chosen.append(ds)
        n += len(ds)
    return chosen


def turning_pairs(pairs, max_pairs: int):
    """:func:`turning_sequences` as one dataset (a ``ConcatDataset``), or None when none is chosen:
    the ``turn_pairs`` of :func:`transfusionodom.inference.calibrate.calibrate_module`."""
    chosen = turning_sequences(pairs, max_pairs)
    return ConcatDataset(chosen) if chosen else None


def check_scale(scale) -> Optional[list]:
    """A stored ``turn_scale`` (6 numbers >= 0) or None; raises ValueError otherwise."""
    if scale is None:
        return None
    k = np.asarray(scale, dtype=np.float64)
    if k.shape != (6,) or not np.all(np.isfinite(k) & (k >= 0)):
        raise ValueError(f"calibration turn_scale must be 6 numbers >= 0 (x .. yaw), got {scale!r}")
    return k.tolist()
