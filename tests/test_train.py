"""Training: learning works, resume is exact, checkpoints are safe, DDP keeps ranks identical."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch
from lightning.pytorch.callbacks import Callback
from torch.utils.data import Dataset

from transfusionodom import geometry
from transfusionodom.config import load_config, to_dict
from transfusionodom.errors import UserError
from transfusionodom.training.checkpoints import check_same_config, read_checkpoint
from transfusionodom.data.loaders import EpochSampler, WindowData
from transfusionodom.inference.calibrate import calibrate_after_fit
from transfusionodom.training.module import OdometryModule, trajectory_metrics
from transfusionodom.training.trainer import fit

ROOT = Path(__file__).resolve().parents[1]
TINY = ROOT / "configs" / "tiny.yaml"


class SyntheticWindows(Dataset):
    """Windows of random LiDAR/IMU images whose mean encodes the motion (learnable), plus GT poses.

    A sequence of ``n_pairs`` relative motions (forward ~1 m, small yaw); window k starts at pair
    ``k * stride``. ``window=1`` and ``stride=1`` give the pairs of the sequence (for validation).
    """

    def __init__(self, cfg, n_pairs=12, window=None, stride=1, seq="00", seed=0, nan_at=None):
        g = np.random.default_rng(seed)
        self.W = window or cfg.data.window
        self.stride = stride
        self.H, self.Wd = cfg.preprocess.height, cfg.preprocess.width
        fwd = 1.0 + 0.3 * g.standard_normal(n_pairs)
        yaw = 0.02 * g.standard_normal(n_pairs)
        xi = np.zeros((n_pairs, 6))
        xi[:, 0], xi[:, 5] = fwd, yaw
        self.rel = geometry.se3_exp(torch.from_numpy(xi)).numpy()
        self.code = np.stack([fwd, yaw * 20.0], 1).astype(np.float32)
        self.noise = g.standard_normal((n_pairs, 13, self.H, self.Wd)).astype(np.float32) * 0.1
        self.seq, self.nan_at = seq, nan_at
        self.n = (n_pairs - self.W) // stride + 1

    def __len__(self):
        return self.n

    def __getitem__(self, k):
        s = k * self.stride
        sl = slice(s, s + self.W)
        x = self.noise[sl].copy()
        x[:, :6] += self.code[sl, 0, None, None, None]
        x[:, 6:12] += self.code[sl, 1, None, None, None]
        x[:, 12] += self.code[sl, 1, None, None] - self.code[sl, 0, None, None]
        f2f = torch.from_numpy(self.rel[sl]).float()
        if self.nan_at is not None and k == self.nan_at:
            f2f = f2f * float("nan")
        return {"inputs": {"vertex": torch.from_numpy(x[:, :6]), "normal": torch.from_numpy(x[:, 6:12]),
                           "imu": torch.from_numpy(x[:, 12:13])},
                "f2f": f2f, "f2g": geometry.chain(f2f)[1:], "valid": torch.ones(self.W, dtype=torch.bool),
                "seq": self.seq, "start": s}


class Recorder(Callback):
    def __init__(self):
        self.losses: dict[int, float] = {}
        self.terms: list[float] = []

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
        self.losses[trainer.global_step] = float(outputs["loss"])
        m = trainer.callback_metrics
        self.terms.append(sum(float(m[f"train/{k}_step"]) for k in ("f2f_t", "f2f_r", "f2g_t", "f2g_r")))


def tiny_cfg(*overrides):
    return load_config(TINY, ["trainer.accelerator=cpu", "trainer.devices=1", *overrides])


def data_for(cfg, n_train=12, val=False, **kw):
    train = SyntheticWindows(cfg, n_pairs=n_train, **kw)
    pairs = SyntheticWindows(cfg, n_pairs=130, window=1, seq=cfg.data.val_seqs[0], seed=7) if val else None
    return WindowData(train, None, pairs, batch_size=cfg.optim.batch_size, seed=cfg.seed)


def test_epoch_sampler_is_deterministic_sharded_and_resumable():
    a = EpochSampler(10, True, seed=3)
    a.set_epoch(2)
    full = list(a)
    assert sorted(full) == list(range(10)) and full != list(range(10))
    a.set_epoch(2)
    assert list(a) == full
    a.set_epoch(3)
    assert list(a) != full
    shards = [list(EpochSampler(10, True, 3, r, 3)) for r in range(3)]
    assert all(len(s) == 4 for s in shards) and set(sum(shards, [])) == set(range(10))
    b = EpochSampler(10, True, seed=3)
    b.set_epoch(2)
    b.resume(2, 4)
    assert list(b) == full[4:]
    assert list(b) == full  # the skip applies once


def test_tiny_model_overfits_tiny_window_set(tmp_path):
    cfg = tiny_cfg("optim.lr=3e-3", "optim.weight_decay=0", "trainer.max_steps=60", "trainer.max_epochs=1000",
                   "optim.batch_size=4", "model.dropout=0")
    rec = Recorder()
    fit(cfg, tmp_path / "run", data_for(cfg, n_train=5), callbacks=[rec], logger=False,
        enable_progress_bar=False, limit_val_batches=0)
    first = float(np.mean(rec.terms[:3]))
    last = float(np.mean(rec.terms[-5:]))
    assert len(rec.terms) == 60
    assert last < first / 10.0, (first, last)


def test_resume_mid_epoch_reproduces_uninterrupted_losses(tmp_path):
    # 12 pairs, window 2, stride 1 -> 11 windows, batch 2 -> 5 batches an epoch; checkpoint at step 4
    over = ["trainer.max_steps=9", "trainer.checkpoint_every_n_steps=4", "trainer.max_epochs=100"]
    cfg = tiny_cfg(*over)
    ref = Recorder()
    fit(cfg, tmp_path / "a", data_for(cfg), callbacks=[ref], logger=False, enable_progress_bar=False,
        limit_val_batches=0)

    class Killed(Exception):
        pass

    class Kill(Callback):
        def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
            if trainer.global_step == 5:
                raise Killed  # like a killed job: steps after the last checkpoint (4) are lost

    first = Recorder()
    with pytest.raises(Killed):
        fit(cfg, tmp_path / "b", data_for(cfg), callbacks=[first, Kill()], logger=False,
            enable_progress_bar=False, limit_val_batches=0)
    assert (tmp_path / "b" / "checkpoints" / "last.ckpt").is_file()
    # same seed, same config: identical losses (CPU determinism)
    assert [first.losses[k] for k in range(1, 6)] == [ref.losses[k] for k in range(1, 6)]
    again = Recorder()
    fit(cfg, tmp_path / "b", data_for(cfg), resume=True, callbacks=[again], logger=False,
        enable_progress_bar=False, limit_val_batches=0)
    assert sorted(again.losses) == [5, 6, 7, 8, 9]
    assert [again.losses[k] for k in range(5, 10)] == [ref.losses[k] for k in range(5, 10)]


def test_checkpoint_is_weights_only_safe_and_other_config_refused(tmp_path):
    cfg = tiny_cfg("trainer.max_steps=2", "trainer.checkpoint_every_n_steps=2", "trainer.max_epochs=5")
    # 3 pairs -> 2 windows -> one batch an epoch: validation runs after each of the two steps
    module, trainer = fit(cfg, tmp_path / "run", data_for(cfg, n_train=3, val=True), norm_stats={"mean": np.zeros(6)},
                          logger=True, enable_progress_bar=False, check_val_every_n_epoch=1,
                          after_fit=calibrate_after_fit)
    run = tmp_path / "run"
    for name in ("config.yaml", "norm_stats.json", "checkpoints/last.ckpt"):
        assert (run / name).is_file(), name
    assert any((run / "tensorboard").iterdir())
    ckpt = torch.load(run / "checkpoints" / "last.ckpt", weights_only=True)  # no pickled code
    assert ckpt["hyper_parameters"]["config"]["model"]["widths"] == [8, 16, 16, 32]
    assert ckpt["hyper_parameters"]["norm_stats"] == {"mean": [0.0] * 6}
    assert "rng_states" in ckpt and ckpt["loops"]["fit_loop"]["state_dict"]["combined_loader"]
    assert "val/t_rel" in trainer.callback_metrics and (run / "checkpoints" / "best.ckpt").is_file()
    other = tiny_cfg("model.heads=2", "loss.distance=l1")
    with pytest.raises(UserError, match=r"loss\.distance.*model\.heads"):
        check_same_config(read_checkpoint(run / "checkpoints" / "last.ckpt")["hyper_parameters"]["config"],
                          to_dict(other), "x")
    with pytest.raises(UserError, match="model.heads"):
        fit(other, run, data_for(other), resume=True, logger=False, enable_progress_bar=False)
    # trainer.* keys may change on resume (more epochs, other devices)
    check_same_config(ckpt["hyper_parameters"]["config"], to_dict(tiny_cfg("trainer.max_epochs=9")), "x")
    m = OdometryModule.load_from_checkpoint(run / "checkpoints" / "last.ckpt", weights_only=True)
    assert m.cfg.model.widths == [8, 16, 16, 32]


def test_non_finite_loss_stops_with_step_and_batch(tmp_path):
    cfg = tiny_cfg("trainer.max_steps=4", "optim.batch_size=1")
    order = EpochSampler(5, True, seed=cfg.seed).indices()  # epoch 0 order of the 5 windows
    data = WindowData(SyntheticWindows(cfg, n_pairs=6, nan_at=order[2]), None, None, 1, seed=cfg.seed)
    with pytest.raises(UserError, match="global step 2, batch 2"):
        fit(cfg, tmp_path / "run", data, logger=False, enable_progress_bar=False, limit_val_batches=0)


def test_trajectory_metrics_perfect_and_zero_motion():
    ds = SyntheticWindows(tiny_cfg(), n_pairs=130, window=1)
    G = ds.rel
    idx = np.arange(len(G))
    seq = np.zeros(len(G), dtype=np.int64)
    m = trajectory_metrics(np.r_[seq, seq[:3]], np.r_[idx, idx[:3]], np.r_[G, G[:3]], np.r_[G, G[:3]])
    assert m[0]["t_rel"] < 1e-6
    zero = np.broadcast_to(np.eye(4), G.shape)
    assert trajectory_metrics(seq, idx, zero, G)[0]["t_rel"] > 90.0


DDP_SCRIPT = textwrap.dedent("""
    import sys, torch
    sys.path.insert(0, {tests!r})
    from test_train import SyntheticWindows, tiny_cfg, data_for
    from transfusionodom.inference.calibrate import calibrate_after_fit
    from transfusionodom.training.trainer import fit
    if __name__ == "__main__":
        out = sys.argv[1]
        cfg = tiny_cfg("trainer.max_steps=2", "trainer.strategy=ddp", "trainer.devices=2", "trainer.max_epochs=5",
                       "trainer.precision=32-true", "optim.batch_size=4")
        # 5 pairs -> 4 windows -> 2 a rank -> one step an epoch (global batch 4 = 2 a rank);
        # validation (pairs gathered) after each
        module, trainer = fit(cfg, out, data_for(cfg, n_train=5, val=True), logger=False, enable_progress_bar=False,
                              after_fit=calibrate_after_fit)
        assert trainer.world_size == 2 and trainer.global_step == 2
        t_rel = float(trainer.callback_metrics["val/t_rel"])
        # parameters (BatchNorm running statistics are per-rank buffers, refreshed from rank 0 at each forward)
        torch.save({{"val/t_rel": t_rel, **{{k: v.detach().clone() for k, v in module.model.named_parameters()}}}},
                   f"{{out}}/weights_rank{{trainer.global_rank}}.pt")
""")


def test_ddp_two_processes_gloo_end_with_identical_weights(tmp_path):
    script = tmp_path / "ddp_job.py"
    script.write_text(DDP_SCRIPT.format(tests=str(Path(__file__).resolve().parent)))
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(ROOT / "src"))
    res = subprocess.run([sys.executable, str(script), str(tmp_path / "run")], env=env, capture_output=True,
                         text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    w0 = torch.load(tmp_path / "run" / "weights_rank0.pt", weights_only=True)
    w1 = torch.load(tmp_path / "run" / "weights_rank1.pt", weights_only=True)
    # both ranks scored the same whole validation trajectory (each predicted half, then all_gather)
    assert w0.pop("val/t_rel") == w1.pop("val/t_rel")
    init = dict(OdometryModule(tiny_cfg()).model.named_parameters())
    assert w0.keys() == w1.keys() == init.keys()
    assert all(torch.equal(w0[k], w1[k]) for k in w0)
    assert any(not torch.equal(w0[k], init[k]) for k in w0)  # it trained


def test_config_key_added_after_checkpoint_is_accepted_at_its_default():
    new = to_dict(tiny_cfg())
    old = to_dict(tiny_cfg())
    del old["model"]["heads"]  # a checkpoint written before 'model.heads' existed
    check_same_config(old, new, "x")  # the current value is the default (4): same model
    with pytest.raises(UserError, match="model.heads"):
        check_same_config(old, to_dict(tiny_cfg("model.heads=2")), "x")


def test_lr_schedule_warms_up_decays_and_stays_constant_without_a_step_bound():
    from transfusionodom.training.module import lr_factor

    assert lr_factor(0, 10, 100) == pytest.approx(0.1) and lr_factor(9, 10, 100) == pytest.approx(1.0)
    assert lr_factor(10, 10, 100) == pytest.approx(1.0)
    assert lr_factor(55, 10, 100) == pytest.approx(0.5)
    assert lr_factor(100, 10, 100) == pytest.approx(0.0, abs=1e-12)
    # a pure time budget (max_epochs = max_steps = -1) used to give total 1: lr 0 after one step
    assert [lr_factor(s, 0, 0) for s in (0, 1, 500)] == [1.0, 1.0, 1.0]


def test_ema_checkpoints_hold_the_averaged_weights(tmp_path):
    cfg = tiny_cfg("optim.ema_decay=0.5", "trainer.max_steps=6", "trainer.max_epochs=100",
                   "trainer.checkpoint_every_n_steps=6", "optim.lr=3e-3")
    module, trainer = fit(cfg, tmp_path / "run", data_for(cfg), logger=False, enable_progress_bar=False,
                          limit_val_batches=0)
    ckpt = torch.load(tmp_path / "run" / "checkpoints" / "last.ckpt", weights_only=True)
    avg, raw = ckpt["state_dict"], ckpt["current_model_state"]
    key = next(k for k in avg if k.endswith("head.translation.weight"))
    # the checkpoint's weights are the EMA, not the last step's weights ...
    assert not torch.equal(avg[key], raw[key])
    assert torch.isfinite(avg[key]).all()
    # ... and they are what prediction loads
    from transfusionodom.inference.predict import load_module

    loaded = load_module(tmp_path / "run" / "checkpoints" / "last.ckpt")
    assert torch.equal(loaded.state_dict()[key], avg[key])


@pytest.mark.filterwarnings("ignore:You are trying to `self.log\\(\\)`")
def test_imu_dropout_zeroes_whole_pairs_at_its_rate_and_only_in_training():
    torch.manual_seed(0)
    module = OdometryModule(tiny_cfg("data.imu_dropout=0.3"))
    inputs = {"vertex": torch.randn(4000, 6, 2, 3), "imu": torch.randn(4000, 1, 2, 3) + 3.0}
    out = module.drop_imu(inputs)
    dropped = (out["imu"] == 0).flatten(1).all(1)
    assert 0.27 < dropped.float().mean() < 0.33
    assert torch.equal(out["imu"][~dropped], inputs["imu"][~dropped])      # the rest untouched
    assert out["vertex"] is inputs["vertex"]
    assert OdometryModule(tiny_cfg()).drop_imu(inputs) is inputs            # default 0: off

    seen = []
    forward = module.model.forward
    module.model.forward = lambda x, **kw: seen.append(x["imu"].clone()) or forward(x, **kw)
    module.cfg.data.imu_dropout = 1.0      # (a config refuses 1.0: no IMU at all is modalities=[vertex, normal])
    cfg = module.cfg
    batch = next(iter(torch.utils.data.DataLoader(SyntheticWindows(cfg, n_pairs=12), batch_size=2)))
    module.shared_step(batch, 0, "val")
    module.shared_step(batch, 0, "train")
    assert seen[0].abs().sum() > 0 and torch.count_nonzero(seen[1]) == 0
    with pytest.raises(UserError, match="imu_dropout"):
        tiny_cfg("data.imu_dropout=1.5")


def test_separate_f2g_log_var_trains_a_step_and_predicts_with_the_f2f_head(tmp_path):
    from transfusionodom.data.windows import collate_windows
    from transfusionodom.inference.predict import load_module

    cfg = tiny_cfg("loss.separate_f2g_log_var=true", "trainer.max_steps=2", "trainer.max_epochs=10",
                   "optim.batch_size=4")
    module, _ = fit(cfg, tmp_path / "run", data_for(cfg, n_train=5), logger=False, enable_progress_bar=False,
                    limit_val_batches=0)
    head = module.model.head
    assert head.separate_f2g and head.log_var_f2g_translation.weight.grad is not None
    assert float(head.log_var_f2g_translation.weight.grad.abs().sum()) > 0
    ck = load_module(tmp_path / "run" / "checkpoints" / "last.ckpt")
    # prediction reads the f2f decoders: changing the f2g ones leaves the sigmas unchanged
    batch = next(iter(torch.utils.data.DataLoader(SyntheticWindows(cfg, n_pairs=4, window=1), batch_size=4,
                                                  collate_fn=collate_windows)))
    inputs = {k: v.flatten(0, 1) for k, v in batch["inputs"].items()}
    with torch.no_grad():
        _, s1 = ck.predict_pairs(inputs)
        ck.model.head.log_var_f2g_translation.bias.add_(5.0)
        _, s2 = ck.predict_pairs(inputs)
        ck.model.head.log_var_translation.bias.add_(1.0)
        _, s3 = ck.predict_pairs(inputs)
    assert torch.equal(s1, s2) and not torch.allclose(s1, s3)


def test_fit_calibrates_best_and_last_on_the_validation_pairs(tmp_path):
    from transfusionodom.interpret.uncertainty import calibration
    from transfusionodom.inference.calibrate import pair_errors_and_sigmas
    from transfusionodom.inference.predict import load_module

    cfg = tiny_cfg("trainer.max_steps=2", "trainer.max_epochs=10", "optim.batch_size=4",
                   "calibration.method=variance_scale")
    data = data_for(cfg, n_train=5, val=True)
    fit(cfg, tmp_path / "run", data, logger=False, enable_progress_bar=False, after_fit=calibrate_after_fit)
    for name in ("last.ckpt", "best.ckpt"):
        raw = torch.load(tmp_path / "run" / "checkpoints" / name, weights_only=True)
        assert raw["calibration"]["pairs"] == len(data.val_pairs)
        assert raw["calibration"]["method"] == "variance_scale"
        m = load_module(tmp_path / "run" / "checkpoints" / name)
        e, sig, _, _, _, _ = pair_errors_and_sigmas(m, data.val_pairs)
        cal_sig = np.exp(0.5 * m.calibration.apply_log_var(np.log(sig**2)))
        assert np.allclose(np.mean(e**2 / cal_sig**2, 0), 1.0, rtol=1e-3)
        assert calibration(e, cal_sig)["nll"]["all"] <= calibration(e, sig)["nll"]["all"] + 1e-9


def test_fit_calibrates_with_the_configured_method_on_train_plus_val(tmp_path):
    from torch.utils.data import ConcatDataset

    from transfusionodom.inference.calibrate import calibration_pairs

    cfg = tiny_cfg("trainer.max_steps=2", "trainer.max_epochs=10", "optim.batch_size=4",
                   "calibration.fit_on=train+val", "calibration.bins=2")
    assert cfg.calibration.method == "isotonic"        # the default
    data = data_for(cfg, n_train=5, val=True)
    data.train_pairs = ConcatDataset([SyntheticWindows(cfg, n_pairs=70, window=1, seq="00", seed=3)])
    pairs, seqs = calibration_pairs(cfg, data)
    assert len(pairs) == 70 + len(data.val_pairs) and seqs == [*cfg.data.train_seqs, *cfg.data.val_seqs]
    fit(cfg, tmp_path / "run", data, logger=False, enable_progress_bar=False, after_fit=calibrate_after_fit)
    c = torch.load(tmp_path / "run" / "checkpoints" / "last.ckpt", weights_only=True)["calibration"]
    assert c["method"] == "isotonic" and c["pairs"] == 70 + len(data.val_pairs)
    assert all(1 <= len(x) <= 2 for x in c["log_sigma_raw"])
    # fit_on=val ignores the training pairs
    cfg.calibration.fit_on = "val"
    assert len(calibration_pairs(cfg, data)[0]) == len(data.val_pairs)


def test_fit_calibrates_only_the_configured_checkpoints_with_the_bins_quantile(tmp_path):
    cfg = tiny_cfg("trainer.max_steps=2", "trainer.max_epochs=10", "optim.batch_size=4", "calibration.bins=2",
                   "calibration.checkpoints=[last]", "calibration.bin_quantile=0.9545")
    data = data_for(cfg, n_train=5, val=True)
    fit(cfg, tmp_path / "run", data, logger=False, enable_progress_bar=False, after_fit=calibrate_after_fit)
    ck = tmp_path / "run" / "checkpoints"
    last = torch.load(ck / "last.ckpt", weights_only=True)
    assert last["calibration"]["method"] == "isotonic"
    assert "calibration" not in torch.load(ck / "best.ckpt", weights_only=True)     # written, not calibrated
    # the stored map is the quantile's: refit the same pairs both ways and compare
    from transfusionodom.inference.calibrate import pair_errors_and_sigmas
    from transfusionodom.uncertainty.calibration import fit_calibration
    from transfusionodom.inference.predict import load_module

    m = load_module(ck / "last.ckpt")
    e, sig = pair_errors_and_sigmas(m, data.val_pairs)[:2]
    q = fit_calibration(e, sig, "isotonic", bins=2, quantile=0.9545)
    assert np.allclose(np.concatenate(last["calibration"]["log_sigma"]), np.concatenate(q.log_sigma))


def _patch_priors(monkeypatch, module, cfg, estimate):
    """Make the model's motion priors ``estimate(true motion (W, 6), mean (6,))`` of each window."""
    motion = {}                                   # vertex tensor id -> its window's true motion

    real_getitem = SyntheticWindows.__getitem__

    def getitem(self, k):
        s = real_getitem(self, k)
        t, r = geometry.pose_to_representation(s["f2f"].double(), cfg.loss.f2f_rotation)
        motion[s["inputs"]["vertex"].data_ptr()] = torch.cat([t, r], -1).float()
        return s

    def priors(inputs):
        mean = torch.cat([module.model.head.t_mean, module.model.head.r_mean]).float()
        return estimate(motion[inputs["vertex"].data_ptr()], mean)

    monkeypatch.setattr(SyntheticWindows, "__getitem__", getitem)
    monkeypatch.setattr(SyntheticWindows, "f2f_targets",
                        lambda self: np.stack([self.rel[k:k + self.W] for k in range(self.n)]), raising=False)
    monkeypatch.setattr(module.model, "motion_priors", priors)


def test_lidar_prior_gain_starts_at_the_slope_of_the_motion_on_the_step(monkeypatch):
    """A geometric step that sees half of every deviation from the mean motion gets gain 2."""
    from transfusionodom.training.prior_fit import start_head_at_prior

    cfg = tiny_cfg("model.lidar_prior=point_to_plane")
    module = OdometryModule(cfg)
    train = SyntheticWindows(cfg, n_pairs=40)
    _patch_priors(monkeypatch, module, cfg, lambda y, mean: {"lidar_prior": mean + 0.5 * (y - mean)})
    assert start_head_at_prior(module, train)
    gain = module.model.head.prior_gain.detach()
    torch.testing.assert_close(gain[[0, 5]], torch.tensor([2.0, 2.0]), atol=1e-3, rtol=0)
    assert torch.all((gain >= 0) & (gain <= 3))


def test_two_priors_on_a_rotation_axis_get_the_least_squares_mix(monkeypatch):
    """With the ICP and the gyro both on the rotation axes, an exact gyro and an ICP rotation that
    is pure noise: the gyro's yaw gain goes to 1, the ICP's to 0, the ICP's forward gain stays 1
    (the synthetic motion moves only x and yaw)."""
    from transfusionodom.training.prior_fit import start_head_at_prior

    cfg = tiny_cfg("model.lidar_prior=point_to_plane", "model.imu_prior=gyro")
    module = OdometryModule(cfg)
    assert module.model.head.prior_axes == (0, 1, 2, 3, 4, 5, 3, 4, 5)
    torch.testing.assert_close(module.model.head.prior_gain.detach(), torch.tensor([1.0] * 3 + [0.5] * 6))
    train = SyntheticWindows(cfg, n_pairs=40)
    gen = torch.Generator().manual_seed(0)

    def estimate(y, mean):
        noise = mean[3:] + 1e-3 * torch.randn(y.shape[0], 3, generator=gen)
        return {"lidar_prior": torch.cat([y[:, :3], noise], 1), "gyro_prior": y[:, 3:]}

    _patch_priors(monkeypatch, module, cfg, estimate)
    assert start_head_at_prior(module, train)
    gain = module.model.head.prior_gain.detach()
    torch.testing.assert_close(gain[[0, 8]], torch.ones(2), atol=0.02, rtol=0)
    assert gain[5].abs() < 0.05
    # x and yaw are explained exactly: their corrections get the smallest scale
    from transfusionodom.training.prior_fit import CORRECTION_MIN
    c = module.model.head.correction_scale
    torch.testing.assert_close(c[[0, 5]], torch.full((2,), CORRECTION_MIN), atol=2e-3, rtol=0)


def test_correction_scale_is_the_residual_spread_after_the_prior(monkeypatch):
    """An ICP whose x is the motion plus noise of 0.3 x the motion's spread: x's correction scale is
    0.3 (the decoder's output is in units of what the prior leaves), yaw's exact prior gets the floor."""
    from transfusionodom.training.prior_fit import start_head_at_prior

    cfg = tiny_cfg("model.lidar_prior=point_to_plane")
    module = OdometryModule(cfg)
    train = SyntheticWindows(cfg, n_pairs=400)
    gen = torch.Generator().manual_seed(1)

    def estimate(y, mean):
        g = y.clone()
        g[:, 0] += 0.3 * module.model.head.t_scale[0] * torch.randn(len(y), generator=gen)
        return {"lidar_prior": g}

    _patch_priors(monkeypatch, module, cfg, estimate)
    assert start_head_at_prior(module, train)
    c = module.model.head.correction_scale
    # least squares shrinks the noisy prior's gain to 1 / (1 + 0.3^2): the residual is 0.3 / sqrt(1.09)
    assert abs(float(c[0]) - 0.3 / 1.09 ** 0.5) < 0.05, c
    assert float(c[5]) < 0.02


def test_calibration_train_worlds_picks_evenly_spread_training_sequences():
    from transfusionodom.data.loaders import calibration_train_seqs

    seqs = [f"{k:02d}" for k in range(16)]
    assert calibration_train_seqs(seqs, 0) == seqs and calibration_train_seqs(seqs, 16) == seqs
    assert calibration_train_seqs(seqs, 4) == ["00", "05", "10", "15"]
    assert calibration_train_seqs(seqs, 1) == ["00"]


def test_calibration_pairs_name_only_the_training_worlds_they_hold():
    from types import SimpleNamespace

    from transfusionodom.inference.calibrate import calibration_pairs

    cfg = tiny_cfg("calibration.fit_on=train+val", "data.train_seqs=[00,01,02,03]", "data.val_seqs=[04]")
    data = SimpleNamespace(train_pairs=[1, 2, 3], val_pairs=[4], train_pair_seqs=["01", "03"])
    pairs, seqs = calibration_pairs(cfg, data)
    assert seqs == ["01", "03", "04"] and len(pairs) == 4


def test_reused_icp_priors_train_to_the_same_weights(tmp_path):
    from transfusionodom.model.priors.icp import projective_icp
    from transfusionodom.training.icp_memo import IcpMemo

    runs = {}
    for reuse in (True, False):
        cfg = tiny_cfg("model.lidar_prior=point_to_plane", f"trainer.reuse_icp={str(reuse).lower()}",
                       "trainer.max_steps=6", "trainer.max_epochs=50", "optim.batch_size=2", "trainer.precision=32-true")
        torch.manual_seed(0)
        runs[reuse], _ = fit(cfg, tmp_path / str(reuse), data_for(cfg, n_train=6), logger=False,
                             enable_progress_bar=False, limit_val_batches=0)
    memo = runs[True].icp_memo
    assert runs[False].icp_memo is None
    # 6 pairs in 5 windows of 2, 2 windows a batch: the first epoch computes, the later ones reuse
    assert set(memo.table) == {("00", i) for i in range(6)} and memo.reused >= 3 and memo.computed >= 1
    data = data_for(tiny_cfg(), n_train=6).train
    for k in range(len(data)):                    # each remembered pair is that pair's own ICP
        w = data[k]
        motion, sigma = projective_icp(w["inputs"]["vertex"], w["inputs"]["normal"], *runs[True].model.fov,
                                       with_sigma=True)
        for j in range(2):
            torch.testing.assert_close(memo.table[("00", w["start"] + j)], torch.cat([motion[j], sigma[j]]),
                                       rtol=1e-5, atol=1e-6)
    a, b = runs[True].state_dict(), runs[False].state_dict()
    assert a.keys() == b.keys()
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=1e-4, atol=1e-5, msg=k)
    assert not IcpMemo.applies(tiny_cfg("model.lidar_prior=point_to_plane", "data.augment_reverse=true"),
                               runs[True].model)
