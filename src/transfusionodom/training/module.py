"""The science of training: :class:`OdometryModule`, a LightningModule.

The network (``model_from_config``), the multi-task loss (:mod:`transfusionodom.training.loss`), AdamW
with a warm-up + cosine schedule (:func:`lr_factor`), one step function for training and
validation (:meth:`OdometryModule.shared_step`), and the trajectory validation: every validation
sequence is predicted pair by pair, chained from the identity and scored with the project's KITTI
evaluator (``val/t_rel`` %, ``val/r_rel`` deg/100 m, in the LiDAR frame; :func:`trajectory_metrics`).
:func:`start_head_at_prior` starts the pose head at the training motion.
"""

from __future__ import annotations

import math
from typing import Optional

import lightning as L
import numpy as np
import torch
from lightning.pytorch.utilities import rank_zero_warn
from torch.utils.data import Dataset

from transfusionodom import config as config_mod
from transfusionodom import geometry
from transfusionodom.config import Config
from transfusionodom.data.loaders import WindowData, get_rng_state, set_rng_state
from transfusionodom.errors import UserError
from transfusionodom.evaluation.metrics import KITTI_LENGTHS, evaluate_sequence
from transfusionodom.model.network import PRIOR_KEYS, model_from_config
from transfusionodom.model.priors import weighting
from transfusionodom.training.checkpoints import check_same_config
from transfusionodom.training.icp_memo import IcpMemo
from transfusionodom.training.loss import OdometryLoss, check_finite


def _to_list(x):
    if isinstance(x, dict):
        return {k: _to_list(v) for k, v in x.items()}
    if isinstance(x, (np.ndarray, torch.Tensor)):
        return np.asarray(x).tolist()
    if isinstance(x, (list, tuple)):
        return [_to_list(v) for v in x]
    if isinstance(x, np.generic):
        return x.item()
    return x


def flatten_inputs(inputs: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """{modality: (B, W, C, H, W)} -> {modality: (B*W, C, H, W)}."""
    return {k: v.flatten(0, 1) for k, v in inputs.items()}


def lr_factor(step: int, warmup: int, total: int) -> float:
    """Learning-rate multiplier: linear warm-up, then cosine to 0 at step ``total``;
    constant after warm-up when ``total`` is 0 (a run bounded only by time)."""
    if step < warmup:
        return (step + 1) / warmup
    if total <= 0:
        return 1.0
    p = min(1.0, (step - warmup) / max(total - warmup, 1))
    return 0.5 * (1.0 + math.cos(math.pi * p))


class OdometryModule(L.LightningModule):
    """TransFusionOdom + multi-task loss + AdamW/cosine, trained on window batches.

    Args:
        config: the run's :class:`Config` or its plain-dict form (as stored in checkpoints).
        norm_stats: the IMU normalisation statistics of the training cache (plain lists);
            stored in every checkpoint so prediction normalises new data identically.
        val_gt: optional ``{seq: (N, 4, 4)}`` ground-truth poses (LiDAR frame) of the validation
            sequences; without it the GT trajectory is chained from the pairs' GT f2f.
    """

    def __init__(self, config: Config | dict, norm_stats: Optional[dict] = None):
        super().__init__()
        cfg_dict = config_mod.to_dict(config) if isinstance(config, Config) else dict(config)
        self.cfg: Config = config_mod.from_dict(cfg_dict)
        cfg_dict = config_mod.to_dict(self.cfg)  # resolved (rotation_dim filled in)
        self.save_hyperparameters({"config": cfg_dict, "norm_stats": _to_list(norm_stats or {})})
        self.model = model_from_config(self.cfg)
        self.criterion = OdometryLoss(self.cfg.loss)
        # the per-axis sigma calibration: None (the identity) here; transfusionodom.inference.load_module
        # sets the checkpoint's
        self.calibration = None
        self._val_pairs: list[tuple[torch.Tensor, ...]] = []
        self._rng_to_restore: Optional[dict] = None
        # trainer.reuse_icp: each pair's ICP prior computed once per run (training.icp_memo)
        self.icp_memo = IcpMemo() if IcpMemo.applies(self.cfg, self.model) else None

    # ---- the science

    def forward(self, inputs: dict[str, torch.Tensor]) -> dict:
        return self.model(inputs)

    def predict_pairs(self, inputs: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """inputs {modality: (N, C, H, W)} -> relative poses (N, 4, 4) float64 and bounded s (N, 6)."""
        return self.pairs_from_output(self.model(inputs))

    def pairs_from_output(self, out: dict) -> tuple[torch.Tensor, torch.Tensor]:
        """A model output -> relative poses (N, 4, 4) float64 and bounded s (N, 6)."""
        return self.criterion.relative_poses(out, torch.float64), self.criterion.log_var(out)

    def shared_step(self, batch: dict, batch_idx: int, stage: str) -> torch.Tensor:
        """One window batch -> loss; logs every term under ``stage/``."""
        inputs = self.batch_inputs(batch)  # (B*W, C, H, W)
        if stage == "train":
            inputs = self.drop_imu(inputs)
        out = self.model(inputs)  # (B*W, ...)
        terms = self.criterion(out, batch["f2f"], batch["f2g"], batch.get("valid"))
        check_finite(terms, self.global_step, batch_idx)
        B = batch["f2f"].shape[0]
        on_step = stage == "train"
        kw = dict(on_step=on_step, on_epoch=True, batch_size=B, sync_dist=not on_step, add_dataloader_idx=False)
        self.log(f"{stage}/loss", terms["loss"], prog_bar=True, **kw)
        for k, v in terms.items():
            if k != "loss":
                self.log(f"{stage}/{k}", v, **kw)
        return terms["loss"]

    def drop_imu(self, inputs: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """``data.imu_dropout``: each pair's IMU image zeroed with that probability."""
        p = float(self.cfg.data.imu_dropout)
        if p <= 0 or "imu" not in inputs:
            return inputs
        imu = inputs["imu"]
        keep = (torch.rand(imu.shape[0], device=imu.device) >= p).to(imu.dtype)
        return dict(inputs, imu=imu * keep.view(-1, *([1] * (imu.dim() - 1))))

    def training_step(self, batch: dict, batch_idx: int) -> torch.Tensor:
        return self.shared_step(batch, batch_idx, "train")

    def validation_step(self, batch: dict, batch_idx: int, dataloader_idx: int = 0) -> None:
        if dataloader_idx == 0:
            self.shared_step(batch, batch_idx, "val")
            return
        # dataloader 1: consecutive pairs of the validation sequences, for val/t_rel and val/r_rel
        T, s = self.predict_pairs(self.batch_inputs(batch))  # (B, 4, 4), (B, 6)
        seq_ids = torch.as_tensor([self.cfg.data.val_seqs.index(str(x)) for x in batch["seq"]], device=T.device)
        self._val_pairs.append((seq_ids, batch["start"].to(T.device), T, batch["f2f"].flatten(0, 1).double()))

    def on_validation_epoch_start(self) -> None:
        self._val_pairs = []

    def on_validation_epoch_end(self) -> None:
        if not self._val_pairs:
            return
        seq, idx, T, G = (torch.cat(x) for x in zip(*self._val_pairs))
        self._val_pairs = []
        if self.trainer.world_size > 1:  # every rank predicted its share: gather them all
            seq, idx, T, G = (self.all_gather(x).flatten(0, 1) for x in (seq, idx, T, G))
        metrics = trajectory_metrics(seq.cpu().numpy(), idx.cpu().numpy(), T.cpu().numpy(), G.cpu().numpy())
        if metrics:
            t_rel = float(np.mean([m["t_rel"] for m in metrics.values()]))
            r_rel = float(np.mean([m["r_rel"] for m in metrics.values()]))
            self.log("val/t_rel", t_rel, sync_dist=False, prog_bar=True)
            self.log("val/r_rel", r_rel, sync_dist=False)
            for sid, m in metrics.items():
                name = self.cfg.data.val_seqs[sid]
                self.log(f"val/t_rel_{name}", m["t_rel"], sync_dist=False)

    # ---- optimiser and schedule

    def optimizer(self) -> torch.optim.Optimizer:
        """AdamW over the network (``optim.weight_decay``) and the loss's learned weights (none), at ``optim.lr``."""
        o = self.cfg.optim
        if o.optimizer != "adamw":
            raise UserError(f"optim.optimizer={o.optimizer!r}: only 'adamw' is implemented", "config")
        groups = [{"params": [p for p in self.model.parameters() if p.requires_grad], "weight_decay": o.weight_decay}]
        loss_params = list(self.criterion.parameters())
        if loss_params:  # learned s_x, s_q: no weight decay (it would pull them to sigma = 1)
            groups.append({"params": loss_params, "weight_decay": 0.0})
        return torch.optim.AdamW(groups, lr=o.lr)

    def configure_optimizers(self):
        o = self.cfg.optim
        opt = self.optimizer()
        if o.scheduler == "none":
            return opt
        total = self._total_steps()
        warm = int(o.warmup_steps)
        if total <= 0:
            rank_zero_warn("no step or epoch bound (a pure trainer.max_time budget): the cosine schedule "
                 "has no end to decay towards, so the learning rate stays at optim.lr after warm-up")
        sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda step: lr_factor(step, warm, total))
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step"}}

    def _total_steps(self) -> int:
        """Optimiser steps of the whole run, for the cosine schedule; 0 when the run has no
        step or epoch bound (only ``trainer.max_time``).

        Computed from the data module's dataset length rather than with
        ``trainer.estimated_stepping_batches``: that property builds and pre-fetches the train
        loader before Lightning restores the loader state of a checkpoint, which would make a
        mid-epoch ``--resume`` start the epoch from its first batch again.
        """
        t = self.trainer
        dm = getattr(t, "datamodule", None)
        unbounded = not (t.max_epochs and t.max_epochs > 0) and not (t.max_steps and t.max_steps > 0)
        if unbounded:
            return 0
        if not isinstance(dm, WindowData):
            return max(int(t.estimated_stepping_batches), 1)
        per_rank = math.ceil(len(dm.train) / t.world_size)  # type: ignore[arg-type]
        drop_last = len(dm.train) > dm.global_batch_size  # type: ignore[arg-type]
        batches = per_rank // dm.batch_size if drop_last else math.ceil(per_rank / dm.batch_size)
        per_epoch = batches / max(int(t.accumulate_grad_batches), 1)
        steps = [math.ceil(per_epoch * t.max_epochs)] if t.max_epochs and t.max_epochs > 0 else []
        if t.max_steps and t.max_steps > 0:
            steps.append(int(t.max_steps))
        return max(min(steps), 1)

    # ---- resume: RNG and config checks

    def on_save_checkpoint(self, checkpoint: dict) -> None:
        checkpoint["rng_states"] = get_rng_state()

    def on_load_checkpoint(self, checkpoint: dict) -> None:
        check_same_config(checkpoint["hyper_parameters"]["config"], self.hparams["config"], "checkpoint")
        self._rng_to_restore = checkpoint.get("rng_states")

    def batch_inputs(self, batch: dict) -> dict[str, torch.Tensor]:
        """A window batch's network inputs (B*W, C, H, W) in the training memory layout, with the ICP
        prior from :attr:`icp_memo` (when there is one)."""
        inputs = self.memory_layout(flatten_inputs(batch["inputs"]))
        if self.icp_memo is not None and "seq" in batch and "start" in batch:
            inputs.update(self.icp_memo.priors(self.model, batch, inputs))
        return inputs

    def memory_layout(self, inputs: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """``trainer.channels_last``: the (N, C, H, W) inputs in channels-last memory, as the network's."""
        if not getattr(self.cfg.trainer, "channels_last", False):
            return inputs
        return {k: v.contiguous(memory_format=torch.channels_last) if v.dim() == 4 else v for k, v in inputs.items()}

    def on_fit_start(self) -> None:
        # trainer.channels_last: the weights in channels-last memory (in place: the optimiser keeps its
        # parameters); a checkpoint's state_dict loads into either layout
        if getattr(self.cfg.trainer, "channels_last", False):
            self.model.to(memory_format=torch.channels_last)

    def on_train_start(self) -> None:
        # restore the RNG exactly as it was when the checkpoint was taken (after loops, loaders
        # and optimisers are restored; nothing draws from the global RNG before the next step)
        if self._rng_to_restore is not None:
            set_rng_state(self._rng_to_restore)
            self._rng_to_restore = None


def trajectory_metrics(seq: np.ndarray, idx: np.ndarray, T: np.ndarray, G: np.ndarray) -> dict[int, dict]:
    """Chain predicted (T) and ground-truth (G) f2f poses per sequence; KITTI metrics per sequence.

    ``seq`` (M,) sequence ids, ``idx`` (M,) pair indices (duplicates from DDP padding are dropped),
    ``T``, ``G`` (M, 4, 4). A sequence too short for KITTI's 100-800 m segments is scored on
    segments of 10-80 m instead (``short_segments`` is then True in its entry); for one shorter
    than that, ``t_rel`` is the end-point drift (100 * |error of the last position| / path length)
    and ``r_rel`` the end rotation error per 100 m.
    """
    out: dict[int, dict] = {}
    for sid in np.unique(seq):
        sel = np.nonzero(seq == sid)[0]
        order = sel[np.argsort(idx[sel], kind="stable")]
        _, first = np.unique(idx[order], return_index=True)
        order = order[first]
        pred = geometry.chain(T[order])
        gt = geometry.chain(G[order])
        m = evaluate_sequence(gt, pred)
        m["short_segments"] = False
        if not m.get("segments", 0):
            m = evaluate_sequence(gt, pred, lengths=tuple(L / 10.0 for L in KITTI_LENGTHS))
            m["short_segments"] = True
        if not m.get("segments", 0) or not np.isfinite(m["t_rel"]):
            length = float(np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1).sum())
            if length <= 0:
                continue
            E = np.linalg.solve(pred[-1], gt[-1])
            angle = float(np.arccos(np.clip((np.trace(E[:3, :3]) - 1) / 2, -1, 1)))
            m = {"t_rel": 100.0 * float(np.linalg.norm(E[:3, 3])) / length,
                 "r_rel": np.degrees(angle) / length * 100.0, "segments": 0, "short_segments": True}
        out[int(sid)] = m
    return out


def start_head_at_prior(module: OdometryModule, train: Optional[Dataset]) -> bool:
    """Start the pose head at the training split's mean motion, per-axis spread and matching
    log-variances (:meth:`OdometryLoss.prior`); a no-op for datasets that are not window datasets."""
    targets = getattr(train, "f2f_targets", None)
    if targets is None or not len(train):
        return False
    prior = module.criterion.prior(torch.from_numpy(targets()))
    module.model.head.set_prior(prior["translation"], prior["rotation"], prior["log_var"],
                                prior["translation_scale"], prior["rotation_scale"], prior.get("log_var_f2g"))
    gyro = getattr(module.model, "gyro", None)
    if gyro is not None and getattr(train, "normalizer", None) is not None:   # the IMU input's statistics
        gyro.set_normalizer(train.normalizer.mean, train.normalizer.std)
    if getattr(module.model.head, "prior", False):
        fit_prior_gain(module, train)
    return True


CORRECTION_MIN = 0.01     # smallest correction scale (a prior that explains 99.99 % of the variance)
PRIOR_GAIN_WINDOWS = 96     # training windows the LiDAR prior's gains are fitted on (768 pairs of ICP at
                            # 0.14 s per 32 pairs on one loaded core: ~3.4 s)


@torch.no_grad()
def fit_prior_gain(module: OdometryModule, train: Dataset, windows: int = PRIOR_GAIN_WINDOWS) -> torch.Tensor:
    """``model.lidar_prior`` / ``model.imu_prior``: start the gains at the least-squares fit of the
    training motion on the prior columns of each output axis, about the head's mean
    (``y_a - mean_a ~ sum_j alpha_j (g_j - mean_a)`` over the columns j of axis a), so the untrained
    model predicts the best linear combination of the estimates: about 1 for the ICP alone with the
    default iterations (one iteration underestimates the motion: slopes 0.4-0.7); for a rotation axis
    with both the ICP and the gyro, the mix that explains the training motion best. Clamped to [0, 3]."""
    head = module.model.head
    picks = np.unique(np.linspace(0, len(train) - 1, min(windows, len(train))).round().astype(int))
    g, y, sig = [], [], []
    for k in picks:
        sample = train[int(k)]
        ok = sample["valid"]
        priors = module.model.motion_priors(sample["inputs"])
        g.append(torch.cat([priors[k] for k in PRIOR_KEYS if k in priors], dim=1)[ok])   # (W', P)
        if "lidar_prior_sigma" in priors:
            sig.append(priors["lidar_prior_sigma"][ok])
        t, r = geometry.pose_to_representation(sample["f2f"].double(), module.criterion.cfg.f2f_rotation)
        y.append(torch.cat([t, r[..., -3:]], dim=-1).float()[ok])                  # (W', 6)
    g, y = torch.cat(g).double(), torch.cat(y).double()
    mean = torch.cat([head.t_mean, head.r_mean[-3:]]).double()
    if head.weighted:
        return _fit_weighted(head, g, torch.cat(sig).double(), y, mean)
    axes = torch.tensor(head.prior_axes)
    gain = torch.zeros(len(axes), dtype=torch.float64)
    for a in axes.unique().tolist():
        cols = (axes == a).nonzero()[:, 0]
        X, dy = g[:, cols] - mean[a], y[:, a] - mean[a]
        A = X.T @ X + 1e-12 * torch.eye(len(cols), dtype=X.dtype) * len(X)
        gain[cols] = torch.linalg.solve(A, X.T @ dy)
    gain = gain.clamp(0.0, 3.0)
    head.prior_gain.copy_(gain.float())
    # the decoders' correction in units of what the prior leaves: residual RMS / the motion's spread
    onehot = head.prior_onehot.double()                                               # (P, 6) column -> axis
    residual = (y - mean) - ((g - mean[axes]) * gain) @ onehot                       # (N, 6)
    has = onehot.sum(0) > 0
    ratio = _correction_ratio(head, residual)
    head.correction_scale.copy_(torch.where(has, ratio, torch.ones_like(ratio)).float())
    return gain.float()


def _correction_ratio(head, residual: torch.Tensor) -> torch.Tensor:
    """(N, 6) training residual after the fitted prior -> (6,) its RMS over the motion's spread per axis,
    clamped to [CORRECTION_MIN, 1]: the decoders' correction in units of what the prior leaves."""
    spread = torch.cat([head.t_scale, head.r_scale[-3:]]).double()
    return (residual.pow(2).mean(0).sqrt() / spread.clamp_min(1e-12)).clamp(CORRECTION_MIN, 1.0)


def _slope(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """(N, k) x, (N, k) y, both about a mean -> (k,) least-squares slopes of y on x, clamped to [0, 3]."""
    return ((x * y).sum(0) / (x * x).sum(0).clamp_min(1e-24)).clamp(0.0, 3.0)


def _fit_weighted(head, g: torch.Tensor, sigma: torch.Tensor, y: torch.Tensor, mean: torch.Tensor) -> torch.Tensor:
    """``model.prior_fusion=inverse_variance``'s fit on the training pairs (``priors.weighting``): the scale of the ICP's Gauss-Newton variance, the
    gyro's bias and variance from its disagreement with the ICP (as at run time, where they are estimated
    again on each recording), the gains alpha of [t_icp, fused rotation], the decoders' view of the ICP's
    sigmas and the correction scale."""
    # the gyro's gain is one number for its three axes (it stands for the true scan interval over the
    # nominal 0.1 s), the least-squares slope on the axis that turns most: on roll and pitch, where the
    # gyro's noise is as large as the motion, a slope would shrink towards 0
    axis = 3 + int((y[:, 3:] - mean[3:]).pow(2).mean(0).argmax())
    beta = _slope(g[:, axis + 3:axis + 4] - mean[axis], y[:, axis:axis + 1] - mean[axis]).expand(3)
    head.prior_gain.copy_(torch.cat([torch.ones(6, dtype=beta.dtype), beta]).float())
    head.icp_var_scale.copy_(weighting.median_ratio_scale(y[:, 3:] - g[:, 3:6], sigma[:, 3:] ** 2).float())
    stats = weighting.gyro_stats(g[:, 3:6].float(), head.icp_var_scale * sigma[:, 3:].float() ** 2,
                                 beta.float() * g[:, 6:].float())
    if stats is not None:
        head.set_gyro_stats(*stats)
    fused, _ = head.weighted_prior(g.float(), sigma.float())
    alpha = _slope(fused.double() - mean, y - mean)
    head.prior_gain[:6].copy_(alpha.float())
    log_sigma = torch.log(sigma.clamp_min(1e-12))
    head.log_sigma_mean.copy_(log_sigma.mean(0).float())
    head.log_sigma_std.copy_(log_sigma.std(0).clamp_min(1e-3).float())
    head.correction_scale.copy_(_correction_ratio(head, (y - mean) - alpha * (fused.double() - mean)).float())
    return head.prior_gain.clone()
