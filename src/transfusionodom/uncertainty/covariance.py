"""Per-pair covariances and their first-order propagation along the chained trajectory.

Conventions (docs/interpretability.md, "Covariances"):

- **Per pair** (``NN_cov.txt``): the network predicts, for the relative pose ``T_i`` of pair i
  (frame i -> i+1, LiDAR frame of frame i), one variance per component of
  ``c = [x, y, z, roll, pitch, yaw]`` (translation in m, Euler angles ``Rz(yaw) Ry(pitch) Rx(roll)``
  in rad), so ``Sigma_c`` is diagonal, units m^2 and rad^2, order x, y, z, roll, pitch, yaw.
- **Perturbation**: right (body-frame) perturbation on SE(3), ``T = T_bar @ exp(xi^)`` with the
  twist ordered ``xi = [rho, phi]`` (rho: translation part, m; phi: rotation vector, rad). A
  per-pair ``Sigma_c`` is mapped to the twist by the exact Jacobian ``J_i = d xi / d c`` at the
  predicted pose (:func:`component_jacobian`; ~identity for small motions):
  ``Sigma_xi,i = J_i Sigma_c,i J_i^T``.
- **Chain**: ``T_{k+1} = T_k @ T_k,rel``. With independent pair errors, to first order
  ``P_{k+1} = Ad(T_rel^-1) P_k Ad(T_rel^-1)^T + Sigma_xi,rel``, ``P_0 = 0``
  (:func:`propagate`), where ``Ad(T) = [[R, hat(t) R], [0, R]]`` for ``[rho, phi]``
  (:func:`adjoint`). ``P_k`` is the covariance of pose k in its own (body) frame.
- **A constant error per sequence** (``bias_cov``): where each pair's component error is
  ``n_i + beta`` with ``beta ~ N(0, Sigma_beta)`` the same for every pair of a sequence, the pairs
  are not independent and a drift from ``beta`` grows linearly with the number of pairs, not as its
  square root. ``beta`` is carried as a constant state: with ``S_k = Cov(xi_k, beta)``, ``S_0 = 0``,
  ``P_{k+1} = A P_k A^T + J Sigma_c J^T + A S_k J^T + J S_k^T A^T + J Sigma_beta J^T`` and
  ``S_{k+1} = A S_k + J Sigma_beta`` (``A = Ad(T_rel^-1)``, ``J`` the pair's Jacobian).
- **Position in the frame of the first scan**: ``p = t_bar + R_bar rho`` to first order, so
  ``Sigma_p,k = R_k P_k[:3, :3] R_k^T`` (:func:`position_covariance`).

Files (one line per pair / frame, ``#`` header lines; readers below):

- ``NN_cov.txt``: per pair, the 6 diagonal variances ``var_x var_y var_z var_roll var_pitch
  var_yaw`` (m^2, rad^2). :func:`read_pair_cov` also accepts 36 numbers a line (a full 6x6 in
  row-major order) and returns (M, 6, 6).
- ``NN_traj_cov.txt``: per frame k (N lines, frame 0 all zeros), the 36 numbers of ``P_k``
  row-major, ``[rho, phi]`` order, right perturbation in the body frame of frame k.
- ``NN_traj_sigma.txt``: per frame, ``sigma_px sigma_py sigma_pz sigma_p`` (m): the standard
  deviations of the position in the LiDAR frame of the first scan and ``sqrt(trace Sigma_p)``,
  the predicted RMS position drift.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from transfusionodom.errors import UserError, first_line
from transfusionodom.geometry import np_hat
from transfusionodom.uncertainty.poses import pose_components

PAIR_COV_HEADER = ("# per-pair covariance (diagonal) of the relative pose of pair i (frame i -> i+1), LiDAR frame of frame i\n"
                   "# var_x[m^2] var_y[m^2] var_z[m^2] var_roll[rad^2] var_pitch[rad^2] var_yaw[rad^2]\n")
TRAJ_COV_HEADER = ("# covariance P_k of pose k (one line per frame, 36 numbers row-major), first-order propagation\n"
                   "# right perturbation T = T_bar exp(xi), xi = [rho_x rho_y rho_z phi_x phi_y phi_z] (m, rad), body frame of frame k\n")
TRAJ_SIGMA_HEADER = ("# predicted position standard deviation of frame k in the LiDAR frame of the first scan\n"
                     "# sigma_px[m] sigma_py[m] sigma_pz[m] sigma_p[m]=sqrt(trace)\n")


def adjoint(T: np.ndarray) -> np.ndarray:
    """SE(3) adjoint for twists ``[rho, phi]``: (..., 4, 4) -> (..., 6, 6) ``[[R, hat(t) R], [0, R]]``."""
    T = np.asarray(T, dtype=np.float64)
    R, t = T[..., :3, :3], T[..., :3, 3]
    A = np.zeros(T.shape[:-2] + (6, 6))
    A[..., :3, :3] = R
    A[..., :3, 3:] = np_hat(t) @ R
    A[..., 3:, 3:] = R
    return A


def component_jacobian(rel: np.ndarray) -> np.ndarray:
    """``J = d xi / d c`` (N, 6, 6) at each relative pose (N, 4, 4): how a change of the components
    ``c = [x, y, z, roll, pitch, yaw]`` moves the right-perturbation twist ``xi = log(T_bar^-1 T(c))``.

    Exact, in closed form: at ``c`` the log has unit derivative, so ``d rho = R^T dt`` and ``d phi`` is
    the body-frame angular rate of ``R = Rz(yaw) Ry(pitch) Rx(roll)``:
    ``[1, 0, -sin p; 0, cos r, sin r cos p; 0, -sin r, cos r cos p] [dr, dp, dy]``."""
    rel = np.asarray(rel, dtype=np.float64)
    c = pose_components(rel)                       # (N, 6)
    sr, cr, sp, cp = np.sin(c[..., 3]), np.cos(c[..., 3]), np.sin(c[..., 4]), np.cos(c[..., 4])
    J = np.zeros(rel.shape[:-2] + (6, 6))
    J[..., :3, :3] = np.swapaxes(rel[..., :3, :3], -1, -2)
    J[..., 3, 3], J[..., 3, 5] = 1.0, -sp
    J[..., 4, 4], J[..., 4, 5] = cr, sr * cp
    J[..., 5, 4], J[..., 5, 5] = -sr, cr * cp
    return J


def diag_cov(var: np.ndarray) -> np.ndarray:
    """Variances (..., 6) -> diagonal covariances (..., 6, 6)."""
    var = np.asarray(var, dtype=np.float64)
    return var[..., :, None] * np.eye(var.shape[-1])


def propagate(rel: np.ndarray, cov_c: np.ndarray, P0: np.ndarray | None = None,
              bias_cov: np.ndarray | None = None, S0: np.ndarray | None = None, return_cross: bool = False):
    """First-order covariance of the chained poses.

    Args:
        rel: predicted relative poses (N, 4, 4) of pairs 0..N-1.
        cov_c: their covariances in components ``[x, y, z, roll, pitch, yaw]``: (N, 6) variances
            or (N, 6, 6) matrices (m^2, rad^2).
        P0: (6, 6) covariance of the first pose (default 0).
        bias_cov: (6,) variances or (6, 6) covariance of an error shared by every pair of the
            sequence, in components (module docstring); None: independent pairs.
        S0: (6, 6) ``Cov(xi_0, beta)`` to start from (a stream's previous step; default 0).
        return_cross: also return ``S_N`` (for the next step of a stream).

    Returns:
        (N+1, 6, 6): ``P_k`` of poses 0..N (``P_0`` first), right perturbation ``[rho, phi]`` in the
        body frame of pose k (module docstring); with ``return_cross`` also ``S_N`` (6, 6).
    """
    rel = np.asarray(rel, dtype=np.float64)
    cov_c = np.asarray(cov_c, dtype=np.float64)
    if cov_c.ndim == 2:
        cov_c = diag_cov(cov_c)
    if cov_c.shape != (len(rel), 6, 6):
        raise ValueError(f"cov_c {cov_c.shape} does not match {len(rel)} relative poses")
    J = component_jacobian(rel) if len(rel) else np.zeros((0, 6, 6))
    Q = J @ cov_c @ np.swapaxes(J, -1, -2)
    A = adjoint(np.linalg.inv(rel)) if len(rel) else np.zeros((0, 6, 6))
    P = np.zeros((len(rel) + 1, 6, 6))
    if P0 is not None:
        P[0] = P0
    S = np.zeros((6, 6)) if S0 is None else np.array(S0, dtype=np.float64)
    B = np.zeros((6, 6)) if bias_cov is None else np.asarray(bias_cov, dtype=np.float64)
    B = diag_cov(B) if B.ndim == 1 else B
    if B.shape != (6, 6):
        raise ValueError(f"bias_cov {B.shape} must be 6 variances or a 6 x 6 covariance")
    for k in range(len(rel)):
        AS_J = A[k] @ S @ J[k].T
        P[k + 1] = A[k] @ P[k] @ A[k].T + Q[k] + AS_J + AS_J.T + J[k] @ B @ J[k].T
        S = A[k] @ S + J[k] @ B
    return (P, S) if return_cross else P


def position_covariance(poses: np.ndarray, P: np.ndarray) -> np.ndarray:
    """Position covariance (N, 3, 3) in the frame of the first pose: ``R_k P_k[:3, :3] R_k^T``."""
    R = np.asarray(poses, dtype=np.float64)[..., :3, :3]
    return R @ P[..., :3, :3] @ np.swapaxes(R, -1, -2)


def position_sigmas(poses: np.ndarray, P: np.ndarray) -> np.ndarray:
    """(N, 4): ``sigma_px, sigma_py, sigma_pz`` and ``sqrt(trace)`` (m) of each pose's position."""
    S = position_covariance(poses, P)
    d = np.clip(np.diagonal(S, axis1=-2, axis2=-1), 0.0, None)
    return np.concatenate([np.sqrt(d), np.sqrt(d.sum(-1, keepdims=True))], axis=-1)


# --------------------------------------------------------------------------- files


def _rows(a: np.ndarray) -> str:
    return "".join(" ".join(f"{v:.6e}" for v in row) + "\n" for row in a)


def pair_cov_text(var: np.ndarray) -> str:
    """Variances (M, 6) -> the ``NN_cov.txt`` text."""
    return PAIR_COV_HEADER + _rows(np.asarray(var, dtype=np.float64).reshape(-1, 6))


def traj_cov_text(P: np.ndarray) -> str:
    """Trajectory covariances (N, 6, 6) -> the ``NN_traj_cov.txt`` text."""
    return TRAJ_COV_HEADER + _rows(np.asarray(P, dtype=np.float64).reshape(-1, 36))


def traj_sigma_text(sig: np.ndarray) -> str:
    """Position sigmas (N, 4) -> the ``NN_traj_sigma.txt`` text."""
    return TRAJ_SIGMA_HEADER + _rows(np.asarray(sig, dtype=np.float64).reshape(-1, 4))


def _read_table(path: str | Path, widths: tuple[int, ...], what: str) -> np.ndarray:
    path = Path(path)
    if not path.is_file():
        raise UserError(f"{what} file not found (tfodom predict writes it)", path)
    try:
        a = np.loadtxt(path, dtype=np.float64, ndmin=2, comments="#")
    except ValueError as exc:
        raise UserError(f"not a table of numbers ({first_line(exc)})", path) from None
    if a.size == 0:
        a = a.reshape(0, widths[0])
    if a.shape[1] not in widths:
        raise UserError(f"expected {' or '.join(map(str, widths))} numbers per line, got {a.shape[1]}", path)
    if not np.all(np.isfinite(a)):
        raise UserError("values must be finite", path)
    return a


def read_pair_cov(path: str | Path) -> np.ndarray:
    """Read ``NN_cov.txt`` (6 variances or 36 numbers a line): (M, 6, 6)."""
    a = _read_table(path, (6, 36), "per-pair covariance")
    return diag_cov(a) if a.shape[1] == 6 else a.reshape(-1, 6, 6)


def read_traj_cov(path: str | Path) -> np.ndarray:
    """Read ``NN_traj_cov.txt``: (N, 6, 6)."""
    return _read_table(path, (36,), "trajectory covariance").reshape(-1, 6, 6)


def read_traj_sigma(path: str | Path) -> np.ndarray:
    """Read ``NN_traj_sigma.txt``: (N, 4) ``sigma_px sigma_py sigma_pz sigma_p`` (m)."""
    return _read_table(path, (4,), "trajectory sigma")
