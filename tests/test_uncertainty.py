"""Uncertainty calibration and the `tfodom uncertainty` command."""

from __future__ import annotations

import json

import numpy as np
import pytest

from transfusionodom.interpret import uncertainty as U
from transfusionodom.io.formats import write_calib, write_poses


def test_calibration_of_errors_drawn_from_the_predicted_gaussian_gives_68_95_99_7():
    rng = np.random.default_rng(0)
    n = 20000
    sig = np.exp(rng.uniform(-4, 0, size=(n, 6)))        # heteroscedastic sigmas
    err = rng.normal(size=(n, 6)) * sig
    cal = U.calibration(err, sig)
    for axis in U.AXES + ("all",):
        assert cal["inside"][axis]["1"] == pytest.approx(0.683, abs=0.015)
        assert cal["inside"][axis]["2"] == pytest.approx(0.954, abs=0.008)
        assert cal["inside"][axis]["3"] == pytest.approx(0.997, abs=0.003)
    # NLL of the true model: E[0.5 log(2 pi s^2) + 0.5 z^2]
    expect = np.mean(0.5 * np.log(2 * np.pi * sig**2)) + 0.5
    assert cal["nll"]["all"] == pytest.approx(expect, abs=0.02)
    assert cal["z_std"]["x"] == pytest.approx(1.0, abs=0.03)


def test_overconfident_sigmas_are_flagged_by_low_coverage_and_high_nll():
    rng = np.random.default_rng(1)
    sig = np.full((5000, 6), 0.1)
    err = rng.normal(size=sig.shape) * 0.3                # true std 3x the claimed one
    cal = U.calibration(err, sig)
    good = U.calibration(err, sig * 3)
    assert cal["inside"]["all"]["1"] < 0.35
    assert cal["nll"]["all"] > good["nll"]["all"] + 0.5


def test_calibration_ignores_non_finite_rows():
    err = np.array([[0.0] * 6, [np.nan] * 6, [2.0] * 6])
    sig = np.ones((3, 6))
    cal = U.calibration(err, sig)
    assert cal["n"] == 2
    assert cal["inside"]["x"]["1"] == 0.5


def _trajectory(n: int, rng) -> np.ndarray:
    import torch

    from transfusionodom.geometry import euler_to_matrix

    T = [np.eye(4)]
    for _ in range(n - 1):
        d = np.eye(4)
        d[:3, :3] = euler_to_matrix(torch.tensor(rng.normal(scale=0.02, size=3))).numpy()
        d[:3, 3] = [1.0, 0.05, 0.0] + rng.normal(scale=0.02, size=3)
        T.append(T[-1] @ d)
    return np.stack(T)


def test_relative_errors_recover_injected_f2f_perturbation():
    import torch

    from transfusionodom.geometry import euler_to_matrix

    rng = np.random.default_rng(2)
    gt = _trajectory(6, rng)
    rel = np.linalg.inv(gt[:-1]) @ gt[1:]
    comp = U.pose_components(rel)
    delta = np.array([0.1, -0.2, 0.05, 0.01, -0.02, 0.03])
    comp2 = comp + delta
    rel2 = np.tile(np.eye(4), (len(rel), 1, 1))
    rel2[:, :3, :3] = euler_to_matrix(torch.tensor(comp2[:, 3:])).numpy()
    rel2[:, :3, 3] = comp2[:, :3]
    pred = [np.eye(4)]
    for r in rel2:
        pred.append(pred[-1] @ r)
    err = U.relative_errors(np.stack(pred), gt)
    np.testing.assert_allclose(err, np.tile(delta, (len(rel), 1)), atol=1e-9)


def test_uncertainty_command_writes_figures_and_numbers(tmp_path):
    rng = np.random.default_rng(3)
    n = 30
    gt = _trajectory(n, rng)
    Tr = np.eye(4)
    Tr[:3, :3] = [[0, -1, 0], [0, 0, -1], [1, 0, 0]]
    from transfusionodom.geometry import cam_from_velo

    noisy = [np.eye(4)]
    rel = np.linalg.inv(gt[:-1]) @ gt[1:]
    for r in rel:
        r = r.copy()
        r[:3, 3] += rng.normal(scale=0.05, size=3)
        noisy.append(noisy[-1] @ r)
    data = tmp_path / "data"
    write_poses(data / "poses" / "00.txt", cam_from_velo(gt, Tr))
    write_calib(data / "sequences" / "00" / "calib.txt", Tr)
    pred = tmp_path / "pred"
    write_poses(pred / "00.txt", cam_from_velo(np.stack(noisy), Tr))
    sig = np.tile([0.05, 0.05, 0.05, 0.01, 0.01, 0.01], (n - 1, 1))
    (pred / "00_sigma.txt").write_text("".join(" ".join(f"{v:.6e}" for v in row) + "\n" for row in sig))
    out = tmp_path / "out"
    from transfusionodom.cli import main

    assert main(["uncertainty", "--pred", str(pred), "--gt", str(data / "poses"), "--seq", "00",
                 "--out", str(out), "--pdf"]) == 0
    for name in ("00_uncertainty.png", "00_uncertainty.pdf", "00_calibration.png", "00_calibration.json",
                 "00_uncertainty.npz"):
        assert (out / name).stat().st_size > 1000 or name.endswith(".json")
    cal = json.loads((out / "00_calibration.json").read_text())
    assert cal["n"] == n - 1
    # translation errors were injected with sigma 0.05 in the LiDAR frame: RMSE near 0.05, rotation ~0
    assert 0.025 < cal["rmse"]["x"] < 0.08
    assert cal["rmse"]["yaw"] < 1e-6
    npz = np.load(out / "00_uncertainty.npz")
    assert npz["errors"].shape == (n - 1, 6)


def test_uncertainty_command_refuses_missing_sigma_file(tmp_path):
    from transfusionodom.cli import main

    write_poses(tmp_path / "gt" / "00.txt", np.tile(np.eye(4), (3, 1, 1)))
    write_poses(tmp_path / "pred" / "00.txt", np.tile(np.eye(4), (3, 1, 1)))
    assert main(["uncertainty", "--pred", str(tmp_path / "pred"), "--gt", str(tmp_path / "gt"),
                 "--seq", "00", "--out", str(tmp_path / "o")]) == 2
    assert not (tmp_path / "o" / "00_calibration.json").exists()


def test_reads_the_sigma_files_predict_writes(tmp_path):
    from transfusionodom.inference.predict import sigma_text

    s = np.log(np.array([[0.1, 0.2, 0.3, 0.01, 0.02, 0.03]]) ** 2).repeat(4, axis=0)   # log-variances
    (tmp_path / "00_sigma.txt").write_text(sigma_text(s))
    sig = U.read_sigmas(tmp_path / "00_sigma.txt", 4)
    np.testing.assert_allclose(sig[0], [0.1, 0.2, 0.3, 0.01, 0.02, 0.03], rtol=1e-5)
    from transfusionodom.errors import UserError

    with pytest.raises(UserError):
        U.read_sigmas(tmp_path / "00_sigma.txt", 5)


def test_reliability_diagonal_for_calibrated_sigmas_and_report_table_states_the_ranges():
    from transfusionodom.demo.findings import uncertainty_table
    from transfusionodom.interpret.uncertainty import AXES, calibration

    rng = np.random.default_rng(0)
    sig = rng.uniform(0.5, 2.0, (20000, 6))
    e = rng.normal(size=sig.shape) * sig * 0.3
    good = calibration(e, sig * 0.3)
    assert np.allclose(good["reliability"]["x"], good["reliability"]["p"], atol=0.02)
    loose = calibration(e, sig)
    assert loose["reliability"]["x"][0] > 0.1 + loose["reliability"]["p"][0]
    entry = lambda c: {"inside": c["inside"], "nll": c["nll"]}   # noqa: E731
    unc = {"17": {"n": 20000, "calibrated": entry(good), "raw": entry(loose)}}
    table, lines = uncertainty_table(unc)
    assert all(a in table for a in AXES)
    assert "every axis: **yes**" in lines[0] and "every axis: **yes**" in lines[1]
    unc = {"17": {"n": 20000, "calibrated": entry(loose), "raw": entry(good)}}
    _, lines = uncertainty_table(unc)
    assert "**no** (outside: x 1σ" in lines[0] and "**no**" in lines[1]


def test_error_offset_tells_a_constant_bias_from_random_errors():
    from transfusionodom.interpret.uncertainty import error_offset

    rng = np.random.default_rng(0)
    e = rng.normal(scale=1e-3, size=(4000, 6))
    e[:, 3] += 5e-3                    # roll: a bias five times the noise
    e[:, 4] = -2e-4                    # pitch: nothing but a (negative) bias
    e[:, 5] = 0.0                      # yaw: no error at all
    off = error_offset(e)
    assert list(off) == ["x", "y", "z", "roll", "pitch", "yaw"]
    assert all(abs(off[a]) < 0.05 for a in ("x", "y", "z"))
    assert off["roll"] == pytest.approx(5 / np.sqrt(26), abs=0.02)      # mean / RMS = b / sqrt(b^2 + s^2)
    assert off["pitch"] == pytest.approx(-1.0)
    assert off["yaw"] == 0.0


def test_component_jacobian_is_the_derivative_of_the_twist_in_the_components():
    from transfusionodom.geometry import np_pose_from_euler, np_se3_log
    from transfusionodom.uncertainty.covariance import component_jacobian

    rng = np.random.default_rng(3)
    c = np.concatenate([rng.normal(0, 2.0, (8, 3)), rng.uniform(-1.4, 1.4, (8, 3))], 1)   # far from identity
    rel = np_pose_from_euler(c)
    J = component_jacobian(rel)
    h, inv = 1e-6, np.linalg.inv(rel)
    for j in range(6):                         # central differences of xi = log(T^-1 T(c + d))
        d = np.zeros(6)
        d[j] = h
        num = (np_se3_log(inv @ np_pose_from_euler(c + d)) - np_se3_log(inv @ np_pose_from_euler(c - d))) / (2 * h)
        assert np.abs(J[:, :, j] - num).max() < 1e-6, j
    assert np.allclose(component_jacobian(np.eye(4)[None]), np.eye(6))
