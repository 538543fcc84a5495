"""Shared test helpers: where the real KITTI samples live, and a quiet, single-thread torch."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("MPLBACKEND", "Agg")
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # see cli.main

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
KITTI = SHARED / "data" / "kitti"


@pytest.fixture(scope="session")
def kitti_dir() -> Path:
    """../shared/data/kitti (real KITTI GT poses, aligned IMU, one scan); skip if absent."""
    if not (KITTI / "poses" / "00.txt").is_file():
        pytest.skip(f"real KITTI samples not found at {KITTI} (the repo's sibling shared/ folder)")
    return KITTI


@pytest.fixture(autouse=True, scope="session")
def _torch_threads():
    try:
        import torch

        torch.set_num_threads(max(1, min(2, os.cpu_count() or 1)))
    except ImportError:  # pragma: no cover
        pass
    yield


@pytest.fixture
def tiny_checkpoint(tmp_path):
    """(dataset root, checkpoint): a 14-frame KITTI-layout dataset with IMU and a random tiny model
    saved in tfodom train's checkpoint format (for the commands that load one)."""
    import sys

    import torch

    sys.path.insert(0, str(Path(__file__).parent))
    from test_baselines import _write_dataset

    from transfusionodom.config import load_config
    from transfusionodom.training.module import OdometryModule

    root = tmp_path / "data"
    _write_dataset(root)
    torch.manual_seed(0)
    module = OdometryModule(load_config("tiny.yaml", ["data.imu_source=mat"]))
    ckpt = tmp_path / "model.ckpt"
    torch.save({"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams)}, ckpt)
    return root, ckpt
