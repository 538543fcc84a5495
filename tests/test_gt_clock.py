"""Ground truth re-timed to the scans' clock (evaluation/gt_clock.py): a car at constant velocity whose
OXTS stamps jitter by the OXTS's 10 ms period, while its scans are evenly spaced."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from transfusionodom.evaluation import gt_clock
from transfusionodom.io.formats import read_poses, write_poses
from transfusionodom.io.writers import datetime_line

SPEED, YAW_RATE, PERIOD = 8.0, 0.2, 0.1     # m/s, rad/s, s


def _pose(t: float) -> np.ndarray:
    """Constant speed along x of a frame turning at a constant rate about z (a circle)."""
    a = YAW_RATE * t
    T = np.eye(4)
    T[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    T[0, 3], T[1, 3] = SPEED / YAW_RATE * np.sin(a), SPEED / YAW_RATE * (1 - np.cos(a))
    return T


def _stamps(n: int, seed: int = 0) -> np.ndarray:
    """Scan k at k * PERIOD, its OXTS record up to 10 ms off (whole OXTS samples)."""
    jitter = np.random.default_rng(seed).integers(-1, 2, n) * 0.01
    return np.arange(n) * PERIOD + jitter


def test_regular_clock_is_the_line_through_the_stamps():
    k = np.arange(20)
    assert np.allclose(gt_clock.regular_clock(3.0 + 0.1036 * k), 3.0 + 0.1036 * k, atol=1e-12)
    t = 0.1 * k + np.where(k % 3 == 0, 0.01, 0.0)
    fit = gt_clock.regular_clock(t)
    assert np.allclose(np.diff(fit), np.diff(fit)[0]) and abs(np.diff(fit)[0] - 0.1) < 1e-3


def test_poses_at_interpolates_inside_and_moves_on_beyond_the_ends():
    t_src = _stamps(15, seed=1) + 0.02            # the first and last stamps lie inside the asked span
    T_src = np.stack([_pose(t) for t in t_src])
    t = np.arange(15) * PERIOD
    got = gt_clock.poses_at(t_src, T_src, t)
    want = np.stack([_pose(x) for x in t])
    # linear translation along a chord of a 40 m circle: L^2 / 8R <= 5 mm; taking the stamped poses as the
    # scans' ones would be v x (up to 30 ms) off
    assert np.abs(got - want)[:, :3, 3].max() < 5e-3 < 0.05 * np.abs(T_src - want)[:, :3, 3].max()
    assert np.abs(got - want)[:, :3, :3].max() < 1e-9       # constant yaw rate: slerp is exact
    exact = gt_clock.poses_at(t_src, T_src, t_src)
    assert np.allclose(exact, T_src, atol=1e-12)


def _raw_tree(root: Path, t_oxts: np.ndarray, t_velo: np.ndarray) -> Path:
    drive = "2011_01_01_drive_0001"
    (root / "poses").mkdir(parents=True)
    write_poses(root / "poses" / "00.txt", np.stack([np.linalg.inv(_pose(t_oxts[0])) @ _pose(t) for t in t_oxts]))
    for sub, t in (("oxts", t_oxts), ("velodyne_points", t_velo)):
        (root / "raw" / f"{drive}_sync" / sub).mkdir(parents=True)
        (root / "raw" / f"{drive}_sync" / sub / "timestamps.txt").write_text(
            "".join(datetime_line(10.0 + x) + "\n" for x in t))
    (root / "raw" / "drives.json").write_text(json.dumps({"00": {"drive": drive, "start_frame": 0}}))
    return root


@pytest.mark.parametrize("velodyne", ["same as oxts", "its own stamps"])
def test_retimed_ground_truth_has_the_scans_even_motion(tmp_path, velodyne):
    n = 30
    t_oxts = _stamps(n, seed=2)
    t_oxts[0] = 0.0                                   # the fitted line then starts near 0 as the scans do
    t_velo = t_oxts if velodyne == "same as oxts" else np.arange(n) * PERIOD + 0.0005
    data = _raw_tree(tmp_path, t_oxts, t_velo)
    summary = gt_clock.write_retimed(data, "00", data / "poses_scan_clock")
    want_source = "regular clock fitted to the stamps" if velodyne == "same as oxts" else "velodyne stamps"
    assert summary["source"] == want_source
    assert summary["intervals_ms"][0] < 95 and summary["intervals_ms"][2] > 105     # the jitter is reported
    T_dev, _ = read_poses(data / "poses" / "00.txt")
    T_new, _ = read_poses(data / "poses_scan_clock" / "00.txt")
    assert np.allclose(T_new[0], np.eye(4), atol=1e-9)
    step = lambda T: np.linalg.norm(np.stack([np.linalg.inv(a) @ b for a, b in zip(T[:-1], T[1:])])[:, :3, 3], axis=1)
    dev, new = step(T_dev), step(T_new)
    assert dev.std() > 0.03                           # the devkit's steps carry v x jitter (8 m/s x 10 ms)
    assert new.std() < 0.1 * dev.std() and abs(new.mean() - SPEED * PERIOD) < 0.01


def test_no_clock_without_raw_stamps(tmp_path):
    assert gt_clock.scan_clock(tmp_path, "00") is None
    assert gt_clock.write_retimed(tmp_path, "00", tmp_path / "out") is None and not (tmp_path / "out").exists()
