"""ResNet pieces (paper's implementation table, rows "SMAF in Layer 1" and "Transformer-based in Layer 1").

torchvision does not import beside the CPU torch used here, so the stem and the
BasicBlock are written out; they follow He et al. (2016) exactly (3x3-3x3 blocks,
a 1x1 stride-2 projection on the shortcut when the shape changes).

- :class:`Stem`: conv 7x7 stride 2 pad 3 -> BatchNorm -> ReLU -> max-pool 3x3 stride 2 pad 1
  (one per input modality: vertex, normal, IMU image, RGB, depth).
- :func:`resnet_layers`: ResNet layers 1-4 built in a loop from block counts
  (``[3, 4, 6, 3]`` = ResNet34, ``[2, 2, 2, 2]`` = ResNet18) and widths.
"""

from __future__ import annotations

import torch
from torch import nn


class Stem(nn.Module):
    """conv7x7/2 -> BN -> ReLU -> maxpool3x3/2: (N, C_in, H, W) -> (N, C, H/4, W/4)."""

    def __init__(self, in_channels: int, width: int):
        super().__init__()
        self.conv = nn.Conv2d(in_channels, width, kernel_size=7, stride=2, padding=3, bias=False)
        self.bn = nn.BatchNorm2d(width)
        self.relu = nn.ReLU(inplace=True)
        self.pool = nn.MaxPool2d(kernel_size=3, stride=2, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # max-pool and ReLU commute (both monotone), so pooling first gives the same numbers
        # with the ReLU on a quarter of the elements
        return self.relu(self.pool(self.bn(self.conv(x))))   # (N, C, H/4, W/4)


class BasicBlock(nn.Module):
    """Two 3x3 conv-BN with an identity (or 1x1 projection) shortcut; ReLU after the sum."""

    def __init__(self, in_channels: int, out_channels: int, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, out_channels, 3, stride=stride, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(out_channels)
        self.conv2 = nn.Conv2d(out_channels, out_channels, 3, stride=1, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(out_channels)
        self.relu = nn.ReLU(inplace=True)
        self.downsample: nn.Module = nn.Identity()
        if stride != 1 or in_channels != out_channels:
            self.downsample = nn.Sequential(
                nn.Conv2d(in_channels, out_channels, 1, stride=stride, bias=False),
                nn.BatchNorm2d(out_channels),
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + self.downsample(x))


def resnet_layer(in_channels: int, out_channels: int, blocks: int, stride: int) -> nn.Sequential:
    """One ResNet layer: ``blocks`` BasicBlocks, the first one with ``stride``."""
    layers = [BasicBlock(in_channels, out_channels, stride)]
    layers += [BasicBlock(out_channels, out_channels) for _ in range(blocks - 1)]
    return nn.Sequential(*layers)


def resnet_layers(stem_width: int, widths: list[int], blocks: list[int]) -> nn.ModuleList:
    """ResNet layers 1-4: layer 1 keeps the stem's resolution, layers 2-4 halve it."""
    if len(widths) != len(blocks):
        raise ValueError(f"widths {widths} and block counts {blocks} differ in length")
    layers, c_in = [], stem_width
    for i, (c_out, n) in enumerate(zip(widths, blocks)):
        layers.append(resnet_layer(c_in, c_out, n, stride=1 if i == 0 else 2))
        c_in = c_out
    return nn.ModuleList(layers)


def init_resnet_(module: nn.Module) -> None:
    """torchvision's ResNet initialisation: Kaiming-normal (fan-out) convolutions,
    BatchNorm weight 1 and bias 0."""
    for m in module.modules():
        if isinstance(m, nn.Conv2d):
            nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
        elif isinstance(m, nn.BatchNorm2d):
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)


class LearnedImuEnlarge(nn.Module):
    """``model.imu_enlarge=learned``: a transposed convolution that enlarges the raw IMU window
    (N, C, gamma, 6) to the IMU image (N, C, H_IMU, W_IMU), in place of the fixed bilinear resize
    (Sec. III.A.2 compared the two and kept the interpolation; this is the other arm).

    Per axis, stride ``s = out // in`` and kernel ``k = out - (in - 1) * s`` (>= s, so every output
    cell is covered): exactly ``out`` cells, e.g. 10 x 6 -> 64 x 720 with k = (10, 120),
    s = (6, 120). The weights start as a box filter (each output the mean of the inputs that
    reach it, averaged over the channels); the bias at 0.
    """

    def __init__(self, channels: int, raw_size: tuple[int, int], image_size: tuple[int, int]):
        super().__init__()
        (h_in, w_in), (h_out, w_out) = raw_size, image_size
        if h_out < h_in or w_out < w_in:
            raise ValueError(f"model.imu_enlarge=learned needs an IMU image of at least the raw window "
                             f"{h_in} x {w_in}, got {h_out} x {w_out}")
        stride = (h_out // h_in, w_out // w_in)
        kernel = (h_out - (h_in - 1) * stride[0], w_out - (w_in - 1) * stride[1])
        self.image_size = (int(h_out), int(w_out))
        self.up = nn.ConvTranspose2d(channels, channels, kernel_size=kernel, stride=stride)
        overlap = -(-kernel[0] // stride[0]) * -(-kernel[1] // stride[1])   # inputs reaching one output, at most
        nn.init.constant_(self.up.weight, 1.0 / (channels * overlap))
        nn.init.zeros_(self.up.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.up(x)                                   # (N, C, gamma, 6) -> (N, C, H_IMU, W_IMU)


class Branch(nn.Module):
    """The backbone of one modality group: a stem per member, then ResNet layers 1-4.

    With ``shared=True`` (vertex/normal, Sec. III.B) the members keep their own stems but
    use ONE set of layer parameters; their features run through each layer as one batch
    of k*N (one large convolution is faster than k small ones; BatchNorm statistics are
    those of the joint batch). With ``shared=False`` each member has its own layers.
    """

    def __init__(self, members: list[str], in_channels: dict[str, int], stem_width: int,
                 widths: list[int], blocks: list[int], shared: bool):
        super().__init__()
        self.members = list(members)
        self.shared = bool(shared and len(self.members) > 1)
        self.stems = nn.ModuleDict({m: Stem(in_channels[m], stem_width) for m in self.members})
        if self.shared:
            self.layers = resnet_layers(stem_width, widths, blocks)
        else:
            self.layers = nn.ModuleDict({m: resnet_layers(stem_width, widths, blocks) for m in self.members})
        self.widths = list(widths)

    def stem(self, inputs: dict[str, torch.Tensor]) -> list[torch.Tensor]:
        """Inputs (N, C_m, H, W) per member -> stem features (N, stem_width, H/4, W/4)."""
        return [self.stems[m](inputs[m]) for m in self.members]

    def layer(self, index: int, xs: list[torch.Tensor]) -> list[torch.Tensor]:
        """Run ResNet layer ``index`` (0-3) on each member's features."""
        if self.shared:
            out = self.layers[index](torch.cat(xs, dim=0))     # (k*N, C_l, H_l, W_l)
            return list(out.chunk(len(xs), dim=0))               # k x (N, C_l, H_l, W_l); ONNX: N stays dynamic
        return [self.layers[m][index](x) for m, x in zip(self.members, xs)]


_CONV_BN_PAIRS = (("conv", "bn"), ("conv1", "bn1"), ("conv2", "bn2"))


def fold_batchnorm_(module: nn.Module) -> nn.Module:
    """Fold every eval-mode BatchNorm that follows a convolution into that convolution.

    For inference only (the module must be in eval mode): the BN becomes an Identity and
    the conv gets the scaled weight and a bias; outputs are unchanged up to rounding.
    Saves the BN pass over every feature map (about a fifth of the CPU forward time).
    """
    from torch.nn.utils.fusion import fuse_conv_bn_eval

    if module.training:
        raise RuntimeError("fold_batchnorm_ needs a module in eval mode")
    for m in list(module.modules()):
        for c_name, b_name in _CONV_BN_PAIRS:
            conv, bn = getattr(m, c_name, None), getattr(m, b_name, None)
            if isinstance(conv, nn.Conv2d) and isinstance(bn, nn.BatchNorm2d):
                setattr(m, c_name, fuse_conv_bn_eval(conv, bn))
                setattr(m, b_name, nn.Identity())
        if isinstance(m, nn.Sequential):
            for i in range(len(m) - 1):
                if isinstance(m[i], nn.Conv2d) and isinstance(m[i + 1], nn.BatchNorm2d):
                    m[i] = fuse_conv_bn_eval(m[i], m[i + 1])
                    m[i + 1] = nn.Identity()
    return module
