"""SO(3)/SE(3) geometry: round trips, conventions, gradients at identity and pi, KITTI frames."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.linalg
import torch
from scipy.spatial.transform import Rotation

from transfusionodom import geometry as g
from transfusionodom.io.formats import read_poses
from transfusionodom.io.kitti_calib import kitti_tr

DT = torch.float64


def _rotvecs(n: int = 64, seed: int = 0) -> torch.Tensor:
    """Random axes with angles covering random, tiny (1e-8..1e-3) and near-pi values."""
    gen = torch.Generator().manual_seed(seed)
    axis = torch.randn(n, 3, generator=gen, dtype=DT)
    axis = axis / axis.norm(dim=-1, keepdim=True)
    angles = torch.cat([
        torch.rand(n - 16, generator=gen, dtype=DT) * math.pi,
        torch.tensor([0.0, 1e-8, 3e-8, 1e-7, 1e-6, 1e-5, 1e-4, 1e-3, 0.0999, 0.1001, 1.0, 2.0], dtype=DT),
        torch.tensor([math.pi - 1e-3, math.pi - 1e-6, math.pi - 1e-8, math.pi - 1e-10], dtype=DT),
    ])
    return axis * angles[:, None]


def _rotvec_close(a: torch.Tensor, b: torch.Tensor, atol: float) -> bool:
    """Rotation vectors equal up to the +-pi ambiguity (compare the rotations)."""
    Ra, Rb = Rotation.from_rotvec(a.numpy()), Rotation.from_rotvec(b.numpy())
    return float((Ra.inv() * Rb).magnitude().max()) < atol


def test_hat_vee_cross():
    v = torch.randn(5, 3, dtype=DT)
    w = torch.randn(5, 3, dtype=DT)
    assert torch.allclose((g.hat(v) @ w[..., None])[..., 0], torch.linalg.cross(v, w))
    assert torch.allclose(g.vee(g.hat(v)), v)


def test_so3_exp_matches_scipy_and_is_orthonormal():
    r = _rotvecs()
    R = g.so3_exp(r)
    R_ref = torch.from_numpy(Rotation.from_rotvec(r.numpy()).as_matrix())
    assert (R - R_ref).abs().max() < 1e-12
    eye = torch.eye(3, dtype=DT)
    assert (R.transpose(-1, -2) @ R - eye).abs().max() < 1e-14
    assert (torch.linalg.det(R) - 1).abs().max() < 1e-14


def test_so3_log_round_trip_all_angles():
    r = _rotvecs()
    back = g.so3_log(g.so3_exp(r))
    # Away from pi the vector is unique: compare component-wise, relative to the tiny angles too.
    away = r.norm(dim=-1) < math.pi - 1e-3
    err = (back[away] - r[away]).norm(dim=-1)
    assert (err <= 1e-12 * torch.clamp(r[away].norm(dim=-1), min=1e-8) + 1e-20).all(), err.max()
    assert _rotvec_close(back, r, 1e-9)
    assert (back.norm(dim=-1) <= math.pi + 1e-12).all()


def test_left_jacobian_is_derivative_and_inverse():
    r = _rotvecs(32, seed=1)
    J = g.so3_left_jacobian(r)
    Jinv = g.so3_left_jacobian_inv(r)
    eye = torch.eye(3, dtype=DT).expand_as(J)
    assert (J @ Jinv - eye).abs().max() < 1e-9
    # J(phi) = sum_k hat(phi)^k / (k+1)!  compared with the integral int_0^1 exp(s hat(phi)) ds.
    phi = torch.tensor([0.3, -0.7, 1.1], dtype=DT)
    s = np.linspace(0.0, 1.0, 2001)
    Rs = Rotation.from_rotvec(np.outer(s, phi.numpy())).as_matrix()
    J_num = np.trapezoid(Rs, s, axis=0) if hasattr(np, "trapezoid") else np.trapz(Rs, s, axis=0)
    assert np.abs(g.so3_left_jacobian(phi).numpy() - J_num).max() < 1e-6


def test_se3_exp_log_against_expm():
    gen = torch.Generator().manual_seed(2)
    r = _rotvecs(40, seed=3)
    rho = torch.randn(40, 3, generator=gen, dtype=DT) * 5.0
    xi = torch.cat([rho, r], dim=-1)
    T = g.se3_exp(xi)
    for k in range(len(xi)):
        M = np.zeros((4, 4))
        M[:3, :3] = g.hat(xi[k, 3:]).numpy()
        M[:3, 3] = xi[k, :3].numpy()
        assert np.abs(scipy.linalg.expm(M) - T[k].numpy()).max() < 1e-9, k
    back = g.se3_log(T)
    away = r.norm(dim=-1) < math.pi - 1e-3
    assert (back[away] - xi[away]).abs().max() < 1e-9
    # Near pi the twist may flip sign of phi; the transform must still match.
    assert (g.se3_exp(back) - T).abs().max() < 1e-7


def test_se3_tiny_twist_accuracy():
    xi = torch.tensor([[1e-8, -2e-8, 3e-8, 1e-8, 2e-8, -1e-8], [0, 0, 0, 0, 0, 0]], dtype=DT)
    T = g.se3_exp(xi)
    assert torch.allclose(T[0, :3, 3], xi[0, :3], atol=1e-20, rtol=1e-7)
    assert torch.equal(T[1], torch.eye(4, dtype=DT))
    assert (g.se3_log(T) - xi).abs().max() < 1e-20


def test_inverse_and_compose():
    xi = torch.randn(8, 6, dtype=DT)
    T = g.se3_exp(xi)
    eye = torch.eye(4, dtype=DT)
    assert (g.se3_compose(T, g.se3_inverse(T)) - eye).abs().max() < 1e-12
    assert torch.allclose(g.se3_inverse(T), torch.linalg.inv(T))
    R, t = T[..., :3, :3], T[..., :3, 3]
    assert torch.equal(g.make_transform(R, t), T)


def test_euler_convention_matches_scipy_xyz():
    gen = np.random.default_rng(4)
    e = np.concatenate([gen.uniform(-math.pi, math.pi, (50, 3)) * [1, 0.49, 1],
                        [[1e-8, -1e-8, 2e-8], [0, 0, 0], [0.1, 0.2, 0.3]]])
    R = g.euler_to_matrix(torch.from_numpy(e))
    R_ref = Rotation.from_euler("xyz", e).as_matrix()
    assert np.abs(R.numpy() - R_ref).max() < 1e-12
    # explicit: R = Rz(yaw) Ry(pitch) Rx(roll)
    roll, pitch, yaw = 0.1, 0.2, 0.3
    Rx = Rotation.from_rotvec([roll, 0, 0]).as_matrix()
    Ry = Rotation.from_rotvec([0, pitch, 0]).as_matrix()
    Rz = Rotation.from_rotvec([0, 0, yaw]).as_matrix()
    assert np.abs(R[-1].numpy() - Rz @ Ry @ Rx).max() < 1e-14
    back = g.matrix_to_euler(R).numpy()
    assert np.abs(back - e).max() < 1e-9
    assert np.abs(back[-3] - e[-3]).max() < 1e-20  # tiny angles stay exact


def test_quaternion_round_trip_and_sign():
    r = _rotvecs()
    R = g.so3_exp(r)
    q = g.matrix_to_quaternion(R)
    assert (q[..., 0] >= 0).all()
    assert (q.norm(dim=-1) - 1).abs().max() < 1e-14
    q_ref = Rotation.from_matrix(R.numpy()).as_quat(scalar_first=True) if "scalar_first" in \
        Rotation.as_quat.__code__.co_varnames else Rotation.from_matrix(R.numpy()).as_quat()[:, [3, 0, 1, 2]]
    q_ref = q_ref * np.where(q_ref[:, :1] < 0, -1, 1)
    assert np.abs(q.numpy() - q_ref).max() < 1e-9
    assert (g.quaternion_to_matrix(q) - R).abs().max() < 1e-13
    assert (g.quaternion_to_matrix(-q) - R).abs().max() < 1e-13   # q and -q: same rotation
    assert (g.quaternion_to_matrix(3.0 * q) - R).abs().max() < 1e-13  # normalised first
    c = g.canonical_quaternion(torch.tensor([[-0.5, 0.5, -0.5, 0.5], [0.0, -1.0, 0.0, 0.0]], dtype=DT))
    assert torch.equal(c, torch.tensor([[0.5, -0.5, 0.5, -0.5], [0.0, 1.0, 0.0, 0.0]], dtype=DT))


@pytest.mark.parametrize("rep", g.REPRESENTATIONS)
def test_representation_round_trip(rep):
    gen = torch.Generator().manual_seed(5)
    r = _rotvecs(48, seed=6)
    if rep == "euler":  # stay away from gimbal lock, where roll/yaw are not unique
        r = r[Rotation.from_rotvec(r.numpy()).as_euler("xyz")[:, 1].__abs__() < 1.4]
    t = torch.randn(len(r), 3, generator=gen, dtype=DT)
    T = g.make_transform(g.so3_exp(r), t)
    tt, rr = g.pose_to_representation(T, rep)
    assert rr.shape[-1] == (4 if rep == "quaternion" else 3)
    back = g.pose_from_representation(tt, rr, rep)
    assert (back - T).abs().max() < 1e-9
    if rep != "se3":
        assert torch.equal(tt, t)


@pytest.mark.parametrize("rep", g.REPRESENTATIONS)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("angle", [0.0, 1e-8, 1e-4, 0.1, 1.0, math.pi - 1e-4])
def test_gradients_finite(rep, dtype, angle):
    axis = torch.tensor([0.6, -0.48, 0.64], dtype=torch.float64)
    T0 = g.make_transform(g.so3_exp(axis * angle), torch.tensor([0.5, -0.1, 0.02], dtype=torch.float64))
    T0 = T0.to(dtype).requires_grad_(True)
    t, r = g.pose_to_representation(T0, rep)
    w = torch.arange(1, r.shape[-1] + 1, dtype=dtype)
    (grad_T,) = torch.autograd.grad((t.sum() + (r * w).sum()), T0)
    assert torch.isfinite(grad_T).all()
    t2 = t.detach().requires_grad_(True)
    r2 = r.detach().requires_grad_(True)
    out = g.pose_from_representation(t2, r2, rep)
    gt, gr = torch.autograd.grad((out * torch.arange(16, dtype=dtype).view(4, 4)).sum(), (t2, r2))
    assert torch.isfinite(gt).all() and torch.isfinite(gr).all()
    assert (out.detach() - T0.detach()).abs().max() < (1e-5 if dtype == torch.float32 else 1e-10)


def test_exp_log_gradients_at_exact_identity():
    phi = torch.zeros(3, dtype=DT, requires_grad=True)
    (gexp,) = torch.autograd.grad(g.so3_exp(phi)[1, 0], phi)
    assert torch.allclose(gexp, torch.tensor([0.0, 0.0, 1.0], dtype=DT))  # d R10 / d phi_z = 1
    xi = torch.zeros(6, dtype=DT, requires_grad=True)
    (gxi,) = torch.autograd.grad(g.se3_exp(xi).sum(), xi)
    assert torch.isfinite(gxi).all()
    T = torch.eye(4, dtype=DT, requires_grad=True)
    (glog,) = torch.autograd.grad(g.se3_log(T).sum(), T)
    assert torch.isfinite(glog).all()
    # d log / d R at identity: phi_z ~ (R10 - R01)/2
    R = torch.eye(3, dtype=DT, requires_grad=True)
    (gR,) = torch.autograd.grad(g.so3_log(R)[2], R)
    assert abs(gR[1, 0].item() - 0.5) < 1e-12 and abs(gR[0, 1].item() + 0.5) < 1e-12


def test_gradient_matches_finite_difference_small_angle():
    phi = torch.tensor([1e-6, -2e-6, 0.5e-6], dtype=DT, requires_grad=True)
    rho = torch.tensor([0.3, 0.1, -0.2], dtype=DT)
    f = lambda p: g.se3_exp(torch.cat([rho, p]))[:3, 3].sum()  # noqa: E731
    (ga,) = torch.autograd.grad(f(phi), phi)
    h = 1e-7
    gn = torch.stack([(f(phi.detach() + h * e) - f(phi.detach() - h * e)) / (2 * h)
                      for e in torch.eye(3, dtype=DT)])
    assert (ga - gn).abs().max() < 1e-7


def test_chain_torch_and_numpy():
    rel = g.se3_exp(torch.randn(6, 6, dtype=DT) * 0.1)
    absolute = g.chain(rel)
    assert absolute.shape == (7, 4, 4)
    assert torch.equal(absolute[0], torch.eye(4, dtype=DT))
    for i in range(6):
        assert (g.se3_inverse(absolute[i]) @ absolute[i + 1] - rel[i]).abs().max() < 1e-12
    np_abs = g.chain(rel.numpy())
    assert isinstance(np_abs, np.ndarray) and np.abs(np_abs - absolute.numpy()).max() < 1e-12
    batched = g.chain(torch.stack([rel, rel]))
    assert batched.shape == (2, 7, 4, 4)


def test_bad_representation_name():
    with pytest.raises(ValueError, match="representation"):
        g.pose_to_representation(torch.eye(4), "matrix")


def test_frame_conversion_round_trip_all_real_sequences(kitti_dir):
    files = sorted((kitti_dir / "poses").glob("*.txt"))
    assert len(files) == 11
    for f in files:
        T_cam, _ = read_poses(f)
        Tr = kitti_tr(f.stem)
        T_velo = g.velo_from_cam(T_cam, Tr)
        assert T_velo.shape == T_cam.shape
        assert np.abs(g.cam_from_velo(T_velo, Tr) - T_cam).max() < 1e-9, f.stem
        # single-pose form too, and relative motions are conjugated the same way
        assert np.abs(g.velo_from_cam(T_cam[5], Tr) - T_velo[5]).max() < 1e-12
        # frame 0 stays the identity (the Velodyne of frame 0 is the origin)
        assert np.abs(T_velo[0] - np.eye(4)).max() < 1e-5
        # distances travelled do not depend on the frame the pose is expressed in (rigid Tr)
        d_cam = np.linalg.norm(np.diff(T_cam[:, :3, 3], axis=0), axis=1).sum()
        d_velo = np.linalg.norm(np.diff(T_velo[:, :3, 3], axis=0), axis=1).sum()
        assert abs(d_cam - d_velo) < 0.01 * d_cam + 5.0


def test_seq00_drives_forward_along_velodyne_x(kitti_dir):
    T_cam, _ = read_poses(kitti_dir / "poses" / "00.txt")
    T_velo = g.velo_from_cam(T_cam, kitti_tr("00"))
    t = T_velo[50, :3, 3]  # ~5 s straight ahead at the start of seq 00
    assert t[0] > 20.0, t                   # forward = +x (Velodyne)
    assert abs(t[1]) < 0.1 * t[0] and abs(t[2]) < 0.1 * t[0], t
    # in cam0 the same drive is along +z
    assert T_cam[50, 2, 3] > 20.0
    # the f2f motion of each early frame is forward (+x) in the Velodyne frame of that frame
    rel = np.linalg.inv(T_velo[:50]) @ T_velo[1:51]
    assert (rel[:, 0, 3] > 0.3).all()
