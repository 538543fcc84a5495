"""The gyro-bias estimate from the LiDAR (transfusionodom.uncertainty.bias): a known bias is found and removed,
the streaming form equals the batch one, it travels in the checkpoint's calibration, and
calibrate_module fits it for a model with both priors only."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from transfusionodom.uncertainty.bias import RotationBias, StreamingBias, fit_rotation_bias, small_angle
from transfusionodom.uncertainty.calibration import Calibration

ROOT = Path(__file__).resolve().parents[1]
TINY = ROOT / "configs" / "tiny.yaml"
BIAS = np.array([4e-5, -6e-5, 3e-5])          # rad a pair: roll, pitch, yaw
ICP_OFFSET = np.array([-1e-5, -5e-5, 2e-5])   # the ICP's own mean error


def _sequence(rng, n):
    """True relative poses, the gyro-driven prediction (true times exp(bias + noise)) and the ICP's
    rotation (true + offset + noise 10x larger), as the fused model and its prior give them."""
    true = np.tile(np.eye(4), (n, 1, 1))
    true[:, :3, :3] = Rotation.from_rotvec(rng.normal(0, [0.002, 0.002, 0.02], (n, 3))).as_matrix()
    true[:, 0, 3] = 1.0
    pred = true.copy()
    pred[:, :3, :3] = true[:, :3, :3] @ Rotation.from_rotvec(BIAS + rng.normal(0, 2e-5, (n, 3))).as_matrix()
    icp = small_angle(true[:, :3, :3]) + ICP_OFFSET + rng.normal(0, 2e-4, (n, 3))
    return true, pred, icp


def _rot_err(pred, true):
    return small_angle(np.einsum("nji,njk->nik", true[:, :3, :3], pred[:, :3, :3]))


def test_a_known_gyro_bias_is_found_from_the_icp_and_removed_on_the_chosen_axes():
    rng = np.random.default_rng(0)
    fit_true, _, fit_icp = _sequence(rng, 2000)           # fit pairs: another sequence, same sensors
    bias = fit_rotation_bias(fit_icp, fit_true, ["roll", "pitch"], warmup=50)
    assert np.allclose(bias.lidar_offset, ICP_OFFSET, atol=1.5e-5)
    true, pred, icp = _sequence(rng, 1500)
    before, after = _rot_err(pred, true)[50:], _rot_err(bias.correct(pred, icp), true)[50:]
    assert np.allclose(before.mean(0), BIAS, atol=3e-6)
    assert np.all(np.abs(after.mean(0)[:2]) < 1.5e-5)                    # roll, pitch: bias gone
    rms = lambda e: np.sqrt((e ** 2).mean(0))                            # noqa: E731
    assert np.all(rms(after[:, :2]) < 3e-5) and np.all(rms(before[:, :2]) > 4.4e-5)   # noise 2e-5 a pair
    assert np.allclose(after[:, 2], before[:, 2])                        # yaw left alone
    assert np.allclose(bias.correct(pred, icp)[:50], pred[:50])          # nothing before the warm-up
    assert np.allclose(bias.correct(pred, icp)[:, :3, 3], pred[:, :3, 3])  # translations untouched
    # causal: pair k's correction does not change when later pairs change
    cut = bias.correct(pred[:300], icp[:300])
    assert np.allclose(cut, bias.correct(pred, icp)[:300])
    assert np.allclose(RotationBias().correct(pred, icp), pred)          # inactive: identity


def test_streaming_estimate_equals_the_batch_one():
    rng = np.random.default_rng(1)
    true, pred, icp = _sequence(rng, 120)
    bias = RotationBias([0, 1, 2], ICP_OFFSET, warmup=10)
    stream = StreamingBias(bias)
    one = np.stack([stream.correct(pred[k], icp[k]) for k in range(len(pred))])
    assert np.abs(one - bias.correct(pred, icp)).max() < 1e-12
    stream.reset()
    assert np.allclose(stream.correct(pred[0], icp[0]), pred[0]) and stream.count == 1


def test_the_bias_travels_in_the_calibration_dict_and_bad_entries_are_refused():
    cal = Calibration(np.full(6, 2.0), rotation_bias=RotationBias([0, 1], ICP_OFFSET, 40))
    d = cal.to_dict()
    assert d["rotation_bias"] == {"axes": ["roll", "pitch"], "lidar_offset": list(ICP_OFFSET), "warmup": 40}
    back = Calibration.from_dict(d)
    assert back.rotation_bias.axes == [0, 1] and back.rotation_bias.warmup == 40
    assert np.allclose(back.rotation_bias.lidar_offset, ICP_OFFSET)
    assert not back.is_identity and not Calibration(rotation_bias=RotationBias([2])).is_identity
    assert not Calibration(icp_weights=[[0.0, 1.0, 0.0]] * 6).is_identity       # the map reads the ICP's sigma
    assert "rotation_bias" not in Calibration().to_dict() and Calibration.from_dict({}).is_identity
    rel = np.tile(np.eye(4), (3, 1, 1))
    assert back.correct(rel, None) is rel                               # ONNX / no prior: unchanged
    for bad in ({"axes": ["heading"]}, {"axes": ["roll"], "lidar_offset": [0, 0]},
                {"axes": ["roll"], "lidar_offset": [0, float("nan"), 0]}):
        with pytest.raises(ValueError, match="rotation_bias"):
            Calibration.from_dict(dict(d, rotation_bias=bad))


@pytest.fixture(scope="module")
def sim_data(tmp_path_factory):
    sim = pytest.importorskip("transfusionodom.sim.simulate", reason="simulator not available")
    out = tmp_path_factory.mktemp("sim") / "data"
    sim.simulate(out, seqs=("00", "01"), frames=14, seed=5, columns=512, workers=1)
    return out


def test_calibrate_module_fits_the_icp_offset_for_a_model_with_both_priors_only(sim_data, tmp_path):
    from transfusionodom.inference.calibrate import calibrate_module
    from transfusionodom.config import load_config
    from transfusionodom.inference.predict import Predictor, model_pair_fn, predict_dataset, predict_pairs, sequence_pairs
    from transfusionodom.training.module import OdometryModule

    torch.manual_seed(0)
    both = OdometryModule(load_config(TINY, ["model.lidar_prior=point_to_plane", "model.imu_prior=gyro"])).eval()
    pairs = sequence_pairs(both.cfg, {}, sim_data, ["00"], None, 1, False, False)["00"]
    cal = calibrate_module(both, pairs, ["00"])
    assert cal.rotation_bias.axes == [0, 1, 2]                  # calibration.bias_axes' default
    rel, s_raw, lidar = predict_pairs(pairs, model_pair_fn(both), progress=False, with_lidar=True)
    gt = np.concatenate([pairs[i]["f2f"].double().numpy()[None, 0] for i in range(len(pairs))])
    assert np.allclose(cal.rotation_bias.lidar_offset, (lidar["theta"] - small_angle(gt[:, :3, :3])).mean(0), atol=1e-7)
    # the trainer measures the ICP's offset without the network, on every pair: the same numbers
    from transfusionodom.inference.calibrate import icp_errors_by_sequence
    from transfusionodom.uncertainty.bias import rotation_offset

    c, n = rotation_offset(icp_errors_by_sequence(pairs, both.model.fov))
    assert n == len(pairs) and np.allclose(c, cal.rotation_bias.lidar_offset, atol=1e-7)
    moved = calibrate_module(both, pairs, ["00"], lidar_offset=c + 1e-3)
    assert np.allclose(moved.rotation_bias.lidar_offset, c + 1e-3)
    # the sigma map reads the ICP's Gauss-Newton sigmas (calibration.icp_feature)
    assert cal.needs_icp and np.asarray(cal.icp_weights).shape == (6, 3)
    with pytest.raises(ValueError, match="ICP"):
        cal.apply_log_var(np.zeros((2, 6)))
    # tfodom predict removes the estimate: the written trajectory is the corrected chain
    cal.rotation_bias.warmup = 3
    cal.warmup_scale = [2.0, 3.0, 4.0]                  # the first 3 pairs' rotation sigmas (fitted: 1-ish here)
    both.calibration = cal
    out = predict_dataset(both.cfg, {}, sim_data, ["00"], tmp_path / "p", model_pair_fn(both), progress=False,
                          calibration=cal)
    from transfusionodom import geometry
    from transfusionodom.io.formats import read_poses

    poses, _ = read_poses(out["00"])
    expect = cal.rotation_bias.correct(rel, lidar["theta"])
    assert np.abs(expect - rel).max() > 1e-6
    velo = geometry.velo_from_cam(poses, _tr(sim_data))
    written = np.einsum("nji,njk->nik", velo[:-1], velo[1:])        # R^T of pose k times pose k+1
    written[:, :3, 3] = np.einsum("nji,nj->ni", velo[:-1, :3, :3], velo[1:, :3, 3] - velo[:-1, :3, 3])
    assert np.abs(written[:, :3, :3] - expect[:, :3, :3]).max() < 1e-5
    # ... and the sigmas of the pairs before the estimate starts carry the warm-up factor
    from transfusionodom.inference.predict import read_sigmas

    ratio = read_sigmas(tmp_path / "p" / "00_sigma.txt") / np.exp(0.5 * cal.apply_log_var(s_raw, lidar["sigma"]))
    assert np.allclose(ratio[:3], [1, 1, 1, 2, 3, 4], rtol=1e-4) and np.allclose(ratio[3:], 1, rtol=1e-4)
    # the streaming Predictor applies the same estimate pair by pair
    from transfusionodom.io.sources import open_sequence

    seq = open_sequence("kitti", sim_data, "00")
    p = Predictor(both, precision="fp32")
    rels = []
    for i in range(len(seq)):
        t_prev = seq.times[i - 1] if i else -np.inf
        r = p.step(seq.scan(i), seq.imu[(seq.imu[:, 0] > t_prev) & (seq.imu[:, 0] <= seq.times[i])], seq.times[i])
        if i:
            rels.append(r.relative)
    assert p._bias.count == len(rels)
    # the streaming sigmas: the warm-up factor on the first 3 pairs only (a map without the ICP's sigma)
    p = Predictor(both, precision="fp32")
    p.calibration = Calibration(rotation_bias=cal.rotation_bias, warmup_scale=[2.0, 3.0, 4.0])
    p.reset()
    ratios = []
    for i in range(6):
        t_prev = seq.times[i - 1] if i else -np.inf
        r = p.step(seq.scan(i), seq.imu[(seq.imu[:, 0] > t_prev) & (seq.imu[:, 0] <= seq.times[i])], seq.times[i])
        if i:
            ratios.append(r.sigma / r.sigma_raw)
    assert np.allclose(ratios[:3], [1, 1, 1, 2, 3, 4], rtol=1e-5) and np.allclose(ratios[3:], 1, rtol=1e-5)
    # the causal IMU filter differs slightly from the offline one at the window ends (test_predict)
    assert np.abs(np.stack(rels)[:, :3, :3] - expect[:, :3, :3]).max() < 0.05
    # a model with the LiDAR prior alone gets no bias estimate
    lidar = OdometryModule(load_config(TINY, ["model.lidar_prior=point_to_plane"])).eval()
    alone = calibrate_module(lidar, pairs, ["00"])
    assert not alone.rotation_bias.active and alone.needs_icp


def _tr(data):
    from transfusionodom.inference.predict import _calib_tr

    return _calib_tr(data, "00")


def test_tfodom_calibrate_measures_the_icp_offset_on_the_offset_sequences(sim_data, tmp_path, capsys):
    from torch.utils.data import ConcatDataset

    from transfusionodom.inference.calibrate import icp_offsets
    from transfusionodom.cli import main
    from transfusionodom.config import load_config
    from transfusionodom.inference.predict import load_module, sequence_pairs
    from transfusionodom.training.module import OdometryModule

    torch.manual_seed(0)
    module = OdometryModule(load_config(TINY, ["model.lidar_prior=point_to_plane", "model.imu_prior=gyro"]))
    ckpt = tmp_path / "m.ckpt"
    torch.save({"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams)}, ckpt)
    assert main(["calibrate", "--checkpoint", str(ckpt), "--data", str(sim_data), "--seqs", "00",
                 "--offset-seqs", "00", "01", "--out", str(tmp_path / "c.ckpt")]) == 0
    assert "gyro bias estimated from the ICP on roll, pitch" in capsys.readouterr().out
    cal = load_module(tmp_path / "c.ckpt").calibration
    pairs = sequence_pairs(module.cfg, {}, sim_data, ["00", "01"], None, 1, False, False)
    both, _ = icp_offsets(ConcatDataset([pairs["00"], pairs["01"]]), module.model.fov)
    one, _ = icp_offsets(pairs["00"], module.model.fov)
    assert np.allclose(cal.rotation_bias.lidar_offset, both) and not np.allclose(both, one)
    assert cal.sequences == ["00"] and cal.pairs == len(pairs["00"])
    assert cal.sequence_var is None                  # two offset sequences: no spread between sequences


def test_the_shared_error_of_a_sequence_is_estimated_from_the_sequence_means():
    """Per-sequence mean errors drawn around a common offset: the spread between sequences less the
    means' sampling noise; about 0 where nothing removes the offset, about the pooled mean on the
    bias estimate's axes."""
    from transfusionodom.uncertainty.bias import rotation_offset, shared_error_var

    rng = np.random.default_rng(3)
    mu, tau, noise, n = np.array([-2e-3, 0, 0, 1e-5, 0, 0]), np.array([8e-4, 3e-4, 1e-4, 1e-5, 1.4e-5, 1e-5]), \
        np.array([4e-3, 2e-3, 4e-4, 4e-5, 4e-5, 8e-5]), 400
    stats = {}
    for q in range(300):
        e = mu + tau * rng.normal(size=6) + noise * rng.normal(size=(n, 6))
        stats[f"{q:03d}"] = (n, e.sum(0), (e ** 2).sum(0))
    about_zero = shared_error_var(stats)
    assert np.allclose(about_zero, mu ** 2 + tau ** 2, rtol=0.2)
    removed = shared_error_var(stats, removed=[0, 1, 2])
    assert np.allclose(removed[3:], tau[3:] ** 2, rtol=0.2) and np.allclose(removed[:3], about_zero[:3])
    assert np.allclose(rotation_offset(stats)[0], mu[3:], atol=2e-6) and rotation_offset(stats)[1] == 300 * n
    assert np.all(shared_error_var(dict(list(stats.items())[:2])) == 0)      # two sequences say nothing


def test_calibrate_module_fits_the_turn_term_on_the_turn_pairs_and_predict_applies_it(sim_data, tmp_path):
    """The turn term's kappa is the fit of the turn pairs' errors against the first map, the map is refitted
    with the term's variance taken out, and tfodom predict and the streaming Predictor add (kappa psi)^2
    with the pair's predicted yaw."""
    from transfusionodom.inference.calibrate import calibrate_module, pair_errors_and_sigmas
    from transfusionodom.uncertainty.calibration import fit_calibration
    from transfusionodom.inference.predict import Predictor, predict_dataset, read_sigmas, sequence_pairs
    from transfusionodom.inference.predict import model_pair_fn, predict_pairs
    from transfusionodom.training.module import OdometryModule
    from transfusionodom.config import load_config
    from transfusionodom.uncertainty.turn_rate import fit_turn_scale, pair_yaw, turn_var

    torch.manual_seed(1)
    both = OdometryModule(load_config(TINY, ["model.lidar_prior=point_to_plane", "model.imu_prior=gyro",
                                             "calibration.bins=2"])).eval()
    pairs = sequence_pairs(both.cfg, {}, sim_data, ["00", "01"], None, 1, False, False)
    cal = calibrate_module(both, pairs["00"], ["00"], turn_pairs=pairs["01"])
    e, sig, bias, icp, warm, yaw = pair_errors_and_sigmas(both, pairs["00"], bias_axes=[0, 1, 2])
    first = fit_calibration(e, sig, "isotonic", bins=2, icp_sigmas=icp, warm=warm, warm_axes=bias.axes)
    et, st, _, it, wt, yt = pair_errors_and_sigmas(both, pairs["01"], bias_axes=[0, 1, 2],
                                                   lidar_offset=cal.rotation_bias.lidar_offset)
    kappa = fit_turn_scale(et, np.exp(first.apply_log_var(2 * np.log(st), it, wt)), yt, [3, 4, 5])
    assert kappa[:3].tolist() == [0.0, 0.0, 0.0]
    if not np.any(kappa > 0):   # an untrained model's errors need not grow with the yaw: no term then
        assert cal.turn_scale is None
        cal.turn_scale = [0.0, 0.0, 0.0, 0.0, 0.0, 0.3]                  # check the application below anyway
    else:
        assert np.allclose(cal.turn_scale, kappa)
        again = fit_calibration(e, sig, "isotonic", bins=2, icp_sigmas=icp, warm=warm, warm_axes=bias.axes,
                                explained=turn_var(kappa, yaw))
        assert np.allclose(np.concatenate(cal.log_sigma), np.concatenate(again.log_sigma))
    both.calibration = cal
    predict_dataset(both.cfg, {}, sim_data, ["00"], tmp_path / "p", model_pair_fn(both), progress=False,
                    calibration=cal)
    rel, s_raw, lidar = predict_pairs(pairs["00"], model_pair_fn(both), progress=False, with_lidar=True)
    rel = cal.correct(rel, lidar["theta"])
    expect = np.exp(0.5 * cal.apply_log_var(s_raw, lidar["sigma"], cal.warm_rows(len(rel)), pair_yaw(rel)))
    assert np.allclose(read_sigmas(tmp_path / "p" / "00_sigma.txt"), expect, rtol=1e-4)
    assert np.all(expect[:, 5] ** 2 >= np.exp(cal.apply_log_var(s_raw, lidar["sigma"], cal.warm_rows(len(rel)),
                                                               np.zeros(len(rel))))[:, 5] * (1 - 1e-9))
    # the streaming Predictor: sigma^2 = (map, warm-up) + (kappa psi)^2 with the corrected pair's yaw
    from transfusionodom.uncertainty.calibration import Calibration
    from transfusionodom.io.sources import open_sequence

    seq = open_sequence("kitti", sim_data, "00")
    p = Predictor(both, precision="fp32")
    p.calibration = Calibration(rotation_bias=cal.rotation_bias, turn_scale=[0.0, 0.0, 0.0, 0.0, 0.1, 0.5])
    p.reset()
    for i in range(5):
        t_prev = seq.times[i - 1] if i else -np.inf
        r = p.step(seq.scan(i), seq.imu[(seq.imu[:, 0] > t_prev) & (seq.imu[:, 0] <= seq.times[i])], seq.times[i])
        if i:
            k = np.array([0.0, 0.0, 0.0, 0.0, 0.1, 0.5])
            assert np.allclose(r.sigma ** 2, r.sigma_raw ** 2 + (k * pair_yaw(r.relative)) ** 2, rtol=1e-6)


def test_turn_pairs_among_the_calibration_pairs_are_read_from_them_not_predicted_again(sim_data, monkeypatch):
    """fit_on=train+val: the turn pairs (training sequences) are rows of the calibration pairs, and the
    calibration is the one fitted with them predicted apart, with one prediction pass fewer."""
    from torch.utils.data import ConcatDataset

    import transfusionodom.inference.calibrate as C
    from transfusionodom.config import load_config
    from transfusionodom.inference.predict import sequence_pairs
    from transfusionodom.training.module import OdometryModule

    torch.manual_seed(2)
    both = OdometryModule(load_config(TINY, ["model.lidar_prior=point_to_plane", "model.imu_prior=gyro",
                                             "calibration.bins=2"])).eval()
    pairs = sequence_pairs(both.cfg, {}, sim_data, ["00", "01"], None, 1, False, False)
    pooled = ConcatDataset([ConcatDataset([pairs["01"]]), pairs["00"]])
    assert C.rows_within(pooled, pairs["01"]).tolist() == list(range(len(pairs["01"])))
    assert C.rows_within(pooled, ConcatDataset([pairs["00"]])).tolist() == list(range(len(pairs["01"]), len(pooled)))
    assert C.rows_within(pairs["00"], pairs["01"]) is None
    offset = np.array([1e-5, -2e-5, 0.0])
    calls = []
    real = C.pair_errors_and_sigmas
    monkeypatch.setattr(C, "pair_errors_and_sigmas", lambda *a, **k: calls.append(1) or real(*a, **k))
    apart = C.calibrate_module(both, pooled, ["01", "00"], lidar_offset=offset,
                               turn_pairs=ConcatDataset([pairs["01"]]))
    assert len(calls) == 1
    monkeypatch.setattr(C, "rows_within", lambda p, s: None)                  # the old path: predicted apart
    old = C.calibrate_module(both, pooled, ["01", "00"], lidar_offset=offset, turn_pairs=ConcatDataset([pairs["01"]]))
    assert len(calls) == 3
    assert apart.turn_scale == old.turn_scale
    assert np.allclose(np.concatenate(apart.log_sigma), np.concatenate(old.log_sigma))


def test_train_plus_val_measures_the_icp_offsets_in_the_calibration_pass(sim_data, tmp_path, monkeypatch):
    """calibrate_run with the offset pairs inside the calibration pairs: no icp_offsets pass, and the
    stored offset, sequence_var and map are the ones of the separate pass; the second checkpoint reuses them."""
    from torch.utils.data import ConcatDataset

    import transfusionodom.inference.calibrate as B
    from transfusionodom.inference.calibrate import calibrate_module, calibrate_run
    from transfusionodom.config import load_config
    from transfusionodom.inference.predict import sequence_pairs
    from transfusionodom.training.module import OdometryModule

    torch.manual_seed(3)
    both = OdometryModule(load_config(TINY, ["model.lidar_prior=point_to_plane", "model.imu_prior=gyro",
                                             "calibration.bins=2", "calibration.turn_axes=[]"])).eval()
    seqs = ["00", "01"]
    pairs = sequence_pairs(both.cfg, {}, sim_data, seqs, None, 1, False, False)
    pooled = ConcatDataset([pairs[s] for s in seqs])
    c, spread = B.icp_offsets(pooled, both.model.fov, ["roll", "pitch", "yaw"])
    # the ICP the model runs gives icp_errors_by_sequence's sums, translation and rotation
    from transfusionodom.inference.calibrate import pair_errors_and_sigmas

    stats = {}
    pair_errors_and_sigmas(both, pooled, icp_stats=stats)
    ref = B.icp_errors_by_sequence(pooled, both.model.fov)
    assert sorted(stats) == sorted(ref) == seqs
    for q in seqs:
        assert stats[q][0] == ref[q][0]
        assert np.allclose(stats[q][1], ref[q][1], rtol=1e-4, atol=1e-7)
        assert np.allclose(stats[q][2], ref[q][2], rtol=1e-3, atol=1e-12)
    apart = calibrate_module(both, pooled, seqs, lidar_offset=c, sequence_var=spread)
    ck = tmp_path / "run" / "checkpoints"
    ck.mkdir(parents=True)
    for name in ("best.ckpt", "last.ckpt"):
        torch.save({"state_dict": both.state_dict(), "hyper_parameters": dict(both.hparams)}, ck / name)
    monkeypatch.setattr(B, "load_module", lambda path: both)
    monkeypatch.setattr(B, "icp_offsets", lambda *a, **k: pytest.fail("a second ICP pass"))
    done = calibrate_run(tmp_path / "run", pooled, seqs, offset_pairs=pooled)
    for name in ("best.ckpt", "last.ckpt"):
        got = done[name]
        assert np.allclose(got["rotation_bias"]["lidar_offset"], c, rtol=1e-4, atol=1e-9)
        assert spread is None and "sequence_var" not in got        # two sequences: no spread either way
        assert np.allclose(np.concatenate(got["log_sigma"]), np.concatenate(apart.log_sigma), atol=1e-6)
