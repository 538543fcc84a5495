"""Multi-task odometry loss: f2f + f2g constraints with uncertainty weighting (paper Sec. III.E).

For a window of W pairs the network predicts, per pair i, a translation ``t_i`` (3), a rotation
``r_i`` (3, or 4 for quaternions) in the f2f representation and six log-variances
``s_i = log sigma_i^2`` (x, y, z, roll, pitch, yaw).

- **f2f** (frame-to-frame): ``(t_i, r_i)`` is compared with the ground-truth relative pose of
  pair i written in ``loss.f2f_rotation`` (translation directly; for ``se3`` the translation
  head is rho and the rotation head phi, eq. 9).
- **f2g** (frame-to-global): the predicted relative poses ``T_i = pose_from_representation(t_i,
  r_i)`` are composed along the window (differentiable SE(3) products, ``geometry.chain``) into
  the pose of frame i+1 relative to the window's first frame; that pose and the ground truth are
  both written in ``loss.f2g_rotation`` and compared.
- **distance**: per axis ``|e|`` (L1) or ``e^2`` (L2).
- **weighting**
    * ``uncertainty`` (eq. 19-21): per pair and axis k,
      ``0.5 * exp(-s_k) * (d_f2f_k + f2g_weight * d_f2g_k) + 0.5 * s_k``, summed over the six
      axes, averaged over the valid pairs of the batch. One ``s`` per axis weighs both the f2f
      and the f2g error of that pair, as in the paper, so ``exp(s)`` estimates their sum.
      With ``loss.separate_f2g_log_var`` (not in the paper) the f2g term has its own
      log-variances ``g`` (``out["log_var_f2g"]``): ``0.5 exp(-s_k) d_f2f_k + 0.5 s_k +
      0.5 exp(-g_k) f2g_weight d_f2g_k + 0.5 g_k``, so ``exp(s)`` estimates the f2f error alone.
    * ``fixed`` (eq. 15): ``D_t + beta * D_r`` with fixed ``loss.beta``.
    * ``learned_scalar`` (eq. 16): ``D_t exp(-s_x) + s_x + D_r exp(-s_q) + s_q`` with two learned
      scalars (``nn.Parameter``, initialised to 0 and -3 as in Kendall et al.'s PoseNet).

  ``D_t`` and ``D_r`` are the per-pair distances summed over the three translation or rotation
  axes (f2f + f2g_weight * f2g), averaged over the valid pairs.

Quaternions (four numbers) are mapped onto the three rotation axes: the prediction is
normalised, the sign of the ground truth is aligned with it (q and -q are the same rotation), the
per-component distances of the vector part (x, y, z) become the roll, pitch and yaw errors, and
the distance of the scalar part w is shared equally between the three (so the sum over the
three axes is the full 4-component distance).

Euler angle differences are wrapped into [-pi, pi). The log-variances are softly bounded into
``[loss.log_var_min, loss.log_var_max]`` with a scaled tanh (:func:`bound_log_var`, also used by
prediction), which is the identity near the middle of the range and never saturates hard.

Everything here runs in float32 with autocast disabled (SE(3) products in bf16 lose the small
motions this loss is about).
"""

from __future__ import annotations

import math

import torch
from torch import nn

from transfusionodom import geometry
from transfusionodom.axes import AXES
from transfusionodom.config import LossConfig


class NonFiniteLossError(RuntimeError):
    """The loss became NaN or inf; raised instead of letting training continue silently."""


def bound_log_var(s: torch.Tensor, lo: float, hi: float) -> torch.Tensor:
    """Softly bound log-variances into ``(lo, hi)`` with a scaled tanh.

    With ``lo < 0 < hi`` (the defaults -12, 8): ``hi * tanh(s / hi)`` for ``s >= 0`` and
    ``lo * tanh(s / lo)`` below, so the map is the identity to first order around ``s = 0`` (where
    the head starts), smooth (C1) and strictly increasing. Otherwise one tanh centred in the range.
    """
    if lo < 0.0 < hi:
        return torch.where(s >= 0, hi * torch.tanh(s / hi), lo * torch.tanh(s / lo))
    mid, half = 0.5 * (hi + lo), 0.5 * (hi - lo)
    return mid + half * torch.tanh((s - mid) / half)


def unbound_log_var(s: torch.Tensor, lo: float, hi: float) -> torch.Tensor:
    """The inverse of :func:`bound_log_var` (``s`` strictly inside ``(lo, hi)``)."""
    if lo < 0.0 < hi:
        return torch.where(s >= 0, hi * torch.atanh(s / hi), lo * torch.atanh(s / lo))
    mid, half = 0.5 * (hi + lo), 0.5 * (hi - lo)
    return mid + half * torch.atanh((s - mid) / half)


def beta_weight(s: torch.Tensor, axis_scale: torch.Tensor | None, beta: float) -> torch.Tensor:
    """The beta-NLL weight ``stopgrad(exp(s) / scale^2) ** beta`` per axis (..., 6).

    With per-sample log-variances the plain NLL (beta = 0) divides each pair's gradient on the
    mean by its predicted variance, so pairs the model finds hard (sharp turns) can be given a
    large sigma instead of being fitted (Seitzer et al., "On the pitfalls of heteroscedastic
    uncertainty estimation", ICLR 2022). The weight undoes that by a power ``beta`` of the
    variance; dividing by the output scale keeps the six axes comparable (at beta = 1 the mean
    sees a standardised L2 loss). The optimum of s is unchanged.
    """
    scale2 = (axis_scale.to(s.dtype) ** 2) if axis_scale is not None else torch.ones(6, dtype=s.dtype, device=s.device)
    return torch.exp(beta * (s.detach() - torch.log(scale2)))


def compose_window(rel: torch.Tensor) -> torch.Tensor:
    """f2g poses from f2f poses: (..., W, 4, 4) -> (..., W, 4, 4), entry i = rel_0 @ ... @ rel_i."""
    return geometry.chain(rel)[..., 1:, :, :]


def _distance(e: torch.Tensor, kind: str) -> torch.Tensor:
    return e * e if kind == "l2" else e.abs()


def _wrap_angle(a: torch.Tensor) -> torch.Tensor:
    return torch.remainder(a + math.pi, 2.0 * math.pi) - math.pi


def rotation_distance(r_pred: torch.Tensor, r_gt: torch.Tensor, rep: str, kind: str) -> torch.Tensor:
    """Per-axis rotation distance (..., 3) (roll, pitch, yaw order) in representation ``rep``."""
    if rep == "quaternion":
        q = r_pred / torch.linalg.vector_norm(r_pred, dim=-1, keepdim=True).clamp_min(1e-8)
        sign = torch.where((q * r_gt).sum(-1, keepdim=True) < 0, -1.0, 1.0).to(r_gt.dtype)
        d = _distance(q - sign * r_gt, kind)  # (..., 4) w, x, y, z
        return d[..., 1:] + d[..., :1] / 3.0
    e = r_pred - r_gt
    if rep == "euler":
        e = _wrap_angle(e)
    return _distance(e, kind)


def pose_distances(t_pred, r_pred, T_gt, rep: str, kind: str) -> torch.Tensor:
    """Per-axis distances (..., 6) between a prediction in ``rep`` and ground-truth poses (..., 4, 4)."""
    t_gt, r_gt = geometry.pose_to_representation(T_gt, rep)
    d_t = _distance(t_pred - t_gt, kind)
    d_r = rotation_distance(r_pred, r_gt, rep, kind)
    return torch.cat([d_t, d_r], dim=-1)


class OdometryLoss(nn.Module):
    """The paper's multi-task loss. ``forward(out, f2f, f2g, valid) -> dict`` of scalar terms.

    Args:
        cfg: :class:`~transfusionodom.config.LossConfig`.
    """

    def __init__(self, cfg: LossConfig):
        super().__init__()
        self.cfg = cfg
        if cfg.weighting == "learned_scalar":
            self.s_x = nn.Parameter(torch.tensor(0.0))
            self.s_q = nn.Parameter(torch.tensor(-3.0))

    def relative_poses(self, out: dict, dtype: torch.dtype = torch.float32) -> torch.Tensor:
        """Predicted f2f poses (N, 4, 4) from the model output (N = B*W), built in ``dtype``.

        Trajectories chained from hundreds of poses need float64 here: a float32 rotation
        is orthonormal to ~3e-7 only, and for a near-constant motion that error adds up
        coherently (1e-4 after ~400 pairs, beyond what a KITTI pose file may hold)."""
        return geometry.pose_from_representation(out["translation"].to(dtype), out["rotation"].to(dtype),
                                                 self.cfg.f2f_rotation)

    def log_var(self, out: dict, key: str = "log_var") -> torch.Tensor:
        """Bounded log-variances (N, 6) from the model output (``key="log_var_f2g"``: the f2g term's)."""
        return bound_log_var(out[key].float(), self.cfg.log_var_min, self.cfg.log_var_max)

    @torch.no_grad()
    def prior(self, f2f: torch.Tensor) -> dict[str, torch.Tensor]:
        """Where the pose head should start, from training targets ``f2f`` (M, W, 4, 4).

        The mean motion in the f2f representation (``translation`` (3,), ``rotation`` (3|4,)),
        its per-axis standard deviation (``translation_scale``, ``rotation_scale``: the
        head's output standardisation), and the raw ``log_var`` (6,) whose bounded value is the per-axis optimum
        ``s = log(d_f2f + f2g_weight * d_f2g)`` of eq. 19-20 for a model that predicts that mean
        motion for every pair (with ``separate_f2g_log_var``: ``log(d_f2f)``, and ``log_var_f2g``
        ``log(f2g_weight * d_f2g)``). Starting there instead of at zero motion and sigma = 1 matters:
        relative rotations are ~1e-2 rad, so with s = 0 their squared errors (~1e-4) weigh
        nothing against the translation's, and s itself moves only ~lr per optimiser step.
        """
        cfg = self.cfg
        f2f = f2f.double()
        t_gt, r_gt = geometry.pose_to_representation(f2f, cfg.f2f_rotation)
        t_all, r_all = t_gt.reshape(-1, t_gt.shape[-1]), r_gt.reshape(-1, r_gt.shape[-1])
        t0, r0 = t_all.mean(0), r_all.mean(0)
        if cfg.f2f_rotation == "quaternion":
            r0 = r0 / torch.linalg.vector_norm(r0).clamp_min(1e-12)
        t = t0.expand_as(t_gt)
        r = r0.expand_as(r_gt)
        d_f2f = pose_distances(t, r, f2f, cfg.f2f_rotation, cfg.distance)
        G = compose_window(geometry.pose_from_representation(t, r, cfg.f2f_rotation))
        f2g = compose_window(f2f)
        tg, rg = geometry.pose_to_representation(G, cfg.f2g_rotation)
        d_f2g = pose_distances(tg, rg, f2g, cfg.f2g_rotation, cfg.distance)
        lo, hi = cfg.log_var_min, cfg.log_var_max
        margin = 0.05 * (hi - lo)

        def optimum(d):  # (..., 6) distances -> the clamped s = log(mean d)
            return torch.log(d.reshape(-1, 6).mean(0).clamp_min(1e-30)).clamp(lo + margin, hi - margin)

        sep = cfg.separate_f2g_log_var
        s = optimum(d_f2f if sep else d_f2f + cfg.f2g_weight * d_f2g)
        g = optimum(cfg.f2g_weight * d_f2g)
        # per-axis spread of the motion, floored so that an axis that never moves in the
        # training split (or the quaternion's w) still has a usable output scale
        t_std = t_all.std(0).clamp_min(1e-2)
        r_std = r_all.std(0).clamp_min(1e-3)
        return {"translation": t0.float(), "rotation": r0.float(),
                "log_var": unbound_log_var(s, lo, hi).float(),
                **({"log_var_f2g": unbound_log_var(g, lo, hi).float()} if sep else {}),
                "translation_scale": t_std.float(), "rotation_scale": r_std.float()}

    def forward(self, out: dict, f2f: torch.Tensor, f2g: torch.Tensor,
                valid: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """Loss of one batch.

        Args:
            out: model output with ``translation`` (B*W, 3), ``rotation`` (B*W, 3|4) and, for
                the ``uncertainty`` weighting, ``log_var`` (B*W, 6).
            f2f: ground-truth relative poses (B, W, 4, 4), LiDAR frame, metres.
            f2g: ground-truth poses of frame i+1 relative to the window's first frame (B, W, 4, 4).
            valid: (B, W) bool; pairs marked False (no IMU coverage) do not count.

        Returns:
            ``loss`` (the scalar to minimise) and detached terms for logging: ``f2f_t``,
            ``f2f_r``, ``f2g_t``, ``f2g_r`` (mean per-pair distance summed over 3 axes) and,
            for ``uncertainty``, ``nll`` (eq. 19-21 without the beta-NLL weights; equal to
            ``loss`` when ``nll_beta`` is 0) and ``sigma_<axis>`` (mean exp(s/2)); for ``learned_scalar``
            ``s_x``, ``s_q``.
        """
        cfg = self.cfg
        B, W = f2f.shape[:2]
        device_type = f2f.device.type
        with torch.autocast(device_type=device_type, enabled=False):
            f2f = f2f.float()
            f2g = f2g.float()
            t = out["translation"].float().reshape(B, W, 3)
            r = out["rotation"].float().reshape(B, W, -1)  # (B, W, 3|4)
            if valid is None:
                valid = torch.ones(B, W, dtype=torch.bool, device=f2f.device)
            w = valid.float()  # (B, W)
            n = w.sum().clamp_min(1.0)

            d_f2f = pose_distances(t, r, f2f, cfg.f2f_rotation, cfg.distance)  # (B, W, 6)
            T_pred = geometry.pose_from_representation(t, r, cfg.f2f_rotation)  # (B, W, 4, 4)
            G_pred = compose_window(T_pred)  # (B, W, 4, 4)
            tg, rg = geometry.pose_to_representation(G_pred, cfg.f2g_rotation)
            d_f2g = pose_distances(tg, rg, f2g, cfg.f2g_rotation, cfg.distance)  # (B, W, 6)
            d = d_f2f + cfg.f2g_weight * d_f2g  # (B, W, 6)

            def mean(x):  # (B, W) -> scalar over valid pairs
                return (x * w).sum() / n

            terms: dict[str, torch.Tensor] = {
                "f2f_t": mean(d_f2f[..., :3].sum(-1)), "f2f_r": mean(d_f2f[..., 3:].sum(-1)),
                "f2g_t": mean(d_f2g[..., :3].sum(-1)), "f2g_r": mean(d_f2g[..., 3:].sum(-1)),
            }
            if cfg.weighting == "uncertainty":
                if out.get("log_var") is None:
                    raise ValueError("loss.weighting=uncertainty needs the model's log_var head "
                                     "(model.multi_task=true)")
                s = self.log_var(out).reshape(B, W, 6)
                if cfg.separate_f2g_log_var:
                    if out.get("log_var_f2g") is None:
                        raise ValueError("loss.separate_f2g_log_var needs the head's f2g log-variance decoders")
                    g = self.log_var(out, "log_var_f2g").reshape(B, W, 6)
                    nll = (0.5 * torch.exp(-s) * d_f2f + 0.5 * s
                           + 0.5 * torch.exp(-g) * cfg.f2g_weight * d_f2g + 0.5 * g)   # (B, W, 6)
                else:
                    nll = 0.5 * torch.exp(-s) * d + 0.5 * s                  # (B, W, 6)
                # eq. 19-21's value, logged whatever nll_beta is: beta-NLL multiplies each term by
                # stopgrad(exp(s) / scale^2) ** beta, a weight that shrinks with sigma, so the
                # weighted objective's value rises towards 0 while every error and the NLL fall
                terms["nll"] = mean(nll.sum(-1))
                if cfg.nll_beta:
                    nll = nll * beta_weight(s, out.get("axis_scale"), cfg.nll_beta)
                per_pair = nll.sum(-1)  # (B, W)
                loss = mean(per_pair)
                sig = torch.exp(0.5 * s.detach())
                for k, name in enumerate(AXES):
                    terms[f"sigma_{name}"] = mean(sig[..., k])
            elif cfg.weighting == "fixed":
                loss = mean(d[..., :3].sum(-1)) + cfg.beta * mean(d[..., 3:].sum(-1))
            elif cfg.weighting == "learned_scalar":
                D_t, D_r = mean(d[..., :3].sum(-1)), mean(d[..., 3:].sum(-1))
                loss = D_t * torch.exp(-self.s_x) + self.s_x + D_r * torch.exp(-self.s_q) + self.s_q
                terms["s_x"], terms["s_q"] = self.s_x.detach(), self.s_q.detach()
            else:
                raise ValueError(f"unknown loss.weighting {cfg.weighting!r}")
        terms = {k: v.detach() for k, v in terms.items()}
        terms["loss"] = loss
        return terms


def check_finite(terms: dict[str, torch.Tensor], step: int, batch_idx: int) -> None:
    """Raise :class:`NonFiniteLossError` naming the step, batch and terms if the loss is NaN/inf."""
    loss = terms["loss"]
    if not bool(torch.isfinite(loss.detach()).all()):
        shown = ", ".join(f"{k}={float(v):.4g}" for k, v in terms.items() if v.numel() == 1)
        raise NonFiniteLossError(
            f"loss is not finite at global step {step}, batch {batch_idx} ({shown}); "
            "training stopped (try a lower optim.lr, optim.grad_clip, or trainer.precision=32-true)")
