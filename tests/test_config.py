import subprocess
import sys

import pytest

from transfusionodom.config import Config, load_config, save_config, to_dict, from_dict
from transfusionodom.errors import UserError


def test_defaults_are_the_papers_training_settings():
    cfg = load_config()
    assert cfg.data.window == 8 and cfg.optim.batch_size == 16 and cfg.trainer.max_epochs == 250
    assert cfg.model.heads == 4 and cfg.model.lidar_layers == [3, 4, 6, 3] and cfg.model.imu_layers == [2, 2, 2, 2]
    assert (cfg.loss.f2f_rotation, cfg.loss.f2g_rotation, cfg.loss.distance) == ("euler", "se3", "l2")


def test_overrides_are_typed_and_quaternion_sets_rotation_dim():
    cfg = load_config(None, ["optim.lr=0.001", "loss.f2f_rotation=quaternion", "data.train_seqs=[00,01]"])
    assert cfg.optim.lr == pytest.approx(1e-3)
    assert cfg.model.rotation_dim == 4
    assert cfg.data.train_seqs == ["00", "01"]


@pytest.mark.parametrize("override, fragment", [
    ("optim.lr=fast", "optim.lr"),
    ("model.nonsense=1", "nonsense"),
    ("loss.distance=l3", "loss.distance"),
    ("noequals", "key=value"),
    ("calibration.bin_quantile=1.0", "calibration.bin_quantile"),
    ("calibration.bin_quantile=-0.5", "calibration.bin_quantile"),
    ("calibration.checkpoints=[best,newest]", "calibration.checkpoints"),
    ("calibration.checkpoints=[last,last]", "calibration.checkpoints"),
])
def test_bad_overrides_are_refused_with_the_key(override, fragment):
    with pytest.raises(UserError, match=fragment):
        load_config(None, [override])


def test_yaml_base_chain_and_round_trip(tmp_path):
    (tmp_path / "a.yaml").write_text("optim:\n  lr: 0.01\nmodel:\n  heads: 2\n")
    (tmp_path / "b.yaml").write_text("base: a.yaml\nmodel:\n  heads: 8\n")
    cfg = load_config(tmp_path / "b.yaml")
    assert cfg.optim.lr == pytest.approx(0.01) and cfg.model.heads == 8
    save_config(cfg, tmp_path / "out.yaml")
    again = load_config(tmp_path / "out.yaml")
    assert to_dict(again) == to_dict(cfg)
    assert to_dict(from_dict(to_dict(cfg))) == to_dict(cfg)


def test_missing_config_file_is_a_user_error(tmp_path):
    with pytest.raises(UserError, match="not found"):
        load_config(tmp_path / "nope.yaml")


def test_cli_lists_commands_and_unknown_command_exits_2():
    out = subprocess.run([sys.executable, "-m", "transfusionodom", "--help"], capture_output=True, text=True)
    assert out.returncode == 0 and "evaluate" in out.stdout and "simulate" in out.stdout
    bad = subprocess.run([sys.executable, "-m", "transfusionodom", "fly"], capture_output=True, text=True)
    assert bad.returncode == 2 and "unknown command" in bad.stderr
