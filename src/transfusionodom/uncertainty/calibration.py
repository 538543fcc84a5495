"""Post-hoc calibration of the predicted sigmas, per axis: the maps and their stored form.

The network's log-variances weigh the pair's f2f error and its window-accumulated f2g error
(eq. 19-21), so the raw ``exp(s)`` is wider than the f2f error alone. A :class:`Calibration` maps the
raw sigma of each axis (x, y, z, roll, pitch, yaw) to a calibrated one (``calibration.method``):

- ``isotonic`` (default): ``sigma' = f_a(sigma)`` with ``f_a`` nondecreasing, piecewise linear in
  log-log between knots (:func:`~transfusionodom.uncertainty.fits.fit_isotonic`; constant ratio
  ``sigma'/sigma`` beyond the end knots). ``sigma'`` stays a Gaussian standard deviation per pair;
- ``variance_scale``: one scale ``k_a`` per axis by maximum likelihood, ``sigma' = sqrt(k_a) sigma``
  (:func:`~transfusionodom.uncertainty.fits.fit_variance_scales`).

Stored form: ``checkpoint["calibration"]``, a top-level key of plain Python numbers (so
``torch.load(weights_only=True)`` reads it)::

    {"method": "isotonic", "axes": ["x", ..., "yaw"],
     "log_sigma_raw": [[...knots of x...], ..., [...yaw...]], "log_sigma": [[...], ...],
     "pairs": N, "sequences": ["08", ...]}
    {"method": "variance_scale", "family": "gaussian", "axes": [...], "variance_scale": [k_x, ..., k_yaw], ...}

A checkpoint without the key is uncalibrated (:data:`IDENTITY`); one without ``method`` is a
variance scale (the first format). The calibration pass that runs a model and writes the key is
:mod:`transfusionodom.inference.calibrate` (after training, and ``tfodom calibrate`` for any checkpoint).
A calibration is valid for the weights it was fitted with only.

Optional terms, each a key of the stored form:

- ``rotation_bias`` (models with both priors, ``calibration.bias_axes``): the gyro-bias estimate of
  :mod:`transfusionodom.uncertainty.bias`; prediction removes it from each sequence's rotations and the
  map is fitted to the errors left after it. The first ``warmup`` pairs of a sequence, which the estimate
  has not reached, get a factor of their own, ``warmup_scale`` (roll, pitch, yaw; >= 1).
- ``icp_weights``: the map reads a score of the raw sigma and the ICP's Gauss-Newton sigma
  (``calibration.icp_feature``; :func:`~transfusionodom.uncertainty.fits.fit_icp_score`).
- ``sequence_var``: the variance of an error shared by a sequence's pairs (the drift envelope's).
- ``turn_scale`` (:mod:`transfusionodom.uncertainty.turn_rate`, ``calibration.turn_axes``): the calibrated
  variance also gets ``(kappa_a psi)^2``, ``psi`` the pair's predicted yaw; :meth:`Calibration.apply_log_var`
  then needs ``yaw=``.

Why these terms: docs/notes/2026-12-17-uncertainty-calibration.md.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from transfusionodom.axes import AXES
from transfusionodom.uncertainty.bias import ROTATION_AXES, RotationBias
from transfusionodom.uncertainty.fits import (FAMILIES, bin_second_moment, check_quantile,  # noqa: F401  (re-exported)
                                              fit_icp_score, fit_isotonic, fit_variance_scales, icp_score_log_sigma,
                                              isotonic_log_sigma)
from transfusionodom.uncertainty.turn_rate import check_scale, turn_var

METHODS = ("isotonic", "variance_scale")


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


def bias_axes_of(cfg) -> list[str]:
    """``calibration.bias_axes`` of a config whose model has both priors (LiDAR ICP and gyro), else none."""
    mcfg, ccfg = cfg.model, cfg.calibration
    both = getattr(mcfg, "lidar_prior", "none") != "none" and getattr(mcfg, "imu_prior", "none") == "gyro"
    return list(getattr(ccfg, "bias_axes", [])) if both else []


def turn_axes_of(cfg) -> list[int]:
    """``calibration.turn_axes`` as indices 0-5 (x .. yaw)."""
    return [AXES.index(a) for a in getattr(cfg.calibration, "turn_axes", [])]


def fit_calibration(errors: np.ndarray, sigmas: np.ndarray, method: str = "isotonic", family: str = "gaussian",
                    bins: int = 8, sequences=(), icp_sigmas: Optional[np.ndarray] = None,
                    warm: Optional[np.ndarray] = None, warm_axes=(),
                    explained: Optional[np.ndarray] = None, quantile: float = 0.0) -> Calibration:
    """A :class:`Calibration` of raw ``sigmas`` (N, 6) for ``errors`` (N, 6) by ``method``; with
    ``icp_sigmas`` (N, 6) the map reads the score of :func:`fit_icp_score` instead of the raw sigma.

    ``warm`` (N,) bool and ``warm_axes`` (rotation indices 0-2, the bias estimate's axes): the pairs
    before the bias estimate starts. Their rotation errors keep the gyro's bias, so on those axes the
    map is fitted without them, and their own factor (``warmup_scale``, at least 1) is the RMS of their
    error over the mapped sigma.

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
