"""The paper configuration and the ablation configs say what the paper says (its Sec. IV training
settings, TransFuser's encoder, the ablation case table); the learnable IMU enlargement of
Sec. III.A.2 is an option; the configured batch is the global one on any number of devices."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from transfusionodom.config import load_config
from transfusionodom.errors import UserError
from transfusionodom.experiments import ablation, cases, splits

# paper Sec. IV.A + TransFuser's published encoder (8 layers, 4 heads, expansion 4, dropout 0.1)
PAPER_SETTINGS = {"model.depth": 8, "model.heads": 4, "model.mlp_ratio": 4.0, "model.dropout": 0.1,
                  "data.window": 8, "optim.batch_size": 16, "model.imu_enlarge": "interpolate",
                  "model.token_grids": [[15, 18], [12, 15], [10, 12], [6, 10]], "model.multi_layer": True,
                  "model.multi_task": True, "model.share_lidar_backbone": True}

# the paper's ablation table: (homogeneous = vertex<->normal, heterogeneous = LiDAR<->IMU, shared
# vertex/normal backbone, multi-layer, multi-task, fixed token grid, transformer mode or None).
# Case (3) ran without sharing: the paper introduced it "to overcome the overfitting problem" of (3).
CASE_TABLE = {
    "case1": ("concat", "concat", True, True, True, False, None),
    "case2": ("smaf", "smaf", True, True, True, False, None),
    "case3_two_stage": ("transformer", "transformer", False, True, True, False, "two_stage"),
    "case3_joint": ("transformer", "transformer", False, True, True, False, "joint"),
    "case4_concat_smaf": ("concat", "smaf", True, True, True, False, None),
    "case4_smaf_concat": ("smaf", "concat", True, True, True, False, None),
    "case5_concat_transformer": ("concat", "transformer", True, True, True, False, None),
    "case5_transformer_concat": ("transformer", "concat", True, True, True, False, "two_stage"),
    "case6": ("smaf", "transformer", True, True, True, False, None),
    "case7": ("smaf", "transformer", True, True, True, True, None),
    # extra rows (no paper numbers)
    "case3_two_stage_shared": ("transformer", "transformer", True, True, True, False, "two_stage"),
    "case3_joint_shared": ("transformer", "transformer", True, True, True, False, "joint"),
    "imu_learned": ("smaf", "transformer", True, True, True, False, None),
}


def _get(cfg, dotted: str):
    sec, key = dotted.split(".")
    return getattr(getattr(cfg, sec), key)


def _switches(cfg) -> tuple:
    m = cfg.model
    mode = m.transformer_mode if m.homogeneous_fusion == "transformer" else None
    return (m.homogeneous_fusion, m.heterogeneous_fusion, m.share_lidar_backbone, m.multi_layer, m.multi_task,
            m.fixed_token_grid, mode)


def test_paper_config_has_the_papers_and_transfusers_settings():
    cfg = load_config("paper.yaml")
    assert {k: _get(cfg, k) for k in PAPER_SETTINGS} == PAPER_SETTINGS
    assert (cfg.preprocess.height, cfg.preprocess.width) == (64, 720)


@pytest.mark.parametrize("name", ["small.yaml", "tiny.yaml", "lidar_only.yaml"])
def test_cpu_configs_keep_one_encoder_layer(name):
    """small/tiny (and so the demo and the experiments' default base) stay at depth 1; the
    uni-modal configs inherit paper.yaml (depth 8) like the other paper-scale configs."""
    expected = 8 if name == "lidar_only.yaml" else 1
    assert load_config(name).model.depth == expected


def test_ablation_rows_are_every_case_yaml_with_the_paper_case_switches(tmp_path):
    assert [c.name for c in ablation.cases()] == list(CASE_TABLE)
    split = splits.Split(["00"], ["01"], ["02"])
    for case in ablation.cases():
        # at the paper's scale (the YAML with its base) ...
        assert _switches(load_config(case.yaml)) == CASE_TABLE[case.name], case.name
        # ... and as the experiment runs it: the YAML's own keys on the small base
        cfg, _ = cases.case_config("small", case.yaml, split, tmp_path)
        assert _switches(cfg) == CASE_TABLE[case.name], case.name
        assert cfg.model.depth == 1 and cfg.model.widths == [16, 32, 64, 128]
        assert cfg.model.imu_enlarge == ("learned" if case.name == "imu_learned" else "interpolate")
    assert {c.paper["case"] for c in ablation.cases() if c.name.endswith("_shared") or c.name == "imu_learned"} \
        == {None}


# ----------------------------------------------------------------------------- IMU enlargement

def _tiny_model(*overrides):
    from transfusionodom.model import model_from_config

    torch.manual_seed(0)
    cfg = load_config("tiny.yaml", list(overrides))
    return cfg, model_from_config(cfg)


def test_learned_imu_enlargement_maps_the_raw_window_to_the_image_and_learns():
    from transfusionodom.model.info import example_inputs

    cfg, model = _tiny_model("model.imu_enlarge=learned", "preprocess.imu_channels=3")
    x = example_inputs(cfg, batch=2)
    assert x["imu"].shape == (2, 3, cfg.preprocess.imu_gamma, 6)                 # the raw window
    assert model.imu_enlarge(x["imu"]).shape == (2, 3, 16, 64)                    # the IMU image size
    model.train()
    out = model(x)
    (out["translation"].square().sum() + out["rotation"].square().sum()).backward()
    up = model.imu_enlarge.up
    assert up.weight.grad is not None and up.weight.grad.abs().sum() > 0 and up.bias.grad.abs().sum() > 0


def test_learned_imu_enlargement_covers_every_paper_size_exactly():
    from transfusionodom.model.backbone import LearnedImuEnlarge

    for size in ((64, 720), (32, 256), (16, 64), (10, 6)):
        up = LearnedImuEnlarge(1, (10, 6), size)
        ones = up(torch.ones(1, 1, 10, 6))
        assert ones.shape[-2:] == size
        assert (ones > 0).all()                                  # no cell of the image left out
    with pytest.raises(ValueError, match="at least"):
        LearnedImuEnlarge(1, (10, 6), (8, 720))


def test_default_keeps_the_interpolated_imu_image_and_no_learned_layer():
    from transfusionodom.preprocess.imu_image import imu_input_size as imu_image_size
    from transfusionodom.preprocess.imu_image import imu_image

    cfg, model = _tiny_model()
    assert model.imu_enlarge is None and imu_image_size(cfg) == (16, 64)
    assert not any("imu_enlarge" in k for k in model.state_dict())
    learned = load_config("tiny.yaml", ["model.imu_enlarge=learned"])
    assert imu_image_size(learned) == (learned.preprocess.imu_gamma, 6)
    # the loader's resize to the window's own size hands the raw window over unchanged
    win = np.random.default_rng(0).standard_normal((3, 10, 6)).astype(np.float32)
    np.testing.assert_array_equal(imu_image(win, 10, 6, 1)[:, 0], win)
    with pytest.raises(UserError, match="imu_enlarge"):
        load_config("tiny.yaml", ["model.imu_enlarge=bicubic"])


# ----------------------------------------------------------------------------- batch across devices

@pytest.mark.parametrize("world,per", [(1, 16), (2, 8), (4, 4), (16, 1)])
def test_global_batch_splits_over_the_world(world, per):
    from transfusionodom.data.loaders import WindowData, per_device_batch

    assert per_device_batch(16, world) == per

    class FakeTrainer:
        global_rank, world_size = 0, world

    data = WindowData(list(range(40)), None, None, batch_size=16)
    data.trainer = FakeTrainer()
    assert data.batch_size == per and data.global_batch_size == 16


@pytest.mark.parametrize("world", [3, 5, 32])
def test_global_batch_that_does_not_split_is_refused(world):
    from transfusionodom.data.loaders import per_device_batch

    with pytest.raises(UserError, match="optim.batch_size=16 .* multiple of"):
        per_device_batch(16, world)


def test_train_line_names_global_batch_and_learning_rate():
    from transfusionodom.training.trainer import batch_line

    line = batch_line(load_config("paper.yaml"), 4, 4)
    assert line.startswith("batch: 16 windows (128 pairs) a step globally = 4 per process x 4")
    assert "learning rate 0.0001" in line


def test_fit_prints_the_batch_line_and_refuses_an_uneven_split_before_writing(tmp_path, monkeypatch):
    import lightning as L

    from test_train import data_for, tiny_cfg
    from transfusionodom.training.trainer import fit

    cfg = tiny_cfg("trainer.max_steps=1", "trainer.precision=32-true")          # global batch 2
    lines: list[str] = []
    fit(cfg, tmp_path / "one", data_for(cfg), logger=False, enable_progress_bar=False, log=lines.append)
    assert lines[0] == ("batch: 2 windows (4 pairs) a step globally = 2 per process x 1 process(es); learning rate "
                        "0.0001 (optim.lr, not scaled: the batch is global)")
    assert len(lines) == 2 and lines[1].startswith("training: 1 steps (from step 0)")   # the run's progress line
    monkeypatch.setattr(L.Trainer, "world_size", property(lambda self: 3))      # as on 3 devices
    with pytest.raises(UserError, match="optim.batch_size=2 .* multiple of 3"):
        fit(cfg, tmp_path / "three", data_for(cfg), logger=False, enable_progress_bar=False, log=lines.append)
    assert not (tmp_path / "three").exists()
