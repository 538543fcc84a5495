"""The multi-task regressor (Sec. III.E, last row of the implementation table).

output_T4 = [SMAF_l4; IMU_l4] is globally average-pooled to one vector per pair
(512 + 512 = 1024 for the paper's widths) and read by four linear decoders:
translation (3), rotation (3, or 4 for quaternions), and the log-variances
s = log sigma^2 of translation (x, y, z) and of rotation (roll, pitch, yaw).
When the pooled width differs from ``head_width`` (uni-modal models, three groups,
small configs) a Linear + ReLU maps it to ``head_width`` first.

Output standardisation (not in the paper; an engineering choice documented in
docs/model.md): the translation and rotation decoders predict standardised motion,
``translation = t_mean + t_scale * decoder(h)``, where ``t_mean`` / ``t_scale`` (and the
rotation's) are buffers set from the training split's per-axis mean and standard
deviation (:meth:`PoseHead.set_prior`, saved in every checkpoint). Without it one Adam
step moves a decoder output by about ``lr * fan_in`` in metres or radians whatever the
target's scale, which is a ~1 m translation but a ~0.01 rad rotation per pair: the
rotation output then jumps by many times its own size every step, and uni-modal models
were seen to collapse to a constant prediction.

LiDAR prior (``model.lidar_prior=point_to_plane``, not in the paper): with ``prior_axes=(0, ..., 5)``
the head also reads a first estimate of the motion g = [t (3), theta (3)] computed from the LiDAR pair
(``priors.icp.projective_icp``). Its standardised value joins the pooled features at the
decoders' input, and ``alpha * (g - mean)`` (one gain per prior column, fitted before training and
then fixed) is added to the translation and rotation outputs, so an untrained model predicts the
geometric step itself and the decoders learn its correction.

Gyro prior (``model.imu_prior=gyro``, not in the paper): the pair's rotation from the gyroscope
(``priors.gyro.GyroPrior``) joins the same way, as three more prior columns on the rotation axes.
``prior_axes`` names the output axis (0-5: x, y, z, roll, pitch, yaw) of every prior column; an axis
with two columns (the ICP's and the gyro's rotation) adds both, each with its own gain, and the gains
start at the least-squares combination of the columns on the training motion
(``training.prior_fit.fit_prior_gain``), which weights each estimate by how well it explains the motion.

Uncertainty-weighted rotation (``model.prior_fusion=inverse_variance``, with both priors): per pair, the
rotation prior is the inverse-variance mean of the ICP's rotation (its Gauss-Newton variance times a
fitted scale) and the gyro's (gain ``beta``, plus a bias and a variance estimated from its disagreement
with the ICP on the recording at hand: ``priors.weighting``), and ``alpha * (fused - mean)`` is added;
the decoders also read the ICP's weight and its standardised log-sigmas.

With a prior the decoders' output is a correction, so its standardisation is the prior's: the same fit
sets ``correction_scale`` (per axis) to the RMS of the training motion's residual after the fitted
prior, over the motion's own spread. Without it, a decoder moving by its usual step adds the noise of a
motion-sized output to a prior that is far better (docs/notes/2026-12-17-demo-runs-15-36.md).
After training, ``correction_kept`` (per axis, in [0, 1]) scales the correction by how much of it
predicts the priors' error on held-out pairs (:mod:`transfusionodom.inference.gate`).

A sparse IMU (gain fusion with both priors): a 10 Hz IMU (KITTI sync's OXTS) gives a pair one sample at
each scan, and the gyro's rotation from two samples is several times worse than from ten. The head holds
a second set of gains and kept fractions for it (``prior_gain_sparse``, ``correction_kept_sparse``),
fitted on the same training and validation pairs with their IMU cut to the two scan-time samples
(``preprocess.imu_image.endpoint_ramp``); the switch ``sparse_imu`` (set per recording from its IMU rate,
``inference.imu_rate.use_imu_regime``) picks them. ``sparse_fitted`` is 0 in a checkpoint written before
that fit, and the switch then changes nothing.
"""

from __future__ import annotations

import torch
from torch import nn

from transfusionodom.model.priors.weighting import PRIOR_FUSIONS, fuse_rotation

FUSED_PRIOR_AXES = (0, 1, 2, 3, 4, 5, 3, 4, 5)     # the ICP's six columns, then the gyro's three


class PoseHead(nn.Module):
    """Pooled features -> translation (N,3), rotation (N,rotation_dim), log_var (N,6)
    (and log_var_f2g (N,6) with ``separate_f2g``: the f2g term's own log-variances).

    With ``multi_task=False`` (the ablation switch) the two uncertainty decoders do not
    exist and ``log_var`` is all zeros (sigma = 1, i.e. unweighted losses).
    Outputs are float32 even under bfloat16 autocast, so losses see full precision.
    """

    def __init__(self, in_features: int, width: int, rotation_dim: int = 3, multi_task: bool = True,
                 separate_f2g: bool = False, prior_axes: tuple[int, ...] = (), prior_fusion: str = "gain"):
        super().__init__()
        self.proj: nn.Module = nn.Identity()
        if in_features != width:
            self.proj = nn.Sequential(nn.Linear(in_features, width), nn.ReLU(inplace=True))
        prior_axes = tuple(int(a) for a in prior_axes)
        if prior_axes and rotation_dim != 3:
            raise ValueError("model.lidar_prior / model.imu_prior need a 3-number rotation (not quaternions)")
        if any(not 0 <= a < 6 for a in prior_axes):
            raise ValueError(f"prior_axes {prior_axes} must be output axes 0-5")
        if prior_fusion not in PRIOR_FUSIONS:
            raise ValueError(f"model.prior_fusion {prior_fusion!r} is not one of {', '.join(PRIOR_FUSIONS)}")
        if prior_fusion == "inverse_variance" and prior_axes != FUSED_PRIOR_AXES:
            raise ValueError("model.prior_fusion=inverse_variance weighs the ICP's rotation against the gyro's: "
                             "it needs both model.lidar_prior and model.imu_prior")
        self.prior = bool(prior_axes)
        self.prior_axes = prior_axes
        self.weighted = prior_fusion == "inverse_variance"
        # inverse_variance: the decoders also read the ICP's weight (3) and standardised log-sigmas (6)
        dec_in = width + len(prior_axes) + (9 if self.weighted else 0)
        self.translation = nn.Linear(dec_in, 3)
        self.rotation = nn.Linear(dec_in, rotation_dim)
        if prior_axes:
            # column j -> output axis prior_axes[j]; an axis fed by k columns starts at 1/k each
            onehot = torch.zeros(len(prior_axes), 6)
            onehot[torch.arange(len(prior_axes)), torch.tensor(prior_axes)] = 1.0
            self.register_buffer("prior_onehot", onehot, persistent=False)
            # fitted (training.prior_fit.fit_prior_gain), not learned: an Adam step moves a gain by ~lr, which
            # is a rotation error of lr x the pair's rotation, more than the gyro's own error
            self.register_buffer("prior_gain", 1.0 / onehot.sum(0)[torch.tensor(prior_axes)])
            self.register_buffer("prior_gain_sparse", self.prior_gain.clone())
            self.register_buffer("sparse_fitted", torch.zeros(()))
        if self.weighted:
            # columns 0-5 of prior_gain: alpha of [t_icp, fused rotation]; 6-8: beta of the gyro
            self.prior_gain.fill_(1.0)
            self.register_buffer("icp_var_scale", torch.ones(3))      # Gauss-Newton variance -> the ICP's
            self.register_buffer("gyro_bias", torch.zeros(3))         # rad a pair, added to beta * gyro
            self.register_buffer("gyro_var", torch.full((3,), 1e-6))  # rad^2 a pair
            self.register_buffer("log_sigma_mean", torch.zeros(6))    # the decoders' view of the ICP's sigmas
            self.register_buffer("log_sigma_std", torch.ones(6))
        self.multi_task = multi_task
        decoders = [self.translation, self.rotation]
        if multi_task:
            self.log_var_translation = nn.Linear(dec_in, 3)
            self.log_var_rotation = nn.Linear(dec_in, 3)
            decoders += [self.log_var_translation, self.log_var_rotation]
        for dec in decoders:   # start near zero motion and sigma = 1, whatever the feature scale
            nn.init.normal_(dec.weight, std=1e-3)
            nn.init.zeros_(dec.bias)
        self.width = dec_in
        self.separate_f2g = False
        if separate_f2g:
            self.add_f2g_log_var()
        # standardisation of the motion outputs (identity until set_prior)
        self.register_buffer("t_mean", torch.zeros(3))
        self.register_buffer("t_scale", torch.ones(3))
        self.register_buffer("r_mean", torch.zeros(rotation_dim))
        self.register_buffer("r_scale", torch.ones(rotation_dim))
        # with a prior: the decoders' part is a correction, scaled to the prior's residual spread
        # (set by training.prior_fit.fit_prior_gain; 1 = the motion's own spread)
        self.register_buffer("correction_scale", torch.ones(6))
        # the fraction of the correction kept per axis, fitted on held-out pairs after training
        # (inference.gate, calibration.correction_gate); 1 = all of it
        self.register_buffer("correction_kept", torch.ones(6))
        self.register_buffer("correction_kept_sparse", torch.ones(6))
        # the reference of every claim about the learned part (``tfodom predict --priors-only``): True zeroes
        # the decoders' motion correction, so a head with a prior predicts mean + the gained prior alone
        # (the log-variance decoders still run); a switch, not a weight (not saved, off after loading)
        self.priors_only = False
        # the sparse-IMU gains and kept fractions (module docstring); a switch, like priors_only
        self.sparse_imu = False

    def add_f2g_log_var(self) -> None:
        """``loss.separate_f2g_log_var``: a second pair of log-variance decoders (width -> 3 + 3),
        read by the loss' f2g term only (``out["log_var_f2g"]``); a no-op without ``multi_task``."""
        if not self.multi_task or self.separate_f2g:
            return
        self.separate_f2g = True
        self.log_var_f2g_translation = nn.Linear(self.width, 3)
        self.log_var_f2g_rotation = nn.Linear(self.width, 3)
        for dec in (self.log_var_f2g_translation, self.log_var_f2g_rotation):
            nn.init.normal_(dec.weight, std=1e-3)
            nn.init.zeros_(dec.bias)

    @torch.no_grad()
    def set_prior(self, translation: torch.Tensor, rotation: torch.Tensor,
                  log_var: torch.Tensor | None = None, translation_scale: torch.Tensor | None = None,
                  rotation_scale: torch.Tensor | None = None, log_var_f2g: torch.Tensor | None = None) -> None:
        """Start the head at a prior: the given motion becomes the output offset (the
        decoder weights stay small, so a new model predicts about this for every pair),
        the scales (per-axis std of the training motion) the output standardisation, and
        the log-variance decoders' biases the given ``log_var`` (and ``log_var_f2g`` for the
        separate f2g decoders)."""
        self.t_mean.copy_(translation)
        self.r_mean.copy_(rotation)
        self.translation.bias.zero_()
        self.rotation.bias.zero_()
        if translation_scale is not None:
            self.t_scale.copy_(translation_scale)
        if rotation_scale is not None:
            self.r_scale.copy_(rotation_scale)
        if self.multi_task and log_var is not None:
            self.log_var_translation.bias.copy_(log_var[:3])
            self.log_var_rotation.bias.copy_(log_var[3:])
        if self.separate_f2g and log_var_f2g is not None:
            self.log_var_f2g_translation.bias.copy_(log_var_f2g[:3])
            self.log_var_f2g_rotation.bias.copy_(log_var_f2g[3:])

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        # checkpoints written before the output standardisation existed hold no scales:
        # they load as the identity standardisation they were trained with
        for name in ("t_mean", "t_scale", "r_mean", "r_scale", "correction_scale", "correction_kept",
                     "correction_kept_sparse"):
            state_dict.setdefault(prefix + name, getattr(self, name).new_full(
                getattr(self, name).shape, 0.0 if name.endswith("mean") else 1.0))
        if self.prior and prefix + "prior_gain" in state_dict:   # before the sparse-IMU fit: the one set of gains
            state_dict.setdefault(prefix + "prior_gain_sparse", state_dict[prefix + "prior_gain"].clone())
            state_dict.setdefault(prefix + "sparse_fitted", torch.zeros(()))
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    @torch.no_grad()
    def set_gyro_stats(self, bias: torch.Tensor, var: torch.Tensor) -> None:
        """``inverse_variance``: the gyro's bias (3,) and variance (3,) a pair (``priors.weighting.gyro_stats``)."""
        self.gyro_bias.copy_(bias)
        self.gyro_var.copy_(var)

    def rotation_sources(self, prior: torch.Tensor, sigma: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """``inverse_variance``: (N, 9) prior columns, (N, 6) the ICP's Gauss-Newton sigmas -> (N, 3) the
        ICP's rotation, (N, 3) its variance (scaled), (N, 3) ``beta * gyro`` (LiDAR axes, bias not added)."""
        prior, sigma = prior.float(), sigma.float()
        return prior[:, 3:6], self.icp_var_scale * sigma[:, 3:] ** 2, self.prior_gain[6:] * prior[:, 6:]

    def weighted_prior(self, prior: torch.Tensor, sigma: torch.Tensor, gyro_bias: torch.Tensor | None = None,
                       gyro_var: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """``inverse_variance``: the (N, 9) prior columns and (N, 6) the ICP's Gauss-Newton sigmas (and the
        gyro's bias and variance per pair, (N, 3) each; the fitted buffers without) -> (N, 6) [t_icp, fused
        rotation] and (N, 3) the ICP's weight on each rotation axis."""
        icp, var_icp, gyro = self.rotation_sources(prior, sigma)
        bias = self.gyro_bias if gyro_bias is None else gyro_bias.float()
        var = self.gyro_var if gyro_var is None else gyro_var.float()
        rotation, w = fuse_rotation(icp, var_icp, gyro + bias, var)
        return torch.cat([prior[:, :3].float(), rotation], dim=1), w

    def forward(self, maps: list[torch.Tensor], prior: torch.Tensor | None = None,
                prior_sigma: torch.Tensor | None = None, gyro_stats: tuple | None = None) -> dict[str, torch.Tensor]:
        """maps: one layer-4 map (N, C_g, H_g, W_g) per group (and ``prior`` (N, P), the prior
        columns of ``prior_axes``; with ``inverse_variance`` also ``prior_sigma`` (N, 6), the ICP's
        Gauss-Newton sigmas, and optionally ``gyro_stats`` = ((N, 3) bias, (N, 3) variance) of the gyro
        estimated on the recording at hand) -> the pose dict."""
        pooled = torch.cat([m.mean(dim=(2, 3)) for m in maps], dim=1)   # (N, sum C_g) = (N, 1024)
        h = self.proj(pooled)                                            # (N, head_width)
        if not self.prior:
            out = {"translation": self.t_mean + self.t_scale * self.translation(h).float(),
                   "rotation": self.r_mean + self.r_scale * self.rotation(h).float()}
        else:
            if prior is None:
                raise ValueError("this head was built with a motion prior: forward(maps, prior) needs it")
            axes = list(self.prior_axes)
            mean, scale = torch.cat([self.t_mean, self.r_mean])[axes], torch.cat([self.t_scale, self.r_scale])[axes]
            offset = prior.float() - mean                                # (N, P), P = len(prior_axes)
            features = [h, (offset / scale).to(h.dtype)]
            if self.weighted:
                if prior_sigma is None:
                    raise ValueError("model.prior_fusion=inverse_variance: forward(maps, prior, prior_sigma) needs "
                                     "the ICP's sigmas")
                fused, w = self.weighted_prior(prior, prior_sigma, *(gyro_stats or (None, None)))
                z = (torch.log(prior_sigma.float().clamp_min(1e-12)) - self.log_sigma_mean) / self.log_sigma_std
                features += [w.to(h.dtype), z.to(h.dtype)]
                gained = self.prior_gain[:6] * (fused - torch.cat([self.t_mean, self.r_mean]))
            else:   # (N, 6): summed per output axis (elementwise, so no autocast lowers it to bf16)
                gain = self.prior_gain_sparse if self.sparse_imu else self.prior_gain
                gained = ((gain * offset)[:, :, None] * self.prior_onehot).sum(1)
            h = torch.cat(features, dim=1)
            c = self.correction_scale * (self.correction_kept_sparse if self.sparse_imu else self.correction_kept)
            # the fitted priors alone (the decoders' correction switched off), output beside the full motion
            alone = {"translation_priors": self.t_mean + gained[:, :3], "rotation_priors": self.r_mean + gained[:, 3:]}
            if self.priors_only:
                out = {"translation": alone["translation_priors"], "rotation": alone["rotation_priors"]}
            else:
                out = {"translation": self.t_mean + self.t_scale * c[:3] * self.translation(h).float() + gained[:, :3],
                       "rotation": self.r_mean + self.r_scale * c[3:] * self.rotation(h).float() + gained[:, 3:]}
            out.update(alone)
        # per-axis output scale (x, y, z, roll, pitch, yaw; a quaternion's x, y, z), for the loss
        out["axis_scale"] = torch.cat([self.t_scale, self.r_scale[-3:]]).float()
        if self.multi_task:
            out["log_var"] = torch.cat([self.log_var_translation(h), self.log_var_rotation(h)], dim=1).float()
            if self.separate_f2g:   # for the loss' f2g term only; prediction reads log_var
                out["log_var_f2g"] = torch.cat([self.log_var_f2g_translation(h),
                                                self.log_var_f2g_rotation(h)], dim=1).float()
        else:
            out["log_var"] = h.new_zeros(h.shape[0], 6, dtype=torch.float32)
        return out
