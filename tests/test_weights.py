"""Shipped weights (``make weights``, ``tfodom weights``, ``demo.weights``): written from a finished demo run,
slim, digest-checked, with their training log and evaluation; predicted by the demo beside its own models."""

from __future__ import annotations

import csv
import json
import shutil

import pytest
import torch

from transfusionodom.cli import main
from transfusionodom.demo import pipeline, plan, weights
from transfusionodom.errors import UserError
from transfusionodom.inference.checkpoint import load_module
from transfusionodom.training.checkpoints import DIGEST_KEY, read_checkpoint

from test_experiments import TINY_SPEC, tiny_dataset  # the session's one tiny simulation


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    data, _ = tiny_dataset(tmp_path_factory)
    out = tmp_path_factory.mktemp("weights") / "run"
    shutil.copytree(data, out / "data", ignore=shutil.ignore_patterns("cache"))
    state = pipeline.demo(out, minutes=0.3, base="tiny", spec=TINY_SPEC, progress=False, attention_pairs=2,
                          threads=2, lanes=1)
    assert state["training"]["fused"]["status"] == "ok", state["failures"]
    return out


def test_tfodom_weights_ships_slim_checked_models_with_log_and_evaluation(tiny_run, tmp_path, capsys):
    dst = tmp_path / "weights"
    assert main(["weights", "--run", str(tiny_run), "--out", str(dst)]) == 0
    manifest = json.loads((dst / "manifest.json").read_text())
    assert manifest["seed"] == TINY_SPEC.seed and manifest["test_seed"] != TINY_SPEC.seed
    assert set(manifest["models"]) == set(plan.LEARNED)
    for m, entry in manifest["models"].items():
        full = read_checkpoint(tiny_run / "runs" / m / "checkpoints" / "last.ckpt")
        slim = read_checkpoint(dst / entry["file"])                   # the digest is checked on reading
        assert "optimizer_states" in full and "optimizer_states" not in slim
        assert entry["sha256"] == slim[DIGEST_KEY] == full[DIGEST_KEY]
        assert entry["bytes"] == (dst / entry["file"]).stat().st_size <= weights.MAX_BYTES
        assert all(torch.equal(full["state_dict"][k], v) for k, v in slim["state_dict"].items())
        assert slim.get("calibration") == full.get("calibration") and slim.get("correction_gate") == full.get("correction_gate")
        module = load_module(dst / entry["file"])                   # loads for inference as it is
        assert module.calibration.is_identity == (slim.get("calibration") is None)   # its calibration kept
        rows = list(csv.DictReader(open(dst / f"{m}_training_log.csv")))
        assert len(rows) == entry["log_rows"] > 0
        assert any(r["tag"].startswith("train/") for r in rows) and all(int(r["step"]) >= 0 for r in rows)
    report, shipped_md = (tiny_run / "report.md").read_text(), (dst / "evaluation.md").read_text()
    assert "![" in report and "![" not in shipped_md                   # the figures stay with the run
    assert [l for l in report.splitlines() if not l.startswith("![")] == shipped_md.splitlines()
    assert weights.shipped(dst) == {m: dst / e["file"] for m, e in manifest["models"].items()}
    assert "manifest:" in capsys.readouterr().out


def test_a_changed_or_missing_shipped_file_is_refused(tiny_run, tmp_path, capsys):
    dst = tmp_path / "w"
    weights.ship(tiny_run, dst)
    assert weights.shipped(tmp_path / "nothing") == {}
    (dst / "imu_only.ckpt").unlink()
    with pytest.raises(UserError, match="imu_only.ckpt"):
        weights.shipped(dst)
    ck = torch.load(dst / "fused.ckpt", weights_only=True)
    next(iter(ck["state_dict"].values())).add_(1.0)                 # weights changed since they were shipped
    torch.save(ck, dst / "fused.ckpt")
    (dst / "manifest.json").write_text(json.dumps({"models": {"fused": {"file": "fused.ckpt"}}}))
    assert main(["demo", "--out", str(tmp_path / "d"), "--weights", str(dst), "--real", "none"]) == 2
    err = capsys.readouterr().err
    assert "fused.ckpt" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "d").exists()
    assert main(["weights", "--run", str(tmp_path), "--out", str(tmp_path / "x")]) == 2   # not a demo run


def test_the_demo_predicts_shipped_weights_in_their_own_rows(tiny_run, tmp_path):
    dst = tmp_path / "weights"
    weights.ship(tiny_run, dst)
    out = tmp_path / "again"
    shutil.copytree(tiny_run / "data", out / "data", ignore=shutil.ignore_patterns("cache"))
    state = pipeline.demo(out, minutes=0.3, base="tiny", spec=TINY_SPEC, progress=False, attention_pairs=2,
                          threads=2, lanes=1, shipped=weights.shipped(dst))
    methods = state["evaluation"]["methods"]
    for m in plan.LEARNED:
        assert f"{m}_shipped" in methods and m in methods
    md = (out / "report.md").read_text()
    assert "| fused: shipped weights |" in md and "| LiDAR-only: shipped weights |" in md
    # the shipped fused model predicts the test worlds as its own checkpoint does
    a = (out / "pred" / "fused_shipped" / f"{TINY_SPEC.split().test[0]}.txt").read_text()
    b_dir = tmp_path / "direct"
    from transfusionodom.experiments.cases import predict_case
    predict_case(tiny_run / "runs" / "fused" / "checkpoints" / "last.ckpt", out / "data", TINY_SPEC.split().test[:1],
                 b_dir, False)
    assert a == (b_dir / f"{TINY_SPEC.split().test[0]}.txt").read_text()


@pytest.mark.skipif(not (weights.REPO_WEIGHTS / "manifest.json").is_file(), reason="no weights/ in this checkout")
def test_the_checkouts_shipped_weights_load_and_were_not_trained_on_the_demos_test_worlds():
    from transfusionodom.experiments.simulate import default_spec, test_seed

    manifest = json.loads((weights.REPO_WEIGHTS / "manifest.json").read_text())
    found = weights.shipped()
    assert set(found) == set(plan.LEARNED)
    demo_test = test_seed(default_spec())
    assert manifest["seed"] != demo_test and manifest["test_seed"] != demo_test
    assert manifest["realism"] == default_spec().realism           # the worlds the demo simulates
    for m, path in found.items():
        assert path.stat().st_size <= weights.MAX_BYTES
        ck = read_checkpoint(path)                                   # digest checked
        assert ck[DIGEST_KEY] == manifest["models"][m]["sha256"]
        module = load_module(path)
        assert ("imu" in module.cfg.data.modalities) == (m != "lidar_only")      # the model the file names
        assert ("vertex" in module.cfg.data.modalities) == (m != "imu_only")
        assert "correction_gate" in ck and manifest["models"][m]["steps"] > 1000
