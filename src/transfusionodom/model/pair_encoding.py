"""How a LiDAR pair enters the stems (``model.pair_input``).

- ``stack`` (the paper): vertex [v_i; v_i+1] and normal [n_i; n_i+1], 6 channels each.
- ``difference``: [frame_i; frame_i+1 - frame_i], the same numbers recoded (not in the paper).
- ``residual`` (not in the paper): the stacked vertex pair plus the per-pixel point-to-plane
  terms of the pair, 7 more vertex channels (:func:`point_to_plane_terms`).

Why ``residual``: a pixel u that sees the same plane (unit normal n, in frame i+1) in both scans
has the point-to-plane residual ``r(u) = n . (v_i(u) - v_i+1(u)) ~ n . t + (v_i+1(u) x n) . theta``
for the motion (t, theta) of frame i+1 in frame i, whichever points of the plane the pixel sees
(identity association, the first step of projective ICP). The motion is linear in ``r``, but
``r`` is a product of two inputs, which stacked coordinates make a convolution learn the hard
way; with ``r * n`` and ``r * (v x n)`` (the rows of J^T r, J = [n, v x n]) as channels, summing
over the image is already the Gauss-Newton gradient, and the network learns the weighting and
the normalisation. Pixels empty in either frame, or with |r| above :data:`MAX_RESIDUAL_M`
(a depth edge seen from two places, not a plane), get zeros.

``model.lidar_prior=point_to_plane`` (not in the paper) goes one step further: the network solves
that Gauss-Newton step over the whole image (:func:`gauss_newton_step`, the motion (t, theta) that
minimises sum_u (r(u) - J(u) (t, theta))^2 over the pixels that see a plane twice) and the pose
head adds it to its output (``heads.PoseHead`` with ``prior=True``). Measured on the 16 training
and 4 development worlds of ``tfodom experiment learning-curve`` (seed 5151), this one step with
identity association alone explains 91 % of the variance of the yaw per pair on the development
worlds (correlation 0.97) and 70 % of the forward motion, by a linear fit on the training worlds,
while the stacked-pair network had learned none of the LiDAR-only yaw in 900 steps.
"""

from __future__ import annotations

import torch

PAIR_INPUTS = ("stack", "difference", "residual")
LIDAR_PRIORS = ("none", "point_to_plane")
RESIDUAL_CHANNELS = 7          # r, r * n (3), r * (v x n) / MOMENT_SCALE_M (3)
MAX_RESIDUAL_M = 1.0           # larger |r|: a depth edge, not a plane seen twice
MOMENT_SCALE_M = 10.0          # v x n is in metres (up to the max range); scaled to ~ r * n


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


def point_to_plane_terms(vertex: torch.Tensor, normal: torch.Tensor) -> torch.Tensor:
    """(N, 6, H, W) vertex pair [v_i; v_i+1] and normal pair -> (N, 7, H, W) [r, r n, r (v x n) / 10].

    ``n`` and ``v`` are frame i+1's; ``r = n . (v_i - v_i+1)`` (m), zeroed where either frame has no
    point (a zero vertex) or |r| > :data:`MAX_RESIDUAL_M`."""
    v0, v1 = vertex[:, :3], vertex[:, 3:]
    n1 = normal[:, 3:]
    r = (n1 * (v0 - v1)).sum(1, keepdim=True)                      # (N, 1, H, W)
    seen = (v0.abs().sum(1, keepdim=True) > 0) & (v1.abs().sum(1, keepdim=True) > 0)
    r = torch.where(seen & (r.abs() <= MAX_RESIDUAL_M), r, torch.zeros_like(r))
    moment = torch.linalg.cross(v1, n1, dim=1) / MOMENT_SCALE_M    # (N, 3, H, W)
    return torch.cat([r, r * n1, r * moment], dim=1)


def gauss_newton_step(vertex: torch.Tensor, normal: torch.Tensor, damping: float = 1e-3) -> torch.Tensor:
    """(N, 6, H, W) vertex and normal pairs -> (N, 6) one point-to-plane Gauss-Newton step
    [t (m), theta (rad)]: frame i+1's pose in frame i to first order (p_i = p_i+1 + theta x p_i+1 + t),
    from the identity association of the two range images. ``damping`` (times the identity, on the
    mean normal matrix) keeps a corridor's unobservable direction at zero motion."""
    with torch.autocast(vertex.device.type, enabled=False):           # float32 whatever the autocast
        return _gauss_newton_step(vertex.float(), normal.float(), damping)


def _gauss_newton_step(vertex: torch.Tensor, normal: torch.Tensor, damping: float) -> torch.Tensor:
    v0, v1 = vertex[:, :3], vertex[:, 3:]
    n1 = normal[:, 3:]
    r = (n1 * (v0 - v1)).sum(1)                                        # (N, H, W)
    seen = (v0.abs().sum(1) > 0) & (v1.abs().sum(1) > 0) & (n1.abs().sum(1) > 0) & (r.abs() <= MAX_RESIDUAL_M)
    w = seen.to(r.dtype)
    J = torch.cat([n1, torch.linalg.cross(v1, n1, dim=1) / MOMENT_SCALE_M], dim=1)   # (N, 6, H, W)
    count = w.sum((1, 2)).clamp(min=1.0)[:, None]                      # (N, 1)
    Jw = J * w[:, None]
    H = torch.einsum("nihw,njhw->nij", Jw, J) / count[..., None]
    b = torch.einsum("nihw,nhw->ni", Jw, r) / count
    eye = torch.eye(6, dtype=H.dtype, device=H.device)
    x = torch.linalg.solve(H + damping * eye, b[..., None])[..., 0]    # (N, 6)
    return torch.cat([x[:, :3], x[:, 3:] / MOMENT_SCALE_M], dim=1)     # theta back to radians


def encode_pairs(pair_input: str, inputs: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The stems' inputs for ``pair_input`` (see the module docstring)."""
    if pair_input == "stack":
        return inputs
    if pair_input == "difference":
        return pair_differences(inputs)
    out = dict(inputs)
    out["vertex"] = torch.cat([inputs["vertex"], point_to_plane_terms(inputs["vertex"], inputs["normal"])], dim=1)
    return out


def encoded_channels(pair_input: str, channels: dict[str, int], modalities: list[str]) -> dict[str, int]:
    """Input channels of the stems: ``residual`` adds :data:`RESIDUAL_CHANNELS` to the vertex stem
    and needs both LiDAR members."""
    if pair_input not in PAIR_INPUTS:
        raise ValueError(f"model.pair_input {pair_input!r} is not one of {', '.join(PAIR_INPUTS)}")
    if pair_input != "residual":
        return dict(channels)
    if not {"vertex", "normal"} <= set(modalities):
        raise ValueError("model.pair_input=residual needs both vertex and normal in data.modalities")
    return dict(channels, vertex=channels["vertex"] + RESIDUAL_CHANNELS)
