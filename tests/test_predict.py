"""Prediction: dataset -> KITTI poses + sigmas -> evaluate round trip, the CLI, and the streaming API."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from transfusionodom import geometry
from transfusionodom.cli import main
from transfusionodom.config import load_config
from transfusionodom.io.formats import read_poses
from transfusionodom.evaluation.metrics import evaluate_sequence
from transfusionodom.inference.predict import (Predictor, model_pair_fn, predict_dataset, read_sigmas)
from transfusionodom.training.module import OdometryModule

ROOT = Path(__file__).resolve().parents[1]
TINY = ROOT / "configs" / "tiny.yaml"
FRAMES = 12


@pytest.fixture(scope="module")
def sim_data(tmp_path_factory):
    sim = pytest.importorskip("transfusionodom.sim.simulate", reason="simulator not available")
    out = tmp_path_factory.mktemp("sim") / "data"
    sim.simulate(out, seqs=("00",), frames=FRAMES, seed=3, columns=512, workers=1)
    return out


def tiny(*over):
    return load_config(TINY, list(over))


def oracle(batch):
    """A 'perfect' predictor: the ground-truth relative pose of each pair, sigma = 1."""
    T = batch["f2f"].flatten(0, 1).double()  # (B, 4, 4)
    return T, torch.zeros(T.shape[0], 6)


def test_predict_evaluate_round_trip_with_perfect_predictor(sim_data, tmp_path):
    cfg = tiny()
    written = predict_dataset(cfg, {}, sim_data, ["00"], tmp_path / "pred", oracle, batch_size=5, progress=False)
    pred, _ = read_poses(written["00"])
    gt, _ = read_poses(sim_data / "poses" / "00.txt")  # cam0 frame
    assert pred.shape == gt.shape == (FRAMES, 4, 4)
    assert np.abs(pred - gt).max() < 1e-4  # float32 GT pairs chained, back in cam0 with Tr
    m = evaluate_sequence(gt, pred)
    assert m["ate_rmse"] < 1e-4 and m["rpe_trans_mean"] < 1e-4
    sig_path = tmp_path / "pred" / "00_sigma.txt"
    assert sig_path.read_text().startswith("# ")
    assert "sigma_roll[rad]" in sig_path.read_text()
    sig = read_sigmas(sig_path)
    assert sig.shape == (FRAMES - 1, 6) and np.allclose(sig, 1.0)


def test_cli_predict_writes_trajectory_and_refuses_bad_checkpoint(sim_data, tmp_path, capsys):
    module = OdometryModule(tiny())
    ckpt = tmp_path / "m.ckpt"
    torch.save({"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams)}, ckpt)
    out = tmp_path / "pred"
    rc = main(["predict", "--checkpoint", str(ckpt), "--data", str(sim_data), "--seqs", "00",
               "--out", str(out), "--batch-size", "4"])
    assert rc == 0
    poses, _ = read_poses(out / "00.txt")
    assert poses.shape == (FRAMES, 4, 4) and np.allclose(poses[0], np.eye(4), atol=1e-9)
    sig = read_sigmas(out / "00_sigma.txt")
    assert sig.shape == (FRAMES - 1, 6) and np.isfinite(sig).all() and (sig > 0).all()
    bad = tmp_path / "bad.ckpt"
    bad.write_bytes(b"not a checkpoint")
    assert main(["predict", "--checkpoint", str(bad), "--data", str(sim_data), "--seqs", "00",
                 "--out", str(tmp_path / "p2")]) == 2
    assert "cannot read checkpoint" in capsys.readouterr().err
    assert not (tmp_path / "p2").exists()


def test_streaming_predictor_matches_batched_prediction(sim_data, tmp_path):
    from transfusionodom.io.sources import open_sequence

    for mods in (["vertex", "normal"], ["vertex", "normal", "imu"]):
        cfg = tiny(f"data.modalities=[{','.join(mods)}]")
        torch.manual_seed(0)
        module = OdometryModule(cfg).eval()
        written = predict_dataset(cfg, {}, sim_data, ["00"], tmp_path / "b", model_pair_fn(module), progress=False)
        seq = open_sequence("kitti", sim_data, "00")
        p = Predictor(module, precision="fp32")   # as model_pair_fn's default, on every CPU
        rels, sigmas = [], []
        for i in range(len(seq)):
            t_prev = seq.times[i - 1] if i else -np.inf
            imu = seq.imu[(seq.imu[:, 0] > t_prev) & (seq.imu[:, 0] <= seq.times[i])]
            r = p.step(seq.scan(i), imu, seq.times[i])
            if i == 0:
                assert r.sigma is None and np.allclose(r.pose, np.eye(4))
                continue
            assert r.imu_valid or "imu" not in mods
            rels.append(r.relative)
            sigmas.append(r.sigma)
        batch_sig = read_sigmas(tmp_path / "b" / "00_sigma.txt")
        stream_poses = geometry.cam_from_velo(geometry.chain(np.stack(rels)), seq.Tr)
        batch_poses, _ = read_poses(written["00"])
        if mods == ["vertex", "normal"]:  # same maps -> same numbers
            assert np.abs(stream_poses - batch_poses).max() < 1e-5
            assert np.allclose(np.stack(sigmas), batch_sig, rtol=1e-4)
        else:  # the causal IMU filter differs slightly from the offline one at the window ends
            assert np.abs(stream_poses - batch_poses).max() < 0.05
            assert np.allclose(np.stack(sigmas), batch_sig, rtol=0.05)


def test_bench_checkpoint_measures_bf16_against_fp32_on_real_pairs(sim_data, tmp_path, capsys):
    from transfusionodom.bench.model import bf16_accuracy

    torch.manual_seed(0)
    module = OdometryModule(tiny())
    # a head with a real motion scale, as a trained model has: ~1 m forward, ~0.01 rad yaw
    module.model.head.set_prior(torch.tensor([0.8, 0.0, 0.0]), torch.tensor([0.0, 0.0, 0.01]),
                                None, torch.tensor([0.3, 0.01, 0.01]), torch.tensor([1e-3, 1e-3, 5e-3]))
    ckpt = tmp_path / "m.ckpt"
    torch.save({"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams)}, ckpt)
    lines = []
    res = bf16_accuracy(str(ckpt), str(sim_data), ["00"], pairs=7, log=lines.append)
    assert res["pairs"] == 7
    # bf16 rounds (relative error > 0) but stays far below the motion itself
    assert 0 < res["translation_relative_error"] < 0.05
    assert 0 <= res["rotation_relative_error"] < 0.5
    # the untrained model is far from the ground truth, and the report says so for scale
    assert res["fp32_translation_error_vs_gt"] > res["translation_relative_error"]
    assert "bf16 vs fp32 on 7 pairs" in lines[0]
    # the CLI refuses a checkpoint without data, one line, exit 2
    assert main(["bench", "--what", "model", "--checkpoint", str(ckpt)]) == 2
    assert "--checkpoint needs --data" in capsys.readouterr().err


def test_bf16_fast_path_predicts_the_fp32_trajectory(sim_data, tmp_path):
    torch.manual_seed(0)
    module = OdometryModule(tiny())
    module.model.head.set_prior(torch.tensor([0.8, 0.0, 0.0]), torch.tensor([0.0, 0.0, 0.01]),
                                None, torch.tensor([0.3, 0.01, 0.01]), torch.tensor([1e-3, 1e-3, 5e-3]))
    module.eval()
    a = predict_dataset(module.cfg, {}, sim_data, ["00"], tmp_path / "a", model_pair_fn(module), progress=False)
    b = predict_dataset(module.cfg, {}, sim_data, ["00"], tmp_path / "b", model_pair_fn(module, precision="bf16"),
                        progress=False)
    pa, _ = read_poses(a["00"])
    pb, _ = read_poses(b["00"])
    # ~9 m travelled; bf16 rounding moves the end by millimetres, not by the motion itself
    assert np.abs(pa[-1, :3, 3]).max() > 1.0
    assert 0 < np.abs(pa - pb).max() < 0.02 * np.linalg.norm(pa[-1, :3, 3])
    with pytest.raises(Exception, match="fp32 or bf16"):
        model_pair_fn(module, precision="fp16")


def test_calibrate_then_predict_writes_calibrated_sigmas_and_covariances(sim_data, tmp_path, capsys):
    from transfusionodom.uncertainty import covariance
    from transfusionodom.inference.calibrate import write_calibrated
    from transfusionodom.uncertainty.calibration import Calibration

    torch.manual_seed(0)
    module = OdometryModule(tiny())
    ckpt = tmp_path / "m.ckpt"
    torch.save({"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams)}, ckpt)
    # tfodom calibrate on the (only) sequence: a calibrated copy, the source untouched
    assert main(["calibrate", "--checkpoint", str(ckpt), "--data", str(sim_data), "--seqs", "00",
                 "--out", str(tmp_path / "c.ckpt"), "--method", "variance_scale"]) == 0
    assert "calibrated" in capsys.readouterr().out
    k_fit = torch.load(tmp_path / "c.ckpt", weights_only=True)["calibration"]["variance_scale"]
    assert "calibration" not in torch.load(ckpt, weights_only=True)
    # k = mean(e^2 / sigma^2) on that sequence: the calibrated sigmas meet the errors there
    assert main(["predict", "--checkpoint", str(tmp_path / "c.ckpt"), "--data", str(sim_data), "--seqs", "00",
                 "--out", str(tmp_path / "p"), "--precision", "fp32"]) == 0
    raw, cal = read_sigmas(tmp_path / "p" / "00_sigma_raw.txt"), read_sigmas(tmp_path / "p" / "00_sigma.txt")
    assert np.allclose(cal / raw, np.sqrt(k_fit), rtol=1e-5)
    from transfusionodom.interpret.uncertainty import relative_errors

    gt, _ = read_poses(sim_data / "poses" / "00.txt")
    pred, _ = read_poses(tmp_path / "p" / "00.txt")
    Tr = geometry_tr(sim_data)
    e = relative_errors(geometry.velo_from_cam(pred, Tr), geometry.velo_from_cam(gt, Tr))
    assert np.allclose(np.mean(e**2 / cal**2, 0), 1.0, rtol=1e-3)
    # the covariance files hold the calibrated variances and a growing position sigma
    C = covariance.read_pair_cov(tmp_path / "p" / "00_cov.txt")
    assert np.allclose(np.diagonal(C, axis1=1, axis2=2), cal**2, rtol=1e-5)
    P = covariance.read_traj_cov(tmp_path / "p" / "00_traj_cov.txt")
    ps = covariance.read_traj_sigma(tmp_path / "p" / "00_traj_sigma.txt")
    assert P.shape == (FRAMES, 6, 6) and ps.shape == (FRAMES, 4) and np.all(ps[0] == 0)
    assert np.all(np.diff(ps[:, 3]) > 0)
    # the default method (isotonic): predict writes the raw sigmas through the stored map
    assert main(["calibrate", "--checkpoint", str(ckpt), "--data", str(sim_data), "--seqs", "00",
                 "--out", str(tmp_path / "iso.ckpt"), "--bins", "2"]) == 0
    assert "isotonic" in capsys.readouterr().out
    iso = Calibration.from_dict(torch.load(tmp_path / "iso.ckpt", weights_only=True)["calibration"])
    assert iso.method == "isotonic"
    assert main(["predict", "--checkpoint", str(tmp_path / "iso.ckpt"), "--data", str(sim_data), "--seqs", "00",
                 "--out", str(tmp_path / "q"), "--precision", "fp32"]) == 0
    raw_q, cal_q = read_sigmas(tmp_path / "q" / "00_sigma_raw.txt"), read_sigmas(tmp_path / "q" / "00_sigma.txt")
    assert np.allclose(raw_q, raw, rtol=1e-5)
    assert np.allclose(cal_q, np.exp(0.5 * iso.apply_log_var(np.log(raw_q**2))), rtol=1e-5)
    C = covariance.read_pair_cov(tmp_path / "q" / "00_cov.txt")
    assert np.allclose(np.diagonal(C, axis1=1, axis2=2), cal_q**2, rtol=1e-5)
    assert main(["calibrate", "--checkpoint", str(ckpt), "--data", str(sim_data), "--seqs", "00",
                 "--bins", "0"]) == 2
    # the streaming Predictor applies the same calibration
    write_calibrated(ckpt, Calibration(np.full(6, 4.0)), tmp_path / "four.ckpt")
    p = Predictor.from_checkpoint(tmp_path / "four.ckpt", precision="fp32")
    from transfusionodom.io.sources import open_sequence

    seq = open_sequence("kitti", sim_data, "00")
    p.step(seq.scan(0), seq.imu[seq.imu[:, 0] <= seq.times[0]], seq.times[0])
    r = p.step(seq.scan(1), seq.imu[(seq.imu[:, 0] > seq.times[0]) & (seq.imu[:, 0] <= seq.times[1])], seq.times[1])
    assert np.allclose(r.sigma, 2.0 * r.sigma_raw) and r.covariance.shape == (6, 6)
    assert np.all(np.diag(r.covariance) > 0)
    p = Predictor.from_checkpoint(tmp_path / "iso.ckpt", precision="fp32")
    p.step(seq.scan(0), seq.imu[seq.imu[:, 0] <= seq.times[0]], seq.times[0])
    r = p.step(seq.scan(1), seq.imu[(seq.imu[:, 0] > seq.times[0]) & (seq.imu[:, 0] <= seq.times[1])], seq.times[1])
    assert np.allclose(r.sigma, np.exp(0.5 * iso.apply_log_var(np.log(r.sigma_raw**2))))
    assert not np.allclose(r.sigma, r.sigma_raw)


def geometry_tr(data):
    from transfusionodom.io.formats import read_calib

    return read_calib(data / "sequences" / "00" / "calib.txt")["Tr"]


# --------------------------------------------------------------------------- --priors-only


@pytest.fixture(scope="module")
def fake_data(tmp_path_factory):
    """A fake KITTI drive (ray-cast walls, OXTS IMU; tests/fake_kitti.py): no simulator needed."""
    from fake_kitti import make_kitti

    return make_kitti(tmp_path_factory.mktemp("fake") / "data", seqs=("00",), n=10)


def _prior_model(modalities=("vertex", "normal", "imu"), gyro=True, seed=0):
    """A tiny model with the demo's priors, non-trivial means, gains and decoders (as a trained one has)."""
    over = [f"data.modalities=[{','.join(modalities)}]", "model.lidar_prior=point_to_plane",
            f"model.imu_prior={'gyro' if gyro else 'none'}"]
    torch.manual_seed(seed)
    module = OdometryModule(tiny(*over))
    head = module.model.head
    head.set_prior(torch.tensor([0.8, 0.02, -0.01]), torch.tensor([0.001, -0.002, 0.01]), None,
                   torch.tensor([0.3, 0.05, 0.02]), torch.tensor([1e-3, 1e-3, 5e-3]))
    with torch.no_grad():
        head.prior_gain.copy_(torch.linspace(0.6, 1.2, len(head.prior_axes)))
        for dec in (head.translation, head.rotation):      # a learned correction far from zero
            dec.weight.normal_(0.0, 0.2)
            dec.bias.normal_(0.0, 0.5)
    return module.eval()


def _hand_prior_poses(module, batch) -> torch.Tensor:
    """mean + sum_j gain_j (prior_j - mean of its axis), per output axis, as poses (B, 4, 4) float64."""
    from transfusionodom.training.module import flatten_inputs

    head = module.model.head
    with torch.no_grad():
        pri = module.model.motion_priors(flatten_inputs(batch["inputs"]))
    cols = torch.cat([pri[k] for k in ("lidar_prior", "gyro_prior") if k in pri], dim=1).double()
    mean = torch.cat([head.t_mean, head.r_mean]).double()
    y = mean.repeat(len(cols), 1)
    for j, a in enumerate(head.prior_axes):
        y[:, a] += float(head.prior_gain[j]) * (cols[:, j] - mean[a])
    return geometry.pose_from_representation(y[:, :3], y[:, 3:], module.criterion.cfg.f2f_rotation)


def test_priors_only_predicts_the_heads_gained_priors_computed_by_hand(fake_data):
    from torch.utils.data import DataLoader

    from transfusionodom.data.windows import collate_windows
    from transfusionodom.inference.runner import sequence_pairs

    module = _prior_model()
    assert len(module.model.head.prior_axes) == 9          # ICP (6 axes) + gyro (3)
    pairs = sequence_pairs(module.cfg, {}, fake_data, ["00"], progress=False)["00"]
    batch = next(iter(DataLoader(pairs, batch_size=5, collate_fn=collate_windows)))
    T_prior, s_prior, icp = model_pair_fn(module, precision="fp32", priors_only=True)(batch)
    T_full, s_full, _ = model_pair_fn(module, precision="fp32")(batch)
    hand = _hand_prior_poses(module, batch)
    assert np.abs(T_prior.numpy() - hand.numpy()).max() < 1e-6
    # the decoders' correction is large here, so the full prediction is elsewhere; the sigmas are the same
    assert np.abs(T_full.numpy()[:, :3, 3] - hand.numpy()[:, :3, 3]).max() > 0.05
    assert torch.allclose(s_prior, s_full) and icp is not None
    # the switch is the pair function's: the module itself still predicts with its decoders
    assert module.model.head.priors_only is False
    assert torch.allclose(model_pair_fn(module, precision="fp32")(batch)[0], T_full)


def test_streaming_predictor_priors_only_matches_the_batch_path(fake_data, tmp_path):
    from transfusionodom.io.sources import open_sequence

    module = _prior_model(("vertex", "normal"), gyro=False)     # LiDAR-only: the maps are the same both ways
    batch_dir = tmp_path / "b"
    written = predict_dataset(module.cfg, {}, fake_data, ["00"], batch_dir,
                              model_pair_fn(module, precision="fp32", priors_only=True), progress=False)
    seq = open_sequence("kitti", fake_data, "00")
    rels = {}
    for only in (True, False):
        p = Predictor(module, precision="fp32", priors_only=only)
        rels[only] = [p.step(seq.scan(i), None, seq.times[i]).relative for i in range(len(seq))][1:]
    stream = geometry.cam_from_velo(geometry.chain(np.stack(rels[True])), seq.Tr)
    batch, _ = read_poses(written["00"])
    assert np.abs(stream - batch).max() < 1e-5
    assert np.abs(np.stack(rels[True]) - np.stack(rels[False])).max() > 0.05


def test_priors_only_is_refused_for_a_model_without_a_prior(fake_data, tmp_path, capsys):
    from transfusionodom.errors import UserError

    torch.manual_seed(0)
    plain = OdometryModule(tiny())
    assert not plain.model.head.prior
    with pytest.raises(UserError, match="no prior"):
        model_pair_fn(plain, priors_only=True)
    with pytest.raises(UserError, match="no prior"):
        Predictor(plain, priors_only=True)
    ckpt = tmp_path / "plain.ckpt"
    torch.save({"state_dict": plain.state_dict(), "hyper_parameters": dict(plain.hparams)}, ckpt)
    out = tmp_path / "pred"
    capsys.readouterr()
    assert main(["predict", "--checkpoint", str(ckpt), "--data", str(fake_data), "--seqs", "00", "--out", str(out),
                 "--priors-only"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "no prior" in err and "plain.ckpt" in err
    assert not out.exists()
    # a model with priors: the CLI writes the priors-alone trajectory, not the full one
    module = _prior_model()
    ckpt = tmp_path / "prior.ckpt"
    torch.save({"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams)}, ckpt)
    for flag, sub in ((["--priors-only"], "p"), ([], "f")):
        assert main(["predict", "--checkpoint", str(ckpt), "--data", str(fake_data), "--seqs", "00",
                     "--out", str(tmp_path / sub), "--precision", "fp32", *flag]) == 0
    ref = predict_dataset(module.cfg, {}, fake_data, ["00"], tmp_path / "ref",
                          model_pair_fn(module, precision="fp32", priors_only=True), progress=False)
    p, f, r = (read_poses(tmp_path / d / "00.txt")[0] for d in ("p", "f", "ref"))
    assert np.abs(p - r).max() < 1e-6 and np.abs(p - f).max() > 0.05


def test_one_pass_writes_a_model_and_its_priors_alone_as_two_passes_do(fake_data, tmp_path):
    """predict_dataset(priors_out=...) with model_pair_fn(with_priors_only=True): the model's files and the
    priors-alone files of one forward pass equal those of the full and the --priors-only passes."""
    module = _prior_model(seed=2)
    kw = dict(progress=False)
    predict_dataset(module.cfg, {}, fake_data, ["00"], tmp_path / "full1",
                    model_pair_fn(module, with_priors_only=True), priors_out=tmp_path / "prior1", **kw)
    predict_dataset(module.cfg, {}, fake_data, ["00"], tmp_path / "full2", model_pair_fn(module), **kw)
    predict_dataset(module.cfg, {}, fake_data, ["00"], tmp_path / "prior2", model_pair_fn(module, priors_only=True),
                    **kw)
    for one, two in (("full1", "full2"), ("prior1", "prior2")):
        names = sorted(p.name for p in (tmp_path / one).iterdir() if p.is_file())
        assert names == sorted(p.name for p in (tmp_path / two).iterdir() if p.is_file()) and "00.txt" in names
        a, _ = read_poses(tmp_path / one / "00.txt")
        b, _ = read_poses(tmp_path / two / "00.txt")
        assert np.abs(a - b).max() < 1e-9
        assert (tmp_path / one / "00_sigma.txt").read_text() == (tmp_path / two / "00_sigma.txt").read_text()
    full, _ = read_poses(tmp_path / "full1" / "00.txt")
    prior, _ = read_poses(tmp_path / "prior1" / "00.txt")
    assert np.abs(full - prior).max() > 0.05            # the decoders' correction is large in this model


def test_one_pass_priors_alone_of_a_model_with_the_gyro_prior_only(fake_data, tmp_path):
    """An IMU-only model (gyro prior, no ICP): the one pass writes its priors alone too, as --priors-only does."""
    torch.manual_seed(3)
    module = OdometryModule(tiny("data.modalities=[imu]", "model.imu_prior=gyro")).eval()
    predict_dataset(module.cfg, {}, fake_data, ["00"], tmp_path / "full", model_pair_fn(module, with_priors_only=True),
                    priors_out=tmp_path / "prior1", progress=False)
    predict_dataset(module.cfg, {}, fake_data, ["00"], tmp_path / "prior2", model_pair_fn(module, priors_only=True),
                    progress=False)
    a, _ = read_poses(tmp_path / "prior1" / "00.txt")
    b, _ = read_poses(tmp_path / "prior2" / "00.txt")
    assert np.abs(a - b).max() < 1e-9


def test_compiled_streaming_predictor_gives_the_eager_poses_and_keeps_its_graph_across_reset(fake_data):
    from transfusionodom.io.sources import open_sequence

    module = _prior_model(("vertex", "normal"), gyro=False)
    seq = open_sequence("kitti", fake_data, "00")
    n = min(len(seq), 4)
    eager = Predictor(module, precision="fp32")
    compiled = Predictor(module, precision="fp32", compile=True)
    assert compiled._fn.model is not module.model                # the network runs through torch.compile
    runs = []
    for p in (eager, compiled, compiled):                          # the compiled one twice: reset keeps its graph
        p.reset()
        runs.append([p.step(seq.scan(i), None, seq.times[i]) for i in range(n)])
    for other in runs[1:]:   # float32 kernels fused differently: a few 1e-6 m over 3 pairs
        assert np.abs(np.stack([r.pose for r in other]) - np.stack([r.pose for r in runs[0]])).max() < 1e-5
        assert np.allclose(np.stack([r.sigma for r in other[1:]]), np.stack([r.sigma for r in runs[0][1:]]), rtol=1e-5)
    assert np.abs(runs[0][-1].pose[:3, 3]).max() > 1e-3          # it moved: the comparison is not of identities
