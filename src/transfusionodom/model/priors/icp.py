"""The LiDAR prior (``model.lidar_prior=point_to_plane``; not in the paper): a few iterations of
projective point-to-plane ICP between the two range images of a pair, computed inside the network
from its own inputs; the pose head adds the result to its output and reads it (``heads.PoseHead``
with ``prior_axes``), so the learned layers correct a geometric estimate instead of finding the
motion in stacked coordinates.

Why: the stacked-pair network of the small configs does not learn LiDAR odometry on a CPU budget; the
measurements behind the iterations and thresholds are in docs/notes/2026-12-16-lidar-motion-and-icp-prior.md.

The first iteration starts from zero motion, so its residual threshold must exceed the largest
motion of a pair (a plane facing the direction of travel is off by the whole step): 4.0 m covers
40 m/s at 10 Hz. The thresholds then halve down to 0.05 m (2.5 times the simulated range noise) over
:data:`ITERATIONS` iterations, but never below :data:`STEP_FACTOR` times the previous iteration's
translation step: while the estimate still moves by decimetres, the planes that constrain the
direction of travel are still off by about that much, and a threshold that shrank below it would drop
them and leave the forward motion short (on development worlds at 1.1-1.4 m a pair, a fixed halving
from 3.0 m left such pairs 0.2-0.8 m short; at 2-4 m a pair it failed on a third of them).

One iteration, for frame i's maps (a, n_a) and frame i+1's points p under the current estimate
(R, t): each q = R p + t is projected into frame i's image with the pre-processing's spherical
projection (H and W from the maps, ``fov_up`` / ``fov_down``), the pixel's point a and normal n
are its association, and the residual r = n . (a - q) is linear in a small motion (dt, dtheta):
r ~ n . dt + (q x n) . dtheta. The damped Gauss-Newton step over the pixels with |r| below the
iteration's threshold updates R <- exp(dtheta) R, t <- exp(dtheta) t + dt.
Everything is elementwise torch (gathers, a Cholesky solve written out), so it runs in float32
under any autocast, needs no gradient, and exports to ONNX.
"""

from __future__ import annotations

import math

import torch

LIDAR_PRIORS = ("none", "point_to_plane")
ITERATIONS = 9
MAX_RESIDUAL_M = (4.0, 2.0, 1.0, 0.5, 0.2, 0.1, 0.05)    # per iteration; the last value repeats
STEP_FACTOR = 3.0                       # threshold >= this x the previous translation step (m)
MOMENT_SCALE_M = 10.0                   # q x n is in metres: scaled to ~ n for the solve
DAMPING = 1e-3                          # times the identity, on the mean normal matrix
POINT_STRIDE = 2                        # frame i+1 points used: every 2nd column


def solve_spd(A: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(N, k, k) symmetric positive-definite A, (N, k) b -> (N, k) x = A^-1 b by a Cholesky
    factorisation: ``torch.linalg``'s, and while exporting to ONNX (which has no linear solver)
    :func:`solve_spd_elementwise`, the same numbers to float rounding."""
    if torch.onnx.is_in_onnx_export():
        return solve_spd_elementwise(A, b)
    L, _ = torch.linalg.cholesky_ex(A)
    return torch.cholesky_solve(b[..., None], L)[..., 0]


def spd_inverse_diagonal(A: torch.Tensor) -> torch.Tensor:
    """(N, k, k) symmetric positive-definite A -> (N, k) the diagonal of A^-1: from ``torch.linalg``'s
    Cholesky factor, and while exporting to ONNX by k solves of :func:`solve_spd`."""
    if torch.onnx.is_in_onnx_export():
        eye = torch.eye(A.shape[-1], dtype=A.dtype, device=A.device)
        return torch.stack([solve_spd(A, eye[k].expand(A.shape[0], -1))[:, k] for k in range(A.shape[-1])], dim=1)
    return torch.diagonal(torch.cholesky_inverse(torch.linalg.cholesky_ex(A)[0]), dim1=-2, dim2=-1)


def solve_spd_elementwise(A: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """:func:`solve_spd` written out in elementwise operations (k = 6 here): exportable to ONNX."""
    k = A.shape[-1]
    L = [[None] * k for _ in range(k)]
    for i in range(k):
        for j in range(i + 1):
            s = A[:, i, j]
            for m in range(j):
                s = s - L[i][m] * L[j][m]
            L[i][j] = torch.sqrt(s.clamp(min=1e-12)) if i == j else s / L[j][j]
    y = []
    for i in range(k):                       # L y = b
        s = b[:, i]
        for m in range(i):
            s = s - L[i][m] * y[m]
        y.append(s / L[i][i])
    x = [None] * k
    for i in reversed(range(k)):             # L^T x = y
        s = y[i]
        for m in range(i + 1, k):
            s = s - L[m][i] * x[m]
        x[i] = s / L[i][i]
    return torch.stack(x, dim=1)


def _small_rotation(theta: torch.Tensor) -> torch.Tensor:
    """(N, 3) rad -> (N, 3, 3) exp(theta) to second order (per-iteration steps are < 0.05 rad:
    the error, |theta|^3 / 6, is below 2e-5)."""
    x, y, z = theta.unbind(1)
    o = torch.zeros_like(x)
    K = torch.stack([o, -z, y, z, o, -x, -y, x, o], dim=1).view(-1, 3, 3)
    eye = torch.eye(3, dtype=theta.dtype, device=theta.device).expand_as(K)
    return eye + K + 0.5 * K @ K


def _project(qx: torch.Tensor, qy: torch.Tensor, qz: torch.Tensor, height: int, width: int,
             fov_up: float, fov_down: float) -> torch.Tensor:
    """Point coordinates (N, P) each -> (N, P) flat pixel index v * W + u of the spherical
    projection (``preprocess.projection.project``'s formulas)."""
    up, down = math.radians(fov_up), math.radians(fov_down)
    fov = up - down
    # atan2(0, 0) is 0 in PyTorch but NaN in ONNX Runtime's decomposition (and a NaN index is out of
    # range there): the points at the origin (empty pixels, weight 0) get atan2(0, 1) = 0 instead
    at_origin = (qx == 0) & (qy == 0)
    qx = torch.where(at_origin, torch.ones_like(qx), qx)
    u = torch.floor(-0.5 * width / math.pi * torch.atan2(qy, qx) + 0.5 * width).clamp(0, width - 1)
    rng = torch.sqrt(qx * qx + qy * qy + qz * qz).clamp(min=1e-6)
    v = torch.floor(-height / fov * torch.asin((qz / rng).clamp(-1.0, 1.0)) + height * (1.0 + down / fov))
    v = v.clamp(0, height - 1)
    return (v * width + u).long()


def projective_icp(vertex: torch.Tensor, normal: torch.Tensor, fov_up: float, fov_down: float,
                   iterations: int = ITERATIONS, with_sigma: bool = False):
    """(N, 6, H, W) vertex and normal pairs [frame_i; frame_i+1] -> (N, 6) [t (m), theta (rad)]:
    frame i+1's pose in frame i (p_i = R p_i+1 + t), theta the small-angle rotation vector of R
    (vee of its antisymmetric part, equal to the rotation vector, the Euler angles and se(3)'s phi
    to second order at per-pair rotations). Zero motion for a pair with no usable pixel.

    ``with_sigma``: also (N, 6) the Gauss-Newton standard deviations of the last iteration, the
    square roots of the diagonal of ``var(r) (sum_p J J^T)^-1`` over its inlier pixels (m, rad):
    large where the scene leaves an axis unconstrained. They feed the sigma calibration
    (:mod:`transfusionodom.uncertainty.calibration`), not the head."""
    with torch.no_grad(), torch.autocast(vertex.device.type, enabled=False):
        motion, sigma = _icp(vertex.float(), normal.float(), fov_up, fov_down, iterations)
    return (motion, sigma) if with_sigma else motion


def _icp(vertex: torch.Tensor, normal: torch.Tensor, fov_up: float, fov_down: float, iterations: int):
    # coordinates as separate (N, HW) planes: elementwise work on contiguous rows (a reduction
    # over a 3-long channel axis, torch.linalg.vector_norm / cross, was 60 % of the time)
    N, _, H, W = vertex.shape
    flat = lambda x, c: x[:, c].reshape(N, H * W).contiguous()     # noqa: E731
    a, na = [flat(vertex, c) for c in range(3)], [flat(normal, c) for c in range(3)]        # frame i
    # frame i+1: every POINT_STRIDE-th column's points (the association still uses all of frame i)
    sub = lambda x, c: x[:, c, :, ::POINT_STRIDE].reshape(N, -1).contiguous()   # noqa: E731
    p, npn = [sub(vertex, c) for c in range(3, 6)], [sub(normal, c) for c in range(3, 6)]
    nonzero = lambda xs: (xs[0] != 0) | (xs[1] != 0) | (xs[2] != 0)  # noqa: E731
    seen_a = (nonzero(a) & nonzero(na)).to(vertex.dtype)                                      # (N, HW)
    seen_p = nonzero(p) & nonzero(npn)
    R = torch.eye(3, dtype=vertex.dtype, device=vertex.device).expand(N, 3, 3)
    t = vertex.new_zeros(N, 3)
    step = vertex.new_zeros(N, 1)                                            # the last translation step (m)
    eye6 = torch.eye(6, dtype=vertex.dtype, device=vertex.device)
    for k in range(iterations):
        q = [R[:, i, 0:1] * p[0] + R[:, i, 1:2] * p[1] + R[:, i, 2:3] * p[2] + t[:, i:i + 1] for i in range(3)]
        idx = _project(*q, H, W, fov_up, fov_down)                           # (N, P)
        a_k = [torch.gather(x, 1, idx) for x in a]
        n_k = [torch.gather(x, 1, idx) for x in na]
        r = n_k[0] * (a_k[0] - q[0]) + n_k[1] * (a_k[1] - q[1]) + n_k[2] * (a_k[2] - q[2])   # (N, HW)
        limit = torch.clamp(STEP_FACTOR * step, min=MAX_RESIDUAL_M[min(k, len(MAX_RESIDUAL_M) - 1)])   # (N, 1)
        w = (seen_p & (r.abs() <= limit)).to(r.dtype) * torch.gather(seen_a, 1, idx)
        moment = [(q[1] * n_k[2] - q[2] * n_k[1]), (q[2] * n_k[0] - q[0] * n_k[2]), (q[0] * n_k[1] - q[1] * n_k[0])]
        J = torch.stack([*n_k, *(m / MOMENT_SCALE_M for m in moment)], dim=1)   # (N, 6, HW)
        count = w.sum(1).clamp(min=1.0)[:, None]
        Jw = J * w[:, None]
        Hm = torch.bmm(Jw, J.transpose(1, 2)) / count[..., None]
        b = torch.bmm(Jw, r[:, :, None])[..., 0] / count
        d = solve_spd(Hm + DAMPING * eye6, b)                                # (N, 6)
        Rd = _small_rotation(d[:, 3:] / MOMENT_SCALE_M)
        R = Rd @ R
        t = (Rd @ t[:, :, None])[..., 0] + d[:, :3]
        step = torch.sqrt((d[:, :3] * d[:, :3]).sum(1, keepdim=True))
    theta = 0.5 * torch.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], dim=1)
    if iterations < 1:
        return torch.cat([t, theta], dim=1), vertex.new_ones(N, 6)
    # the last iteration's covariance: var(r) / count * (mean J J^T)^-1, its diagonal
    var_r = (w * r * r).sum(1) / count[:, 0]
    A = Hm + DAMPING * eye6
    diag = spd_inverse_diagonal(A)
    sd = torch.sqrt((diag * (var_r / count[:, 0])[:, None]).clamp(min=1e-24))
    scale = torch.tensor([1.0, 1.0, 1.0, 1.0 / MOMENT_SCALE_M, 1.0 / MOMENT_SCALE_M, 1.0 / MOMENT_SCALE_M],
                         dtype=sd.dtype, device=sd.device)
    return torch.cat([t, theta], dim=1), sd * scale
