"""The held-out correction gate (inference.gate): the fit on arrays, and a checkpoint gated in place."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).parent))

from transfusionodom.inference.gate import MIN_PAIRS, fit_gate, gate_checkpoint, gate_vectors  # noqa: E402


def _arrays(n=400, seed=0):
    rng = np.random.default_rng(seed)
    truth = rng.normal(0.0, [0.3, 0.05, 0.02, 1e-3, 1e-3, 5e-3], (n, 6))
    miss = rng.normal(0.0, [0.02, 0.01, 0.01, 2e-4, 2e-4, 1e-3], (n, 6))    # what the priors miss
    return truth, truth - miss, miss


def test_a_correction_that_predicts_the_priors_error_is_kept_and_noise_is_not():
    truth, priors, miss = _arrays()
    rng = np.random.default_rng(1)
    noise = rng.normal(0.0, 1.0, miss.shape) * miss.std(0)
    # axes 0-1: the exact miss; 2-3: half of it; 4: noise alone; 5: the miss with the wrong sign
    corr = np.stack([miss[:, 0], miss[:, 1], 2.0 * miss[:, 2], 2.0 * miss[:, 3], noise[:, 4], -miss[:, 5]], 1)
    g = fit_gate(priors + corr, priors, truth)
    kept = np.array(g["kept"])
    assert np.allclose(kept[:2], 1.0) and np.allclose(kept[2:4], 0.5, atol=1e-9)
    assert kept[4] < 0.15 and kept[5] == 0.0
    assert g["pairs"] == 400
    # the gated model is never worse than the priors alone, per axis, on the pairs it was fitted on
    assert all(gt <= pr + 1e-15 for gt, pr in zip(g["rms_gated"], g["rms_priors"]))
    assert g["rms_gated"][0] < 1e-12 and g["rms_full"][5] > 1.9 * g["rms_priors"][5]


def test_too_few_pairs_or_no_truth_keeps_the_whole_correction():
    truth, priors, miss = _arrays(n=MIN_PAIRS - 1)
    assert fit_gate(priors - miss, priors, truth)["kept"] == [1.0] * 6     # the wrong sign: but too few
    truth, priors, miss = _arrays(n=60)
    truth[: 60 - MIN_PAIRS + 1] = np.nan                                   # pairs without ground truth
    g = fit_gate(priors - miss, priors, truth)
    assert g["pairs"] == MIN_PAIRS - 1 and g["kept"] == [1.0] * 6


@pytest.fixture(scope="module")
def fake_data(tmp_path_factory):
    from fake_kitti import make_kitti

    return make_kitti(tmp_path_factory.mktemp("fake") / "data", seqs=("00",), n=12)


def test_a_checkpoint_is_gated_in_place_and_loads_with_its_digest(fake_data, tmp_path, monkeypatch):
    from test_predict import _prior_model

    from transfusionodom.inference.checkpoint import load_module
    from transfusionodom.inference.runner import sequence_pairs
    from transfusionodom.training.checkpoints import DIGEST_KEY, read_checkpoint, weights_digest

    module = _prior_model(seed=4)
    pairs = sequence_pairs(module.cfg, {}, fake_data, ["00"], progress=False)["00"]
    full, priors, truth = gate_vectors(module, pairs)
    assert full.shape == priors.shape == truth.shape == (11, 6)
    sd = module.state_dict()
    ckpt = tmp_path / "m.ckpt"
    torch.save({"state_dict": sd, "hyper_parameters": dict(module.hparams), DIGEST_KEY: weights_digest(sd)}, ckpt)
    monkeypatch.setattr("transfusionodom.inference.gate.MIN_PAIRS", 5)     # 11 pairs in this drive
    g = gate_checkpoint(ckpt, pairs, ["00"])
    again = gate_checkpoint(ckpt, pairs, ["00"])       # refitted from a full correction: the same
    expected = fit_gate(full, priors, truth)["kept"]
    assert np.allclose(g["kept"], again["kept"])
    assert np.allclose(g["kept"], expected)
    kept = np.array(g["kept"])
    assert ((kept >= 0) & (kept <= 1)).all() and (kept < 1).any()   # a random correction: mostly switched off
    stored = read_checkpoint(ckpt)                       # the digest was rewritten with the weights
    assert stored["correction_gate"]["seqs"] == ["00"]
    gated = load_module(ckpt)
    assert torch.allclose(gated.model.head.correction_kept, torch.tensor(kept, dtype=torch.float32))
    f2, p2, _ = gate_vectors(gated, pairs)
    # the priors alone are untouched; the translation is the priors' plus the kept part of the correction
    assert np.abs(p2 - priors).max() < 1e-6
    assert np.abs(f2[:, :3] - (priors[:, :3] + kept[:3] * (full[:, :3] - priors[:, :3]))).max() < 1e-5
    assert np.abs(f2 - full).max() > 1e-3


def test_a_model_without_a_prior_is_left_as_it_is(fake_data, tmp_path):
    from test_predict import tiny

    from transfusionodom.inference.runner import sequence_pairs
    from transfusionodom.training.module import OdometryModule

    module = OdometryModule(tiny())
    ckpt = tmp_path / "plain.ckpt"
    torch.save({"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams)}, ckpt)
    before = ckpt.read_bytes()
    pairs = sequence_pairs(module.cfg, {}, fake_data, ["00"], progress=False)["00"]
    assert gate_checkpoint(ckpt, pairs) == {} and ckpt.read_bytes() == before


def test_tfodom_train_gates_a_model_with_priors_on_its_validation_world(tmp_path, monkeypatch):
    from fake_kitti import make_kitti

    from transfusionodom.cli import main
    from transfusionodom.inference.gate import stored_gate
    from transfusionodom.training.checkpoints import read_checkpoint

    ds = make_kitti(tmp_path / "d", seqs=("00", "01"), n=16)
    monkeypatch.setattr("transfusionodom.inference.gate.MIN_PAIRS", 5)     # 15 pairs in the validation world
    over = [f"data.root={ds}", "data.imu_source=oxts", "data.train_seqs=[00]", "data.val_seqs=[01]",
            "trainer.max_steps=2", "trainer.precision=32-true", "trainer.accelerator=cpu",
            "model.lidar_prior=point_to_plane", "model.imu_prior=gyro", "calibration.checkpoints=[last]"]
    for name, extra in (("gated", []), ("kept", ["calibration.correction_gate=false"])):
        assert main(["train", "--config", "tiny.yaml", "--out", str(tmp_path / name), *over, *extra]) == 0
    ck = tmp_path / "gated" / "checkpoints" / "last.ckpt"
    g = stored_gate(ck)
    assert g["seqs"] == ["01"] and g["pairs"] == 15 and all(0 <= k <= 1 for k in g["kept"])
    stored = read_checkpoint(ck)
    assert stored["state_dict"]["model.head.correction_kept"].tolist() == pytest.approx(g["kept"])
    assert "calibration" in stored                      # the sigmas were calibrated after the gate
    # the fused model also fitted gains for a one-sample-a-scan IMU, and gated them on the same pairs
    sd = stored["state_dict"]
    assert float(sd["model.head.sparse_fitted"]) == 1.0 and g["sparse_imu"]["pairs"] == 15
    assert sd["model.head.correction_kept_sparse"].tolist() == pytest.approx(g["sparse_imu"]["kept"])
    assert not torch.equal(sd["model.head.prior_gain_sparse"], sd["model.head.prior_gain"])
    assert stored_gate(tmp_path / "kept" / "checkpoints" / "last.ckpt") is None
