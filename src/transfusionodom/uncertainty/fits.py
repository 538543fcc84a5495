"""Fits on arrays of errors and raw sigmas: the maps of :mod:`transfusionodom.uncertainty.calibration`.

- :func:`fit_variance_scales`: one variance scale per axis by maximum likelihood;
- :func:`fit_isotonic`: a nondecreasing map raw sigma -> calibrated sigma per axis (equal-count bins,
  isotonic regression, knots in log-log; :func:`isotonic_log_sigma` applies it);
- :func:`fit_icp_score`: a score that also reads the ICP's Gauss-Newton sigmas (:func:`icp_score_log_sigma`).

Rows with a non-finite value or a sigma <= 0 are ignored by every fit.
"""

from __future__ import annotations

from typing import Optional

import numpy as np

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
