"""model.prior_fusion=inverse_variance: the ICP's and the gyro's rotation weighted per pair by their own
variances (model/priors/weighting.py), its fit (training.module) and its run-time estimate of the gyro's
bias and variance on the recording at hand (inference/adapt.py), in the batch and the streaming paths."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from transfusionodom import geometry
from transfusionodom.config import load_config
from transfusionodom.inference import adapt
from transfusionodom.model.network import model_from_config
from transfusionodom.model.priors import weighting
from transfusionodom.training.module import OdometryModule

ROOT = Path(__file__).resolve().parents[1] / "src" / "transfusionodom"
TINY = ROOT / "configs" / "tiny.yaml"

def tiny(*over):
    return load_config(TINY, ["trainer.accelerator=cpu", "trainer.devices=1", *over])


WEIGHTED = ("model.lidar_prior=point_to_plane", "model.imu_prior=gyro", "model.prior_fusion=inverse_variance")


def test_fuse_rotation_weights_each_source_by_its_inverse_variance():
    icp = torch.tensor([[1.0, 1.0, 1.0]])
    gyro = torch.tensor([[0.0, 0.0, 0.0]])
    var_icp = torch.tensor([[1.0, 1.0, 1e6]])
    var_gyro = torch.tensor([1.0, 3.0, 1.0])
    fused, w = weighting.fuse_rotation(icp, var_icp, gyro, var_gyro)
    torch.testing.assert_close(w, torch.tensor([[0.5, 0.75, 1.0 / (1.0 + 1e6)]]))
    torch.testing.assert_close(fused, w)       # icp = 1, gyro = 0: the fused value is the ICP's weight


def test_gyro_stats_recover_bias_and_variance_from_the_disagreement_alone():
    g = torch.Generator().manual_seed(0)
    n = 4000
    truth = 0.01 * torch.randn(n, 3, generator=g)
    sd_icp, sd_gyro = torch.tensor([1e-4, 2e-4, 1e-4]), torch.tensor([3e-4, 1e-4, 5e-4])
    bias = torch.tensor([2e-4, -1e-4, 5e-4])
    icp = truth + sd_icp * torch.randn(n, 3, generator=g)
    icp[::50] += 0.05                                  # failed registrations: the robust statistics ignore them
    gyro = truth - bias + sd_gyro * torch.randn(n, 3, generator=g)
    est_bias, est_var = weighting.gyro_stats(icp, (sd_icp ** 2).expand(n, 3), gyro)
    torch.testing.assert_close(est_bias, bias, atol=3e-5, rtol=0)
    # a difference of two variance estimates: tight where the gyro is the noisier source, looser where not
    torch.testing.assert_close(est_var.sqrt()[[0, 2]], sd_gyro[[0, 2]], atol=0, rtol=0.15)
    torch.testing.assert_close(est_var.sqrt()[1], sd_gyro[1], atol=0, rtol=0.35)
    assert weighting.gyro_stats(icp[:10], (sd_icp ** 2).expand(10, 3), gyro[:10]) is None   # too few pairs


def test_inverse_variance_needs_both_priors():
    with pytest.raises(Exception, match="prior_fusion"):
        model_from_config(tiny("model.lidar_prior=point_to_plane", "model.prior_fusion=inverse_variance"))
    with pytest.raises(Exception, match="prior_fusion"):
        load_config(TINY, ["model.prior_fusion=average"])


def test_a_pair_the_icp_leaves_unconstrained_follows_the_gyro():
    """Same ICP and gyro rotations, one pair with a Gauss-Newton sigma 1000x the others': its prior is the
    gyro's, the others' lean on the ICP (the gyro's variance is 100x the ICP's there)."""
    module = OdometryModule(tiny(*WEIGHTED))
    head = module.model.head
    head.set_gyro_stats(torch.zeros(3), torch.full((3,), 1e-6))
    prior = torch.zeros(2, 9)
    prior[:, 3:6] = 0.01               # ICP rotation
    prior[:, 6:9] = 0.02               # gyro rotation (beta = 1)
    sigma = torch.full((2, 6), 1e-4)
    sigma[1, 3:] = 0.1
    fused, w = head.weighted_prior(prior, sigma)
    assert (w[0] > 0.98).all() and (w[1] < 1e-3).all()
    torch.testing.assert_close(fused[0, 3:], torch.full((3,), 0.01), atol=2e-4, rtol=0)
    torch.testing.assert_close(fused[1, 3:], torch.full((3,), 0.02), atol=1e-5, rtol=0)


def test_fit_sets_gyro_gain_icp_scale_and_gyro_variance(monkeypatch):
    """Synthetic training pairs: the ICP's rotation has honest Gauss-Newton sigmas (scale 1), the gyro reads
    0.9 x the rotation plus noise 3x the ICP's: its gain is 1 / 0.9 on every axis (the yaw's slope; roll and
    pitch do not move here), its variance (3 x the ICP's sigma / 0.9)^2."""
    from test_train import SyntheticWindows, _patch_priors

    from transfusionodom.training.prior_fit import start_head_at_prior

    cfg = tiny(*WEIGHTED)
    module = OdometryModule(cfg)
    train = SyntheticWindows(cfg, n_pairs=600)
    gen = torch.Generator().manual_seed(3)
    sd = 2e-4

    def estimate(y, mean):
        n = len(y)
        icp = y.clone()
        icp[:, 3:] += sd * torch.randn(n, 3, generator=gen)
        gyro = 0.9 * (y[:, 3:] + 3 * sd * torch.randn(n, 3, generator=gen))
        sigma = torch.full((n, 6), sd)
        return {"lidar_prior": icp, "lidar_prior_sigma": sigma, "gyro_prior": gyro}

    _patch_priors(monkeypatch, module, cfg, estimate)
    assert start_head_at_prior(module, train)
    head = module.model.head
    torch.testing.assert_close(head.prior_gain[6:], torch.full((3,), 1 / 0.9), atol=0.01, rtol=0)
    torch.testing.assert_close(head.prior_gain[[0, 5]], torch.ones(2), atol=0.05, rtol=0)   # alpha
    torch.testing.assert_close(head.icp_var_scale, torch.ones(3), atol=0.5, rtol=0)   # a median of ~200 pairs
    torch.testing.assert_close(head.gyro_var.sqrt(), torch.full((3,), 3 * sd), atol=0, rtol=0.3)
    # the ICP's weight is 1 / (1 + 1/9) = 0.9 on every axis
    prior = torch.zeros(4, 9)
    _, w = head.weighted_prior(prior, torch.full((4, 6), sd))
    torch.testing.assert_close(w, torch.full((4, 3), 0.9), atol=0.05, rtol=0)


@pytest.fixture(scope="module")
def fake_drive(tmp_path_factory):
    """A fake KITTI drive of 40 scans (ray-cast walls, OXTS IMU): more pairs than adapt.MIN_PAIRS."""
    from fake_kitti import make_kitti

    return make_kitti(tmp_path_factory.mktemp("fake") / "data", seqs=("00",), n=40)


def _weighted_model(seed=0):
    torch.manual_seed(seed)
    module = OdometryModule(tiny(*WEIGHTED))
    head = module.model.head
    head.set_prior(torch.tensor([0.8, 0.02, -0.01]), torch.tensor([0.001, -0.002, 0.01]), None,
                   torch.tensor([0.3, 0.05, 0.02]), torch.tensor([1e-3, 1e-3, 5e-3]))
    head.set_gyro_stats(torch.tensor([1e-3, -1e-3, 2e-3]), torch.tensor([1e-4, 1e-4, 1e-4]))   # far from the data's
    return module.eval()


def test_predict_estimates_the_gyro_stats_causally_on_the_recording(fake_drive):
    """predict_pairs passes pair i the bias and variance of the pairs before it (the training values for
    the first MIN_PAIRS), which change the prediction from the training values'; the module is left as it was."""
    from torch.utils.data import DataLoader

    from transfusionodom.data.windows import collate_windows
    from transfusionodom.inference.runner import model_pair_fn, predict_pairs, sequence_pairs
    from transfusionodom.training.module import flatten_inputs

    module = _weighted_model()
    before = {k: v.clone() for k, v in module.state_dict().items()}
    pairs = sequence_pairs(module.cfg, {}, fake_drive, ["00"], progress=False)["00"]
    fn = model_pair_fn(module, precision="fp32")
    adapted, _ = predict_pairs(pairs, fn, batch_size=8, progress=False)
    # by hand: the sources of every pair, their causal statistics, one forward with them
    batch = next(iter(DataLoader(pairs, batch_size=len(pairs), collate_fn=collate_windows)))
    inputs = flatten_inputs(batch["inputs"])
    with torch.no_grad():
        pre = adapt.prior_batch(module.model, inputs)
        bias, var = adapt.causal_gyro_stats(pre["sources"], fn.default_stats)
        assert torch.equal(bias[:weighting.MIN_PAIRS], module.model.head.gyro_bias.expand(weighting.MIN_PAIRS, 3))
        assert not torch.allclose(bias[-1], module.model.head.gyro_bias)
        out = module.model(dict(inputs, gyro_bias=bias, gyro_var=var))
        fixed = module.model(inputs)                # the training values for every pair
    hand = module.pairs_from_output(out)[0].double().numpy()
    assert np.abs(adapted - hand).max() < 1e-6
    assert np.abs(adapted[weighting.MIN_PAIRS:] - module.pairs_from_output(fixed)[0].double().numpy()
                  [weighting.MIN_PAIRS:]).max() > 1e-6
    for k, v in module.state_dict().items():
        assert torch.equal(v, before[k]), k


def test_running_gyro_stats_are_the_causal_ones_pair_by_pair():
    g = torch.Generator().manual_seed(5)
    n = 260                                            # past the window, so old pairs drop out
    sources = torch.stack([0.01 * torch.randn(n, 3, generator=g), torch.full((n, 3), 1e-8),
                           0.01 * torch.randn(n, 3, generator=g)])
    default = (torch.full((3,), 7e-3), torch.full((3,), 5e-6))
    bias, var = adapt.causal_gyro_stats(sources, default)
    run = adapt.RunningGyroStats(default)
    for i in range(n):
        b, v = run.current()
        torch.testing.assert_close(b[0], bias[i])
        torch.testing.assert_close(v[0], var[i])
        run.add(sources[:, i:i + 1])
    assert torch.equal(bias[0], default[0]) and not torch.equal(bias[-1], default[0])


def test_streaming_predictor_adapts_the_weighted_model_like_the_batch_path(fake_drive, tmp_path):
    from transfusionodom.inference.predict import Predictor, model_pair_fn, predict_dataset
    from transfusionodom.io.formats import read_poses
    from transfusionodom.io.sources import open_sequence

    module = _weighted_model(seed=1)
    written = predict_dataset(module.cfg, {}, fake_drive, ["00"], tmp_path / "b",
                              model_pair_fn(module, precision="fp32", priors_only=True), progress=False)
    seq = open_sequence("kitti", fake_drive, "00")
    p = Predictor(module, precision="fp32", priors_only=True)
    rels = []
    for i in range(len(seq)):
        t_prev = seq.times[i - 1] if i else -np.inf
        rels.append(p.step(seq.scan(i), seq.imu[(seq.imu[:, 0] > t_prev) & (seq.imu[:, 0] <= seq.times[i])],
                           seq.times[i]).relative)
    assert len(p._gyro.recent) == len(seq) - 1
    assert not torch.allclose(p._gyro.current()[0][0], module.model.head.gyro_bias)
    stream = geometry.cam_from_velo(geometry.chain(np.stack(rels[1:])), seq.Tr)
    batch, _ = read_poses(written["00"])
    # the causal IMU filter differs slightly from the offline one at the window ends (Predictor docstring)
    assert np.abs(stream - batch).max() < 0.05
