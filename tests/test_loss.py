"""The multi-task loss (paper eq. 15-21): zero at the truth, finite gradients, f2g composition."""

from __future__ import annotations

import itertools
import math

import pytest
import torch

from transfusionodom import geometry
from transfusionodom.config import LossConfig
from transfusionodom.training.loss import (AXES, NonFiniteLossError, OdometryLoss, bound_log_var, check_finite,
                                  compose_window)

REPS = geometry.REPRESENTATIONS
SETTINGS = [(a, b, d) for a, b in itertools.product(REPS, REPS) for d in ("l1", "l2")]


def random_rel(B, W, scale=1.0, seed=0):
    """Random small relative motions (B, W, 4, 4), like consecutive LiDAR frames."""
    g = torch.Generator().manual_seed(seed)
    rho = torch.randn(B, W, 3, generator=g, dtype=torch.float64) * torch.tensor([1.0, 0.1, 0.05]) * scale
    phi = torch.randn(B, W, 3, generator=g, dtype=torch.float64) * 0.05 * scale
    return geometry.se3_exp(torch.cat([rho, phi], -1))


def perfect_output(f2f, rep, log_var=0.0):
    t, r = geometry.pose_to_representation(f2f, rep)
    B, W = f2f.shape[:2]
    return {"translation": t.reshape(B * W, 3).float(), "rotation": r.reshape(B * W, -1).float(),
            "log_var": torch.full((B * W, 6), float(log_var))}


def targets(f2f):
    return f2f, compose_window(f2f)


@pytest.mark.parametrize("f2f_rep,f2g_rep,dist", SETTINGS)
def test_loss_is_zero_for_perfect_prediction(f2f_rep, f2g_rep, dist):
    f2f = random_rel(3, 5)
    a, b = targets(f2f)
    loss = OdometryLoss(LossConfig(f2f_rotation=f2f_rep, f2g_rotation=f2g_rep, distance=dist))
    terms = loss(perfect_output(f2f, f2f_rep), a, b)
    for k in ("f2f_t", "f2f_r", "f2g_t", "f2g_r"):
        assert float(terms[k]) < 1e-5, (k, float(terms[k]))
    # s = 0: only the (zero) s terms remain
    assert abs(float(terms["loss"])) < 1e-4
    # s = -1: loss is exactly the s terms, 0.5 * s * 6
    terms = loss(perfect_output(f2f, f2f_rep, log_var=-1.0), a, b)
    s = float(bound_log_var(torch.tensor(-1.0), -12.0, 8.0))
    assert float(terms["loss"]) == pytest.approx(3 * s, abs=2e-3)


@pytest.mark.parametrize("f2f_rep,f2g_rep,dist", SETTINGS)
def test_loss_gradient_finite_including_identity(f2f_rep, f2g_rep, dist):
    loss = OdometryLoss(LossConfig(f2f_rotation=f2f_rep, f2g_rotation=f2g_rep, distance=dist))
    f2f = random_rel(2, 4)
    f2f[0] = torch.eye(4, dtype=f2f.dtype)  # identity motions in the first window
    a, b = targets(f2f)
    for out in (perfect_output(f2f, f2f_rep),                        # exactly at the truth
                perfect_output(torch.eye(4).expand(2, 4, 4, 4).clone(), f2f_rep),  # predict identity
                perfect_output(random_rel(2, 4, seed=5), f2f_rep)):  # somewhere else
        leaves = {k: v.clone().requires_grad_(True) for k, v in out.items()}
        terms = loss(leaves, a, b)
        terms["loss"].backward()
        for k, v in leaves.items():
            assert v.grad is not None and torch.isfinite(v.grad).all(), (k, f2f_rep, f2g_rep, dist)


def test_loss_grows_with_error_and_learns_direction():
    f2f = random_rel(2, 4)
    a, b = targets(f2f)
    loss = OdometryLoss(LossConfig())
    out = perfect_output(f2f, "euler")
    out["translation"] = out["translation"] + 0.1
    t = out["translation"].clone().requires_grad_(True)
    terms = loss({**out, "translation": t}, a, b)
    terms["loss"].backward()
    assert float(terms["f2f_t"]) == pytest.approx(3 * 0.01, rel=1e-3)  # L2: 3 axes x 0.1^2
    assert float(terms["f2g_t"]) > float(terms["f2f_t"])  # offsets accumulate along the window
    assert (t.grad > 0).all()  # gradient points back towards the truth


def test_f2g_composition_matches_geometry_chain_and_gt_definition():
    # absolute poses -> f2f = inv(T_i) T_{i+1}; f2g = inv(T_s) T_{i+1} (ARCHITECTURE.md)
    rel = random_rel(1, 7, seed=3)[0]
    T = geometry.chain(rel)  # (8, 4, 4)
    s = 2
    f2f = geometry.se3_inverse(T[s:-1]) @ T[s + 1:]
    f2g = geometry.se3_inverse(T[s]) @ T[s + 1:]
    assert torch.allclose(compose_window(f2f), f2g, atol=1e-10)
    assert torch.allclose(compose_window(rel), geometry.chain(rel)[1:], atol=1e-12)


def test_uncertainty_weighting_optimum_is_the_error():
    # for L2, d/ds [0.5 exp(-s) e + 0.5 s] = 0 at s = log e: sigma^2 learns the error
    f2f = random_rel(1, 3)
    a, b = targets(f2f)
    loss = OdometryLoss(LossConfig(f2g_weight=0.0))
    out = perfect_output(f2f, "euler")
    out["translation"] = out["translation"] + torch.tensor([0.2, 0.0, 0.0])
    s = torch.zeros(3, 6, requires_grad=True)
    opt = torch.optim.Adam([s], lr=0.05)
    for _ in range(600):
        opt.zero_grad()
        loss({**out, "log_var": s}, a, b)["loss"].backward()
        opt.step()
    sb = bound_log_var(s.detach(), -12.0, 8.0)
    assert float(sb[:, 0].mean()) == pytest.approx(math.log(0.04), abs=0.05)


@pytest.mark.parametrize("weighting", ["fixed", "learned_scalar"])
def test_ablation_weightings(weighting):
    f2f = random_rel(2, 3)
    a, b = targets(f2f)
    loss = OdometryLoss(LossConfig(weighting=weighting, beta=10.0))
    out = perfect_output(f2f, "euler")
    out["rotation"] = out["rotation"] + 0.01
    terms = loss(out, a, b)
    D_r = float(terms["f2f_r"] + terms["f2g_r"])
    D_t = float(terms["f2f_t"] + terms["f2g_t"])  # rotation errors move the composed f2g translations
    assert D_t > 0
    if weighting == "fixed":
        assert float(terms["loss"]) == pytest.approx(D_t + 10.0 * D_r, rel=1e-4)
    else:
        assert len(list(loss.parameters())) == 2
        expected = D_t + D_r * math.exp(3.0) - 3.0
        assert float(terms["loss"].detach()) == pytest.approx(expected, rel=1e-4)
        terms["loss"].backward()
        assert loss.s_q.grad is not None


def test_invalid_pairs_do_not_count_and_terms_logged():
    f2f = random_rel(2, 3)
    a, b = targets(f2f)
    loss = OdometryLoss(LossConfig())
    out = perfect_output(f2f, "euler")
    out["translation"] = out["translation"].clone()
    out["translation"][0] += 5.0  # pair 0 of window 0 badly wrong ...
    valid = torch.ones(2, 3, dtype=torch.bool)
    valid[0, 0] = False  # ... but marked invalid
    terms = loss(out, a, b, valid)
    assert float(terms["f2f_t"]) < 1e-6
    assert set(f"sigma_{k}" for k in AXES) <= set(terms)


def test_log_var_bound_is_soft_and_bounded():
    s = torch.linspace(-100, 100, 101, requires_grad=True)
    b = bound_log_var(s, -12.0, 8.0)
    assert float(b.min()) >= -12.0 and float(b.max()) <= 8.0
    assert float(bound_log_var(torch.tensor(-0.01), -12.0, 8.0)) == pytest.approx(-0.01, abs=1e-6)
    assert float(bound_log_var(torch.tensor(0.0), -12.0, 8.0)) == 0.0
    assert (b.diff() >= 0).all()
    b.sum().backward()
    assert torch.isfinite(s.grad).all()


def test_non_finite_loss_raises_with_step_and_batch():
    with pytest.raises(NonFiniteLossError, match="global step 17, batch 3"):
        check_finite({"loss": torch.tensor(float("nan")), "f2f_t": torch.tensor(1.0)}, step=17, batch_idx=3)
    check_finite({"loss": torch.tensor(1.0)}, step=0, batch_idx=0)


@pytest.mark.parametrize("rep", ["euler", "axis_angle", "quaternion", "se3"])
def test_prior_is_the_mean_motion_and_the_optimal_log_variance(rep):
    from transfusionodom.training.loss import unbound_log_var

    torch.manual_seed(0)
    cfg = LossConfig(f2f_rotation=rep)
    loss = OdometryLoss(cfg)
    f2f = random_rel(6, 4, scale=0.3)
    f2f[..., 0, 3] += 1.0                                          # driving forward ~1 m a pair
    prior = loss.prior(f2f)
    t_gt, r_gt = geometry.pose_to_representation(f2f.double(), rep)
    assert torch.allclose(prior["translation"].double(), t_gt.reshape(-1, 3).mean(0), atol=1e-6)
    s = bound_log_var(prior["log_var"], cfg.log_var_min, cfg.log_var_max)
    assert torch.allclose(unbound_log_var(s, cfg.log_var_min, cfg.log_var_max), prior["log_var"], atol=1e-4)
    # the loss of the constant-prior prediction is minimal in s there: nudging s either way costs
    n = f2f.shape[0] * f2f.shape[1]
    rot = prior["rotation"].expand(n, -1)
    def total(ds):
        out = {"translation": prior["translation"].expand(n, 3), "rotation": rot,
               "log_var": unbound_log_var((s + ds).expand(n, 6), cfg.log_var_min, cfg.log_var_max)}
        return float(loss(out, *targets(f2f))["loss"])
    assert total(0.0) < total(0.3) and total(0.0) < total(-0.3)
    # rotations are small: their optimal log-variances sit far below the translations'
    assert s[3:].max() < s[:3].min()


def test_prior_start_lowers_the_initial_loss_of_a_model():
    from transfusionodom.model.heads import PoseHead

    torch.manual_seed(0)
    cfg = LossConfig()
    loss = OdometryLoss(cfg)
    f2f = random_rel(4, 8, scale=0.05)
    f2f[..., 0, 3] += 1.0
    head = PoseHead(16, 16)
    maps = [torch.randn(32, 16, 2, 2)]
    before = float(loss(head(maps), *targets(f2f))["loss"])
    p = loss.prior(f2f)
    head.set_prior(p["translation"], p["rotation"], p["log_var"])
    after = float(loss(head(maps), *targets(f2f))["loss"])
    assert after < before - 1.0


def test_relative_poses_in_float64_chain_into_rigid_trajectories():
    # a model predicting (nearly) the same motion every pair: float32 rotations drift off
    # SO(3) coherently (the demo's LiDAR-only model wrote a non-rigid pose at pair 288)
    loss = OdometryLoss(LossConfig())
    n = 2000
    out = {"translation": torch.tensor([[0.62, 0.01, 0.0]]).expand(n, 3),
           "rotation": torch.tensor([[1e-4, -2e-4, 1.2e-3]]).expand(n, 3)}
    def drift(dtype):
        R = geometry.chain(loss.relative_poses(out, dtype).double())[..., :3, :3]
        return float((R.transpose(-1, -2) @ R - torch.eye(3, dtype=R.dtype)).abs().max())
    assert drift(torch.float64) < 1e-10
    assert drift(torch.float32) > 1e-6      # what the float64 path avoids


def test_head_predicts_standardised_motion_and_loads_older_checkpoints():
    from transfusionodom.model.heads import PoseHead

    torch.manual_seed(0)
    f2f = random_rel(6, 4, scale=0.05)
    f2f[..., 0, 3] += 1.0
    p = OdometryLoss(LossConfig()).prior(f2f)
    t_gt, r_gt = geometry.pose_to_representation(f2f.double(), "euler")
    # the scales are the per-axis spread of the targets (floored for axes that barely move)
    assert torch.allclose(p["translation_scale"].double(), t_gt.reshape(-1, 3).std(0).clamp_min(1e-2), rtol=1e-5)
    assert torch.allclose(p["rotation_scale"].double(), r_gt.reshape(-1, 3).std(0).clamp_min(1e-3), rtol=1e-5)
    head = PoseHead(16, 16)
    head.set_prior(p["translation"], p["rotation"], p["log_var"], p["translation_scale"], p["rotation_scale"])
    maps = [torch.randn(5, 16, 2, 2)]
    h = maps[0].mean(dim=(2, 3))
    out = head(maps)
    assert torch.allclose(out["translation"], p["translation"] + p["translation_scale"] * head.translation(h), atol=1e-6)
    assert torch.allclose(out["rotation"], p["rotation"] + p["rotation_scale"] * head.rotation(h), atol=1e-7)
    # the standardisation travels with the weights ...
    fresh = PoseHead(16, 16)
    fresh.load_state_dict(head.state_dict())
    assert torch.equal(fresh(maps)["translation"], out["translation"])
    # ... and a state dict written before it existed loads as the identity it was trained with
    old = {k: v for k, v in head.state_dict().items() if not k.endswith(("_mean", "_scale"))}
    fresh.load_state_dict(old)
    assert torch.equal(fresh.t_scale, torch.ones(3)) and torch.equal(fresh.r_mean, torch.zeros(3))


def test_beta_nll_at_one_fits_the_mean_like_standardised_l2_and_keeps_the_optimal_s():
    torch.manual_seed(0)
    f2f = random_rel(2, 3, scale=0.2).float()
    n = 6
    t_gt, r_gt = geometry.pose_to_representation(f2f.reshape(n, 4, 4).double(), "euler")
    scale = torch.tensor([0.5, 0.02, 0.02, 1e-3, 1e-3, 5e-3])
    t = (t_gt.float() + 0.1 * torch.randn(n, 3)).requires_grad_(True)
    r = (r_gt.float() + 0.01 * torch.randn(n, 3)).requires_grad_(True)
    s = torch.randn(n, 6, requires_grad=True)
    out = {"translation": t, "rotation": r, "log_var": s, "axis_scale": scale}
    cfg = LossConfig(nll_beta=1.0, f2g_weight=0.0, log_var_min=-30.0, log_var_max=30.0)
    OdometryLoss(cfg)(out, *targets(f2f))["loss"].backward()
    # d loss / d t = e / scale^2 / n: the prediction's sigma no longer scales its gradient
    e_t = (t - t_gt.float()).detach()
    assert torch.allclose(t.grad, e_t / scale[:3] ** 2 / n, rtol=2e-3, atol=1e-6)
    # the gradient on s still vanishes where exp(s) is the squared error
    d = torch.cat([e_t, (r - r_gt.float()).detach()], 1) ** 2
    from transfusionodom.training.loss import unbound_log_var

    def s_grad(shift):
        s2 = unbound_log_var(torch.log(d) + shift, -30.0, 30.0).clone().requires_grad_(True)
        OdometryLoss(cfg)({"translation": t.detach(), "rotation": r.detach(), "log_var": s2, "axis_scale": scale},
                          *targets(f2f))["loss"].backward()
        return s2.grad.abs()
    assert (s_grad(0.0) < 0.01 * s_grad(0.5)).all()
    # beta = 0 is eq. 19-21 as written: sigma divides the gradient
    t.grad = None
    out["log_var"] = s.detach()
    OdometryLoss(LossConfig(f2g_weight=0.0, log_var_min=-30.0, log_var_max=30.0))(out, *targets(f2f))["loss"].backward()
    sb = bound_log_var(s.detach(), -30.0, 30.0)
    assert torch.allclose(t.grad, e_t * torch.exp(-sb[:, :3]) / n, rtol=2e-3, atol=1e-6)


def test_nll_term_is_eq_19_21_unweighted_and_falls_as_sigma_shrinks_while_beta_nll_loss_rises():
    """``nll`` is the eq. 19-21 value whatever nll_beta is; the beta-weighted objective is not
    comparable across steps (why the demo's loss curve used to rise while every error fell)."""
    f2f = random_rel(2, 3, scale=0.2).float()
    scale = torch.tensor([0.5, 0.05, 0.05, 1e-3, 1e-3, 5e-3])
    cfg = dict(f2g_weight=0.0, log_var_min=-30.0, log_var_max=30.0)
    plain, beta = OdometryLoss(LossConfig(**cfg)), OdometryLoss(LossConfig(nll_beta=1.0, **cfg))
    out = dict(perfect_output(f2f, "euler"), axis_scale=scale)
    out["translation"] = out["translation"] + 0.01    # a 1 cm error on every axis
    vals = {}
    for name, sigma in (("loose", 0.1), ("tight", 0.02)):
        o = dict(out, log_var=torch.full((6, 6), 2 * math.log(sigma)))
        t_plain, t_beta = plain(o, *targets(f2f)), beta(o, *targets(f2f))
        assert float(t_plain["nll"]) == pytest.approx(float(t_plain["loss"]), rel=1e-6)
        assert float(t_beta["nll"]) == pytest.approx(float(t_plain["nll"]), rel=1e-6)
        vals[name] = (float(t_beta["nll"]), float(t_beta["loss"]))
    assert vals["tight"][0] < vals["loose"][0]      # the NLL falls as sigma approaches the error
    assert vals["tight"][1] > vals["loose"][1]      # the beta-weighted objective's value rises


def test_training_curves_plot_the_nll_where_it_was_logged():
    from transfusionodom.evaluation.report import loss_series

    sc = {"train/loss_step": [(1, -50.0), (2, -40.0)], "train/nll_step": [(1, -3.0), (2, -4.0)],
          "val/loss": [(2, -30.0)], "val/nll": [(2, -3.5)]}
    assert loss_series(sc) == (sc["train/nll_step"], sc["val/nll"])
    old = {"train/loss_step": [(1, 2.0)], "val/loss_epoch": [(1, 2.5)]}       # runs from before nll existed
    assert loss_series(old) == (old["train/loss_step"], old["val/loss_epoch"])


def test_separate_f2g_log_var_learns_the_f2f_error_alone_while_eq_19_21_learns_the_sum():
    # an error on pair 0 of a 3-pair window: its f2f error is 0.2 m, its f2g error 0.2 m on
    # every later pair as well; the shared s learns d_f2f + d_f2g, the separate one d_f2f
    f2f = random_rel(1, 3)
    a, b = targets(f2f)
    out = perfect_output(f2f, "euler")
    out["translation"] = out["translation"] + torch.tensor([0.2, 0.0, 0.0])
    learned = {}
    for sep in (False, True):
        loss = OdometryLoss(LossConfig(separate_f2g_log_var=sep))
        s = torch.zeros(3, 6, requires_grad=True)
        g = torch.zeros(3, 6, requires_grad=True)
        opt = torch.optim.Adam([s, g], lr=0.05)
        for _ in range(600):
            opt.zero_grad()
            loss({**out, "log_var": s, "log_var_f2g": g}, a, b)["loss"].backward()
            opt.step()
        learned[sep] = float(bound_log_var(s.detach(), -12.0, 8.0)[:, 0].mean())
    assert learned[True] == pytest.approx(math.log(0.04), abs=0.05)
    assert learned[False] > math.log(0.04) + 0.3                 # wider: it also carries the f2g error
    with pytest.raises(ValueError, match="f2g log-variance"):
        OdometryLoss(LossConfig(separate_f2g_log_var=True))(out, a, b)
