"""The fusion boxes of Fig. 2: concatenation, SMAF (Sec. III.B) and the Transformer T_l (Sec. III.C).

Building blocks, bottom-up:

- :class:`ConcatFusion`   [x_1; ...; x_k] -> 1x1 conv -> BN -> ReLU (the ablation's "Concat.").
- :class:`SMAF`           soft-mask attentional fusion, eq. (4)-(5):
                          M_i = sigmoid(MLP_i([x_1; ...; x_k])), SMAF = sum_i x_i * M_i.
- :class:`Attention`      multi-head self-attention, eq. (6)-(7); fused
                          ``F.scaled_dot_product_attention`` normally, the explicit
                          softmax(QK^T / sqrt(d)) only when the matrices are asked for.
- :class:`EncoderBlock`   pre-norm Transformer-encoder block, eq. (8).
- :class:`TransformerFusion` T_l: pool each token set to the layer's token grid, add the
                          positional and modality-type embeddings (eq. 9-11), encode,
                          split, upsample bilinearly and add back as a residual.

Then the two roles a fusion plays in the network (one class each):

- :class:`HomogeneousFusion`    same-kind members of one group (vertex/normal, rgb/depth)
                                -> one map (SMAF_l in the paper).
- :class:`HeterogeneousFusion`  one map per group (LiDAR, camera, IMU) -> one map per group
                                with the fused information added (S_l, IMU_l in the paper).
- :class:`JointFusion`          ablation case (3), "one Transformer, three token sets".
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn


@dataclass(frozen=True)
class TransformerSpec:
    """Hyper-parameters shared by every T_l (from ModelConfig)."""

    heads: int = 4
    depth: int = 1
    mlp_ratio: float = 4.0
    dropout: float = 0.1
    clamp_grid: bool = False    # True: never more tokens than feature cells (min(grid, size))


def _resize(x: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Bilinear resize to ``size`` (a no-op when it already has that size)."""
    if tuple(x.shape[-2:]) == tuple(size):
        return x
    return F.interpolate(x, size=size, mode="bilinear", align_corners=False)


# --------------------------------------------------------------------------- concat / SMAF

class ConcatFusion(nn.Module):
    """[x_1; ...; x_k] (N, k*C, H, W) -> 1x1 conv -> BN -> ReLU -> (N, C, H, W)."""

    def __init__(self, channels: int, n_inputs: int):
        super().__init__()
        self.proj = nn.Sequential(
            nn.Conv2d(n_inputs * channels, channels, 1, bias=False),
            nn.BatchNorm2d(channels),
            nn.ReLU(inplace=True),
        )

    def forward(self, xs: list[torch.Tensor]) -> torch.Tensor:
        return self.proj(torch.cat(xs, dim=1))  # (N, k*C, H, W) -> (N, C, H, W)


class SMAF(nn.Module):
    """Soft-mask attentional fusion, eq. (4)-(5).

    ``mlps[i]`` is MLP_i of the paper (``mlps[0]`` = MLP_v, ``mlps[1]`` = MLP_n): a per-pixel
    fully connected layer (1x1 convolution, the table's FC) from the concatenated k*C
    channels to the C channels of mask M_i. Returns the fused map and the masks in [0, 1].
    """

    def __init__(self, channels: int, n_inputs: int = 2):
        super().__init__()
        self.mlps = nn.ModuleList(nn.Conv2d(n_inputs * channels, channels, 1) for _ in range(n_inputs))

    def forward(self, xs: list[torch.Tensor]) -> tuple[torch.Tensor, list[torch.Tensor]]:
        cat = torch.cat(xs, dim=1)                                   # (N, k*C, H, W)
        masks = [torch.sigmoid(mlp(cat)) for mlp in self.mlps]       # k x (N, C, H, W)
        fused = xs[0] * masks[0]
        for x, m in zip(xs[1:], masks[1:]):
            fused = fused + x * m
        return fused, masks


# --------------------------------------------------------------------------- Transformer

class Attention(nn.Module):
    """Multi-head self-attention over (N, M, D) tokens, eq. (6)-(7).

    ``forward(x, return_attention=True)`` also returns softmax(QK^T/sqrt(d)) per head,
    (N, heads, M, M); it computes the same numbers as the fused path (tested).
    """

    def __init__(self, dim: int, heads: int, dropout: float, attn_dropout: float = 0.0):
        super().__init__()
        if dim % heads:
            raise ValueError(f"token dimension {dim} is not divisible by {heads} heads")
        self.heads = heads
        self.qkv = nn.Linear(dim, 3 * dim)      # M^q, M^k, M^v in one matrix
        self.proj = nn.Linear(dim, dim)
        # dropout on the attention matrix itself is off by default (timm's choice): with it
        # the CPU falls back from the fused kernel to the explicit path in training
        self.attn_drop = attn_dropout
        self.proj_drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor, return_attention: bool = False):
        n, m, d = x.shape
        qkv = self.qkv(x).reshape(n, m, 3, self.heads, d // self.heads)
        q, k, v = qkv.permute(2, 0, 3, 1, 4).unbind(0)              # 3 x (N, heads, M, d_h)
        p = self.attn_drop if self.training else 0.0
        attn = None
        if return_attention:
            attn = torch.softmax((q @ k.transpose(-2, -1)) / math.sqrt(q.shape[-1]), dim=-1)  # (N, heads, M, M)
            ctx = F.dropout(attn, p, self.training) @ v
        else:
            ctx = F.scaled_dot_product_attention(q, k, v, dropout_p=p)
        ctx = ctx.transpose(1, 2).reshape(n, m, d)                   # (N, M, D)
        return self.proj_drop(self.proj(ctx)), attn


class EncoderBlock(nn.Module):
    """Pre-norm encoder block: x + Attn(LN(x)), then x + MLP(LN(x)) (GELU MLP)."""

    def __init__(self, dim: int, spec: TransformerSpec):
        super().__init__()
        hidden = int(round(dim * spec.mlp_ratio))
        self.norm1 = nn.LayerNorm(dim)
        self.attn = Attention(dim, spec.heads, spec.dropout)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = nn.Sequential(
            nn.Linear(dim, hidden), nn.GELU(), nn.Dropout(spec.dropout),
            nn.Linear(hidden, dim), nn.Dropout(spec.dropout),
        )

    def forward(self, x: torch.Tensor, return_attention: bool = False):
        a, attn = self.attn(self.norm1(x), return_attention)
        x = x + a
        x = x + self.mlp(self.norm2(x))
        return x, attn


class TransformerFusion(nn.Module):
    """T_l: fuse ``n_sets`` feature maps of C channels through one Transformer encoder.

    Each map (N, C, H_i, W_i) is adaptive-average-pooled to the token grid, as the paper's
    table does (``AdaptiveAvgPool2d((12,15))`` of an 8 x 90 layer-2 map: a grid taller than
    the map repeats rows; with ``clamp_grid`` the grid is cut to the feature size instead),
    gets a learnable positional embedding (one per set, stored at the configured grid and
    resized bilinearly when clamped) and a
    learnable modality-type embedding; all tokens are concatenated (LiDAR first), encoded,
    split back, reshaped, resized bilinearly to (H_i, W_i) and added to the map:
    ``out_i = x_i + up(T(x)_i)`` (S_l = SMAF_l + SMAF_T, IMU_l = I_l + I_T).
    """

    def __init__(self, channels: int, n_sets: int, grid: tuple[int, int], spec: TransformerSpec):
        super().__init__()
        self.grid = (int(grid[0]), int(grid[1]))
        self.clamp_grid = bool(spec.clamp_grid)
        self.pos_embed = nn.ParameterList(
            nn.Parameter(torch.zeros(1, channels, *self.grid)) for _ in range(n_sets))
        self.type_embed = nn.Parameter(torch.zeros(n_sets, channels))   # one row per modality
        self.drop = nn.Dropout(spec.dropout)
        self.blocks = nn.ModuleList(EncoderBlock(channels, spec) for _ in range(spec.depth))
        self.norm = nn.LayerNorm(channels)
        for p in self.pos_embed:
            nn.init.trunc_normal_(p, std=0.02)
        nn.init.trunc_normal_(self.type_embed, std=0.02)

    def token_grid(self, feature_size: tuple[int, int]) -> tuple[int, int]:
        """The grid used for a feature map of ``feature_size``: the configured one, or min(grid, size) when clamped."""
        if not self.clamp_grid:
            return self.grid
        return min(self.grid[0], int(feature_size[0])), min(self.grid[1], int(feature_size[1]))

    def forward(self, xs: list[torch.Tensor], return_attention: bool = False):
        """xs: n_sets x (N, C, H_i, W_i) -> (outs like xs, attention (N, heads, M, M) or None)."""
        grids, tokens = [], []
        for i, x in enumerate(xs):
            g = self.token_grid(x.shape[-2:])
            pooled = F.adaptive_avg_pool2d(x, g) + _resize(self.pos_embed[i], g)   # (N, C, gh, gw)
            tokens.append(pooled.flatten(2).transpose(1, 2) + self.type_embed[i])  # (N, gh*gw, C)
            grids.append(g)
        t = self.drop(torch.cat(tokens, dim=1))                                     # (N, M, C)
        attn = None
        for block in self.blocks:
            t, a = block(t, return_attention)
            attn = a if a is not None else attn      # the last block's matrices
        t = self.norm(t)
        outs, start = [], 0
        for x, g in zip(xs, grids):
            n_tok = g[0] * g[1]
            part = t[:, start:start + n_tok].transpose(1, 2)                       # (N, C, gh*gw)
            part = part.reshape(x.shape[0], x.shape[1], g[0], g[1])                # (N, C, gh, gw)
            outs.append(x + _resize(part, tuple(x.shape[-2:])))                    # (N, C, H_i, W_i)
            start += n_tok
        return outs, attn


# --------------------------------------------------------------------------- roles

def _check_kind(kind: str) -> None:
    if kind not in ("smaf", "concat", "transformer"):
        raise ValueError(f"unknown fusion {kind!r} (smaf | concat | transformer)")


class HomogeneousFusion(nn.Module):
    """Members of one group (same kind, same size) -> one map (N, C, H, W).

    smaf: SMAF_l (eq. 5); concat: 1x1 conv of the concatenation; transformer (case 3,
    two-stage reading): a Transformer over the members' token sets, whose residual outputs
    are averaged. Returns (fused, channel-mean masks per member or None, attention or None).
    """

    def __init__(self, kind: str, channels: int, n_members: int, grid: tuple[int, int], spec: TransformerSpec):
        super().__init__()
        _check_kind(kind)
        self.kind = kind
        if kind == "smaf":
            self.fuse = SMAF(channels, n_members)
        elif kind == "concat":
            self.fuse = ConcatFusion(channels, n_members)
        else:
            self.fuse = TransformerFusion(channels, n_members, grid, spec)

    def forward(self, xs: list[torch.Tensor], return_attention: bool = False):
        if self.kind == "smaf":
            fused, masks = self.fuse(xs)
            return fused, [m.mean(dim=1) for m in masks], None    # masks: k x (N, H, W)
        if self.kind == "concat":
            return self.fuse(xs), None, None
        outs, attn = self.fuse(xs, return_attention)
        return torch.stack(outs, 0).mean(0), None, attn


class HeterogeneousFusion(nn.Module):
    """One map per group -> one map per group, the fused information added to each.

    transformer: T_l, out_g = G_g + up(T_g) (the paper's S_l and IMU_l).
    concat / smaf (ablation cases 1, 2, 4, 5): all maps are resized to the first group's
    size, fused into one map F, and out_g = G_g + resize(F).
    """

    def __init__(self, kind: str, channels: int, n_groups: int, grid: tuple[int, int], spec: TransformerSpec):
        super().__init__()
        _check_kind(kind)
        self.kind = kind
        if kind == "transformer":
            self.fuse = TransformerFusion(channels, n_groups, grid, spec)
        elif kind == "smaf":
            self.fuse = SMAF(channels, n_groups)
        else:
            self.fuse = ConcatFusion(channels, n_groups)

    def forward(self, groups: list[torch.Tensor], return_attention: bool = False):
        if self.kind == "transformer":
            return self.fuse(groups, return_attention)
        size = tuple(groups[0].shape[-2:])
        same = [_resize(g, size) for g in groups]
        fused = self.fuse(same)[0] if self.kind == "smaf" else self.fuse(same)
        return [g + _resize(fused, tuple(g.shape[-2:])) for g in groups], None


class JointFusion(nn.Module):
    """Ablation case (3), joint reading: every member (vertex, normal, IMU) is its own token
    set in one Transformer; a group's map is the mean of its members' residual outputs."""

    def __init__(self, channels: int, group_sizes: list[int], grid: tuple[int, int], spec: TransformerSpec):
        super().__init__()
        self.group_sizes = list(group_sizes)
        self.fuse = TransformerFusion(channels, sum(group_sizes), grid, spec)

    def forward(self, members: list[list[torch.Tensor]], return_attention: bool = False):
        flat = [x for group in members for x in group]
        outs, attn = self.fuse(flat, return_attention)
        groups, start = [], 0
        for k in self.group_sizes:
            part = outs[start:start + k]
            groups.append(part[0] if k == 1 else torch.stack(part, 0).mean(0))
            start += k
        return groups, attn
