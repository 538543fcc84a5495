"""`tfodom reliance`: input variants, slopes, and the whole command on a checkpoint."""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from torch.utils.data import Dataset

from transfusionodom.interpret import reliance
from transfusionodom.geometry import euler_to_matrix


def test_still_images_repeats_the_first_frame_and_mean_imu_zeroes():
    x = {"vertex": torch.arange(2 * 6 * 2 * 2.0).view(2, 6, 2, 2), "imu": torch.ones(2, 1, 2, 2)}
    s = reliance.still_images(x)
    assert torch.equal(s["vertex"][:, 3:], x["vertex"][:, :3]) and torch.equal(s["vertex"][:, :3], x["vertex"][:, :3])
    assert not torch.equal(x["vertex"][:, 3:], x["vertex"][:, :3])        # the input itself is not changed
    assert s["imu"] is x["imu"]
    assert torch.count_nonzero(reliance.mean_imu(x)["imu"]) == 0
    assert list(reliance.variants(["vertex", "normal", "imu"])) == ["as recorded", "LiDAR still", "IMU at mean"]
    assert list(reliance.variants(["imu"])) == ["as recorded", "IMU at mean"]
    assert list(reliance.variants(["rgb", "depth"])) == ["as recorded", "camera still"]


def test_fit_recovers_slopes_and_axis_values_read_euler_in_degrees():
    g = np.random.default_rng(0)
    gt = g.normal(size=(500, 6))
    pred = gt * np.array([1.0, 0.5, 0.0, 2.0, 1.0, -1.0]) + 0.3
    res = reliance.fit(pred, gt)
    assert [round(res[a]["slope"], 6) for a in reliance.AXES] == [1.0, 0.5, 0.0, 2.0, 1.0, -1.0]
    assert res["x"]["rmse"] == pytest.approx(0.3)
    e = torch.tensor([[0.01, -0.02, 0.05]], dtype=torch.float64)
    T = np.eye(4)[None].repeat(1, 0)
    T[0, :3, :3] = euler_to_matrix(e)[0].numpy()
    T[0, :3, 3] = [1.0, 2.0, 3.0]
    assert np.allclose(reliance.axis_values(T)[0], [1, 2, 3, *np.degrees([0.01, -0.02, 0.05])])


class _Pairs(Dataset):
    """Pairs whose true forward motion is written into the IMU image and the LiDAR's second frame."""

    def __init__(self, n=40):
        self.fwd = np.linspace(0.2, 1.4, n)
        self.seqs = {"00": SimpleNamespace(poses=np.eye(4)[None].repeat(n + 1, 0))}

    def f2f_targets(self):
        T = np.eye(4)[None].repeat(len(self.fwd), 0)
        T[:, 0, 3] = self.fwd
        return T[:, None]

    def __len__(self):
        return len(self.fwd)

    def __getitem__(self, i):
        f2f = torch.eye(4, dtype=torch.float64)
        f2f[0, 3] = self.fwd[i]
        v = torch.zeros(1, 6, 2, 2)
        v[:, 3:] = float(self.fwd[i])
        return {"inputs": {"vertex": v, "imu": torch.full((1, 1, 2, 2), float(self.fwd[i]))}, "f2f": f2f[None]}


class _Module:
    """A 'model' that reads its forward motion from the IMU only."""

    class cfg:
        class data:
            modalities = ["vertex", "imu"]

    @staticmethod
    def model(inputs):
        return {"x": inputs["imu"].mean(dim=(1, 2, 3))}

    @staticmethod
    def pairs_from_output(out):
        T = torch.eye(4, dtype=torch.float64).repeat(len(out["x"]), 1, 1)
        T[:, 0, 3] = out["x"].double()
        return T, torch.zeros(len(out["x"]), 6)


def test_analyse_finds_which_input_the_forward_motion_comes_from():
    res = reliance.analyse(_Module(), {"00": _Pairs(), "01": _Pairs(10)}, batch_size=8)
    v = res["variants"]
    assert res["pairs"] == 50
    assert v["as recorded"]["x"]["slope"] == pytest.approx(1.0)
    assert v["LiDAR still"]["x"]["slope"] == pytest.approx(1.0)      # the LiDAR's motion is not used
    assert v["IMU at mean"]["x"]["slope"] == pytest.approx(0.0, abs=1e-9)
    assert v["as recorded"]["yaw"]["slope"] != v["as recorded"]["yaw"]["slope"]   # NaN: no yaw in the truth
    md = reliance.markdown(res)
    assert md.count("\n| ") == 3 and "| IMU at mean | 0.00 | -" in md
    lines = reliance.summary_lines(res)
    assert any("IMU at mean: the forward motion slope goes from 1.00 to 0.00" in s for s in lines)


def test_analyse_on_one_pair_in_k_reads_the_same_pairs_of_every_row():
    """every=3: pairs 0, 3, 6, ... of each sequence, in the predicted rows, the truth and the recorded row."""
    from transfusionodom.errors import UserError

    seqs = {"00": _Pairs(), "01": _Pairs(10)}
    recorded = {}
    for name, p in seqs.items():               # an as-recorded row that is not linear in the truth
        T = np.eye(4)[None].repeat(len(p), 0)
        T[:, 0, 3] = p.fwd ** 3
        recorded[name] = T
    res = reliance.analyse(_Module(), seqs, batch_size=8, recorded=recorded, every=3)
    assert res["pairs"] == 14 + 4 and res["every"] == 3
    gt = np.concatenate([p.fwd[::3] for p in seqs.values()])
    want = reliance.fit(np.c_[gt ** 3, np.zeros((len(gt), 5))], np.c_[gt, np.zeros((len(gt), 5))])
    assert res["variants"]["as recorded"]["x"]["slope"] == pytest.approx(want["x"]["slope"])
    assert res["variants"]["LiDAR still"]["x"]["slope"] == pytest.approx(1.0)
    assert res["forward_mean"]["ground truth"] == pytest.approx(gt.mean())
    assert "18 pairs of 00, 01 (one pair in 3)" in reliance.markdown(res)
    with pytest.raises(UserError, match="every 0"):
        reliance.analyse(_Module(), seqs, every=0)


def test_reliance_command_on_a_checkpoint(tmp_path, tiny_checkpoint):
    from transfusionodom.cli import main

    root, ckpt = tiny_checkpoint
    out = tmp_path / "rel"
    assert main(["reliance", "--checkpoint", str(ckpt), "--data", str(root), "--seqs", "00", "--out", str(out)]) == 0
    res = json.loads((out / "reliance.json").read_text())
    assert list(res["variants"]) == ["as recorded", "LiDAR still", "IMU at mean"] and res["pairs"] > 5
    assert all(np.isfinite(a["rmse"]) for v in res["variants"].values() for a in v.values())
    assert (out / "reliance.md").read_text().startswith("| input |")
    assert main(["reliance", "--checkpoint", str(tmp_path / "missing.ckpt"), "--data", str(root),
                 "--seqs", "00", "--out", str(tmp_path / "x")]) == 2
    assert not (tmp_path / "x").exists()


def test_the_as_recorded_row_can_be_read_from_the_checkpoints_predictions(tmp_path, tiny_checkpoint):
    """reliance_report(recorded_dir=...) reads the as-recorded poses that tfodom predict wrote with the
    same checkpoint (the demo does, to save a pass): the same table as predicting them again."""
    from transfusionodom.cli import main
    from transfusionodom.interpret.reliance import reliance_report

    root, ckpt = tiny_checkpoint
    pred = tmp_path / "pred"
    assert main(["predict", "--checkpoint", str(ckpt), "--data", str(root), "--seqs", "00", "--out", str(pred)]) == 0
    again = reliance_report(ckpt, root, ["00"], tmp_path / "a")
    read = reliance_report(ckpt, root, ["00"], tmp_path / "b", recorded_dir=pred)
    assert read["pairs"] == again["pairs"]
    for variant in again["variants"]:
        for axis, fit in again["variants"][variant].items():
            assert abs(read["variants"][variant][axis]["slope"] - fit["slope"]) < 1e-4, (variant, axis)
