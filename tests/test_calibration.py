"""Sigma calibration (per-axis variance scales), covariance propagation and their file formats."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from transfusionodom import covariance, geometry
from transfusionodom.calibration import (Calibration, checkpoint_calibration, fit_variance_scales,
                                         write_calibrated)
from transfusionodom.cli import main
from transfusionodom.config import load_config
from transfusionodom.train.module import OdometryModule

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


def _ckpt(tmp_path, module):
    path = tmp_path / "m.ckpt"
    torch.save({"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams)}, path)
    return path


def test_old_checkpoint_loads_uncalibrated_and_calibrated_one_loads_weights_only(tmp_path):
    from transfusionodom.predict import load_module

    path = _ckpt(tmp_path, OdometryModule(load_config(TINY)))
    assert load_module(path).calibration.is_identity
    write_calibrated(path, Calibration(np.full(6, 0.25), pairs=5, sequences=["01"]), tmp_path / "c.ckpt")
    raw = torch.load(tmp_path / "c.ckpt", weights_only=True)
    assert raw["calibration"]["variance_scale"] == [0.25] * 6
    assert np.allclose(load_module(tmp_path / "c.ckpt").calibration.variance_scale, 0.25)
    assert load_module(path).calibration.is_identity        # the source is left as it was


# --------------------------------------------------------------------------- covariance


def _random_rel(rng, n):
    c = np.concatenate([rng.normal([1.0, 0.05, 0.0], 0.1, size=(n, 3)), rng.normal(0, 0.05, size=(n, 3))], 1)
    return covariance.pose_from_components(c)


def test_adjoint_moves_a_right_perturbation_across_a_pose():
    rng = np.random.default_rng(3)
    T = _random_rel(rng, 1)[0]
    xi = rng.normal(0, 1e-3, 6)
    exp = lambda v: geometry.se3_exp(torch.as_tensor(v)).numpy()   # noqa: E731
    # exp(xi) T = T exp(Ad(T^-1) xi)
    assert np.allclose(exp(xi) @ T, T @ exp(covariance.adjoint(np.linalg.inv(T)) @ xi), atol=1e-12)


def test_propagation_matches_monte_carlo_sampling_of_the_chain():
    from transfusionodom.interpret.uncertainty import pose_components

    rng = np.random.default_rng(4)
    n, samples = 20, 4000
    rel = _random_rel(rng, n)
    var = np.tile([4e-4, 1e-4, 1e-4, 1e-5, 1e-5, 4e-5], (n, 1)) * rng.uniform(0.5, 1.5, (n, 6))
    P = covariance.propagate(rel, var)
    c = pose_components(rel)                                   # (n, 6)
    noisy = c[None] + rng.normal(size=(samples, n, 6)) * np.sqrt(var)[None]
    chains = geometry.chain(covariance.pose_from_components(noisy))       # (S, n+1, 4, 4)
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
