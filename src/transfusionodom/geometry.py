"""SO(3) / SE(3) geometry: batched, differentiable torch functions and KITTI frame changes.

Conventions (docs/ARCHITECTURE.md):

- Transforms are homogeneous 4x4 matrices batched as ``(..., 4, 4)``; ``T_a_b`` maps points of
  frame b into frame a. Rotations are ``(..., 3, 3)``.
- Twists are ``xi = [rho, phi]`` (the paper's eq. 9-10): ``phi`` is the rotation vector (rad) and
  ``rho`` the translational part, coupled to the translation by the SO(3) left Jacobian:
  ``t = J(phi) @ rho``.
- Euler angles are ``(roll, pitch, yaw)`` in radians about x, y, z with
  ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)`` (extrinsic x-y-z, SciPy ``from_euler("xyz")``).
- Quaternions are ``(w, x, y, z)`` scalar-first; ``q`` and ``-q`` are the same rotation; the
  functions that return quaternions give the canonical one with ``w >= 0``.

Every function is accurate and has finite gradients at and near the identity (angles down to
1e-8 rad and exactly 0) and up to pi: the coefficients of the Rodrigues formulas switch to Taylor
series below a threshold, and square roots are only taken of values bounded away from zero.
Conversions between rotation matrices, rotation vectors, quaternions and Euler angles use
``roma`` (whose implementations are checked by tests/test_geometry.py).

The NumPy functions at the end (:func:`velo_from_cam`, :func:`cam_from_velo`) convert KITTI
ground truth between the cam0 and the Velodyne frame on the data side.
"""

from __future__ import annotations

import numpy as np
import roma
import torch

REPRESENTATIONS = ("euler", "axis_angle", "quaternion", "se3")

# Below this squared angle (rad^2) the Rodrigues coefficients use Taylor series. The series are
# taken to theta^8, so their truncation error at the threshold (theta = 0.1) is below 1e-17
# while the closed forms have lost at most ~eps / theta^2 ~ 1e-14 to cancellation there.
_TAYLOR_THETA2 = 1e-2


# --------------------------------------------------------------------------- basics


def hat(v: torch.Tensor) -> torch.Tensor:
    """Skew-symmetric matrix of ``v``: ``hat(v) @ w == cross(v, w)``. (..., 3) -> (..., 3, 3)."""
    x, y, z = v.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack([o, -z, y, z, o, -x, -y, x, o], dim=-1).unflatten(-1, (3, 3))


def vee(M: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`hat` (antisymmetric part of ``M``). (..., 3, 3) -> (..., 3)."""
    return 0.5 * torch.stack([M[..., 2, 1] - M[..., 1, 2],
                              M[..., 0, 2] - M[..., 2, 0],
                              M[..., 1, 0] - M[..., 0, 1]], dim=-1)


def make_transform(R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """4x4 transform from rotation (..., 3, 3) and translation (..., 3) -> (..., 4, 4)."""
    batch = torch.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    R = R.expand(*batch, 3, 3)
    t = t.expand(*batch, 3)
    top = torch.cat([R, t.unsqueeze(-1)], dim=-1)  # (..., 3, 4)
    bottom = torch.zeros(*batch, 1, 4, dtype=top.dtype, device=top.device)
    bottom[..., 0, 3] = 1.0
    return torch.cat([top, bottom], dim=-2)  # (..., 4, 4)


def se3_inverse(T: torch.Tensor) -> torch.Tensor:
    """Inverse of rigid transforms (..., 4, 4), using ``R^T`` (exact for rigid inputs)."""
    Rt = T[..., :3, :3].transpose(-1, -2)
    t = T[..., :3, 3]
    return make_transform(Rt, -(Rt @ t.unsqueeze(-1)).squeeze(-1))


def se3_compose(A: torch.Tensor, B: torch.Tensor) -> torch.Tensor:
    """``A @ B`` for transforms (..., 4, 4) (broadcasting)."""
    return A @ B


# --------------------------------------------------------------------------- Rodrigues coefficients


def _theta2(phi: torch.Tensor) -> torch.Tensor:
    return (phi * phi).sum(-1)


def _safe_theta(theta2: torch.Tensor, small: torch.Tensor) -> torch.Tensor:
    # sqrt only of values >= threshold, so the gradient is finite on the Taylor branch too.
    return torch.sqrt(torch.where(small, torch.full_like(theta2, _TAYLOR_THETA2), theta2))


def _coef_B(theta2: torch.Tensor) -> torch.Tensor:
    """(1 - cos theta) / theta^2, written as 2 sin^2(theta/2) / theta^2."""
    small = theta2 < _TAYLOR_THETA2
    th = _safe_theta(theta2, small)
    closed = 2.0 * torch.sin(0.5 * th) ** 2 / (th * th)
    t2 = theta2
    taylor = 0.5 - t2 / 24.0 + t2 ** 2 / 720.0 - t2 ** 3 / 40320.0 + t2 ** 4 / 3628800.0
    return torch.where(small, taylor, closed)


def _coef_C(theta2: torch.Tensor) -> torch.Tensor:
    """(theta - sin theta) / theta^3."""
    small = theta2 < _TAYLOR_THETA2
    th = _safe_theta(theta2, small)
    closed = (th - torch.sin(th)) / (th * th * th)
    t2 = theta2
    taylor = 1.0 / 6.0 - t2 / 120.0 + t2 ** 2 / 5040.0 - t2 ** 3 / 362880.0 + t2 ** 4 / 39916800.0
    return torch.where(small, taylor, closed)


def _coef_D(theta2: torch.Tensor) -> torch.Tensor:
    """(1 - theta sin theta / (2 (1 - cos theta))) / theta^2 = 1/theta^2 - cot(theta/2) / (2 theta).

    The coefficient of ``hat(phi)^2`` in the inverse left Jacobian; finite at pi (cot(pi/2) = 0).
    """
    small = theta2 < _TAYLOR_THETA2
    th = _safe_theta(theta2, small)
    half = 0.5 * th
    closed = 1.0 / (th * th) - torch.cos(half) / (2.0 * th * torch.sin(half))
    t2 = theta2
    taylor = 1.0 / 12.0 + t2 / 720.0 + t2 ** 2 / 30240.0 + t2 ** 3 / 1209600.0 + t2 ** 4 / 47900160.0
    return torch.where(small, taylor, closed)


# --------------------------------------------------------------------------- SO(3)


def rotvec_to_matrix(r: torch.Tensor) -> torch.Tensor:
    """Rotation vector (axis * angle, rad) (..., 3) -> rotation matrix (..., 3, 3)."""
    # Through the unit quaternion: roma's sinc uses a Taylor series near 0, so this is exact
    # (orthonormal to machine precision) and smooth at every angle, unlike a first-order
    # small-angle switch.
    return roma.unitquat_to_rotmat(roma.rotvec_to_unitquat(r))


def matrix_to_rotvec(R: torch.Tensor) -> torch.Tensor:
    """Rotation matrix (..., 3, 3) -> rotation vector (..., 3) with angle in [0, pi]."""
    return roma.rotmat_to_rotvec(R)


def so3_exp(phi: torch.Tensor) -> torch.Tensor:
    """Exponential map so(3) -> SO(3): (..., 3) rad -> (..., 3, 3)."""
    return rotvec_to_matrix(phi)


def so3_log(R: torch.Tensor) -> torch.Tensor:
    """Logarithm SO(3) -> so(3): (..., 3, 3) -> (..., 3), norm in [0, pi]."""
    return matrix_to_rotvec(R)


def so3_left_jacobian(phi: torch.Tensor) -> torch.Tensor:
    """Left Jacobian of SO(3): ``J = I + B hat(phi) + C hat(phi)^2``. (..., 3) -> (..., 3, 3)."""
    t2 = _theta2(phi)
    K = hat(phi)
    eye = torch.eye(3, dtype=phi.dtype, device=phi.device)
    return eye + _coef_B(t2)[..., None, None] * K + _coef_C(t2)[..., None, None] * (K @ K)


def so3_left_jacobian_inv(phi: torch.Tensor) -> torch.Tensor:
    """Inverse left Jacobian: ``J^-1 = I - hat(phi)/2 + D hat(phi)^2``. (..., 3) -> (..., 3, 3).

    Finite for angles up to (and at) pi; singular only at 2 pi, which :func:`so3_log` never returns.
    """
    t2 = _theta2(phi)
    K = hat(phi)
    eye = torch.eye(3, dtype=phi.dtype, device=phi.device)
    return eye - 0.5 * K + _coef_D(t2)[..., None, None] * (K @ K)


# --------------------------------------------------------------------------- SE(3)


def se3_exp(xi: torch.Tensor) -> torch.Tensor:
    """Exponential map se(3) -> SE(3): twist ``[rho, phi]`` (..., 6) -> (..., 4, 4).

    ``R = exp(hat(phi))``, ``t = J(phi) @ rho`` (left Jacobian).
    """
    rho, phi = xi[..., :3], xi[..., 3:]
    R = so3_exp(phi)
    t = (so3_left_jacobian(phi) @ rho.unsqueeze(-1)).squeeze(-1)
    return make_transform(R, t)


def se3_log(T: torch.Tensor) -> torch.Tensor:
    """Logarithm SE(3) -> se(3): (..., 4, 4) -> twist ``[rho, phi]`` (..., 6), ``|phi| <= pi``."""
    phi = so3_log(T[..., :3, :3])
    rho = (so3_left_jacobian_inv(phi) @ T[..., :3, 3].unsqueeze(-1)).squeeze(-1)
    return torch.cat([rho, phi], dim=-1)


# --------------------------------------------------------------------------- representations


def euler_to_matrix(e: torch.Tensor) -> torch.Tensor:
    """Euler ``(roll, pitch, yaw)`` rad (..., 3) -> ``Rz(yaw) @ Ry(pitch) @ Rx(roll)`` (..., 3, 3)."""
    return roma.euler_to_rotmat("xyz", e)


def matrix_to_euler(R: torch.Tensor) -> torch.Tensor:
    """Rotation (..., 3, 3) -> Euler ``(roll, pitch, yaw)`` rad (..., 3), pitch in [-pi/2, pi/2].

    Closed form for ``R = Rz Ry Rx`` with ``atan2`` only, so tiny angles keep full relative
    precision (a route through quaternions loses ~1e-8 relative on a 1e-8 rad pitch). At gimbal
    lock (pitch = +-pi/2) roll and yaw are not unique and have no gradient; odometry motions
    never come near it.
    """
    roll = torch.atan2(R[..., 2, 1], R[..., 2, 2])
    pitch = torch.atan2(-R[..., 2, 0], torch.sqrt(R[..., 2, 1] ** 2 + R[..., 2, 2] ** 2))
    yaw = torch.atan2(R[..., 1, 0], R[..., 0, 0])
    return torch.stack([roll, pitch, yaw], dim=-1)


def canonical_quaternion(q: torch.Tensor) -> torch.Tensor:
    """Flip ``q`` (w, x, y, z) (..., 4) to the sign with ``w > 0`` (ties: first non-zero > 0)."""
    sign = torch.zeros_like(q[..., 0])
    for k in range(4):  # first non-zero component decides; w almost always
        c = q[..., k]
        sign = torch.where((sign == 0) & (c != 0), torch.sign(c), sign)
    sign = torch.where(sign == 0, torch.ones_like(sign), sign)
    return q * sign.unsqueeze(-1)


def quaternion_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """Quaternion (w, x, y, z) (..., 4) -> rotation (..., 3, 3). ``q`` is normalised first."""
    q = q / torch.linalg.vector_norm(q, dim=-1, keepdim=True).clamp_min(1e-12)
    return roma.unitquat_to_rotmat(roma.quat_wxyz_to_xyzw(q))


def matrix_to_quaternion(R: torch.Tensor) -> torch.Tensor:
    """Rotation (..., 3, 3) -> unit quaternion (w, x, y, z) (..., 4) with ``w >= 0``."""
    return canonical_quaternion(roma.quat_xyzw_to_wxyz(roma.rotmat_to_unitquat(R)))


def pose_to_representation(T: torch.Tensor, rep: str) -> tuple[torch.Tensor, torch.Tensor]:
    """Split transforms (..., 4, 4) into ``(t (..., 3), r (..., 3 | 4))`` for representation ``rep``.

    ``euler``: t, (roll, pitch, yaw); ``axis_angle``: t, rotation vector; ``quaternion``: t,
    (w, x, y, z) with w >= 0; ``se3``: ``t`` is rho and ``r`` is phi of :func:`se3_log`.
    """
    if rep == "se3":
        xi = se3_log(T)
        return xi[..., :3], xi[..., 3:]
    R, t = T[..., :3, :3], T[..., :3, 3]
    if rep == "euler":
        return t, matrix_to_euler(R)
    if rep == "axis_angle":
        return t, matrix_to_rotvec(R)
    if rep == "quaternion":
        return t, matrix_to_quaternion(R)
    raise ValueError(f"unknown rotation representation {rep!r} (choose from {REPRESENTATIONS})")


def pose_from_representation(t: torch.Tensor, r: torch.Tensor, rep: str) -> torch.Tensor:
    """Inverse of :func:`pose_to_representation`: (..., 3), (..., 3 | 4) -> (..., 4, 4).

    Quaternions need not be unit (a network's raw output is normalised here).
    """
    if rep == "se3":
        return se3_exp(torch.cat([t, r], dim=-1))
    if rep == "euler":
        R = euler_to_matrix(r)
    elif rep == "axis_angle":
        R = rotvec_to_matrix(r)
    elif rep == "quaternion":
        R = quaternion_to_matrix(r)
    else:
        raise ValueError(f"unknown rotation representation {rep!r} (choose from {REPRESENTATIONS})")
    return make_transform(R, t)


def chain(rel):
    """Absolute poses from relative ones: (N, 4, 4) -> (N + 1, 4, 4), the first the identity.

    ``out[i + 1] = out[i] @ rel[i]`` (f2f poses ``inv(T_i) @ T_{i+1}`` chain back to ``T_i``
    relative to frame 0). Accepts a torch tensor (differentiable) or a NumPy array (float64
    result); extra leading batch dimensions ``(..., N, 4, 4)`` are kept.
    """
    if isinstance(rel, np.ndarray):
        rel = np.asarray(rel, dtype=np.float64)
        out = np.empty(rel.shape[:-3] + (rel.shape[-3] + 1, 4, 4))
        out[..., 0, :, :] = np.eye(4)
        for i in range(rel.shape[-3]):
            out[..., i + 1, :, :] = out[..., i, :, :] @ rel[..., i, :, :]
        return out
    eye = torch.eye(4, dtype=rel.dtype, device=rel.device).expand(*rel.shape[:-3], 4, 4)
    poses = [eye]
    for i in range(rel.shape[-3]):
        poses.append(poses[-1] @ rel[..., i, :, :])
    return torch.stack(poses, dim=-3)  # (..., N + 1, 4, 4)


# --------------------------------------------------------------------------- NumPy: KITTI frames


def velo_from_cam(T_cam: np.ndarray, Tr: np.ndarray) -> np.ndarray:
    """KITTI cam0 poses -> Velodyne frame: ``inv(Tr) @ T_cam @ Tr``; (4, 4) or (N, 4, 4), float64.

    ``Tr`` (4, 4) maps Velodyne points into cam0 (calib.txt ``Tr``). The result is the pose of
    each frame's Velodyne in the Velodyne frame of frame 0. ``Tr`` is inverted exactly
    (``np.linalg.inv``): KITTI's published ``Tr`` is orthonormal only to ~1e-7, and a transpose
    would make the round trip with :func:`cam_from_velo` lose ~1e-5 m on long sequences.
    """
    T_cam = np.asarray(T_cam, dtype=np.float64)
    Tr = np.asarray(Tr, dtype=np.float64)
    return np.linalg.inv(Tr) @ T_cam @ Tr


def cam_from_velo(T_velo: np.ndarray, Tr: np.ndarray) -> np.ndarray:
    """Velodyne-frame poses -> KITTI cam0 frame: ``Tr @ T_velo @ inv(Tr)``; (4, 4) or (N, 4, 4)."""
    T_velo = np.asarray(T_velo, dtype=np.float64)
    Tr = np.asarray(Tr, dtype=np.float64)
    return Tr @ T_velo @ np.linalg.inv(Tr)


# --------------------------------------------------------------------------- NumPy (float64)
# The data, evaluation and uncertainty code works in NumPy; these wrap the torch functions above
# so that there is one implementation of each formula.


def np_hat(v: np.ndarray) -> np.ndarray:
    """(..., 3) -> skew matrices (..., 3, 3), float64 (:func:`hat`)."""
    return hat(torch.as_tensor(np.asarray(v, dtype=np.float64))).numpy()


def np_so3_exp(phi: np.ndarray) -> np.ndarray:
    """Rotation vectors (..., 3) -> rotation matrices (..., 3, 3), float64 (:func:`so3_exp`)."""
    return so3_exp(torch.as_tensor(np.asarray(phi, dtype=np.float64))).numpy()


def np_se3_log(T: np.ndarray) -> np.ndarray:
    """Transforms (..., 4, 4) -> twists ``[rho, phi]`` (..., 6), float64 (:func:`se3_log`)."""
    return se3_log(torch.as_tensor(np.asarray(T, dtype=np.float64))).numpy()


def np_pose_from_euler(c: np.ndarray) -> np.ndarray:
    """``[x, y, z, roll, pitch, yaw]`` (..., 6) -> transforms (..., 4, 4), float64."""
    c = torch.as_tensor(np.asarray(c, dtype=np.float64))
    return pose_from_representation(c[..., :3], c[..., 3:], "euler").numpy()


def small_angle(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotations -> (..., 3): the vee of the antisymmetric part, ``0.5 (R - R^T)^vee``
    (the rotation vector to first order; exact direction, sin(theta) magnitude)."""
    R = np.asarray(R)
    return 0.5 * np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
