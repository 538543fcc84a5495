"""The demo's reference rows and real section: the learned models against their own priors alone
(computed acceptance lines), and every model, its priors alone and KISS-ICP on the shared real KITTI drive."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from transfusionodom.cli import main
from transfusionodom.config import load_config
from transfusionodom.demo import findings, real, report
from transfusionodom.experiments.summary import json_safe
from transfusionodom.training.module import OdometryModule

ROOT = Path(__file__).resolve().parents[1]
DRIVES = ROOT.parent / "shared" / "data" / "kitti-raw"


def _methods(**t_rel):
    return {"sequences": ["05"], "methods": {n: {"all": {"t_rel": v}, "sequences": {"05": {"ate_rmse": 1.0}}}
                                             for n, v in t_rel.items()}}


def test_prior_checks_compare_the_learned_models_with_their_priors_alone():
    held = findings.prior_checks(_methods(fused=0.20, fused_priors=0.75, lidar_only_prior=0.33, lidar_only=0.30,
                                          imu_only=21.0))
    assert "= 0.24 %: 0.20 % — **holds**" in held[0]                 # 0.2 <= 0.8 x min(0.75, 0.33, 0.30, 21)
    assert "LiDAR-only: ICP prior alone 0.33" in held[0]
    assert "0.30 % vs 0.33 % — **holds**" in held[1]
    # the issue's figures of main 29f99b0: neither holds
    today = findings.prior_checks(_methods(fused=0.49, fused_priors=0.75, lidar_only_prior=0.33, lidar_only=0.43,
                                           imu_only=21.0))
    assert "= 0.26 %: 0.49 % — **does not hold**" in today[0]
    assert "0.43 % vs 0.33 % — **does not hold**" in today[1]
    nan = findings.prior_checks(_methods(fused=0.2, fused_priors=float("nan"), lidar_only_prior=0.33,
                                         lidar_only=0.3, imu_only=21.0))
    assert "**not computed** (t_rel undefined" in nan[0] and "**holds**" in nan[1]   # no pass, no fail
    old = findings.prior_checks(_methods(fused=0.49, lidar_only=0.43, imu_only=21.0))   # a run from before
    assert all("not computed: this run has no" in line for line in old)
    assert "fused: priors alone" in old[0] and "LiDAR-only: ICP prior alone" in old[1]


def test_gate_lines_state_what_each_model_keeps_and_the_errors_behind_it():
    gate = {"kept": [0.0, 0.25, 1.0, 0.0, 0.0, 0.5], "pairs": 399, "seqs": ["16"],
            "rms_priors": [0.003, 0.004, 0.0, 1e-4, 0.0, 2e-4], "rms_full": [0.006, 0.008, 0.0, 2e-4, 0.0, 2e-4],
            "rms_gated": [0.003, 0.0035, 0.0, 1e-4, 0.0, 1.5e-4]}
    lines = findings.gate_lines({"fused": gate, "imu_only": None})
    assert len(lines) == 1 and lines[0].startswith("- TransFusionOdom (fused): kept x 0.00, y 0.25, z 1.00, roll 0.00")
    assert "on 399 pairs of 16" in lines[0]
    assert "translation 5.0 / 10.0 / 4.6 mm" in lines[0]            # norms over x, y, z: 5 / 10 / 4.61
    assert f"rotation {math.degrees(math.hypot(1e-4, 2e-4)):.4f} /" in lines[0]
    text = report.gate_text({"fused": gate})
    assert "calibration.correction_gate" in text and lines[0] in text
    assert report.gate_text({}) == "" and findings.gate_lines({"fused": None}) == []


def _real_entry(fused_t=0.050, fused_r=0.10, cov=(0.6, 0.9)):
    def m(t, r):
        return {"ate_rmse": 0.2, "ate_rmse_aligned": 0.1, "rpe_trans_rmse": t, "rpe_rot_rmse_deg": r}

    inside = {"all": {"1": cov[0], "2": cov[1], "3": 1.0}}
    return {"drive": "/x/2011_09_26_drive_0048_sync", "name": "2011_09_26_drive_0048_sync", "frames": 22,
            "path_length_m": 17.0, "failures": [], "figures": [],
            "methods": {"fused": m(fused_t, fused_r), "fused_priors": m(0.0500, 0.10), "lidar_only": m(0.0500, 0.10),
                        "kiss-icp": m(0.0610, 0.116)},
            "coverage": {"n": 21, "inside": inside, "nll": 1.0, "raw_inside": None}}


def test_real_checks_state_the_issues_lines_with_their_slack():
    lines = real.real_checks(_real_entry(fused_t=0.0504))              # within 1 % of LiDAR-only and the priors
    assert len(lines) == 6
    assert "0.0504 m vs 0.0500 m — **holds**" in lines[0]
    assert "0.0504 m vs 0.0549 m (KISS-ICP 0.0610 m) — **holds**" in lines[1]
    assert "**holds**" in lines[2] and "**holds**" in lines[3]
    assert "60.0 % — **holds**" in lines[4] and "90.0 % — **holds**" in lines[5]
    worse = real.real_checks(_real_entry(fused_t=0.0510, fused_r=0.102, cov=(0.07, 0.17)))   # 2 % worse
    assert "**does not hold**" in worse[0] and "**holds**" in worse[1]
    assert "**does not hold**" in worse[2] and "**does not hold**" in worse[3]
    assert "7.0 % — **does not hold**" in worse[4] and "17.0 % — **does not hold**" in worse[5]
    kiss = real.real_checks(_real_entry(fused_t=0.056))                 # > 0.9 x KISS-ICP's 0.061
    assert "**does not hold**" in kiss[1]
    gone = _real_entry()
    del gone["methods"]["kiss-icp"]
    gone["coverage"] = None
    lines = real.real_checks(gone)
    assert "not computed (no KISS-ICP on the drive)" in lines[1] and "not computed" in lines[-1]


def test_a_report_with_a_real_section_is_rebuilt_from_its_json(tmp_path):
    from test_demo import _fake_run

    state = _fake_run(tmp_path)
    entry = _real_entry()
    entry["methods"]["lidar_only"]["ate_rmse_aligned"] = float("nan")     # null in demo.json
    state["real"] = entry
    from transfusionodom.demo.pipeline import write_results
    from transfusionodom.experiments.splits import Split
    from test_experiments import TINY_SPEC

    write_results(tmp_path, state, Split(["00"], [], ["05"]), TINY_SPEC)
    md = report.build_report(tmp_path, state)[0].read_text()
    assert "## Real KITTI drive" in md and "| KISS-ICP | 0.200 | 0.100 | 0.0610 | 0.116 |" in md
    assert "fused RPE translation <= 0.9 x KISS-ICP's" in md
    assert "not computed: this run has no row for fused: priors alone" in md      # no priors rows in the fake run
    assert main(["demo", "--report-only", str(tmp_path)]) == 0
    assert (tmp_path / "report.md").read_text() == md


def test_default_drive_is_the_shared_one_when_present(tmp_path):
    assert real.default_drive(tmp_path / "nowhere") is None
    (tmp_path / "2011_01_01" / "2011_01_01_drive_0001_sync" / "velodyne_points").mkdir(parents=True)
    assert real.default_drive(tmp_path).name == "2011_01_01_drive_0001_sync"
    if DRIVES.is_dir():
        assert real.default_drive() is not None and real.SHARED_DRIVES == DRIVES


def test_demo_refuses_a_real_folder_that_is_not_a_drive(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--real", str(tmp_path / "nowhere"), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "nowhere" in err
    assert not out.exists()


def _checkpoint(tmp_path: Path, name: str, modalities: str, imu_prior: str) -> Path:
    torch.manual_seed(0)
    cfg = load_config(ROOT / "configs" / "tiny.yaml", [f"data.modalities={modalities}",
                                                       "model.lidar_prior=point_to_plane", f"model.imu_prior={imu_prior}"])
    module = OdometryModule(cfg)
    head = module.model.head
    head.set_prior(torch.tensor([0.8, 0.0, 0.0]), torch.zeros(3), None, torch.tensor([0.3, 0.05, 0.02]),
                   torch.tensor([1e-3, 1e-3, 5e-3]))
    with torch.no_grad():                       # decoders that add a large (untrained) correction
        for dec in (head.translation, head.rotation):
            dec.weight.normal_(0.0, 0.2)
            dec.bias.normal_(0.0, 0.5)
    path = tmp_path / f"{name}.ckpt"
    torch.save({"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams)}, path)
    return path


def test_real_section_on_the_shared_kitti_drive(tmp_path):
    drive = real.default_drive()
    if drive is None:
        pytest.skip(f"no KITTI raw drive under {DRIVES} (the repo's sibling shared/ folder)")
    assert real.drive_scans(drive) == 22
    ckpts = {"fused": _checkpoint(tmp_path, "fused", "[vertex,normal,imu]", "gyro"),
             "lidar_only": _checkpoint(tmp_path, "lidar_only", "[vertex,normal]", "none")}
    entry = real.run_real(drive, tmp_path / "demo", ckpts, log=None)
    assert not entry["failures"], entry["failures"]
    assert list(entry["methods"]) == ["fused", "fused_priors", "lidar_only", "lidar_only_prior", "kiss-icp"]
    assert entry["frames"] == 22 and 15.0 < entry["path_length_m"] < 19.0     # the README's 17.0 m
    for name, m in entry["methods"].items():
        assert all(math.isfinite(v) and v >= 0 for v in m.values()), name
    # KISS-ICP agrees with the OXTS to ~0.06 m a frame (README); zero motion would be 0.81 m
    assert entry["methods"]["kiss-icp"]["rpe_trans_rmse"] < 0.15
    # random decoders: the priors alone (the converged ICP) are far better than the whole model
    assert entry["methods"]["lidar_only_prior"]["rpe_trans_rmse"] < entry["methods"]["lidar_only"]["rpe_trans_rmse"]
    cov = entry["coverage"]
    assert cov["n"] == 21 and 0.0 <= cov["inside"]["all"]["1"] <= cov["inside"]["all"]["2"] <= 1.0
    sc = entry["scan_clock"]     # the drive's OXTS stamps are 90-120 ms apart; this copy's Velodyne stamps are the OXTS ones
    assert sc["source"] == "regular clock fitted to the stamps" and sc["intervals_ms"][0] < 95 < 115 < sc["intervals_ms"][2]
    assert list(sc["methods"]) == list(entry["methods"]) and sc["coverage"]["n"] == 21
    # against the scans' clock KISS-ICP's frame-to-frame error halves (measured 0.061 -> 0.027 m)
    assert sc["methods"]["kiss-icp"]["rpe_trans_rmse"] < 0.6 * entry["methods"]["kiss-icp"]["rpe_trans_rmse"]
    text = real.real_text(json.loads(json.dumps(json_safe(entry))))      # as demo.json stores it (NaN: null)
    assert "re-timed to the scans' clock" in text and text.count("fused RPE rotation <= 1.01") == 2
    assert "| LiDAR-only: ICP prior alone |" in text and len(real.real_checks(entry)) == 7
    # the coverage with the ground truth's own noise added: wider sigmas, never less inside
    ref = cov["with_reference"]["inside"]
    assert all(ref[a][k] >= cov["inside"][a][k] for a in ref for k in ("1", "2", "3"))
    d = np.load(tmp_path / "demo" / "real" / "uncertainty" / "00_uncertainty.npz")
    sd_ref = np.nan_to_num(np.array(entry["who_errs"]["reference"]) / np.r_[1, 1, 1, np.degrees(np.ones(3))])
    inside_x = np.mean(np.abs(d["errors"][:, 0]) < np.hypot(d["sigmas"][:, 0], sd_ref[0]))
    assert ref["x"]["1"] == pytest.approx(inside_x)         # sigma and the reference's sd in quadrature
    assert text.count("for reading, not an acceptance line") == 2 and "the ground truth's own noise %" in text
    assert all((tmp_path / "demo" / f).is_file() for f in entry["figures"])
    # who carries the error: the ground truth's own x noise is the OXTS clock's, which re-timing removes
    who, who_sc = entry["who_errs"], sc["who_errs"]
    assert list(who) == ["lidar_only_prior", "kiss-icp", "reference", "fused_sigma"]
    assert who["reference"][0] > 0.03 and not who_sc["reference"][0] > 0.5 * who["reference"][0]
    assert any(not math.isfinite(v) for v in who["lidar_only_prior"])    # an axis 21 pairs do not resolve: "—"
    assert all(v > 0 for v in who["fused_sigma"])
    assert text.count("**Who carries the error**") == 2 and "| the ground truth itself |" in text
