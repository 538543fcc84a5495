"""TransFusionOdom (Fig. 2): one network class for the paper's model, its ablation cases,
the uni-modal models and the generalisation to other modality sets (Sec. IV.E).

Modalities form groups of the same kind; each group has one :class:`Branch`:

    lidar  = vertex + normal   ResNet34 layers (``model.lidar_layers``), shared by the members
    camera = rgb + depth       ResNet34 layers, shared by the members
    imu    = imu               ResNet18 layers (``model.imu_layers``)

After ResNet layer l (every layer, or only layer 4 when ``multi_layer`` is off) one
:class:`FusionStage` runs: the members of each group are fused by the homogeneous fusion
(SMAF in the paper) into one map per group, the groups by the heterogeneous fusion (the
Transformer T_l), which returns one map per group (S_l for LiDAR, IMU_l for the IMU).
The next layer of a two-member group takes ``member_l + S_l`` (v_l + S_l, n_l + S_l);
a one-member group continues with its fused map (IMU_l). The head reads the groups'
layer-4 maps ([SMAF_l4; IMU_l4]).
"""

from __future__ import annotations

import copy
from typing import Optional

import torch
from torch import nn

from transfusionodom.errors import UserError
from transfusionodom.model.backbone import Branch, LearnedImuEnlarge, fold_batchnorm_, init_resnet_
from transfusionodom.model.fusion import (HeterogeneousFusion, HomogeneousFusion, JointFusion,
                                          TransformerFusion, TransformerSpec)
from transfusionodom.model.heads import PoseHead
from transfusionodom.model.priors.gyro import IMU_PRIORS, GyroPrior
from transfusionodom.model.priors.icp import LIDAR_PRIORS, projective_icp
from transfusionodom.model.pair_encoding import encode_pairs
from transfusionodom.preprocess.imu_image import CHANNELS, imu_image_size

PRIOR_KEYS = ("lidar_prior", "gyro_prior")      # what the head adds, in its prior_axes order

# group name -> its members in token order, and which block counts its backbone uses
GROUPS: tuple[tuple[str, tuple[str, ...], str], ...] = (
    ("lidar", ("vertex", "normal"), "lidar_layers"),
    ("camera", ("rgb", "depth"), "lidar_layers"),
    ("imu", ("imu",), "imu_layers"),
)
DEFAULT_IN_CHANNELS = {"vertex": 6, "normal": 6, "imu": 1, "rgb": 6, "depth": 2}


def group_modalities(modalities: list[str] | tuple[str, ...]) -> list[tuple[str, list[str]]]:
    """["vertex", "normal", "imu"] -> [("lidar", ["vertex", "normal"]), ("imu", ["imu"])]."""
    unknown = set(modalities) - set(DEFAULT_IN_CHANNELS)
    if unknown or not modalities:
        raise ValueError(f"modalities {list(modalities)} must be a non-empty subset of {list(DEFAULT_IN_CHANNELS)}")
    groups = []
    for name, members, _ in GROUPS:
        present = [m for m in members if m in modalities]
        if present:
            groups.append((name, present))
    return groups


class FusionStage(nn.Module):
    """The fusion after one ResNet layer: homogeneous within groups, heterogeneous between.

    ``forward(feats)`` takes the members' maps per group and returns one map per group
    plus what it saw: attention matrices, SMAF masks and token counts.
    """

    def __init__(self, cfg, groups: list[tuple[str, list[str]]], channels: int,
                 grid: tuple[int, int], spec: TransformerSpec):
        super().__init__()
        self.group_names = [g for g, _ in groups]
        self.joint = cfg.homogeneous_fusion == "transformer" and cfg.transformer_mode == "joint"
        self.homogeneous = nn.ModuleDict()
        self.heterogeneous: Optional[nn.Module] = None
        self.jointly: Optional[JointFusion] = None
        if self.joint:
            self.jointly = JointFusion(channels, [len(m) for _, m in groups], grid, spec)
            self.token_sets = [m for _, ms in groups for m in ms]
            return
        for name, members in groups:
            if len(members) > 1:
                self.homogeneous[name] = HomogeneousFusion(cfg.homogeneous_fusion, channels, len(members), grid, spec)
        # a single group still gets a Transformer (self-attention over its own tokens: the
        # uni-modal rows of the generalisation figure); concat / SMAF need two groups.
        if len(groups) > 1 or cfg.heterogeneous_fusion == "transformer":
            self.heterogeneous = HeterogeneousFusion(cfg.heterogeneous_fusion, channels, len(groups), grid, spec)
        self.token_sets = self.group_names

    def main_transformer(self) -> Optional[TransformerFusion]:
        """The Transformer whose attention is reported as T_l (joint or heterogeneous)."""
        if self.jointly is not None:
            return self.jointly.fuse
        if self.heterogeneous is not None and self.heterogeneous.kind == "transformer":
            return self.heterogeneous.fuse
        return None

    def forward(self, feats: list[list[torch.Tensor]], return_attention: bool = False):
        info: dict = {"attention": None, "homogeneous_attention": [], "masks": None, "token_counts": None}
        t = self.main_transformer()
        if self.jointly is not None:
            maps, info["attention"] = self.jointly(feats, return_attention)
            info["token_counts"] = tuple(_count(t, x) for xs in feats for x in xs)
            return maps, info
        maps = []
        for name, xs in zip(self.group_names, feats):
            if len(xs) == 1:
                maps.append(xs[0])
                continue
            fused, masks, attn = self.homogeneous[name](xs, return_attention)
            if masks is not None and info["masks"] is None:
                info["masks"] = tuple(masks)                 # k x (N, H_l, W_l)
            if attn is not None:
                info["homogeneous_attention"].append(attn)
            maps.append(fused)
        if self.heterogeneous is not None:
            if t is not None:
                info["token_counts"] = tuple(_count(t, m) for m in maps)
            maps, info["attention"] = self.heterogeneous(maps, return_attention)
        return maps, info


def _count(t: TransformerFusion, x: torch.Tensor) -> int:
    gh, gw = t.token_grid(tuple(x.shape[-2:]))
    return int(gh * gw)


class TransFusionOdom(nn.Module):
    """inputs {modality: (N, C, H, W)} -> {translation (N,3), rotation (N,r), log_var (N,6), ...}.

    N is batch x window (pairs). See docs/ARCHITECTURE.md "Model" for the output dict.
    With ``cfg.imu_enlarge == "learned"`` the imu input is the raw window (N, C, gamma, 6) and
    ``imu_sizes = ((gamma, 6), (H_IMU, W_IMU))`` says what :class:`LearnedImuEnlarge` maps it to.
    """

    def __init__(self, cfg, modalities: list[str] | tuple[str, ...], in_channels: dict[str, int] | None = None,
                 imu_sizes: tuple[tuple[int, int], tuple[int, int]] | None = None,
                 fov: tuple[float, float] = (3.0, -25.0)):
        super().__init__()
        self.fov = (float(fov[0]), float(fov[1]))      # the range images' fov_up / fov_down (deg)
        channels = dict(DEFAULT_IN_CHANNELS, **(in_channels or {}))
        self.modalities = list(modalities)
        self.pair_input = str(getattr(cfg, "pair_input", "stack"))
        self.lidar_prior = str(getattr(cfg, "lidar_prior", "none"))
        if self.lidar_prior not in LIDAR_PRIORS:
            raise ValueError(f"model.lidar_prior {self.lidar_prior!r} is not one of {', '.join(LIDAR_PRIORS)}")
        if self.lidar_prior != "none" and not {"vertex", "normal"} <= set(self.modalities):
            raise ValueError(f"model.lidar_prior={self.lidar_prior} needs both vertex and normal in data.modalities")
        self.imu_prior = str(getattr(cfg, "imu_prior", "none"))
        if self.imu_prior not in IMU_PRIORS:
            raise ValueError(f"model.imu_prior {self.imu_prior!r} is not one of {', '.join(IMU_PRIORS)}")
        if self.imu_prior != "none" and "imu" not in self.modalities:
            raise ValueError(f"model.imu_prior={self.imu_prior} needs imu in data.modalities")
        self.gyro: Optional[GyroPrior] = None
        if self.imu_prior == "gyro":
            if imu_sizes is None:
                raise ValueError("model.imu_prior=gyro needs imu_sizes ((gamma, 6), (H_IMU, W_IMU))")
            learned = getattr(cfg, "imu_enlarge", "interpolate") == "learned"   # the input is the raw window
            (gamma, _), image = imu_sizes
            self.gyro = GyroPrior(gamma, *((gamma, 6) if learned else image))
        self.imu_enlarge: Optional[LearnedImuEnlarge] = None
        if getattr(cfg, "imu_enlarge", "interpolate") == "learned" and "imu" in self.modalities:
            if imu_sizes is None:
                raise ValueError("model.imu_enlarge=learned needs imu_sizes ((gamma, 6), (H_IMU, W_IMU))")
            self.imu_enlarge = LearnedImuEnlarge(channels["imu"], *imu_sizes)
        self.groups = group_modalities(self.modalities)
        widths = list(cfg.widths)
        blocks = {name: list(getattr(cfg, attr)) for name, _, attr in GROUPS}
        self.branches = nn.ModuleList(
            Branch(members, channels, cfg.stem_width, widths, blocks[name], shared=cfg.share_lidar_backbone)
            for name, members in self.groups
        )
        spec = TransformerSpec(heads=cfg.heads, depth=cfg.depth, mlp_ratio=cfg.mlp_ratio, dropout=cfg.dropout,
                               clamp_grid=cfg.clamp_token_grid)
        grids = [tuple(cfg.token_grids[3])] * 4 if cfg.fixed_token_grid else [tuple(g) for g in cfg.token_grids]
        self.fused_layers = [0, 1, 2, 3] if cfg.multi_layer else [3]
        self.stages = nn.ModuleDict({
            f"l{l + 1}": FusionStage(cfg, self.groups, widths[l], grids[l], spec) for l in self.fused_layers
        })
        prior_axes = (tuple(range(6)) if self.lidar_prior != "none" else ()) + ((3, 4, 5) if self.gyro else ())
        self.head = PoseHead(widths[3] * len(self.groups), cfg.head_width, cfg.rotation_dim, cfg.multi_task,
                             prior_axes=prior_axes, prior_fusion=str(getattr(cfg, "prior_fusion", "gain")))
        for b in self.branches:
            init_resnet_(b)

    def forward(self, inputs: dict[str, torch.Tensor], return_attention: bool = False) -> dict:
        missing = [m for m in self.modalities if m not in inputs]
        if missing:
            raise KeyError(f"model inputs lack {missing} (model built for {self.modalities})")
        priors = self.motion_priors(inputs)
        # the gyro's bias and variance on the recording at hand (model.prior_fusion=inverse_variance), per pair
        stats = (inputs["gyro_bias"], inputs["gyro_var"]) if "gyro_bias" in inputs else None
        head_priors = [priors[k] for k in PRIOR_KEYS if k in priors]
        inputs = encode_pairs(self.pair_input, {m: inputs[m] for m in self.modalities})
        if self.imu_enlarge is not None:
            inputs = dict(inputs, imu=self.imu_enlarge(inputs["imu"]))   # (N, C, H_IMU, W_IMU)
        feats = [b.stem(inputs) for b in self.branches]          # groups x members x (N, C0, H/4, W/4)
        attention, homo_attention, masks, tokens = [], [], [], []
        maps: list[torch.Tensor] = []
        for l in range(4):
            feats = [b.layer(l, xs) for b, xs in zip(self.branches, feats)]   # (N, C_l, H_l, W_l)
            if l not in self.fused_layers:
                continue
            maps, info = self.stages[f"l{l + 1}"](feats, return_attention)
            if info["attention"] is not None:
                attention.append(info["attention"])            # (N, heads, M, M)
            homo_attention += info["homogeneous_attention"]
            if info["masks"] is not None:
                masks.append(info["masks"])
            if info["token_counts"] is not None:
                tokens.append(info["token_counts"])
            if l < 3:   # v_{l+1} input = v_l + S_l ; IMU_{l+1} input = IMU_l
                feats = [[x + m for x in xs] if len(xs) > 1 else [m] for xs, m in zip(feats, maps)]
        out = self.head(maps, torch.cat(head_priors, dim=1) if head_priors else None, priors.get("lidar_prior_sigma"),
                        stats)
        out.update(priors)             # with the ICP's Gauss-Newton sigmas (calibration only)
        out["smaf_masks"] = masks
        out["token_counts"] = tokens
        if return_attention:
            out["attention"] = attention
            if homo_attention:
                out["attention_homogeneous"] = homo_attention
        return out

    def motion_priors(self, inputs: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """The geometric estimates the head adds (:data:`PRIOR_KEYS`, in its ``prior_axes`` order):
        ``lidar_prior`` (N, 6) [t, theta] of the ICP (``model.lidar_prior``), ``gyro_prior`` (N, 3)
        theta of the gyroscope (``model.imu_prior``); empty without either. With the ICP also
        ``lidar_prior_sigma`` (N, 6), its Gauss-Newton sigmas, which the head does not read (the
        sigma calibration and, with ``model.prior_fusion=inverse_variance``, the head's weighting do).
        Precomputed priors under the same keys in ``inputs`` are used as they are."""
        priors: dict[str, torch.Tensor] = {}
        if self.lidar_prior != "none" and "lidar_prior" in inputs:
            priors["lidar_prior"], priors["lidar_prior_sigma"] = inputs["lidar_prior"], inputs["lidar_prior_sigma"]
        elif self.lidar_prior != "none":
            priors["lidar_prior"], priors["lidar_prior_sigma"] = projective_icp(
                inputs["vertex"], inputs["normal"], *self.fov, with_sigma=True)
        if self.gyro is not None:
            priors["gyro_prior"] = inputs["gyro_prior"] if "gyro_prior" in inputs else self.gyro(inputs["imu"])
        return priors

    def describe(self) -> dict:
        """Which fusion each stage uses (module types), for model-info and tests."""
        d = {"groups": {n: m for n, m in self.groups},
             "shared_layers": {n: b.shared for (n, _), b in zip(self.groups, self.branches)},
             "fused_layers": [f"l{l + 1}" for l in self.fused_layers], "stages": {}}
        for name, st in self.stages.items():
            t = st.main_transformer()
            d["stages"][name] = {
                "homogeneous": {g: type(h.fuse).__name__ for g, h in st.homogeneous.items()},
                "heterogeneous": None if st.heterogeneous is None else type(st.heterogeneous.fuse).__name__,
                "joint": st.jointly is not None,
                "token_sets": list(st.token_sets),
                "token_grid": None if t is None else list(t.grid),
            }
        return d


def build_model(model_cfg, modalities=("vertex", "normal", "imu"), in_channels: dict[str, int] | None = None,
                imu_sizes: tuple[tuple[int, int], tuple[int, int]] | None = None,
                fov: tuple[float, float] = (3.0, -25.0)) -> TransFusionOdom:
    """The network for ``model_cfg`` (ModelConfig) and ``modalities`` (data.modalities);
    ``imu_sizes`` for ``imu_enlarge=learned`` (see :class:`TransFusionOdom`); ``fov`` (fov_up,
    fov_down) of the range images for ``lidar_prior``."""
    return TransFusionOdom(model_cfg, list(modalities), in_channels, imu_sizes, fov)


def in_channels_from_config(cfg) -> dict[str, int]:
    """Input channels per modality for a full Config (IMU: preprocess.imu_channels)."""
    return dict(DEFAULT_IN_CHANNELS, imu=int(cfg.preprocess.imu_channels))


def imu_sizes_from_config(cfg) -> tuple[tuple[int, int], tuple[int, int]]:
    """((gamma, 6) raw IMU window, (H_IMU, W_IMU) IMU image) of a full Config."""
    return (int(cfg.preprocess.imu_gamma), len(CHANNELS)), imu_image_size(cfg.preprocess)


def model_from_config(cfg) -> TransFusionOdom:
    """build_model for a full Config (model section, data.modalities, IMU channels).

    A model section that cannot be built (e.g. widths not divisible by the heads) raises
    :class:`UserError`."""
    try:
        model = build_model(cfg.model, cfg.data.modalities, in_channels_from_config(cfg), imu_sizes_from_config(cfg),
                            (cfg.preprocess.fov_up, cfg.preprocess.fov_down))
    except ValueError as exc:
        raise UserError(f"model config cannot be built: {exc}", "model") from None
    if getattr(cfg.loss, "separate_f2g_log_var", False):   # the f2g term's own log-variance decoders
        model.head.add_f2g_log_var()
    return model


def optimize_for_inference(model: TransFusionOdom, channels_last: bool = True) -> TransFusionOdom:
    """A copy of ``model`` for prediction: eval mode, BatchNorm folded into the convolutions,
    channels-last memory format. Outputs equal the eval-mode model's up to rounding."""
    fast = fold_batchnorm_(copy.deepcopy(model).eval())
    return fast.to(memory_format=torch.channels_last) if channels_last else fast
