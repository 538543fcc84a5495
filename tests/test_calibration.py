"""Sigma calibration (per-axis variance scales), covariance propagation and their file formats."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from transfusionodom import geometry

from transfusionodom.uncertainty import covariance
from transfusionodom.inference.calibrate import write_calibrated
from transfusionodom.uncertainty.calibration import (Calibration, checkpoint_calibration, fit_calibration,
                                                     fit_variance_scales)
from transfusionodom.interpret.uncertainty import calibration as score
from transfusionodom.cli import main
from transfusionodom.config import load_config
from transfusionodom.training.module import OdometryModule

ROOT = Path(__file__).resolve().parents[1]
TINY = ROOT / "configs" / "tiny.yaml"


@pytest.mark.parametrize("family", ["gaussian", "laplace"])
def test_fit_recovers_a_known_variance_scale(family):
    rng = np.random.default_rng(0)
    n = 20000
    sig = rng.uniform(0.5, 2.0, size=(n, 6)) * np.array([1, 1, 1, 1e-2, 1e-2, 1e-2])
    k_true = np.array([0.1, 0.25, 1.0, 4.0, 0.05, 9.0])       # variance scales
    std = sig * np.sqrt(k_true)
    e = rng.normal(size=(n, 6)) * std if family == "gaussian" else rng.laplace(size=(n, 6)) * std / np.sqrt(2)
    k = fit_variance_scales(e, sig, family)
    assert np.allclose(k, k_true, rtol=0.05)


def test_a_calibrated_input_is_left_alone():
    rng = np.random.default_rng(1)
    sig = rng.uniform(0.1, 3.0, size=(20000, 6))
    k = fit_variance_scales(rng.normal(size=sig.shape) * sig, sig)
    assert np.all(np.abs(k - 1.0) < 0.04)


def test_calibration_lowers_the_nll_and_fixes_coverage():
    from transfusionodom.interpret.uncertainty import calibration

    rng = np.random.default_rng(2)
    sig = rng.uniform(0.5, 1.5, size=(5000, 6))
    e = rng.normal(size=sig.shape) * sig * 0.3               # sigmas ~3x too loose
    cal = Calibration(fit_variance_scales(e, sig))
    raw, fixed = calibration(e, sig), calibration(e, np.exp(0.5 * cal.apply_log_var(np.log(sig**2))))
    assert raw["inside"]["all"]["1"] > 0.99
    assert 0.66 < fixed["inside"]["all"]["1"] < 0.71 and fixed["nll"]["all"] < raw["nll"]["all"]


def test_calibration_dict_round_trip_and_identity_default():
    c = Calibration(np.array([1, 2, 3, 4, 5, 6.0]), "gaussian", 10, ["08"])
    back = Calibration.from_dict(c.to_dict())
    assert np.array_equal(back.variance_scale, c.variance_scale) and back.sequences == ["08"]
    assert checkpoint_calibration({}).is_identity
    s = torch.zeros(3, 6)
    assert torch.allclose(back.apply_log_var(s), torch.log(torch.tensor([1, 2, 3, 4, 5, 6.0])).expand(3, 6))
    with pytest.raises(ValueError):
        Calibration.from_dict({"variance_scale": [1, 2, -1, 1, 1, 1]})


def _heteroscedastic(rng, n):
    """Errors whose true std dev is sigma_true, and raw sigmas that rank it with the wrong slope
    (sigma_raw = 3 sigma_true^0.4, axis-specific units): e / (k sigma_raw) is a heavy-tailed
    scale mixture for every one scale k."""
    true = np.exp(rng.normal(0, 1.0, size=(n, 6))) * np.array([0.2, 0.01, 0.01, 1e-3, 1e-3, 2e-3])
    return rng.normal(size=true.shape) * true, 3.0 * true**0.4


def _sig(cal, raw):
    return np.exp(0.5 * cal.apply_log_var(np.log(raw**2)))


def test_isotonic_fixes_the_shape_of_heavy_tailed_errors_on_fresh_samples():
    rng = np.random.default_rng(7)
    e, raw = _heteroscedastic(rng, 30000)
    iso, var = fit_calibration(e, raw, "isotonic", bins=32), fit_calibration(e, raw, "variance_scale")
    e2, raw2 = _heteroscedastic(rng, 30000)                       # fresh samples of the same law
    s_iso, s_var, s_raw = score(e2, _sig(iso, raw2)), score(e2, _sig(var, raw2)), score(e2, raw2)
    for a in ("x", "y", "z", "roll", "pitch", "yaw"):
        got = s_iso["inside"][a]
        assert abs(got["1"] - 0.683) < 0.02 and abs(got["2"] - 0.954) < 0.01 and abs(got["3"] - 0.997) < 0.004
        assert s_iso["nll"][a] < s_var["nll"][a] < s_raw["nll"][a]
    # one scale per axis cannot: too many inside 1 sigma, too few inside 3 sigma (the bands)
    assert s_var["inside"]["all"]["1"] > 0.76 and s_var["inside"]["all"]["3"] < 0.985   # outside the bands


def test_isotonic_leaves_a_calibrated_gaussian_input_nearly_alone():
    rng = np.random.default_rng(8)
    sig = np.exp(rng.normal(0, 0.5, size=(20000, 6))) * np.array([0.2, 0.01, 0.01, 1e-3, 1e-3, 2e-3])
    cal = fit_calibration(rng.normal(size=sig.shape) * sig, sig, "isotonic")
    lo, hi = np.quantile(sig, [0.1, 0.9], axis=0)
    inner = (sig >= lo) & (sig <= hi)
    ratio = _sig(cal, sig) / sig
    assert np.all(np.abs(ratio[inner] - 1.0) < 0.08) and abs(np.median(ratio) - 1.0) < 0.03


def test_isotonic_map_is_monotone_and_extrapolates_by_a_constant_ratio():
    rng = np.random.default_rng(9)
    e, raw = _heteroscedastic(rng, 4000)
    cal = fit_calibration(e, raw, "isotonic", bins=8)
    for x, y in zip(cal.log_sigma_raw, cal.log_sigma):
        assert len(x) == 8 and np.all(np.diff(x) > 0) and np.all(np.diff(y) >= 0)
    grid = np.log(np.geomspace(1e-6, 10.0, 400) ** 2)[:, None].repeat(6, 1)
    out = cal.apply_log_var(grid)
    assert np.all(np.diff(out, axis=0) >= -1e-12)
    far = cal.apply_log_var(np.full((2, 6), -30.0)) - cal.apply_log_var(np.full((2, 6), -29.0))
    assert np.allclose(far, -1.0)                               # below the knots: sigma' / sigma constant
    # few pairs: fewer knots (>= 30 a bin), a constant sigma: one knot (a variance scale)
    assert all(len(x) == 2 for x in fit_calibration(e[:70], raw[:70], "isotonic").log_sigma_raw)
    one = fit_calibration(e, np.ones_like(e), "isotonic")
    assert all(len(x) == 1 for x in one.log_sigma_raw)
    assert np.allclose(_sig(one, np.ones((1, 6)))[0], np.sqrt(np.mean(e**2, 0)))


def test_isotonic_by_a_quantile_recovers_the_sigma_and_ignores_a_few_pairs_far_out():
    from transfusionodom.uncertainty.calibration import fit_isotonic

    rng = np.random.default_rng(11)
    n = 40000
    sig = np.exp(rng.normal(0, 0.5, size=(n, 6))) * np.array([0.2, 0.01, 0.01, 1e-3, 1e-3, 2e-3])
    e = rng.normal(size=sig.shape) * sig
    # a Gaussian input: the 95.45 % quantile over 2 is its sigma, bin by bin, as the mean square is
    cal = fit_calibration(e, sig, "isotonic", quantile=0.9545)
    lo, hi = np.quantile(sig, [0.1, 0.9], axis=0)
    inner = (sig >= lo) & (sig <= hi)
    assert np.all(np.abs((_sig(cal, sig) / sig)[inner] - 1.0) < 0.1)
    # 1.5 % of the pairs 30 sigma out (a world where the model fails): the mean square widens every
    # bin about 4x, the quantile by the few percent the shifted quantile costs
    bad = rng.random(n) < 0.015
    e_bad = np.where(bad[:, None], 30.0 * sig * np.sign(e), e)
    rms = _sig(fit_calibration(e_bad, sig, "isotonic"), sig) / sig
    qnt = _sig(fit_calibration(e_bad, sig, "isotonic", quantile=0.9545), sig) / sig
    assert np.median(rms) > 3.0 and 1.0 < np.median(qnt) < 1.15
    # on the other pairs: inside the bands (a little wide: the quantile sits at 96.9 % of them),
    # where the mean square puts nearly every one inside 1 sigma
    s_q = score(e[~bad], (qnt * sig)[~bad])["inside"]["all"]
    s_r = score(e[~bad], (rms * sig)[~bad])["inside"]["all"]
    assert 0.68 < s_q["1"] < 0.76 and 0.95 < s_q["2"] < 0.98 and s_r["1"] > 0.99
    # the explained variance comes off the quantile's variance as off the mean square's
    flat = np.ones_like(sig) * sig[0]                              # one knot an axis
    e_flat = rng.normal(size=sig.shape) * flat
    y_q = fit_isotonic(e_flat, flat, 4, quantile=0.9545, explained=0.5 * flat**2)[1]
    y_0 = fit_isotonic(e_flat, flat, 4, quantile=0.9545)[1]
    assert np.allclose(np.array(y_q) - np.array(y_0), 0.5 * np.log(0.5), atol=0.02)
    assert np.allclose(np.exp(np.array(y_0))[:, 0], sig[0], rtol=0.03)
    for q in (-0.1, 1.0, 1.5):
        with pytest.raises(ValueError, match="quantile"):
            fit_isotonic(e, sig, 4, quantile=q)


def test_isotonic_dict_round_trip_and_bad_entries():
    rng = np.random.default_rng(10)
    e, raw = _heteroscedastic(rng, 2000)
    c = fit_calibration(e, raw, "isotonic", sequences=["16"])
    back = Calibration.from_dict(c.to_dict())
    s = np.log(raw[:50] ** 2)
    assert back.method == "isotonic" and back.sequences == ["16"] and not back.is_identity
    assert np.array_equal(back.apply_log_var(s), c.apply_log_var(s))
    assert torch.allclose(back.apply_log_var(torch.as_tensor(s, dtype=torch.float32)),
                          torch.as_tensor(c.apply_log_var(s), dtype=torch.float32))
    d = c.to_dict()
    d["log_sigma"][2] = d["log_sigma"][2][::-1]                 # decreasing: not a monotone map
    with pytest.raises(ValueError, match="nondecreasing"):
        Calibration.from_dict(d)
    with pytest.raises(ValueError, match="not one of"):
        Calibration.from_dict({"method": "platt"})


def test_the_pairs_before_the_bias_estimate_get_their_own_rotation_factor():
    """The first pairs of a sequence keep the gyro's bias (rotation errors 3x wider on roll and
    pitch here): the map is fitted without them on the estimate's axes, and they get a factor."""
    from transfusionodom.uncertainty.bias import RotationBias

    rng = np.random.default_rng(12)
    sig = np.exp(rng.normal(0, 0.3, size=(4000, 6))) * np.array([0.2, 0.01, 0.01, 1e-3, 1e-3, 2e-3])
    warm = np.zeros(len(sig), bool)
    warm[::8] = True                                              # 12.5 %, as 50 of a 400-pair world
    e = rng.normal(size=sig.shape) * sig
    e[warm, 3:5] *= 3.0
    together = fit_calibration(e, sig, "variance_scale")
    apart = fit_calibration(e, sig, "variance_scale", warm=warm, warm_axes=[0, 1])
    assert together.warmup_scale is None and apart.pairs == len(e)
    assert np.all(together.variance_scale[3:5] > 1.8)             # 1 + 8 / 8 = 2: too wide for the rest
    assert np.allclose(apart.variance_scale, 1.0, atol=0.1)         # the rest alone: about right
    assert np.allclose(apart.warmup_scale, [3.0, 3.0, 1.0], atol=[0.3, 0.3, 0.0])   # yaw: not an estimate axis
    apart.rotation_bias = RotationBias([0, 1], np.zeros(3), warmup=5)
    assert apart.warm_rows(7).tolist() == [True] * 5 + [False] * 2 and together.warm_rows(7) is None
    s = np.log(sig[:7] ** 2)
    d = apart.apply_log_var(s, warm=apart.warm_rows(7)) - apart.apply_log_var(s)
    assert np.allclose(d[:5, 3:], 2 * np.log(apart.warmup_scale)) and np.allclose(d[:5, :3], 0) and np.allclose(d[5:], 0)
    t = apart.apply_log_var(torch.as_tensor(s), warm=apart.warm_rows(7))       # torch in, torch out
    assert torch.allclose(t, torch.as_tensor(apart.apply_log_var(s, warm=apart.warm_rows(7))))
    back = Calibration.from_dict(apart.to_dict())
    assert back.warmup_scale == apart.warmup_scale and not Calibration(warmup_scale=[1, 1, 1]).is_identity
    for bad in ([1, 2], [1, 0, 1], [1, float("inf"), 1]):
        with pytest.raises(ValueError, match="warmup_scale"):
            Calibration.from_dict(dict(apart.to_dict(), warmup_scale=bad))


def test_config_validates_the_calibration_keys():
    from transfusionodom.errors import UserError

    assert load_config(TINY).calibration.method == "isotonic"
    assert load_config(TINY).calibration.bias_axes == ["roll", "pitch", "yaw"]
    assert load_config(TINY, ["calibration.bias_axes=[]"]).calibration.bias_axes == []
    for bad in ("calibration.method=platt", "calibration.fit_on=test", "calibration.bins=0",
                "calibration.bias_axes=[heading]", "calibration.bias_axes=[roll,roll]"):
        with pytest.raises(UserError, match="calibration"):
            load_config(TINY, [bad])


def _ckpt(tmp_path, module):
    path = tmp_path / "m.ckpt"
    torch.save({"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams)}, path)
    return path


def test_old_checkpoint_loads_uncalibrated_and_calibrated_one_loads_weights_only(tmp_path):
    from transfusionodom.inference.predict import load_module

    path = _ckpt(tmp_path, OdometryModule(load_config(TINY)))
    assert load_module(path).calibration.is_identity
    write_calibrated(path, Calibration(np.full(6, 0.25), pairs=5, sequences=["01"]), tmp_path / "c.ckpt")
    raw = torch.load(tmp_path / "c.ckpt", weights_only=True)
    assert raw["calibration"]["variance_scale"] == [0.25] * 6
    assert np.allclose(load_module(tmp_path / "c.ckpt").calibration.variance_scale, 0.25)
    assert load_module(path).calibration.is_identity        # the source is left as it was
    iso = fit_calibration(*_heteroscedastic(np.random.default_rng(11), 500), "isotonic")
    write_calibrated(path, iso, tmp_path / "i.ckpt")
    assert torch.load(tmp_path / "i.ckpt", weights_only=True)["calibration"]["method"] == "isotonic"
    s = np.log(np.geomspace(1e-4, 1.0, 6) ** 2)[None]
    assert np.allclose(load_module(tmp_path / "i.ckpt").calibration.apply_log_var(s), iso.apply_log_var(s))


# --------------------------------------------------------------------------- covariance


def _random_rel(rng, n):
    c = np.concatenate([rng.normal([1.0, 0.05, 0.0], 0.1, size=(n, 3)), rng.normal(0, 0.05, size=(n, 3))], 1)
    return geometry.np_pose_from_euler(c)


def test_adjoint_moves_a_right_perturbation_across_a_pose():
    rng = np.random.default_rng(3)
    T = _random_rel(rng, 1)[0]
    xi = rng.normal(0, 1e-3, 6)
    exp = lambda v: geometry.se3_exp(torch.as_tensor(v)).numpy()   # noqa: E731
    # exp(xi) T = T exp(Ad(T^-1) xi)
    assert np.allclose(exp(xi) @ T, T @ exp(covariance.adjoint(np.linalg.inv(T)) @ xi), atol=1e-12)


def test_propagation_matches_monte_carlo_sampling_of_the_chain():
    from transfusionodom.uncertainty.poses import pose_components

    rng = np.random.default_rng(4)
    n, samples = 20, 4000
    rel = _random_rel(rng, n)
    var = np.tile([4e-4, 1e-4, 1e-4, 1e-5, 1e-5, 4e-5], (n, 1)) * rng.uniform(0.5, 1.5, (n, 6))
    P = covariance.propagate(rel, var)
    c = pose_components(rel)                                   # (n, 6)
    noisy = c[None] + rng.normal(size=(samples, n, 6)) * np.sqrt(var)[None]
    chains = geometry.chain(geometry.np_pose_from_euler(noisy))       # (S, n+1, 4, 4)
    mean = geometry.chain(rel)
    xi = geometry.se3_log(torch.as_tensor(np.linalg.inv(mean[-1])[None] @ chains[:, -1])).numpy()
    emp = np.cov(xi.T)
    sd = np.sqrt(np.diag(P[-1]))
    assert np.allclose(np.sqrt(np.diag(emp)), sd, rtol=0.08)
    corr_pred = P[-1] / np.outer(sd, sd)
    corr_emp = emp / np.outer(np.sqrt(np.diag(emp)), np.sqrt(np.diag(emp)))
    assert np.abs(corr_pred - corr_emp).max() < 0.08
    # the position sigma in the first frame, against the sampled positions
    pos = chains[:, -1, :3, 3]
    ps = covariance.position_sigmas(mean, P)[-1]
    assert np.allclose(pos.std(0), ps[:3], rtol=0.08)
    assert np.isclose(ps[3], np.sqrt((ps[:3] ** 2).sum()))


def test_propagation_with_a_constant_error_per_sequence_matches_monte_carlo():
    """Every pair's error is its own noise plus one draw shared by the whole chain: the sampled
    drift grows linearly in the pairs, and the bias-aware propagation follows it."""
    from transfusionodom.uncertainty.poses import pose_components

    rng = np.random.default_rng(5)
    n, samples = 30, 4000
    rel = _random_rel(rng, n)
    var = np.tile([4e-4, 1e-4, 1e-4, 1e-5, 1e-5, 4e-5], (n, 1))
    bias = np.array([2e-4, 5e-5, 5e-5, 4e-6, 4e-6, 1e-5])             # variances of the shared draw
    P = covariance.propagate(rel, var, bias_cov=bias)
    c = pose_components(rel)
    noisy = c[None] + rng.normal(size=(samples, n, 6)) * np.sqrt(var)[None] \
        + rng.normal(size=(samples, 1, 6)) * np.sqrt(bias)[None, None]
    chains = geometry.chain(geometry.np_pose_from_euler(noisy))
    mean = geometry.chain(rel)
    xi = geometry.se3_log(torch.as_tensor(np.linalg.inv(mean[-1])[None] @ chains[:, -1])).numpy()
    emp = np.cov(xi.T)
    assert np.allclose(np.sqrt(np.diag(emp)), np.sqrt(np.diag(P[-1])), rtol=0.08)
    pos = chains[:, -1, :3, 3]
    assert np.allclose(pos.std(0), covariance.position_sigmas(mean, P)[-1, :3], rtol=0.08)
    alone = covariance.propagate(rel, var)                  # independent pairs: far too small here
    assert np.all(np.sqrt(np.diag(alone[-1]))[:3] < 0.75 * np.sqrt(np.diag(emp))[:3])
    # a stream, pair by pair, carrying S: the same as the batch
    Pk, Sk = np.zeros((6, 6)), np.zeros((6, 6))
    for k in range(n):
        step, Sk = covariance.propagate(rel[k:k + 1], var[k:k + 1], Pk, bias, Sk, return_cross=True)
        Pk = step[-1]
    assert np.allclose(Pk, P[-1], rtol=1e-10, atol=1e-18)


def test_covariance_files_round_trip(tmp_path):
    rng = np.random.default_rng(5)
    rel = _random_rel(rng, 7)
    var = rng.uniform(1e-6, 1e-2, (7, 6))
    P = covariance.propagate(rel, var)
    (tmp_path / "a.txt").write_text(covariance.pair_cov_text(var))
    (tmp_path / "b.txt").write_text(covariance.traj_cov_text(P))
    sig = covariance.position_sigmas(geometry.chain(rel), P)
    (tmp_path / "c.txt").write_text(covariance.traj_sigma_text(sig))
    assert np.allclose(covariance.read_pair_cov(tmp_path / "a.txt"), covariance.diag_cov(var), rtol=1e-6)
    assert np.allclose(covariance.read_traj_cov(tmp_path / "b.txt"), P, rtol=1e-6, atol=1e-300)
    assert np.allclose(covariance.read_traj_sigma(tmp_path / "c.txt"), sig, rtol=1e-6)
    (tmp_path / "d.txt").write_text("1 2 3\n")
    with pytest.raises(Exception, match="expected 6 or 36"):
        covariance.read_pair_cov(tmp_path / "d.txt")


def test_cli_calibrate_refuses_a_missing_checkpoint(tmp_path, capsys):
    rc = main(["calibrate", "--checkpoint", str(tmp_path / "no.ckpt"), "--data", str(tmp_path), "--seqs", "00"])
    assert rc == 2 and "checkpoint not found" in capsys.readouterr().err


@pytest.mark.parametrize("q", ["1.0", "-0.2"])
def test_cli_calibrate_refuses_a_bin_quantile_outside_0_1(tmp_path, capsys, q):
    rc = main(["calibrate", "--checkpoint", str(tmp_path / "no.ckpt"), "--data", str(tmp_path), "--seqs", "00",
               "--bin-quantile", q])
    err = capsys.readouterr().err
    assert rc == 2 and "--bin-quantile" in err and len(err.strip().splitlines()) == 1
