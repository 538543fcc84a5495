"""The batch runner: a model as a function of a batch of pairs, run over the pairs of a sequence.

- :data:`PairFn`: ``(batch) -> relative poses (B, 4, 4), log-variances (B, 6)[, the ICP's outputs]``;
  :func:`model_pair_fn` makes one of a PyTorch model (:class:`~transfusionodom.inference.onnx.OnnxModel`
  has its own ``pair_fn``).
- :func:`predict_pairs`: every pair of a dataset of pairs, in order.
- :func:`sequence_pairs`: the pairs of sequences of a dataset folder, through the project's cache
  (:func:`transfusionodom.preprocess.cache.ensure_cache`).
"""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from torch.utils.data import DataLoader
from tqdm import tqdm

from transfusionodom import config as config_mod
from transfusionodom.data.windows import SequencePairs, collate_windows
from transfusionodom.errors import UserError
from transfusionodom.inference import adapt
from transfusionodom.model.network import optimize_for_inference
from transfusionodom.precision import announce, inference_precision
from transfusionodom.preprocess.cache import ensure_cache, load_cache
from transfusionodom.preprocess.imu_image import ImuNormalizer, imu_input_size
from transfusionodom.preprocess.manifest import read_manifest
from transfusionodom.training.module import flatten_inputs

# (batch) -> relative poses (B, 4, 4), log-variances (B, 6)[, the ICP's {"theta": (B, 3), "sigma": (B, 6)} or None]
PairFn = Callable[[dict], tuple]


def has_priors(module) -> bool:
    """Whether the model's pose head adds a fitted prior (``model.lidar_prior`` / ``model.imu_prior``)."""
    return bool(getattr(module.model.head, "prior", False))


def check_priors_only(module, where: str | Path) -> None:
    """Refuse ``priors_only`` for a model without a prior (there would be nothing left to predict)."""
    if not has_priors(module):
        raise UserError("--priors-only: this model has no prior (model.lidar_prior and model.imu_prior are none): "
                        "without its decoders it predicts nothing", where)


def model_pair_fn(module, device: str | torch.device = "cpu", precision: str = "fp32",
                  compile: bool = False, priors_only: bool = False, with_priors_only: bool = False) -> PairFn:
    """The network as a :data:`PairFn` (no autograd).

    ``precision="fp32"``: the model as trained. ``"bf16"``: the fast inference path measured by
    ``tfodom bench`` (BatchNorm folded into the convolutions, channels-last, bfloat16 autocast;
    relative poses still built in float64); ``"fp16"`` the same in float16 (CUDA only).
    ``"auto"``: bf16 where the device runs it natively, fp16 on older GPUs, else fp32
    (:func:`transfusionodom.precision.inference_precision`). ``compile`` wraps that network in
    ``torch.compile`` (one graph per batch shape; the last, shorter batch of a sequence compiles once more).
    The third output is the ICP prior's ``{"theta": rotation (B, 3), "t": translation (B, 3), "sigma":
    Gauss-Newton sigmas (B, 6)}``
    (``model.lidar_prior``; None without it): the reference of the gyro-bias estimate
    (:mod:`transfusionodom.uncertainty.bias`) and a feature of the sigma calibration.
    With ``model.prior_fusion=inverse_variance`` the function also has ``priors(batch)`` and
    ``default_stats``, and :func:`predict_pairs` passes it each batch's priors and the gyro's bias and
    variance estimated on the recording (``fn(batch, extra)``; :mod:`transfusionodom.inference.adapt`).
    ``with_priors_only``: the third output also holds ``"T_priors"`` (B, 4, 4), the poses of ``priors_only``
    from the same forward pass (the head outputs both), so one pass predicts a model and its priors alone.
    ``priors_only``: the decoders' motion correction switched off (:attr:`PoseHead.priors_only
    <transfusionodom.model.heads.PoseHead>`): poses from the head's mean and fitted priors alone, log-variances
    still from its decoders; refused (:class:`UserError`) for a model without a prior.
    """
    if priors_only or with_priors_only:
        check_priors_only(module, "tfodom predict")
    dev = torch.device(device)
    if precision not in ("fp32", "bf16", "auto") and not (precision == "fp16" and dev.type == "cuda"):
        raise UserError(f"precision {precision!r} on {dev.type}: auto, fp32 or bf16 (fp16 on CUDA)", "tfodom predict")
    precision = announce(inference_precision(precision, str(dev)), "inference")
    low = {"bf16": torch.bfloat16, "fp16": torch.float16}.get(precision)   # None: float32
    net = optimize_for_inference(module.model) if low is not None else module.model
    if priors_only:   # a copy whose head adds the fitted priors alone; ``module`` itself stays as it was
        net = net if low is not None else copy.deepcopy(net)
        net.head.priors_only = True
    if compile:
        net = torch.compile(net, dynamic=False)

    def batch_inputs(batch: dict) -> dict[str, torch.Tensor]:
        return {k: v.to(dev) for k, v in flatten_inputs(batch["inputs"]).items()}  # (B*1, C, H, W)

    @torch.no_grad()
    def fn(batch: dict, extra: dict | None = None):
        inputs = batch_inputs(batch)
        if low is not None:
            inputs = {k: v.contiguous(memory_format=torch.channels_last) for k, v in inputs.items()}
        inputs.update({k: v.to(dev) for k, v in (extra or {}).items()})   # precomputed priors, gyro stats
        with torch.autocast(device_type=dev.type, dtype=low or torch.bfloat16, enabled=low is not None):
            out = net(inputs)
        T, s = module.pairs_from_output(out)
        lidar = out.get("lidar_prior")
        icp = None if lidar is None else {"theta": lidar[:, 3:].float().cpu(), "t": lidar[:, :3].float().cpu(),
                                          "sigma": out["lidar_prior_sigma"].float().cpu()}
        if with_priors_only:   # a model with the gyro prior alone has no ICP outputs, only these poses
            icp = icp if icp is not None else {}
            icp["T_priors"] = module.criterion.relative_poses(
                {"translation": out["translation_priors"], "rotation": out["rotation_priors"]}, torch.float64).cpu()
        return T.cpu(), s.cpu(), icp

    if adapt.is_weighted(net):   # the gyro's bias and variance are estimated on the recording (predict_pairs)
        fn.priors = lambda batch: adapt.prior_batch(net, batch_inputs(batch))
        fn.default_stats = (net.head.gyro_bias.detach().cpu(), net.head.gyro_var.detach().cpu())
    fn.model = net    # the network it runs (a copy under priors_only / low precision): its head's switches
    return fn


def _weighted_extras(loader, fn) -> list[dict]:
    """Models with ``model.prior_fusion=inverse_variance``: each batch's priors (the ICP's one run) and
    the gyro's causal per-pair bias and variance over the recording (:mod:`.adapt`)."""
    pre = [fn.priors(batch) for batch in loader]
    bias, var = adapt.causal_gyro_stats(torch.cat([p["sources"].cpu() for p in pre], dim=1), fn.default_stats)
    extras, a = [], 0
    for p in pre:
        b = a + p["sources"].shape[1]
        extras.append(adapt.extra_inputs(p, bias[a:b], var[a:b]))
        a = b
    return extras


def predict_pairs(pairs, fn: PairFn, batch_size: int = 32, desc: str = "predict",
                  progress: bool = True, with_lidar: bool = False) -> tuple:
    """Every pair of a :class:`~transfusionodom.data.windows.SequencePairs` in order.

    Returns relative poses (N-1, 4, 4) float64 and log-variances (N-1, 6); with ``with_lidar`` also
    the ICP prior's ``{"theta": (N-1, 3), "sigma": (N-1, 6)}`` (None when ``fn`` gives none: no prior,
    or ONNX).
    """
    loader = DataLoader(pairs, batch_size=batch_size, shuffle=False, collate_fn=collate_windows)
    extras = _weighted_extras(loader, fn) if hasattr(fn, "priors") else None
    Ts, ss, ls = [], [], []
    for k, batch in enumerate(tqdm(loader, desc=desc, unit="batch", disable=not progress)):
        T, s, *lidar = fn(batch) if extras is None else fn(batch, extras[k])
        Ts.append(T.double().numpy())
        ss.append(s.float().numpy())
        ls.append(lidar[0] if lidar else None)
    rel, s = np.concatenate(Ts), np.concatenate(ss)
    if not with_lidar:
        return rel, s
    if any(x is None for x in ls):
        return rel, s, None
    return rel, s, {k: np.concatenate([x[k].double().numpy() for x in ls]) for k in ls[0]}


def sequence_pairs(cfg, norm_stats: dict, data: str | Path, seqs: list[str], cache: str | None = None,
                   workers: int = 1, progress: bool = True, rebuild_cache: bool = False) -> dict:
    """Pre-process ``data`` with ``cfg`` where its cache lacks ``seqs``, and return ``{seq: SequencePairs}``
    (every consecutive pair, IMU normalised with ``norm_stats``). A stale cache is refused unless
    ``rebuild_cache`` (then rebuilt with every sequence it held)."""
    data = Path(data)
    if not data.is_dir():
        raise UserError("data folder not found", data)
    cfg = config_mod.from_dict(config_mod.to_dict(cfg))  # a copy
    cfg.data.root, cfg.data.cache = str(data), cache or ""
    cfg.data.train_seqs, cfg.data.val_seqs = [], list(seqs)
    cache_dir = ensure_cache(cfg, list(seqs), workers=workers, progress=progress, rebuild=rebuild_cache)
    skipped = set(read_manifest(cache_dir).get("skipped", []))
    if set(seqs) & skipped:
        raise UserError(f"sequences {sorted(set(seqs) & skipped)} could not be pre-processed (no IMU?)", data)
    cached = load_cache(cache_dir, cfg, list(seqs))
    normalizer = ImuNormalizer.from_dict(norm_stats) if norm_stats else ImuNormalizer.identity()
    return {seq: SequencePairs(cached[seq], modalities=tuple(cfg.data.modalities), normalizer=normalizer,
                               imu_size=imu_input_size(cfg), imu_channels=int(cfg.preprocess.imu_channels),
                               batched=True)
            for seq in seqs}
