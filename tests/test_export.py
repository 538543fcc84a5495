"""tfodom export: ONNX outputs equal PyTorch's; predict --onnx and Predictor.from_onnx run it; user errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("onnxruntime", reason="the onnx extra is not installed (pip install -e '.[onnx]')")

from transfusionodom.cli import main  # noqa: E402
from transfusionodom.io.formats import read_poses  # noqa: E402
from transfusionodom.inference.predict import read_sigmas  # noqa: E402


@pytest.fixture
def exported(tiny_checkpoint, tmp_path):
    root, ckpt = tiny_checkpoint
    out = tmp_path / "onnx"
    rc = main(["export", "--checkpoint", str(ckpt), "--out", str(out), "--data", str(root), "--seq", "0",
               "--pairs", "8", "--batch-size", "3"])
    assert rc == 0
    return root, ckpt, out


def test_export_writes_onnx_that_matches_pytorch_within_1e4(exported):
    from transfusionodom.inference.export import OnnxModel
    from transfusionodom.model.info import example_inputs
    from transfusionodom.inference.predict import load_module

    root, ckpt, out = exported
    info = json.loads((out / "export.json").read_text())
    assert info["pairs"] == 8 and info["within_tolerance"]
    assert set(info["max_abs_diff"]) == {"translation", "rotation", "log_var"}
    assert all(0 <= v <= 1e-4 for v in info["max_abs_diff"].values())
    assert info["pairs_per_s"]["pytorch"] > 0 and info["pairs_per_s"]["onnxruntime"] > 0
    assert info["compared_on"].endswith("sequence 00")
    # the batch axis is dynamic (traced at 2, run at 5) and the config travels in the metadata
    onnx_model = OnnxModel(out / "model.onnx")
    module = load_module(ckpt)
    assert onnx_model.input_names == list(module.cfg.data.modalities)
    x = example_inputs(module.cfg, batch=5)
    got = onnx_model(x)
    with torch.no_grad():
        ref = module.model(x)
    for k in ("translation", "rotation", "log_var"):
        assert got[k].shape == ref[k].shape
        assert (got[k] - ref[k]).abs().max() < 1e-4
    assert not list(out.glob(".*"))      # no temporary files left


def predict_both_ways(root, ckpt, onnx, tmp_path) -> tuple[Path, Path]:
    """``tfodom predict`` of sequence 00 with the checkpoint (fp32) and with its ONNX export: the two
    prediction folders."""
    a, b = tmp_path / "pt", tmp_path / "ort"
    assert main(["predict", "--checkpoint", str(ckpt), "--precision", "fp32", "--data", str(root), "--seqs", "00",
                 "--out", str(a)]) == 0
    assert main(["predict", "--onnx", str(onnx), "--data", str(root), "--seqs", "00", "--out", str(b)]) == 0
    return a, b


def test_predict_onnx_gives_the_pytorch_trajectory(exported, tmp_path):
    root, ckpt, out = exported
    a, b = predict_both_ways(root, ckpt, out / "model.onnx", tmp_path)
    pa, _ = read_poses(a / "00.txt")
    pb, _ = read_poses(b / "00.txt")
    assert pa.shape == pb.shape == (14, 4, 4)
    assert np.abs(pa - pb).max() < 1e-4
    assert np.allclose(read_sigmas(a / "00_sigma.txt"), read_sigmas(b / "00_sigma.txt"), rtol=1e-4)


def test_streaming_predictor_runs_the_onnx_model(exported):
    from transfusionodom.io.sources import open_sequence
    from transfusionodom.inference.predict import Predictor, load_module

    root, ckpt, out = exported
    module = load_module(ckpt)
    seq = open_sequence("kitti", root, "00", imu_source="mat")
    ort, pt = Predictor.from_onnx(out / "model.onnx"), Predictor(module, precision="fp32")
    for i in range(4):
        t_prev = seq.times[i - 1] if i else -np.inf
        imu = seq.imu[(seq.imu[:, 0] > t_prev) & (seq.imu[:, 0] <= seq.times[i])]
        r_ort, r_pt = ort.step(seq.scan(i), imu, seq.times[i]), pt.step(seq.scan(i), imu, seq.times[i])
    assert np.abs(r_ort.pose - r_pt.pose).max() < 1e-4 and not np.allclose(r_pt.pose, np.eye(4))
    assert np.allclose(r_ort.sigma, r_pt.sigma, rtol=1e-4)


def test_export_user_errors_exit_2_name_the_file_and_write_nothing(tiny_checkpoint, tmp_path, capsys):
    root, ckpt = tiny_checkpoint
    out = tmp_path / "o"
    missing = tmp_path / "missing.ckpt"
    assert main(["export", "--checkpoint", str(missing), "--out", str(out), "--data", str(root)]) == 2
    assert str(missing) in capsys.readouterr().err and not out.exists()
    bad = tmp_path / "bad.ckpt"
    bad.write_bytes(b"not a checkpoint")
    assert main(["export", "--checkpoint", str(bad), "--out", str(out), "--data", str(root)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cannot read checkpoint" in err[0] and str(bad) in err[0] and not out.exists()
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    for target in (a_file, a_file / "sub"):
        assert main(["export", "--checkpoint", str(ckpt), "--out", str(target), "--data", str(root)]) == 2
        assert str(a_file) in capsys.readouterr().err
    assert a_file.read_text() == "x"
    bad_onnx = tmp_path / "bad.onnx"
    bad_onnx.write_bytes(b"\x00garbage")
    assert main(["predict", "--onnx", str(bad_onnx), "--data", str(root), "--seqs", "00",
                 "--out", str(tmp_path / "p")]) == 2
    err = capsys.readouterr().err
    assert "cannot read ONNX model" in err and str(bad_onnx) in err and not (tmp_path / "p").exists()


def test_the_motion_priors_export_and_match_pytorch():
    """The LiDAR prior (a written-out Cholesky, gathers) and the gyro prior (a fixed functional of the
    IMU input, with its statistics) trace to ONNX and give PyTorch's outputs."""
    from transfusionodom.inference import export
    from transfusionodom.config import load_config
    from transfusionodom.model.info import example_inputs
    from transfusionodom.training.module import OdometryModule

    cfg = load_config("tiny.yaml", ["model.imu_prior=gyro", "model.lidar_prior=point_to_plane"])
    module = OdometryModule(cfg).eval()
    module.model.gyro.set_normalizer([0.1] * 6, [2.0] * 6)
    x = example_inputs(cfg, batch=3)
    with torch.no_grad():
        priors = module.model.motion_priors(x)
    assert priors["gyro_prior"].abs().min() > 0          # the statistics reach the prior (mean 0.1 rad/s)
    diff = export.compare(module, export.OnnxModel(export.onnx_bytes(module, x)), [x])["max_abs_diff"]
    assert max(diff.values()) < 1e-4, diff
