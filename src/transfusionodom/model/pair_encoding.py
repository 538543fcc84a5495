"""How a LiDAR pair enters the stems (``model.pair_input``).

- ``stack`` (the paper): vertex [v_i; v_i+1] and normal [n_i; n_i+1], 6 channels each.
- ``difference``: [frame_i; frame_i+1 - frame_i], the same numbers recoded (not in the paper).
"""

from __future__ import annotations

import torch

PAIR_INPUTS = ("stack", "difference")


def pair_differences(inputs: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """``difference``: each LiDAR pair [frame_i; frame_i+1] (N, 2c, H, W) becomes
    [frame_i; frame_i+1 - frame_i], so a first-layer filter sees the motion without having to learn
    two weights that cancel on the (much larger) coordinates themselves."""
    out = dict(inputs)
    for m in ("vertex", "normal"):
        if m in out:
            x = out[m]
            c = x.shape[1] // 2
            out[m] = torch.cat([x[:, :c], x[:, c:] - x[:, :c]], dim=1)
    return out


def encode_pairs(pair_input: str, inputs: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The stems' inputs for ``pair_input`` (see the module docstring)."""
    if pair_input not in PAIR_INPUTS:
        raise ValueError(f"model.pair_input {pair_input!r} is not one of {', '.join(PAIR_INPUTS)}")
    return inputs if pair_input == "stack" else pair_differences(inputs)
