"""The pose head's sparse-IMU gains (PoseHead.sparse_imu): what a one-sample-a-scan IMU gives a pair, the
switch that picks the second set of gains, old checkpoints, and the rate that turns it on in the batch and
streaming paths."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from test_predict import _prior_model

from transfusionodom.inference.imu_rate import set_imu_regime
from transfusionodom.preprocess.imu_image import SPARSE_IMU_HZ, endpoint_ramp, resample_imu
from transfusionodom.training.module import flatten_inputs


def test_endpoint_ramp_is_what_a_sample_at_each_scan_gives_the_pair():
    rng = np.random.default_rng(0)
    t = np.arange(0.0, 0.31, 0.01)                             # 100 Hz
    samples = np.cumsum(rng.normal(size=(len(t), 6)), axis=0)
    t0, t1 = 0.1036, 0.2072
    dense = resample_imu(t, samples, t0, t1, 10)
    two = resample_imu(np.array([t0, t1]), dense[[0, -1]], t0, t1, 10)   # the stream sampled at the scans only
    ramp = endpoint_ramp(dense[None])[0]
    assert np.allclose(ramp, two, atol=1e-12) and not np.allclose(ramp, dense, atol=1e-3)
    assert np.allclose(endpoint_ramp(two), two, atol=1e-12)   # already two samples: unchanged


def _sparse_head(module, gain_scale=0.5):
    head = module.model.head
    with torch.no_grad():
        head.prior_gain_sparse.copy_(gain_scale * head.prior_gain)
        head.correction_kept_sparse.zero_()                   # its decoders switched off on a sparse IMU
        head.sparse_fitted.fill_(1.0)
    return head


def test_the_switch_picks_the_sparse_gains_and_kept_fractions(fake_data):
    from test_predict import _hand_prior_poses

    from transfusionodom.inference.runner import sequence_pairs

    module = _prior_model(seed=3)
    head = _sparse_head(module)
    pairs = sequence_pairs(module.cfg, {}, fake_data, ["00"], progress=False)["00"]
    batch = pairs.get_batch(list(range(4)))
    with torch.no_grad():
        dense = module.model(flatten_inputs(batch["inputs"]))
        assert set_imu_regime(module.model, 10.0) and head.sparse_imu
        sparse = module.model(flatten_inputs(batch["inputs"]))
    # kept 0: the sparse model predicts its sparse-gained priors alone, by the hand formula with those gains
    for key in ("translation", "rotation"):
        assert torch.allclose(sparse[key], sparse[f"{key}_priors"], atol=1e-7)
        assert (sparse[key] - dense[key]).abs().max() > 1e-3
    with torch.no_grad():
        head.prior_gain.copy_(head.prior_gain_sparse)
        head.sparse_imu = False
        want = _hand_prior_poses(module, batch)
    got = module.criterion.relative_poses({"translation": sparse["translation"], "rotation": sparse["rotation"]},
                                          torch.float64)
    assert (got - want).abs().max() < 1e-5
    assert not set_imu_regime(module.model, 100.0) and not head.sparse_imu
    assert not set_imu_regime(module.model, None)
    assert SPARSE_IMU_HZ == 20.0


def test_a_checkpoint_without_the_sparse_fit_loads_with_one_set_of_gains():
    module = _prior_model(seed=5)
    sd = {k: v for k, v in module.state_dict().items() if "sparse" not in k}   # written before the fit existed
    fresh = _prior_model(seed=6)
    fresh.load_state_dict(sd)
    head = fresh.model.head
    assert torch.equal(head.prior_gain_sparse, head.prior_gain) and float(head.sparse_fitted) == 0.0
    assert torch.equal(head.correction_kept_sparse, torch.ones(6))
    assert not set_imu_regime(fresh.model, 10.0) and not head.sparse_imu   # nothing fitted: nothing switches


@pytest.mark.parametrize("rate_hz", [10, 100])
def test_the_streaming_predictor_switches_with_the_rate_it_receives(fake_data, rate_hz):
    from transfusionodom.inference.predict import Predictor
    from transfusionodom.io.sources import open_sequence

    module = _prior_model(seed=7)
    _sparse_head(module)
    seq = open_sequence("kitti", fake_data, "00")
    p = Predictor(module, precision="fp32")
    step = 100 // rate_hz
    imu = seq.imu[::step]
    for i in range(3):
        t_prev = seq.times[i - 1] if i else -np.inf
        p.step(seq.scan(i), imu[(imu[:, 0] > t_prev) & (imu[:, 0] <= seq.times[i])], seq.times[i])
    assert p._fn.model.head.sparse_imu == (rate_hz <= SPARSE_IMU_HZ)


@pytest.fixture(scope="module")
def fake_data(tmp_path_factory):
    from fake_kitti import make_kitti

    return make_kitti(tmp_path_factory.mktemp("fake") / "data", seqs=("00",), n=12)
