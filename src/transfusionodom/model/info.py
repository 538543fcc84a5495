"""What ``tfodom model-info --config CFG`` (:mod:`transfusionodom.cli.model_info`) prints: :func:`model_info`.

Parameter counts (total and per block), FLOPs per pair (torch.utils.flop_counter, one
forward at batch 1: a multiply-add counts 2), output shapes, token counts per Transformer,
the peak resident-memory growth of a batch-1 forward, and for comparison the parameter
counts of a plain ResNet34 and ResNet18 (3-channel stem, 1000-class fc, as in torchvision).
"""

from __future__ import annotations

import gc
import resource

import torch
from torch import nn
from torch.utils.flop_counter import FlopCounterMode

from transfusionodom.model.backbone import Stem, resnet_layers
from transfusionodom.model.network import in_channels_from_config, model_from_config
from transfusionodom.preprocess.imu_image import imu_input_size


def example_inputs(cfg, batch: int = 1, channels_last: bool = False) -> dict[str, torch.Tensor]:
    """Random inputs of the config's sizes: {modality: (batch, C, H, W)} float32."""
    pp = cfg.preprocess
    chans = in_channels_from_config(cfg)
    sizes = {
        "vertex": (pp.height, pp.width), "normal": (pp.height, pp.width),
        "imu": imu_input_size(cfg),
        "rgb": (pp.image_height or pp.height, pp.image_width or pp.width),
        "depth": (pp.image_height or pp.height, pp.image_width or pp.width),
    }
    gen = torch.Generator().manual_seed(0)
    out = {}
    for m in cfg.data.modalities:
        x = torch.randn(batch, chans[m], *sizes[m], generator=gen)
        out[m] = x.contiguous(memory_format=torch.channels_last) if channels_last else x
    return out


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def parameter_blocks(model) -> dict[str, int]:
    """Parameters per box of Fig. 2: stems, ResNet layers per group, fusion stages, head."""
    blocks: dict[str, int] = {}
    if model.imu_enlarge is not None:
        blocks["imu.enlarge"] = count_parameters(model.imu_enlarge)
    for (name, _), branch in zip(model.groups, model.branches):
        blocks[f"{name}.stems"] = count_parameters(branch.stems)
        blocks[f"{name}.layers"] = count_parameters(branch.layers)
    for name, stage in model.stages.items():
        for g, h in stage.homogeneous.items():
            blocks[f"{name}.homogeneous.{g}.{h.kind}"] = count_parameters(h)
        if stage.heterogeneous is not None:
            blocks[f"{name}.heterogeneous.{stage.heterogeneous.kind}"] = count_parameters(stage.heterogeneous)
        if stage.jointly is not None:
            blocks[f"{name}.joint_transformer"] = count_parameters(stage.jointly)
    blocks["head"] = count_parameters(model.head)
    return blocks


def plain_resnet_parameters() -> dict[str, int]:
    """torchvision-equivalent ResNet34 / ResNet18 (3-channel stem, 1000-class fc)."""
    out = {}
    for name, blocks in (("resnet34", [3, 4, 6, 3]), ("resnet18", [2, 2, 2, 2])):
        body = count_parameters(Stem(3, 64)) + count_parameters(resnet_layers(64, [64, 128, 256, 512], blocks))
        out[f"{name}_without_fc"] = body
        out[name] = body + 512 * 1000 + 1000
    out["resnet34+resnet18"] = out["resnet34"] + out["resnet18"]
    out["resnet34+resnet18_without_fc"] = out["resnet34_without_fc"] + out["resnet18_without_fc"]
    return out


def _shapes(out: dict) -> dict:
    shapes = {}
    for k, v in out.items():
        if torch.is_tensor(v):
            shapes[k] = list(v.shape)
        elif k == "token_counts":
            continue
        elif k in ("attention", "attention_homogeneous"):
            shapes[k] = [list(a.shape) for a in v]
        elif k == "smaf_masks":
            shapes[k] = [[list(m.shape) for m in layer] for layer in v]
    return shapes


def _flops_per_block(model, counts: dict) -> dict[str, float]:
    """Group the counter's per-module FLOPs into the blocks of :func:`parameter_blocks`.
    (Branches run through their stems and layers, not their own forward, so the counter
    sees ``branches.i.stems.*`` and ``branches.i.layers.*``.)"""
    prefixes = {"TransFusionOdom.imu_enlarge": "imu.enlarge"}
    for i, (name, _) in enumerate(model.groups):
        prefixes[f"TransFusionOdom.branches.{i}.stems."] = f"{name}.stems"
        prefixes[f"TransFusionOdom.branches.{i}.layers."] = f"{name}.layers"
    for st in model.stages:
        for part in ("homogeneous", "heterogeneous", "jointly"):
            prefixes[f"TransFusionOdom.stages.{st}.{part}"] = f"{st}.{part}"
    prefixes["TransFusionOdom.head"] = "head"
    out: dict[str, float] = {}
    for prefix, block in prefixes.items():
        # the shallowest module keys under this prefix (so nothing is counted twice)
        keys = [k for k in counts if k.startswith(prefix)]
        if not keys:
            continue
        depth = min(k.count(".") for k in keys)
        total = sum(sum(counts[k].values()) for k in keys if k.count(".") == depth)
        out[block] = round(total / 1e9, 4)
    return out


def _max_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0   # Linux: KiB


def model_info(cfg, flops: bool = True) -> dict:
    """Everything model-info prints, as a dict."""
    torch.manual_seed(cfg.seed)
    model = model_from_config(cfg).eval()
    x = example_inputs(cfg, batch=1)
    gc.collect()
    rss0 = _max_rss_mb()
    with torch.inference_mode():
        out = model(x, return_attention=True)
    peak = _max_rss_mb() - rss0
    info = {
        "config_modalities": list(cfg.data.modalities),
        "input_shapes": {k: list(v.shape) for k, v in x.items()},
        "parameters": count_parameters(model),
        "parameters_per_block": parameter_blocks(model),
        "output_shapes": _shapes(out),
        "token_counts": [list(t) for t in out["token_counts"]],
        "token_sets": {name: list(st.token_sets) for name, st in model.stages.items()},
        "variant": model.describe(),
        "peak_forward_rss_growth_mb_batch1": round(peak, 1),
        "parameter_mb_fp32": round(count_parameters(model) * 4 / 2**20, 1),
        "plain_resnet_parameters": plain_resnet_parameters(),
    }
    if flops:
        counter = FlopCounterMode(display=False, depth=6)
        with torch.inference_mode(), counter:
            model(x)
        info["flops_per_pair"] = int(counter.get_total_flops())
        info["gflops_per_pair"] = round(counter.get_total_flops() / 1e9, 3)
        info["gflops_per_block"] = _flops_per_block(model, counter.get_flop_counts())
    return info
