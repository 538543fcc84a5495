"""The gyro's bias and variance on the recording at hand, for models with
``model.prior_fusion=inverse_variance`` (``model.priors.weighting``).

For pair i they are estimated from the disagreement between the ICP's and the gyro's rotation over
the :data:`WINDOW` pairs before it (causal, so ``tfodom predict`` and the streaming
:class:`~transfusionodom.inference.stream.Predictor` give the same poses); until :data:`MIN_PAIRS`
earlier pairs exist, the values fitted on the training data are used. No ground truth is read.

- :func:`prior_batch`: the priors of a batch (the ICP runs once; the network then reads them,
  with :func:`extra_inputs`).
- :func:`causal_gyro_stats`: per-pair bias and variance over a whole recording.
- :class:`RunningGyroStats`: the same, one pair at a time.
"""

from __future__ import annotations

from collections import deque

import torch

from transfusionodom.model.priors.weighting import MIN_PAIRS, gyro_stats

WINDOW = 200          # pairs (20 s at 10 Hz): long enough for a robust spread, short enough to follow the IMU


def is_weighted(net) -> bool:
    """Whether ``net``'s head weighs its rotation priors by their variances."""
    return bool(getattr(getattr(net, "head", None), "weighted", False))


@torch.no_grad()
def prior_batch(net, inputs: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The network's priors for ``inputs`` (``motion_priors``) plus what the weighting reads:
    ``rotation_sources`` = the ICP's rotation (N, 3), its variance (N, 3), ``beta * gyro`` (N, 3)."""
    priors = net.motion_priors(inputs)
    cols = torch.cat([priors["lidar_prior"], priors["gyro_prior"]], dim=1)
    return dict(priors, sources=torch.stack(net.head.rotation_sources(cols, priors["lidar_prior_sigma"]), dim=0))


def extra_inputs(priors: dict[str, torch.Tensor], bias: torch.Tensor, var: torch.Tensor) -> dict[str, torch.Tensor]:
    """What the network reads beside a batch (``fn(batch, extra)``): its precomputed priors
    (:func:`prior_batch`, without ``sources``) and the gyro's bias and variance for its pairs."""
    return {k: v for k, v in priors.items() if k != "sources"} | {"gyro_bias": bias, "gyro_var": var}


def causal_gyro_stats(sources: torch.Tensor, default: tuple[torch.Tensor, torch.Tensor],
                      window: int = WINDOW) -> tuple[torch.Tensor, torch.Tensor]:
    """(3, N, 3) stacked [theta_icp, var_icp, beta * gyro] of a recording's pairs in order -> (N, 3) bias
    and (N, 3) variance of pair i from pairs max(0, i - window) .. i - 1 (``default`` where too few)."""
    icp, var, gyro = sources.float()
    n = icp.shape[0]
    bias = default[0].float().expand(n, 3).clone()
    variance = default[1].float().expand(n, 3).clone()
    for i in range(MIN_PAIRS, n):
        a = max(0, i - window)
        est = gyro_stats(icp[a:i], var[a:i], gyro[a:i])
        if est is not None:
            bias[i], variance[i] = est
    return bias, variance


class RunningGyroStats:
    """:func:`causal_gyro_stats` one pair at a time: :meth:`current` before a pair, :meth:`add` after it."""

    def __init__(self, default: tuple[torch.Tensor, torch.Tensor], window: int = WINDOW):
        self.default = (default[0].float().clone(), default[1].float().clone())
        self.recent: deque = deque(maxlen=int(window))

    def current(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(1, 3) bias and (1, 3) variance for the next pair."""
        if len(self.recent) >= MIN_PAIRS:
            est = gyro_stats(*(torch.stack(x) for x in zip(*self.recent)))
            if est is not None:
                return est[0][None], est[1][None]
        return self.default[0][None], self.default[1][None]

    def add(self, sources: torch.Tensor) -> None:
        """(3, 1, 3) the pair's [theta_icp, var_icp, beta * gyro] (:func:`prior_batch`)."""
        icp, var, gyro = sources.float()[:, 0]
        self.recent.append((icp, var, gyro))
