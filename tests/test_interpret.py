"""Attention statistics, overlays and SMAF summaries (interpret.cross_attention, interpret.smaf), their plots, and `tfodom attention`."""

from __future__ import annotations

import numpy as np
import pytest

from transfusionodom.interpret import cross_attention as S
from transfusionodom.interpret import smaf


def _hand_built(n_l: int = 6, n_i: int = 4) -> np.ndarray:
    """Attention (1 sample, 2 heads, M, M) with a known answer.

    Head 0: every query attends only to its own modality (top-5 of a 6-token LiDAR block
    are all LiDAR; IMU rows give 4 IMU keys + 1 LiDAR key). Head 1: LiDAR rows 0..2 put
    their top-5 mass on the 4 IMU keys (+1 LiDAR) -> 4 other >= 3; LiDAR rows 3..5 put 2 on
    IMU keys and 3 on LiDAR keys -> 2 other < 3; all IMU rows put top-5 on LiDAR keys.
    """
    M = n_l + n_i
    A = np.full((2, M, M), 1e-3)
    A[0, :n_l, :n_l] = 1.0
    A[0, n_l:, n_l:] = 1.0
    A[0, n_l:, 0] = 0.5                         # 5th-best key of IMU rows: one LiDAR token
    for q in range(3):
        A[1, q, n_l:] = 1.0
        A[1, q, q] = 0.5
    for q in range(3, n_l):
        A[1, q, [0, 1, 2]] = 1.0
        A[1, q, [n_l, n_l + 1]] = 0.9
    A[1, n_l:, :5] = 1.0
    A /= A.sum(-1, keepdims=True)
    return A[None]


def test_cross_topk_counts_on_a_hand_built_matrix():
    A = _hand_built()
    c = S.cross_topk_counts(A, n_lidar=6)
    assert c.tolist() == [[0, 0], [3, 4]]


def test_cross_attention_stats_accumulate_percentages_over_frames_and_render_paper_table():
    A = _hand_built()
    st = S.CrossAttentionStats()
    st.update([A, A], [(6, 4), (6, 4)])
    st.update([A, A[:, ::-1]], [(6, 4), (6, 4)])      # heads swapped in T2 for the second frame
    pct = st.percentages()
    assert pct.shape == (2, 2, 2)
    np.testing.assert_allclose(pct[0], [[0, 0], [50, 100]])
    np.testing.assert_allclose(pct[1], [[25, 50], [25, 50]])
    d = st.to_dict()
    assert d["frames"] == 2 and d["stages"] == ["T1", "T2"]
    md = S.markdown_table(d)
    lines = md.splitlines()
    assert lines[0] == "| Head | T1 L_t | T1 I_t | T2 L_t | T2 I_t |"
    assert lines[3] == "| 2 | 50.0 | 100.0 | 25.0 | 50.0 |"


def test_block_split_matches_token_counts_and_rows_partition_mass():
    rng = np.random.default_rng(0)
    nl, ni = 12, 5
    A = rng.random((3, 2, nl + ni, nl + ni))
    A /= A.sum(-1, keepdims=True)
    b = S.split_blocks(A, nl, ni)
    assert b["lidar_self"].shape[-2:] == (nl, nl)
    assert b["lidar_to_imu"].shape[-2:] == (nl, ni)
    assert b["imu_to_lidar"].shape[-2:] == (ni, nl)
    assert b["imu_self"].shape[-2:] == (ni, ni)
    m = S.block_mass(A, nl, ni)
    assert m["lidar_self"] + m["lidar_to_imu"] == pytest.approx(1.0)
    assert m["imu_self"] + m["imu_to_lidar"] == pytest.approx(1.0)
    with pytest.raises(ValueError):
        S.split_blocks(A, nl, ni + 1)


def test_overlay_reshapes_the_query_row_to_the_other_modality_grid():
    gl, gi = (2, 3), (2, 2)
    nl, ni = 6, 4
    A = np.zeros((nl + ni, nl + ni))
    A[nl + 1, :nl] = np.arange(nl) / 100.0          # IMU query 1 -> LiDAR keys 0..5
    A[nl + 1, nl + 1] = 1 - A[nl + 1, :nl].sum()
    ov = S.overlay(A, "imu", 1, nl, gl, gi)
    assert ov.other.shape == gl
    assert ov.other[1, 2] == pytest.approx(0.05)    # token 5 = row 1, col 2 (row-major)
    assert ov.own_sum == pytest.approx(0.85)
    img = S.upsample_grid(ov.other, (4, 9))
    assert img.shape == (4, 9) and img[3, 8] == pytest.approx(0.05) and img[0, 0] == 0
    assert S.token_box(5, gl, (4, 9)) == (6.0, 2.0, 3.0, 2.0)


def test_query_rules_pick_the_expected_tokens():
    grid = (2, 4)
    imu = np.zeros((4, 8))
    imu[2:, 2:4] = 5.0          # acc half (cols 0..3): token row 1, col 1 -> 5
    imu[0:2, 6:8] = 9.0         # gyro half: token 3 highest
    imu[2:, 4:6] = -3.0         # gyro half: token 6 lowest
    assert S.pick_query("max_acc", grid, imu_image=imu) == ("imu", 5)
    assert S.pick_query("max_gyro", grid, imu_image=imu) == ("imu", 3)
    assert S.pick_query("min_gyro", grid, imu_image=imu) == ("imu", 6)
    rng_img = np.full((8, 16), 10.0)
    rng_img[:4, 12:] = 30.0     # a depth edge inside token row 0, col 3 (and its neighbour)
    mod, idx = S.pick_query("lidar_corner", grid, range_image=rng_img)
    assert mod == "lidar" and idx == 3


def test_pool_to_grid_matches_torch_adaptive_avg_pool():
    import torch

    x = np.random.default_rng(1).random((13, 29))
    ref = torch.nn.functional.adaptive_avg_pool2d(torch.tensor(x)[None, None], (4, 6))[0, 0].numpy()
    np.testing.assert_allclose(S.pool_to_grid(x, (4, 6)), ref, atol=1e-12)


def test_smaf_means_and_turning_spans():
    v = np.stack([np.full((2, 3), 0.2), np.full((2, 3), 0.4)])
    n = 1 - v
    m = smaf.smaf_means([(v, n), (v[:, :1, :1], n[:, :1, :1])])
    assert m.shape == (2, 2, 2)
    np.testing.assert_allclose(m[:, 0, 0], [0.2, 0.4])
    np.testing.assert_allclose(m[:, 1, 1], [0.8, 0.6])
    assert smaf.turning_spans([0, 1, 1, 0, 0, 1]) == [(1, 3), (5, 6)]
    T = np.tile(np.eye(4), (2, 1, 1))
    c, s = np.cos(0.1), np.sin(0.1)
    T[1, :2, :2] = [[c, -s], [s, c]]
    np.testing.assert_allclose(smaf.yaw_rates(T, np.array([0.1, 0.1])), [0.0, 1.0])


# ----------------------------------------------------------------------------- tiny model
@pytest.fixture(scope="module")
def tiny_model():
    import torch

    from transfusionodom.config import load_config
    from transfusionodom.model.network import model_from_config

    torch.manual_seed(0)
    cfg = load_config("tiny.yaml")
    return model_from_config(cfg).eval(), cfg


def _pairs(n: int, turning_from: int = 3):
    import torch

    from transfusionodom.interpret.attention import Pair

    g = torch.Generator().manual_seed(1)
    out = []
    for i in range(n):
        f2f = np.eye(4)
        yaw = 0.05 if i >= turning_from else 0.0          # 0.5 rad/s = 28.6 deg/s
        f2f[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
        out.append(Pair(i, {"vertex": torch.rand(1, 6, 16, 64, generator=g) * 30,
                            "normal": torch.rand(1, 6, 16, 64, generator=g) * 2 - 1,
                            "imu": torch.randn(1, 1, 16, 64, generator=g)}, f2f, 0.1))
    return out


def test_attention_capture_does_not_change_the_prediction(tiny_model):
    from transfusionodom.interpret.attention import forward_both

    model, _ = tiny_model
    plain, captured = forward_both(model, _pairs(1)[0].inputs)
    for key in ("translation", "rotation", "log_var"):
        np.testing.assert_allclose(plain[key].numpy(), captured[key].numpy(), rtol=1e-5, atol=1e-6)
    assert "attention" not in plain and len(captured["attention"]) == 4


def test_recorded_token_grids_match_token_counts_and_attention_shape(tiny_model):
    from transfusionodom.interpret.attention import analyse, lidar_grid

    model, cfg = tiny_model
    res = analyse(model, _pairs(2))
    for s, (grids, (nl, ni), att) in enumerate(zip(res.grids, res.token_counts, res.shown["attention"])):
        assert lidar_grid(grids)[0] * lidar_grid(grids)[1] == nl
        assert grids[-1][0] * grids[-1][1] == ni
        assert att.shape == (cfg.model.heads, nl + ni, nl + ni)
        blocks = S.split_blocks(att, nl, ni)
        assert blocks["lidar_to_imu"].shape == (cfg.model.heads, nl, ni)
    assert res.cross.frames == 2
    assert res.cross.totals[0].tolist() == [2 * res.token_counts[0][0], 2 * res.token_counts[0][1]]


def test_figures_and_data_written_for_a_short_sequence(tiny_model, tmp_path):
    import json

    from transfusionodom.interpret.attention import analyse, write_outputs

    model, _ = tiny_model
    res = analyse(model, _pairs(6), show_frame=4)
    summary = write_outputs(res, tmp_path, heads=[2], queries=["max_gyro", "imu:1"],
                            turn_threshold_deg=10.0)
    assert summary["shown_frame"] == 4 and summary["pairs"] == 6
    for name in ("attention_matrices.png", "cross_attention.png", "smaf.png", "overlay_T1_imu1.png", "overlay_T4_imu1.png", "overlay_T1_max_gyro.png"):
        assert (tmp_path / name).stat().st_size > 5000, name
    table = json.loads((tmp_path / "cross_attention.json").read_text())
    assert len(table["L_t"]) == 4 and len(table["L_t"][0]) == 4
    assert all(0 <= v <= 100 for row in table["L_t"] + table["I_t"] for v in row)
    md = (tmp_path / "cross_attention.md").read_text()
    assert "| Head | T1 L_t | T1 I_t |" in md and md.count("\n| ") == 5
    smaf = np.load(tmp_path / "smaf.npz")
    assert smaf["vertex"].shape == (6, 4)
    assert smaf["turning"].tolist() == [False] * 3 + [True] * 3
    assert np.all((smaf["vertex"] > 0) & (smaf["vertex"] < 1))
    ov = np.load(tmp_path / "overlay_T4_max_gyro.npz")
    assert ov["own_sum"] + ov["other"].sum() == pytest.approx(1.0, abs=1e-5)
    for m in summary["block_mass"].values():
        assert m["lidar_self"] + m["lidar_to_imu"] == pytest.approx(1.0, abs=1e-5)


def test_bad_heads_and_frames_are_user_errors(tiny_model, tmp_path):
    from transfusionodom.errors import UserError
    from transfusionodom.interpret.attention import analyse, parse_frames, write_outputs

    model, _ = tiny_model
    res = analyse(model, _pairs(1))
    with pytest.raises(UserError):
        write_outputs(res, tmp_path, heads=[9])
    assert parse_frames("2:5", 10) == range(2, 5)
    assert parse_frames(":", 4) == range(0, 4)
    with pytest.raises(UserError):
        parse_frames("8:9", 5)
    with pytest.raises(UserError):
        analyse(model, _pairs(2), show_frame=7)


def test_attention_command_end_to_end_on_a_small_dataset_and_checkpoint(tmp_path, tiny_checkpoint):
    """A checkpoint in tfodom train's format (random tiny model) + a 14-frame KITTI-layout dataset."""
    import json

    from transfusionodom.cli import main

    root, ckpt = tiny_checkpoint
    out = tmp_path / "att"
    assert main(["attention", "--checkpoint", str(ckpt), "--data", str(root), "--seq", "00", "--out", str(out),
                 "--frames", "2:6", "--query", "max_gyro", "--overlay-stages", "4", "--heads", "4"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == [2, 6] and summary["pairs"] == 4 and summary["heads"] == [4]
    assert (out / "overlay_T4_max_gyro.png").stat().st_size > 5000
    assert (out / "smaf.png").is_file() and (out / "attention_matrices.png").is_file()
    smaf = np.load(out / "smaf.npz")
    assert smaf["frames"].tolist() == [2, 3, 4, 5]
    # the drive turns at 17-29 deg/s: every pair is above the 5 deg/s threshold
    assert np.degrees(np.abs(smaf["yaw_rate"])).min() > 15 and smaf["turning"].all()
    assert main(["attention", "--checkpoint", str(tmp_path / "missing.ckpt"), "--data", str(root),
                 "--seq", "00", "--out", str(tmp_path / "x")]) == 2


def test_single_stage_model_names_its_transformer_by_layer(tmp_path):
    """multi_layer off: only layer 4 is fused, so the one Transformer is T4 (not T1)."""
    import torch

    from transfusionodom.config import load_config
    from transfusionodom.errors import UserError
    from transfusionodom.interpret.attention import analyse, write_outputs
    from transfusionodom.model.network import model_from_config

    torch.manual_seed(0)
    model = model_from_config(load_config("tiny.yaml", ["model.multi_layer=false"])).eval()
    res = analyse(model, _pairs(2))
    assert res.stage_names == ["T4"]
    summary = write_outputs(res, tmp_path, queries=["lidar:0"], overlay_stages=[4])
    assert list(summary["block_mass"]) == ["T4"] and (tmp_path / "overlay_T4_lidar0.png").is_file()
    with pytest.raises(UserError):
        write_outputs(res, tmp_path / "bad", overlay_stages=[1])
    with pytest.raises(UserError):
        write_outputs(res, tmp_path / "bad", queries=["imu:99"])
    assert not (tmp_path / "bad").exists()          # refused before anything is written
