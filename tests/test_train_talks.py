"""Training in a log file (a line per validation, third-party noise off, a final line) and ``--init``."""

from __future__ import annotations

import logging
import sys
import warnings
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).parent))
from test_train import SyntheticWindows, _patch_priors, data_for, tiny_cfg  # noqa: E402

from transfusionodom.config import to_dict  # noqa: E402
from transfusionodom.errors import UserError  # noqa: E402
from transfusionodom.training.checkpoints import check_same_model, read_checkpoint  # noqa: E402
from transfusionodom.training.module import OdometryModule  # noqa: E402
from transfusionodom.training.progress import hms, max_time_seconds, quiet_third_party, time_left  # noqa: E402
from transfusionodom.training.trainer import fit, start_from_weights  # noqa: E402


def test_durations_and_time_left():
    assert hms(0) == "0:00:00" and hms(3725.4) == "1:02:05" and hms(float("inf")) == "?"
    assert max_time_seconds("00:01:30:00") == 5400.0 and max_time_seconds("02:00") == 120.0
    assert max_time_seconds(None) is None
    assert time_left(10, 40, 20.0, None) == pytest.approx(60.0)        # 30 steps at 2 s
    assert time_left(10, 40, 20.0, 50.0) == pytest.approx(30.0)        # capped by max_time
    assert time_left(0, None, 5.0, None) == float("inf")


def test_fit_says_a_line_per_validation_with_step_t_rel_and_time(tmp_path):
    cfg = tiny_cfg("trainer.max_steps=4", "trainer.max_epochs=100", "trainer.val_check_interval=2",
                   "optim.batch_size=2")
    lines: list[str] = []
    fit(cfg, tmp_path / "run", data_for(cfg, n_train=12, val=True), logger=False, log=lines.append)
    per_val = [ln for ln in lines if ln.startswith("step ")]
    assert [ln.split(":")[0] for ln in per_val] == ["step 2/4", "step 4/4"], lines
    for ln in per_val:
        assert "val t_rel" in ln and "elapsed" in ln and "left ~" in ln
    assert any(ln.startswith("training: 4 steps") for ln in lines)
    assert all(ln.startswith(("training:", "step ", "batch:")) for ln in lines), lines


def test_quiet_third_party_drops_the_litlogger_tip_and_the_leafspec_deprecation(caplog):
    quiet_third_party()
    logger = logging.getLogger("lightning.pytorch.utilities.rank_zero")
    with caplog.at_level(logging.INFO, logger=logger.name):
        logger.info("Tip: try installing [litlogger](https://pypi.org/project/litlogger/)")
        logger.info("GPU available: False, used: False")
    assert [r.getMessage() for r in caplog.records] == ["GPU available: False, used: False"]
    with warnings.catch_warnings(record=True) as got:
        warnings.simplefilter("default")
        quiet_third_party.__globals__["_QUIETED"] = False     # re-install the filter inside this block
        quiet_third_party()
        warnings.warn("`isinstance(treespec, LeafSpec)` is deprecated, use ...", FutureWarning)
        warnings.warn("something else", FutureWarning)
    assert [str(w.message) for w in got] == ["something else"]


def test_the_train_command_ends_with_the_checkpoint_and_the_next_command(tiny_checkpoint, tmp_path, capsys):
    from transfusionodom.cli import main

    root, _ = tiny_checkpoint
    out = tmp_path / "run"
    assert main(["train", "--config", "tiny.yaml", f"data.root={root}", "data.imu_source=mat",
                 'data.train_seqs=["00"]', 'data.val_seqs=["00"]', "trainer.accelerator=cpu", "trainer.max_steps=2",
                 "trainer.val_check_interval=2", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "step 2/2: val t_rel" in text
    assert "calibrating the sigmas of best.ckpt, last.ckpt" in text and "calibration of last.ckpt:" in text
    last = text.strip().splitlines()[-1]
    assert last.startswith(f"done: {out / 'checkpoints' / 'best.ckpt'} (val t_rel ")
    assert "Next: tfodom predict --checkpoint" in last and "tfodom evaluate" in last


# --------------------------------------------------------------------------- --init


def test_init_refuses_another_network_in_one_line_and_writes_nothing(tiny_checkpoint, tmp_path, capsys):
    from transfusionodom.cli import main

    root, ckpt = tiny_checkpoint
    out = tmp_path / "run"
    rc = main(["train", "--config", "tiny.yaml", f"data.root={root}", "model.widths=[8,16,16,16]",
               "--init", str(ckpt), "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and not out.exists()
    assert len(err) == 1 and "model.widths" in err[0] and str(ckpt) in err[0]
    assert main(["train", "--config", "tiny.yaml", "--init", str(ckpt), "--resume", "--out", str(out)]) == 2
    assert main(["train", "--config", "tiny.yaml", "--keep-prior-gains", "--out", str(out)]) == 2


def test_check_same_model_accepts_other_data_and_training_keys():
    a = to_dict(tiny_cfg())
    check_same_model(a, to_dict(tiny_cfg("optim.lr=0.01", "data.window=3", "loss.nll_beta=1.0")), "ckpt")
    with pytest.raises(UserError, match="model.lidar_prior"):
        check_same_model(a, to_dict(tiny_cfg("model.lidar_prior=point_to_plane")), "ckpt")


def test_init_starts_from_the_weights_and_refits_the_prior_gains(monkeypatch):
    cfg = tiny_cfg("model.lidar_prior=point_to_plane")
    source = OdometryModule(cfg)
    source.model.head.prior_gain.fill_(0.25)
    source.model.head.correction_scale.fill_(0.5)
    state = {k: v.clone() for k, v in source.state_dict().items()}
    for keep in (True, False):
        module = OdometryModule(cfg)
        module.load_state_dict(state)
        train = SyntheticWindows(cfg, n_pairs=40)
        _patch_priors(monkeypatch, module, cfg, lambda y, mean: {"lidar_prior": mean + 0.5 * (y - mean)})
        line = start_from_weights(module, train, refit_prior_gains=not keep)
        gain = module.model.head.prior_gain
        if keep:
            assert "kept" in line and torch.all(gain == 0.25)
        else:   # the new data's slope (the prior sees half of each deviation: gain 2), the correction scale kept
            assert "refitted" in line
            torch.testing.assert_close(gain[[0, 5]], torch.tensor([2.0, 2.0]), atol=1e-3, rtol=0)
        assert torch.all(module.model.head.correction_scale == 0.5)
        w = "model.head.out.weight" if "model.head.out.weight" in state else next(k for k in state if "weight" in k)
        assert torch.equal(module.state_dict()[w], state[w])


def test_fit_with_init_trains_from_the_given_weights(tmp_path):
    cfg = tiny_cfg("trainer.max_steps=1", "trainer.max_epochs=10", "optim.lr=1e-12", "optim.weight_decay=0",
                   "model.dropout=0")
    source = OdometryModule(cfg)
    state = {k: v.clone() for k, v in source.state_dict().items()}
    k = next(k for k in state if k.endswith("weight") and state[k].dtype.is_floating_point and state[k].ndim > 1)
    state[k] += 1.0                                          # no initialisation gives these
    fit(cfg, tmp_path / "run", data_for(cfg, n_train=5), logger=False, enable_progress_bar=False,
        limit_val_batches=0, init=(state, Path("src.ckpt")))
    saved = read_checkpoint(tmp_path / "run" / "checkpoints" / "last.ckpt")["state_dict"]
    torch.testing.assert_close(saved[k], state[k], atol=1e-6, rtol=0)           # lr 1e-12: still the given weights


# --------------------------------------------------------------------------- IMU rate


def test_imu_rate_is_measured_and_a_different_rate_is_warned_once_with_both(monkeypatch, capsys):
    import numpy as np

    from transfusionodom.inference import imu_rate as R

    t = np.arange(0, 2, 0.01)
    assert R.imu_rate_hz(np.c_[t, np.zeros((len(t), 6))]) == pytest.approx(100.0)
    assert R.imu_rate_hz(None) is None
    assert R.rate_mismatch(100.0, 110.0) is None and R.rate_mismatch(None, 10.0) is None
    msg = R.rate_mismatch(100.0, 10.0)
    assert "10 Hz" in msg and "100 Hz" in msg
    monkeypatch.setattr(R, "dataset_imu_rate", lambda cfg, root, seqs: 10.0)
    monkeypatch.setattr(R, "_warned", set())
    cfg = tiny_cfg()
    assert R.warn_imu_rate({"imu_rate_hz": 100.0}, cfg, "data", ["00"]) == msg
    R.warn_imu_rate({"imu_rate_hz": 100.0}, cfg, "data", ["00"])
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "10 Hz" in err[0] and "100 Hz" in err[0]
    assert R.warn_imu_rate({"mean": [0] * 6}, cfg, "data", ["00"]) is None      # an older checkpoint: silent


def test_the_training_rate_is_stored_with_the_model(tiny_checkpoint, tmp_path):
    import json

    from transfusionodom.cli import main

    root, _ = tiny_checkpoint
    out = tmp_path / "run"
    assert main(["train", "--config", "tiny.yaml", f"data.root={root}", "data.imu_source=mat",
                 'data.train_seqs=["00"]', 'data.val_seqs=["00"]', "trainer.accelerator=cpu", "trainer.max_steps=1",
                 "--out", str(out)]) == 0
    stats = json.loads((out / "norm_stats.json").read_text())
    assert stats["imu_rate_hz"] == pytest.approx(100.0, rel=0.05)        # the .mat holds 10 rows a 0.1 s pair
    ckpt = read_checkpoint(out / "checkpoints" / "last.ckpt")
    assert ckpt["hyper_parameters"]["norm_stats"]["imu_rate_hz"] == stats["imu_rate_hz"]


def test_between_validations_a_line_at_most_every_every_s(tmp_path):
    from transfusionodom.training.progress import ValidationLines

    cfg = tiny_cfg("trainer.max_steps=3", "trainer.max_epochs=100", "optim.batch_size=2")
    lines: list[str] = []
    fit(cfg, tmp_path / "run", data_for(cfg, n_train=12), logger=False, enable_progress_bar=False,
        limit_val_batches=0, callbacks=[ValidationLines(lines.append, every_s=0.0)])
    steps = [ln.split(":")[0] for ln in lines if ln.startswith("step ")]
    assert steps == ["step 1/3", "step 2/3", "step 3/3"] and all("train loss" in ln for ln in lines[1:])
