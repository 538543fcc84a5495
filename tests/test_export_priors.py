"""tfodom export on models with the ICP and gyro priors (the demo's recipe): ONNX equals PyTorch.

The ICP prior projects every point, including the empty pixels at the origin; ONNX Runtime's atan2
returns NaN at (0, 0) where PyTorch returns 0, and a NaN pixel index made GatherElements fail.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("onnxruntime", reason="the onnx extra is not installed (pip install -e '.[onnx]')")

from transfusionodom.cli import main  # noqa: E402
from transfusionodom.config import load_config  # noqa: E402
from transfusionodom.io.formats import read_poses  # noqa: E402
from transfusionodom.model.priors.icp import _project  # noqa: E402
from transfusionodom.training.module import OdometryModule  # noqa: E402


def test_projection_of_points_at_the_origin_is_pixel_column_of_azimuth_zero():
    z = torch.zeros(1, 3)
    idx = _project(z, z, z, 8, 16, 3.0, -25.0)
    assert idx.dtype == torch.int64 and (idx >= 0).all() and (idx < 8 * 16).all()
    # azimuth 0 (straight ahead) is the middle column, as for a point on the +x axis
    ahead = _project(torch.ones(1, 3), z, z, 8, 16, 3.0, -25.0)
    assert ((idx % 16) == (ahead % 16)).all()


def _export(module, tmp_path, *args) -> tuple[Path, Path, dict]:
    """Save ``module`` as a checkpoint, ``tfodom export`` it with ``args``: (checkpoint, export folder, export.json)."""
    ckpt, out = tmp_path / "model.ckpt", tmp_path / "onnx"
    torch.save({"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams)}, ckpt)
    assert main(["export", "--checkpoint", str(ckpt), "--out", str(out), *args]) == 0
    return ckpt, out, json.loads((out / "export.json").read_text())


@pytest.mark.parametrize("priors", [["model.lidar_prior=point_to_plane"],
                                    ["model.lidar_prior=point_to_plane", "model.imu_prior=gyro"]],
                         ids=["icp", "icp+gyro"])
def test_export_of_a_model_with_priors_passes_its_check_and_predicts_the_pytorch_trajectory(tmp_path, priors):
    sys.path.insert(0, str(Path(__file__).parent))
    from test_baselines import _write_dataset
    from test_export import predict_both_ways

    root = tmp_path / "data"
    _write_dataset(root)
    torch.manual_seed(0)
    module = OdometryModule(load_config("tiny.yaml", ["data.imu_source=mat", *priors]))
    ckpt, out, info = _export(module, tmp_path, "--data", str(root), "--seq", "0", "--pairs", "8", "--batch-size", "3")
    assert info["within_tolerance"] and all(v <= 1e-4 for v in info["max_abs_diff"].values())
    a, b = predict_both_ways(root, ckpt, out / "model.onnx", tmp_path)
    pa, _ = read_poses(a / "00.txt")
    pb, _ = read_poses(b / "00.txt")
    assert np.isfinite(pa).all() and np.abs(pa - pb).max() < 1e-4


def test_an_export_compared_on_a_10_hz_recording_carries_the_sparse_imu_gains(tmp_path):
    sys.path.insert(0, str(Path(__file__).parent))
    from test_export import predict_both_ways

    from transfusionodom.sim import Realism, simulate

    root = tmp_path / "sync"
    simulate(root, seqs=("00",), frames=12, seed=0, columns=128, workers=1, realism=Realism(imu_rate=10))
    torch.manual_seed(0)
    module = OdometryModule(load_config("tiny.yaml", ["model.lidar_prior=point_to_plane", "model.imu_prior=gyro"]))
    head = module.model.head
    head.prior_gain_sparse.copy_(torch.linspace(0.2, 1.5, head.prior_gain.numel()))   # unlike the 100 Hz ones
    head.sparse_fitted.fill_(1.0)
    ckpt, out, info = _export(module, tmp_path, "--data", str(root), "--seq", "00", "--pairs", "6", "--batch-size", "3")
    assert info["imu_gains"].startswith("sparse-IMU") and info["within_tolerance"]
    a, b = predict_both_ways(root, ckpt, out / "model.onnx", tmp_path)   # predict --checkpoint: sparse gains too
    pa, _ = read_poses(a / "00.txt")
    pb, _ = read_poses(b / "00.txt")
    assert np.abs(pa - pb).max() < 1e-4
    other = tmp_path / "onnx100"   # compared on the default (100 Hz) simulated sequence: the recorded gains
    assert main(["export", "--checkpoint", str(ckpt), "--out", str(other), "--pairs", "4", "--batch-size", "2"]) == 0
    assert json.loads((other / "export.json").read_text())["imu_gains"].startswith("as recorded")


def test_a_calibrated_model_exports_its_calibration_and_icp_outputs_and_streams_as_the_checkpoint(tmp_path):
    """The graph outputs the ICP prior's estimate and sigmas and carries the calibration (the gyro-bias estimate
    included), so ONNX Runtime gives the checkpoint's calibrated sigmas and bias-corrected poses, batch and
    streaming."""
    sys.path.insert(0, str(Path(__file__).parent))
    from test_export import predict_both_ways

    from transfusionodom.inference.calibrate import calibrate_module
    from transfusionodom.inference.checkpoint import load_module
    from transfusionodom.inference.onnx import OnnxModel
    from transfusionodom.inference.predict import Predictor, read_sigmas, sequence_pairs
    from transfusionodom.io.sources import open_sequence
    from transfusionodom.sim import simulate

    root = tmp_path / "sim"
    simulate(root, seqs=("00",), frames=12, seed=3, columns=128, workers=1)
    torch.manual_seed(0)
    module = OdometryModule(load_config("tiny.yaml", ["model.lidar_prior=point_to_plane", "model.imu_prior=gyro"])).eval()
    cal = calibrate_module(module, sequence_pairs(module.cfg, {}, root, ["00"], None, 1, False, False)["00"], ["00"])
    cal.rotation_bias.warmup = 2                     # the estimate acts within this short sequence
    assert cal.rotation_bias.active and cal.needs_icp
    ckpt, out = tmp_path / "model.ckpt", tmp_path / "onnx"
    torch.save({"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams),
                "calibration": cal.to_dict()}, ckpt)
    assert main(["export", "--checkpoint", str(ckpt), "--out", str(out), "--data", str(root), "--seq", "00",
                 "--pairs", "6", "--batch-size", "3"]) == 0
    info = json.loads((out / "export.json").read_text())
    assert info["within_tolerance"] and set(info["max_abs_diff"]) >= {"lidar_prior", "lidar_prior_sigma"}
    assert info["calibration"] == "the checkpoint's, in the metadata"
    onnx = OnnxModel(out / "model.onnx")
    assert onnx.has_icp and onnx.calibration.to_dict() == cal.to_dict()
    a, b = predict_both_ways(root, ckpt, out / "model.onnx", tmp_path)
    pa, pb = read_poses(a / "00.txt")[0], read_poses(b / "00.txt")[0]
    assert np.abs(pa - pb).max() < 1e-4
    sa, sb = read_sigmas(a / "00_sigma.txt"), read_sigmas(b / "00_sigma.txt")
    assert np.allclose(sa, sb, rtol=1e-4)
    seq = open_sequence("kitti", root, "00")
    ort, pt = Predictor(onnx), Predictor(load_module(ckpt), precision="fp32")
    for i in range(len(seq)):
        imu = seq.imu[(seq.imu[:, 0] > (seq.times[i - 1] if i else -np.inf)) & (seq.imu[:, 0] <= seq.times[i])]
        r_ort, r_pt = ort.step(seq.scan(i), imu, seq.times[i]), pt.step(seq.scan(i), imu, seq.times[i])
        if i:
            assert np.abs(r_ort.pose - r_pt.pose).max() < 1e-4
            assert np.allclose(r_ort.sigma, r_pt.sigma, rtol=1e-4)
            assert not np.allclose(r_ort.sigma, r_ort.sigma_raw, rtol=1e-3)   # calibrated, not raw
    assert ort._bias.count == pt._bias.count == len(seq) - 1
    assert np.abs(ort._bias.sum - pt._bias.sum).max() < 1e-5 and np.abs(ort._bias.sum).max() > 0
