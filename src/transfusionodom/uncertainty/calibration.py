"""Post-hoc calibration of the predicted sigmas, per axis, stored in checkpoints.

The network is trained by eq. 19-21, where one log-variance per axis weighs the pair's f2f
error *and* its window-accumulated f2g error, so ``exp(s)`` estimates their sum and is several
times wider than the f2f error alone. After training a map per axis (x, y, z, roll, pitch, yaw)
from the raw sigma to a calibrated one is fitted on held-out pairs (``calibration.method``):

- ``isotonic`` (default): ``sigma' = f_a(sigma)`` with ``f_a`` nondecreasing
  (:func:`fit_isotonic`): the pairs are sorted by their raw sigma into ``calibration.bins``
  equal-count bins, each bin's knot is (mean log raw sigma, log RMS f2f error of the bin), the
  bin variances are made nondecreasing by isotonic regression, and ``log f`` is piecewise linear
  in ``log sigma`` between the knots (constant ratio ``sigma'/sigma`` beyond the end knots).
  ``sigma'`` stays a Gaussian standard deviation per pair: the error's RMS among pairs with that
  raw sigma. It changes the *shape* of ``e / sigma'``: where the raw sigma ranks the errors but
  with the wrong slope, ``e / (k sigma)`` is a heavy-tailed scale mixture for every one scale ``k``;
- ``variance_scale``: one scale ``k_a`` per axis by maximum likelihood (:func:`fit_variance_scales`),
  ``sigma' = sqrt(k_a) sigma`` (the special case ``f_a(sigma) = sqrt(k_a) sigma``).

Where it lives: ``checkpoint["calibration"]`` (a top-level key of plain Python numbers, so
``torch.load(weights_only=True)`` reads it)::

    {"method": "isotonic", "axes": ["x", ..., "yaw"],
     "log_sigma_raw": [[...knots of x...], ..., [...yaw...]], "log_sigma": [[...], ...],
     "pairs": N, "sequences": ["08", ...]}
    {"method": "variance_scale", "family": "gaussian", "axes": [...], "variance_scale": [k_x, ..., k_yaw], ...}

A checkpoint without the key is uncalibrated (:data:`IDENTITY`); one without ``method`` is a
variance scale (the first format). It is written by :func:`transfusionodom.training.trainer.fit` at
the end of training into ``best.ckpt`` and ``last.ckpt`` (each fitted with its own weights) with
the configured method on the validation pairs (``calibration.fit_on: train+val``: also on every
training pair), and by ``tfodom calibrate`` for any checkpoint::

    tfodom calibrate --checkpoint CKPT --data DIR --seqs 08 [--method isotonic|variance_scale] [--out CALIBRATED.ckpt]

(default ``--out``: ``CKPT`` itself, replaced atomically; the raw sigmas stay recoverable since
only the map is stored). Checkpoints Lightning writes during training carry no calibration:
a calibration is valid for the weights it was fitted with only.

For a model with both priors (``model.lidar_prior`` and ``model.imu_prior=gyro``) the calibration
also holds the gyro-bias estimate (:mod:`transfusionodom.uncertainty.bias`, ``calibration.bias_axes``;
``"rotation_bias": {"axes": ["roll", "pitch"], "lidar_offset": [c_roll, c_pitch, c_yaw], "warmup": 50}``):
the ICP's mean rotation error on the fit pairs. Prediction removes the estimate from each
sequence's rotations, and the sigma map is fitted to the errors left after it. The first ``warmup``
pairs of a sequence, which the estimate has not reached, keep the bias: on the estimate's axes the map
is fitted without them, and they get a factor of their own, ``"warmup_scale": [k_roll, k_pitch, k_yaw]``
(>= 1; :func:`fit_calibration`).

The turn term (:mod:`transfusionodom.uncertainty.turn_rate`, ``calibration.turn_axes``): rotation errors grow with
the pair's yaw, which neither the raw sigma nor the ICP's sees, so the calibrated variance also gets
``(kappa_a psi)^2`` (``"turn_scale": [k_x, ..., k_yaw]``, ``psi`` the pair's predicted yaw in rad),
``kappa`` fitted on the training sequences that turn most. :meth:`Calibration.apply_log_var` then needs
the predicted yaw (``yaw=``).
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np

from transfusionodom.uncertainty.bias import ROTATION_AXES, RotationBias, add_icp_errors, fit_rotation_bias
from transfusionodom.errors import UserError
from transfusionodom.uncertainty.turn_rate import check_scale, fit_turn_scale, pair_yaw, turn_var

AXES = ("x", "y", "z", "roll", "pitch", "yaw")
FAMILIES = ("gaussian", "laplace")
METHODS = ("isotonic", "variance_scale")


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
    ok = _ok_rows(e, s)
    z = np.where(ok, np.abs(e) / np.where(ok, s, 1.0), 0.0)
    n = ok.sum(0)
    if family == "gaussian":
        k = (z**2).sum(0) / np.maximum(n, 1)
    else:
        k = 2.0 * ((z.sum(0) / np.maximum(n, 1)) ** 2)
    k = np.where(n > 0, k, 1.0)
    return np.maximum(k, 1e-12)


def fit_icp_score(errors: np.ndarray, sigmas: np.ndarray, icp_sigmas: np.ndarray,
                  explained: Optional[np.ndarray] = None) -> list[list[float]]:
    """Per axis ``w = (a, b, c)`` of the score ``log sigma_s = a + b log sigma_raw + c log sigma_icp``
    by Gaussian maximum likelihood of ``errors`` (N, 6) (BFGS from ``(log RMS e, 0, 0)``, a small ridge
    on b and c). ``icp_sigmas``: the ICP's Gauss-Newton sigmas of the same pairs (``lidar_prior``).
    ``explained`` (N, 6): a variance of each pair accounted for elsewhere (the turn term), added to
    the score's in the likelihood."""
    from scipy.optimize import minimize

    e, s, g = (np.asarray(x, dtype=np.float64) for x in (errors, sigmas, icp_sigmas))
    u_all = np.zeros_like(e) if explained is None else np.asarray(explained, dtype=np.float64)
    if not (e.shape == s.shape == g.shape and e.ndim == 2):
        raise ValueError(f"errors {e.shape}, sigmas {s.shape}, icp sigmas {g.shape} must all be (N, D)")
    W = []
    for j in range(e.shape[1]):
        ok = _ok_rows(e[:, j], s[:, j]) & np.isfinite(g[:, j]) & (g[:, j] > 0)
        if ok.sum() < 3:
            W.append([0.0, 1.0, 0.0])
            continue
        F = np.stack([np.ones(ok.sum()), np.log(s[ok, j]), np.log(g[ok, j])], 1)
        F0 = F.mean(0)
        F0[0] = 0.0
        Fc = F - F0                                    # centred features: a well-conditioned fit
        e2, u = e[ok, j] ** 2, u_all[ok, j]

        def nll(w):
            v0 = np.exp(2.0 * (Fc @ w))
            var = v0 + u
            q = e2 / var
            dl = (1.0 - q) * v0 / var                  # d(0.5 log var + 0.5 q) / d(Fc @ w)
            return np.mean(0.5 * np.log(var) + 0.5 * q) + 1e-4 * (w[1] ** 2 + w[2] ** 2), \
                np.r_[np.mean(dl), np.mean(Fc[:, 1] * dl), np.mean(Fc[:, 2] * dl)] + 2e-4 * np.r_[0.0, w[1], w[2]]

        w0 = np.array([0.5 * np.log(max(e2.mean(), 1e-300)), 0.0, 0.0])
        w = minimize(nll, w0, jac=True, method="BFGS").x
        W.append([float(w[0] - w[1] * F0[1] - w[2] * F0[2]), float(w[1]), float(w[2])])
    return W


def icp_score_log_sigma(weights, log_sigma: np.ndarray, log_icp: np.ndarray) -> np.ndarray:
    """(..., 6) raw log sigmas and ICP log sigmas -> the score's log sigmas (:func:`fit_icp_score`)."""
    W = np.asarray(weights, dtype=np.float64)                     # (6, 3)
    return W[:, 0] + W[:, 1] * log_sigma + W[:, 2] * log_icp


def _ok_rows(e: np.ndarray, s: np.ndarray) -> np.ndarray:
    return np.isfinite(e) & np.isfinite(s) & (s > 0)


def fit_isotonic(errors: np.ndarray, sigmas: np.ndarray, bins: int = 8, min_per_bin: int = 30,
                 explained: Optional[np.ndarray] = None,
                 quantile: float = 0.0) -> tuple[list[list[float]], list[list[float]]]:
    """A nondecreasing map raw sigma -> calibrated sigma per axis, as knots in log-log.

    Per axis the usable pairs (finite, sigma > 0) are sorted by sigma and split into
    ``min(bins, n // min_per_bin)`` (at least 1) equal-count bins; a bin's knot is
    ``x = mean(log sigma)`` and its variance ``mean(e^2)``; the variances are made
    nondecreasing in ``x`` by isotonic regression (weighted by the bin sizes) and
    ``y = 0.5 log(variance)``. Bins with the same ``x`` (a constant raw sigma) merge.

    ``explained`` (N, 6): a variance of each pair accounted for elsewhere (the turn term), taken out of
    each bin's variance (which keeps at least 1 % of its own).

    ``quantile`` q in (0, 1): a bin's variance is ``(Q_q(|e|) / z_q)^2`` instead of ``mean(e^2)``, with
    ``Q_q`` the bin's q-quantile of ``|e|`` and ``z_q`` a Gaussian's (q = 0.9545: z = 2), so the bin's
    coverage at ``z_q`` sigma is right whatever its tail; a few pairs far out (a world where the model
    fails) no longer widen the bin for the rest. The same for Gaussian errors; it needs bins of some
    hundred pairs (``calibration.bin_quantile``, with ``fit_on=train+val``). 0: ``mean(e^2)``.

    Returns ``(x, y)``: for each axis the knots' ``log sigma_raw`` (increasing) and
    ``log sigma_calibrated``; an axis with no usable pair gets the identity knot ``([0], [0])``.
    """
    from scipy.optimize import isotonic_regression

    check_quantile(quantile)
    e = np.asarray(errors, dtype=np.float64)
    s = np.asarray(sigmas, dtype=np.float64)
    if e.ndim != 2 or e.shape != s.shape:
        raise ValueError(f"errors {e.shape} and sigmas {s.shape} must both be (N, D)")
    u_all = np.zeros_like(e) if explained is None else np.asarray(explained, dtype=np.float64)
    xs, ys = [], []
    for j in range(e.shape[1]):
        ok = _ok_rows(e[:, j], s[:, j])
        ej, lj, uj = e[ok, j], np.log(s[ok, j]), u_all[ok, j]
        if not len(ej):
            xs.append([0.0]), ys.append([0.0])
            continue
        parts = np.array_split(np.argsort(lj, kind="stable"), max(1, min(int(bins), len(ej) // min_per_bin)))
        x = np.array([lj[p].mean() for p in parts])
        n = np.array([len(p) for p in parts], dtype=np.float64)
        m2 = np.array([bin_second_moment(ej[p], quantile) for p in parts])
        v = np.array([max(m - np.mean(uj[p]), 0.01 * m) for m, p in zip(m2, parts)])
        keep = np.r_[True, np.diff(x) > 1e-9 * np.maximum(1.0, np.abs(x[1:]))]
        grp = np.cumsum(keep) - 1                                    # merge knots with the same x
        n_g = np.bincount(grp, n)
        x, v = np.bincount(grp, x * n) / n_g, np.bincount(grp, v * n) / n_g
        v = np.maximum(isotonic_regression(v, weights=n_g).x, 1e-300)
        xs.append([float(t) for t in x]), ys.append([float(t) for t in 0.5 * np.log(v)])
    return xs, ys


def check_quantile(q: float) -> None:
    """``calibration.bin_quantile``: 0 or a number in (0, 1); raises ValueError otherwise."""
    if not (q == 0 or 0 < q < 1):
        raise ValueError(f"the isotonic bins' quantile must be 0 (mean square) or in (0, 1), got {q!r}")


def bin_second_moment(e: np.ndarray, quantile: float = 0.0) -> float:
    """A bin's Gaussian variance from its errors ``e``: ``mean(e^2)`` (``quantile`` 0), else
    ``(Q_q(|e|) / z_q)^2`` (:func:`fit_isotonic`)."""
    if quantile == 0:
        return float(np.mean(e ** 2))
    from scipy.stats import norm

    return float((np.quantile(np.abs(e), quantile) / norm.ppf(0.5 + 0.5 * quantile)) ** 2)


def isotonic_log_sigma(log_sigma: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Calibrated log sigma of raw ``log_sigma`` through knots ``(x, y)`` of :func:`fit_isotonic`:
    linear between the knots, constant ``y - x`` beyond the end knots."""
    x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
    ls = np.asarray(log_sigma, dtype=np.float64)
    inside = np.interp(ls, x, y)
    return np.where(ls < x[0], ls + (y[0] - x[0]), np.where(ls > x[-1], ls + (y[-1] - x[-1]), inside))


@dataclass
class Calibration:
    """A per-axis map of predicted log-variances ``s = log sigma^2`` (module docstring).

    ``method="variance_scale"``: ``s + log(variance_scale)``; ``"isotonic"``: through the knots
    ``log_sigma_raw`` / ``log_sigma`` (six lists, one per axis)."""

    variance_scale: np.ndarray = field(default_factory=lambda: np.ones(6))   # (6,) x, y, z, roll, pitch, yaw
    family: str = "gaussian"
    pairs: int = 0
    sequences: list = field(default_factory=list)
    method: str = "variance_scale"
    log_sigma_raw: Optional[list] = None      # isotonic: 6 lists of knots (increasing)
    log_sigma: Optional[list] = None          # isotonic: 6 lists, same lengths
    rotation_bias: RotationBias = field(default_factory=RotationBias)   # the gyro-bias estimate (bias.py)
    icp_weights: Optional[list] = None        # 6 x (a, b, c): the map reads a + b log sigma + c log sigma_icp
    warmup_scale: Optional[list] = None       # roll, pitch, yaw: sigma factor of a sequence's first pairs
    #                                           (before the bias estimate starts; rotation_bias.warmup)
    sequence_var: Optional[list] = None       # x .. yaw: variance of an error shared by a sequence's pairs
    #                                           (the drift envelope's; covariance.propagate's bias_cov)
    turn_scale: Optional[list] = None         # x .. yaw: kappa of the turn term (kappa psi)^2 (turn_rate.py)

    @property
    def is_identity(self) -> bool:
        return self.method == "variance_scale" and bool(np.all(self.variance_scale == 1.0)) \
            and not self.rotation_bias.active and self.icp_weights is None and self.warmup_scale is None \
            and self.sequence_var is None and self.turn_scale is None

    def warm_rows(self, n: int) -> Optional[np.ndarray]:
        """(n,) True for the pairs of one sequence (in order) that the bias estimate has not reached
        (the first ``rotation_bias.warmup`` pairs, at least the first), whose rotations keep the gyro's
        bias and get :attr:`warmup_scale`; None when the calibration has no such scale."""
        if self.warmup_scale is None or not self.rotation_bias.active:
            return None
        return self.rotation_bias.warm_rows(n)

    def correct(self, rel: np.ndarray, theta_lidar: Optional[np.ndarray]) -> np.ndarray:
        """One sequence's relative poses (N, 4, 4) in order, with the gyro-bias estimate removed
        (:mod:`transfusionodom.uncertainty.bias`) when the calibration has one and the LiDAR prior's rotations
        (N, 3) are given (None: an ONNX model or no prior; ``rel`` unchanged)."""
        if theta_lidar is None or not self.rotation_bias.active:
            return rel
        return self.rotation_bias.correct(rel, theta_lidar)

    def _apply_np(self, s: np.ndarray) -> np.ndarray:
        s = np.asarray(s, dtype=np.float64)
        if self.method == "variance_scale":
            return s + np.log(self.variance_scale)
        out = np.empty_like(s)
        for j in range(6):
            out[..., j] = 2.0 * isotonic_log_sigma(0.5 * s[..., j], self.log_sigma_raw[j], self.log_sigma[j])
        return out

    @property
    def needs_icp(self) -> bool:
        """The map reads the ICP's Gauss-Newton sigmas (``lidar_prior_sigma``) besides the raw ones."""
        return self.icp_weights is not None

    def _score(self, s: np.ndarray, icp_sigma) -> np.ndarray:
        s = np.asarray(s, dtype=np.float64)
        if self.icp_weights is None:
            return s
        if icp_sigma is None:
            raise ValueError("this calibration reads the ICP's sigmas (icp_weights), and none were given")
        g = np.log(np.maximum(np.asarray(icp_sigma, dtype=np.float64), 1e-300))
        return 2.0 * icp_score_log_sigma(self.icp_weights, 0.5 * s, g)

    def _warm(self, out: np.ndarray, warm) -> np.ndarray:
        if warm is None or self.warmup_scale is None:
            return out
        w = np.asarray(warm, dtype=bool)
        out = out.copy()
        out[..., 3:] += np.where(w[..., None], 2.0 * np.log(np.asarray(self.warmup_scale, dtype=np.float64)), 0.0)
        return out

    @property
    def needs_yaw(self) -> bool:
        """The turn term reads the pairs' predicted yaw (``apply_log_var(..., yaw=)``)."""
        return self.turn_scale is not None

    def _turn(self, out: np.ndarray, yaw) -> np.ndarray:
        if self.turn_scale is None:
            return out
        if yaw is None:
            raise ValueError("this calibration has a turn term (turn_scale): give the pairs' predicted yaw")
        return np.log(np.exp(out) + turn_var(self.turn_scale, yaw))

    def apply_log_var(self, s, icp_sigma=None, warm=None, yaw=None):
        """Raw (bounded) log-variances (..., 6) (numpy or torch) -> calibrated ones, same type.
        ``icp_sigma`` (..., 6): the ICP's Gauss-Newton sigmas of the same pairs, needed when
        :attr:`needs_icp`. ``warm`` (...,) bool: the pairs the bias estimate has not reached
        (:meth:`warm_rows`), whose rotation sigmas get :attr:`warmup_scale`. ``yaw`` (...,): the pairs'
        predicted yaw (rad, :func:`~transfusionodom.uncertainty.turn_rate.pair_yaw`), needed when :attr:`needs_yaw`."""
        if icp_sigma is not None and not isinstance(icp_sigma, np.ndarray):
            icp_sigma = icp_sigma.detach().cpu().double().numpy()
        if yaw is not None and not isinstance(yaw, np.ndarray):
            yaw = np.asarray(yaw.detach().cpu().double().numpy() if hasattr(yaw, "detach") else yaw, dtype=np.float64)
        try:
            import torch

            if isinstance(s, torch.Tensor):
                out = self._turn(self._warm(self._apply_np(self._score(s.detach().cpu().double().numpy(), icp_sigma)),
                                            warm), yaw)
                return torch.as_tensor(out, dtype=s.dtype, device=s.device)
        except ImportError:  # pragma: no cover
            pass
        return self._turn(self._warm(self._apply_np(self._score(s, icp_sigma)), warm), yaw)

    def factors(self) -> list[tuple[float, float]]:
        """Per axis the smallest and largest factor ``sigma' / sigma`` (equal for variance_scale)."""
        if self.method == "variance_scale":
            return [(float(np.sqrt(k)), float(np.sqrt(k))) for k in self.variance_scale]
        r = [np.exp(np.asarray(y) - np.asarray(x)) for x, y in zip(self.log_sigma_raw, self.log_sigma)]
        return [(float(v.min()), float(v.max())) for v in r]

    def to_dict(self) -> dict:
        """Plain-Python form stored as ``checkpoint["calibration"]`` (weights_only safe)."""
        d = {"method": self.method, "axes": list(AXES), "pairs": int(self.pairs),
             "sequences": [str(x) for x in self.sequences]}
        if self.method == "variance_scale":
            d.update(family=self.family, variance_scale=[float(v) for v in self.variance_scale])
        else:
            d.update(log_sigma_raw=[[float(t) for t in a] for a in self.log_sigma_raw],
                     log_sigma=[[float(t) for t in a] for a in self.log_sigma])
        if self.rotation_bias.active:
            d["rotation_bias"] = self.rotation_bias.to_dict()
        if self.icp_weights is not None:
            d["icp_weights"] = [[float(v) for v in w] for w in self.icp_weights]
        if self.warmup_scale is not None:
            d["warmup_scale"] = [float(v) for v in self.warmup_scale]
        if self.sequence_var is not None:
            d["sequence_var"] = [float(v) for v in self.sequence_var]
        if self.turn_scale is not None:
            d["turn_scale"] = [float(v) for v in self.turn_scale]
        return d

    @classmethod
    def from_dict(cls, d: Optional[dict]) -> "Calibration":
        """``checkpoint.get("calibration")`` -> Calibration; None / missing = identity (scale 1)."""
        if not d:
            return cls()
        method = d.get("method", "variance_scale")
        icp = d.get("icp_weights")
        if icp is not None:
            W = np.asarray(icp, dtype=np.float64)
            if W.shape != (6, 3) or not np.all(np.isfinite(W)):
                raise ValueError(f"calibration icp_weights must be 6 x 3 finite numbers, got {icp!r}")
            icp = W.tolist()
        warm = d.get("warmup_scale")
        if warm is not None:
            k = np.asarray(warm, dtype=np.float64)
            if k.shape != (3,) or not np.all(np.isfinite(k) & (k > 0)):
                raise ValueError(f"calibration warmup_scale must be 3 positive numbers (roll, pitch, yaw), got {warm!r}")
            warm = k.tolist()
        seq_var = d.get("sequence_var")
        if seq_var is not None:
            v = np.asarray(seq_var, dtype=np.float64)
            if v.shape != (6,) or not np.all(np.isfinite(v) & (v >= 0)):
                raise ValueError(f"calibration sequence_var must be 6 variances >= 0 (x .. yaw), got {seq_var!r}")
            seq_var = v.tolist()
        common = dict(pairs=int(d.get("pairs", 0)), sequences=list(d.get("sequences", [])), method=method,
                      rotation_bias=RotationBias.from_dict(d.get("rotation_bias")), icp_weights=icp,
                      warmup_scale=warm, sequence_var=seq_var, turn_scale=check_scale(d.get("turn_scale")))
        if method == "variance_scale":
            k = np.asarray(d["variance_scale"], dtype=np.float64)
            if k.shape != (6,) or not np.all(np.isfinite(k) & (k > 0)):
                raise ValueError(f"calibration variance_scale must be 6 positive numbers, got {d['variance_scale']!r}")
            return cls(k, d.get("family", "gaussian"), **common)
        if method != "isotonic":
            raise ValueError(f"calibration method {method!r} is not one of {', '.join(METHODS)}")
        xs, ys = d.get("log_sigma_raw"), d.get("log_sigma")
        if not (isinstance(xs, list) and isinstance(ys, list) and len(xs) == len(ys) == 6):
            raise ValueError("isotonic calibration needs 6 lists of knots in log_sigma_raw and log_sigma")
        for x, y in zip(xs, ys):
            x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
            if x.ndim != 1 or not len(x) or x.shape != y.shape or not np.all(np.isfinite(x) & np.isfinite(y)) \
                    or np.any(np.diff(x) <= 0) or np.any(np.diff(y) < 0):
                raise ValueError("isotonic knots must be finite, x increasing, y nondecreasing, same lengths")
        return cls(log_sigma_raw=[list(map(float, x)) for x in xs], log_sigma=[list(map(float, y)) for y in ys],
                   **common)


IDENTITY = Calibration()


def checkpoint_calibration(ckpt: dict) -> Calibration:
    """The calibration stored in a checkpoint dict (identity when it has none)."""
    return Calibration.from_dict(ckpt.get("calibration"))


def pair_errors_and_sigmas(module, pairs, batch_size: int = 32, device: str = "cpu",
                           bias_axes=(), lidar_offset: Optional[np.ndarray] = None, icp_stats: Optional[dict] = None
                           ) -> tuple[np.ndarray, np.ndarray, RotationBias, Optional[np.ndarray], np.ndarray,
                                      np.ndarray]:
    """Raw f2f errors (N, 6), raw sigmas (N, 6) of a model on a dataset of pairs, the gyro-bias
    estimate fitted on them (inactive unless ``bias_axes`` and the model has a LiDAR prior), the
    ICP's Gauss-Newton sigmas (N, 6) (None without the prior), (N,) True for the pairs the bias
    estimate has not reached (the first ``warmup`` of each sequence; all False without an estimate)
    and (N,) the predicted yaw (rad; the turn term's feature). ``lidar_offset``: the ICP's rotation
    offset measured elsewhere (:func:`transfusionodom.uncertainty.bias.icp_offsets`), else from these pairs.
    ``icp_stats``: a dict that receives the ICP's per-sequence error sums of these pairs
    (:func:`transfusionodom.uncertainty.bias.icp_errors_by_sequence`'s, from the ICP the model ran: no second pass).

    ``pairs``: a dataset of window-of-1 dicts with ``inputs``, ``f2f``, ``seq`` and ``start`` (a
    :class:`~transfusionodom.data.windows.SequencePairs`, a concatenation of them, or the trainer's
    ``val_pairs``). Errors as :func:`transfusionodom.interpret.uncertainty.pair_errors` (m, rad;
    LiDAR frame), after the bias estimate, which runs along each sequence in order.
    """
    from transfusionodom.interpret.uncertainty import pair_errors
    from transfusionodom.inference.predict import model_pair_fn, predict_pairs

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


def bias_axes_of(cfg) -> list[str]:
    """``calibration.bias_axes`` of a config whose model has both priors (LiDAR ICP and gyro), else none."""
    mcfg, ccfg = cfg.model, cfg.calibration
    both = getattr(mcfg, "lidar_prior", "none") != "none" and getattr(mcfg, "imu_prior", "none") == "gyro"
    return list(getattr(ccfg, "bias_axes", [])) if both else []


def fit_calibration(errors: np.ndarray, sigmas: np.ndarray, method: str = "isotonic", family: str = "gaussian",
                    bins: int = 8, sequences=(), icp_sigmas: Optional[np.ndarray] = None,
                    warm: Optional[np.ndarray] = None, warm_axes=(),
                    explained: Optional[np.ndarray] = None, quantile: float = 0.0) -> Calibration:
    """A :class:`Calibration` of raw ``sigmas`` (N, 6) for ``errors`` (N, 6) by ``method``; with
    ``icp_sigmas`` (N, 6) the map reads the score of :func:`fit_icp_score` instead of the raw sigma.

    ``warm`` (N,) bool and ``warm_axes`` (rotation indices 0-2, the bias estimate's axes): the pairs
    before the bias estimate starts. Their rotation errors keep the gyro's bias, so on those axes the
    map is fitted without them, and their own factor (``warmup_scale``, at least 1) is the RMS of their
    error over the mapped sigma. (One world of 400 pairs has 50 such pairs, 12 %; a test world of 1300
    has 4 %: fitted together, the map was too wide for the rest.)

    ``explained`` (N, 6): a variance of each pair that another term accounts for (the turn term's
    ``(kappa psi)^2``): the isotonic map and the ICP score are fitted to what is left, and the warm-up
    factor compares the errors with the map and the term together. (``variance_scale`` ignores it.)
    ``quantile``: the isotonic bins' statistic (:func:`fit_isotonic`; 0: the mean square)."""
    if method not in METHODS:
        raise ValueError(f"calibration method must be one of {METHODS}, got {method!r}")
    w = None if warm is None else np.asarray(warm, dtype=bool)
    if w is not None and len(warm_axes) and w.any():
        cols = [3 + int(a) for a in warm_axes]
        rest = np.array(errors, dtype=np.float64)
        rest[np.ix_(w, cols)] = np.nan                       # _ok_rows drops them from the map's fit
        cal = fit_calibration(rest, sigmas, method, family, bins, sequences, icp_sigmas, explained=explained,
                              quantile=quantile)
        mapped = np.exp(cal.apply_log_var(2.0 * np.log(np.asarray(sigmas, dtype=np.float64)[w]),
                                          None if icp_sigmas is None else np.asarray(icp_sigmas)[w]))
        mapped = np.sqrt(mapped + (0.0 if explained is None else np.asarray(explained, dtype=np.float64)[w]))
        z = np.asarray(errors, dtype=np.float64)[w] / mapped
        k = np.ones(3)
        for a in warm_axes:
            zj = z[:, 3 + int(a)]
            zj = zj[np.isfinite(zj)]
            k[int(a)] = max(1.0, float(np.sqrt(np.mean(zj ** 2)))) if len(zj) else 1.0
        cal.warmup_scale = k.tolist()
        return cal
    common = dict(pairs=len(errors), sequences=[str(s) for s in sequences])
    if icp_sigmas is not None:
        W = fit_icp_score(errors, sigmas, icp_sigmas, explained)
        score = np.exp(icp_score_log_sigma(W, np.log(np.maximum(sigmas, 1e-300)),
                                           np.log(np.maximum(icp_sigmas, 1e-300))))
        cal = fit_calibration(errors, score, method, family, bins, sequences, explained=explained, quantile=quantile)
        cal.icp_weights = W
        return cal
    if method == "variance_scale":
        return Calibration(fit_variance_scales(errors, sigmas, family), family, method=method, **common)
    xs, ys = fit_isotonic(errors, sigmas, bins, explained=explained, quantile=quantile)
    return Calibration(method=method, log_sigma_raw=xs, log_sigma=ys, **common)


def turn_axes_of(cfg) -> list[int]:
    """``calibration.turn_axes`` as indices 0-5 (x .. yaw)."""
    return [AXES.index(a) for a in getattr(cfg.calibration, "turn_axes", [])]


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
    the ICP the model runs on them (as :func:`transfusionodom.uncertainty.bias.icp_offsets` would give, without its
    second pass); ``lidar_offset`` and ``sequence_var`` are then ignored."""
    ccfg = module.cfg.calibration
    if family is None:
        family = "laplace" if module.cfg.loss.distance == "l1" else "gaussian"
    stats = {} if offsets_from_pairs else None
    e, sig, bias, icp, warm, yaw = pair_errors_and_sigmas(module, pairs, batch_size, bias_axes=bias_axes_of(module.cfg),
                                                          lidar_offset=None if offsets_from_pairs else lidar_offset,
                                                          icp_stats=stats)
    if stats:
        from transfusionodom.uncertainty.bias import axis_indices, shared_error_var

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


def write_calibrated(ckpt_path: str | Path, calibration: Calibration, out: str | Path | None = None) -> Path:
    """Store ``calibration`` in the checkpoint at ``ckpt_path``, written atomically to ``out``
    (default: replace ``ckpt_path``). Returns the path written."""
    import torch

    from transfusionodom.fsutil import atomic_path
    from transfusionodom.training.checkpoints import read_checkpoint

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
    from torch.utils.data import ConcatDataset

    from transfusionodom.uncertainty.bias import icp_offsets
    from transfusionodom.inference.predict import load_module, sequence_pairs

    module = load_module(checkpoint)
    from transfusionodom.uncertainty.turn_rate import turning_pairs

    if bin_quantile is not None:
        module.cfg.calibration.bin_quantile = float(bin_quantile)

    extra = [s for s in dict.fromkeys((offset_seqs or []) + (turn_seqs or [])) if s not in seqs]
    all_pairs = sequence_pairs(module.cfg, module.hparams.get("norm_stats") or {}, data, list(seqs) + extra, cache,
                               progress=progress)
    offset = spread = None
    if offset_seqs and bias_axes_of(module.cfg):
        offset, spread = icp_offsets(ConcatDataset([all_pairs[s] for s in offset_seqs]), module.model.fov,
                                     bias_axes_of(module.cfg))
    turn = turning_pairs(ConcatDataset([all_pairs[s] for s in turn_seqs]),
                         int(module.cfg.calibration.turn_pairs)) if turn_seqs else None
    cal = calibrate_module(module, ConcatDataset([all_pairs[s] for s in seqs]), seqs, family,
                           method=method, bins=bins, lidar_offset=offset, sequence_var=spread, turn_pairs=turn)
    write_calibrated(checkpoint, cal, out)
    return cal


def describe(cal: Calibration) -> str:
    """One line: the factors sigma'/sigma per axis (a range for isotonic)."""
    f = ", ".join(f"{a} {lo:.3g}" if np.isclose(lo, hi) else f"{a} {lo:.3g}-{hi:.3g}"
                  for a, (lo, hi) in zip(AXES, cal.factors()))
    what = cal.family if cal.method == "variance_scale" else f"{len(cal.log_sigma_raw[0])} knots on x"
    line = f"{cal.method}: sigma x {f} ({what}, {cal.pairs} pairs of {', '.join(cal.sequences) or '?'})"
    b = cal.rotation_bias
    if b.active:
        line += ("; gyro bias estimated from the ICP on " + ", ".join(ROTATION_AXES[a] for a in b.axes)
                 + " (ICP offset " + ", ".join(f"{1e6 * b.lidar_offset[a]:+.0f}" for a in b.axes) + " urad)")
    if cal.warmup_scale is not None:
        line += (f"; the first {b.warmup} pairs of a sequence: sigma x "
                 + ", ".join(f"{ROTATION_AXES[a]} {cal.warmup_scale[a]:.3g}" for a in range(3)))
    if cal.sequence_var is not None:
        line += "; error shared by a sequence's pairs (sd) " + ", ".join(
            f"{a} {np.sqrt(v):.2g}" for a, v in zip(AXES, cal.sequence_var))
    if cal.turn_scale is not None:
        line += "; turn term: sigma grows by " + ", ".join(
            f"{a} {100 * k:.3g} %" for a, k in zip(AXES, cal.turn_scale) if k > 0) + " of the pair's yaw"
    return line


# --------------------------------------------------------------------------- CLI


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", required=True, help="a checkpoint of tfodom train")
    p.add_argument("--data", required=True, help="dataset folder holding the calibration sequences")
    p.add_argument("--seqs", nargs="+", required=True, help="held-out sequences to fit on (not the test ones)")
    p.add_argument("--out", default=None, help="calibrated checkpoint to write (default: replace --checkpoint)")
    p.add_argument("--method", choices=METHODS, default=None,
                   help="isotonic (monotone map raw -> calibrated sigma) or variance_scale (one factor per "
                        "axis); default: the checkpoint's calibration.method")
    p.add_argument("--bins", type=int, default=None, help="isotonic: raw-sigma bins per axis (default: "
                                                           "the checkpoint's calibration.bins)")
    p.add_argument("--bin-quantile", type=float, default=None,
                   help="isotonic: set each bin's sigma from this quantile of |error| (0.9545: half of it) instead "
                        "of its RMS; 0 = the RMS (default: the checkpoint's calibration.bin_quantile). Wants bins "
                        "of some hundred pairs: --seqs with the training sequences too")
    p.add_argument("--family", choices=FAMILIES, default=None,
                   help="variance_scale: error distribution (default: gaussian for loss.distance=l2, laplace for l1)")
    p.add_argument("--cache", default=None, help="pre-processing cache folder (default DATA/cache/<key>)")
    p.add_argument("--offset-seqs", nargs="+", default=None,
                   help="a model with both priors: sequences on which the ICP's rotation offset of the gyro-bias "
                        "estimate is measured (default --seqs; tfodom train uses every training and validation one)")
    p.add_argument("--turn-seqs", nargs="+", default=None,
                   help="sequences with turns (training ones will do) on which the turn term is fitted: the "
                        "rotation sigmas' growth with the pair's yaw (default: none, no turn term; tfodom train "
                        "uses the training sequences that turn most)")


def run(args: argparse.Namespace) -> int:
    seqs = [s.zfill(2) if s.isdigit() else s for s in args.seqs]
    if args.bins is not None and args.bins < 1:
        raise UserError("--bins must be >= 1", "tfodom calibrate")
    if args.bin_quantile is not None:
        try:
            check_quantile(args.bin_quantile)
        except ValueError:
            raise UserError(f"--bin-quantile {args.bin_quantile} must be 0 or in (0, 1)", "tfodom calibrate") from None
    offset_seqs = [s.zfill(2) if s.isdigit() else s for s in args.offset_seqs] if args.offset_seqs else None
    turn_seqs = [s.zfill(2) if s.isdigit() else s for s in args.turn_seqs] if args.turn_seqs else None
    cal = calibrate_checkpoint(args.checkpoint, args.data, seqs, args.out, args.cache, args.family,
                               method=args.method, bins=args.bins, offset_seqs=offset_seqs, turn_seqs=turn_seqs,
                               bin_quantile=args.bin_quantile)
    print(f"{args.out or args.checkpoint}: calibrated, {describe(cal)}")
    return 0
