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

from transfusionodom import config as config_mod
from transfusionodom import geometry
from transfusionodom.config import Config
from transfusionodom.data.loaders import WindowData, get_rng_state, set_rng_state
from transfusionodom.errors import UserError
from transfusionodom.evaluation.metrics import KITTI_LENGTHS, evaluate_sequence
from transfusionodom.model.network import model_from_config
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
