"""KITTI metrics, ATE, RPE and ``tfodom evaluate``: hand-computed cases, refusals, real data."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from transfusionodom import cli
from transfusionodom.bench.evaluate import bench_evaluate
from transfusionodom.evaluation.evaluate import evaluate_dirs, evaluate_poses, parse_pred, perturb_poses
from transfusionodom.io.formats import format_poses, read_poses, write_poses
from transfusionodom.evaluation.metrics import (KITTI_LENGTHS, evaluate_sequence, kitti_segments,
                                     path_distances, umeyama_se3)

LENGTHS = np.array(KITTI_LENGTHS, dtype=float)


# --------------------------------------------------------------------------- helpers


def line(n: int, spacing: float = 1.0) -> np.ndarray:
    """Straight drive along cam0 +z, ``spacing`` m a frame: (n, 4, 4)."""
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, 2, 3] = spacing * np.arange(n)
    return T


def transform(rotvec=(0.0, 0.0, 0.0), t=(0.0, 0.0, 0.0)) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = t
    return T


def chain_np(rel: np.ndarray, start=None) -> np.ndarray:
    out = [np.eye(4) if start is None else start]
    for r in rel:
        out.append(out[-1] @ r)
    return np.stack(out)


def segments_per_length_line(n_frames: int) -> dict[float, int]:
    """By hand for a 1 m/frame line: segment (f, L) ends at f + L + 1 (strictly beyond f + L);
    it exists iff f + L + 1 <= n_frames - 1, f a multiple of 10."""
    return {L: max(0, (n_frames - 2 - int(L)) // 10 + 1) for L in LENGTHS}


def devkit_reference(G: np.ndarray, P: np.ndarray, lengths=LENGTHS, step=10):
    """A literal loop port of the devkit's computeSequenceErrors, independent of the vectorised code."""
    dist = [0.0]
    for i in range(1, len(G)):
        dist.append(dist[-1] + float(np.linalg.norm(G[i, :3, 3] - G[i - 1, :3, 3])))
    t_errs, r_errs = [], []
    for first in range(0, len(G), step):
        for L in lengths:
            last = -1
            for i in range(first, len(dist)):
                if dist[i] > dist[first] + L:
                    last = i
                    break
            if last == -1:
                continue
            dG = np.linalg.inv(G[first]) @ G[last]
            dP = np.linalg.inv(P[first]) @ P[last]
            E = np.linalg.inv(dP) @ dG
            d = 0.5 * (E[0, 0] + E[1, 1] + E[2, 2] - 1.0)
            r_errs.append(math.acos(max(min(d, 1.0), -1.0)) / L)
            t_errs.append(float(np.linalg.norm(E[:3, 3])) / L)
    return 100 * np.mean(t_errs), 100 * 180 / math.pi * np.mean(r_errs), len(t_errs)


# --------------------------------------------------------------------------- segments


def test_segments_end_strictly_beyond_length():
    dist = path_distances(line(1001))
    assert np.array_equal(dist, np.arange(1001.0))
    first, last, length = kitti_segments(dist)
    assert np.array_equal(last, first + length + 1)  # dist == f + L is not beyond: next frame
    counts = segments_per_length_line(1001)
    assert counts[100] == 90 and counts[800] == 20
    for L, c in counts.items():
        assert (length == L).sum() == c
    assert len(first) == sum(counts.values()) == 440


# --------------------------------------------------------------------------- hand-computed metrics


def test_identity_prediction_gives_zero():
    G = perturb_poses(line(1201), seed=3, trans_sigma=0.05, rot_sigma_deg=0.2)
    r = evaluate_sequence(G, G.copy())
    assert r["segments"] > 0
    for k in ("t_rel", "r_rel", "ate_rmse", "ate_rmse_aligned", "rpe_trans_rmse", "rpe_rot_rmse_deg",
              "rpe_trans_mean", "rpe_rot_mean_deg"):
        assert abs(r[k]) < 1e-9, k


def test_scaled_line_translation_error_by_hand():
    G = line(1001)
    P = G.copy()
    P[:, 2, 3] *= 1.01
    r = evaluate_sequence(G, P)
    # Segment (f, L) spans L + 1 m of ground truth (strict end) and 1.01 (L + 1) m of prediction:
    # |t_E| = 0.01 (L + 1), divided by the nominal L. Mean over all 440 segments, in percent.
    counts = segments_per_length_line(1001)
    expected = 100 * sum(c * 0.01 * (L + 1) / L for L, c in counts.items()) / sum(counts.values())
    assert r["segments"] == 440
    assert r["t_rel"] == pytest.approx(expected, rel=1e-12)
    assert 1.0 < r["t_rel"] < 1.01         # "1 % scale error" reads as ~1 % (the +1 m overshoot)
    assert r["r_rel"] == 0.0
    for L, c in counts.items():
        assert r["per_length"][f"{L:g}"]["t_rel"] == pytest.approx(100 * 0.01 * (L + 1) / L, rel=1e-12)
        assert r["per_length"][f"{L:g}"]["segments"] == c
    # ATE: frame i is off by 0.01 i m; RMSE = 0.01 sqrt(mean(i^2)).
    assert r["ate_rmse"] == pytest.approx(0.01 * math.sqrt(np.mean(np.arange(1001.0) ** 2)), rel=1e-12)
    # RPE: every step is 0.01 m too long.
    assert r["rpe_trans_mean"] == pytest.approx(0.01, rel=1e-9)
    assert r["rpe_trans_rmse"] == pytest.approx(0.01, rel=1e-9)


def test_constant_yaw_drift_by_hand():
    eps = 1e-4  # rad of yaw (about cam0 y) added to every step
    G = line(1001)
    P = chain_np(np.repeat(transform((0, eps, 0), (0, 0, 1))[None], 1000, axis=0))
    r = evaluate_sequence(G, P)
    # Over k = L + 1 steps the prediction turns k eps: R_E = Ry(-k eps), angle k eps.
    # Its position is sum_{j<k} (sin j eps, 0, cos j eps) (closed-form geometric sums); the
    # ground truth's is (0, 0, k); |t_E| is the distance between the two.
    counts = segments_per_length_line(1001)
    n = sum(counts.values())
    r_exp, t_exp = 0.0, 0.0
    for L, c in counts.items():
        k = L + 1
        f = math.sin(k * eps / 2) / math.sin(eps / 2)
        px, pz = math.sin((k - 1) * eps / 2) * f, math.cos((k - 1) * eps / 2) * f
        r_exp += c * k * eps / L
        t_exp += c * math.hypot(px, pz - k) / L
    assert r["r_rel"] == pytest.approx(100 * 180 / math.pi * r_exp / n, rel=1e-8)
    assert r["t_rel"] == pytest.approx(100 * t_exp / n, rel=1e-8)
    # frame-to-frame: every pair is off by exactly eps of rotation and nothing in translation
    assert r["rpe_rot_mean_deg"] == pytest.approx(math.degrees(eps), rel=1e-9)
    assert r["rpe_rot_rmse_deg"] == pytest.approx(math.degrees(eps), rel=1e-9)
    assert r["rpe_trans_rmse"] < 1e-12


def test_rpe_constant_offset_on_real_motion(kitti_dir):
    G, _ = read_poses(kitti_dir / "poses" / "04.txt")
    rel = np.linalg.inv(G[:-1]) @ G[1:]
    D = transform((0, 0, 0.01), (0.1, 0, 0))  # 0.1 m and 0.01 rad extra in every step
    P = chain_np(rel @ D)
    r = evaluate_sequence(G, P)
    # inv(P_i) P_{i+1} = rel_i D, so E_i = inv(rel_i D) rel_i = inv(D): 0.1 m and 0.01 rad per pair.
    assert r["rpe_trans_mean"] == pytest.approx(0.1, rel=1e-9)
    assert r["rpe_trans_rmse"] == pytest.approx(0.1, rel=1e-9)
    assert r["rpe_rot_mean_deg"] == pytest.approx(math.degrees(0.01), rel=1e-9)
    assert r["rpe_rot_rmse_deg"] == pytest.approx(math.degrees(0.01), rel=1e-9)
    assert r["rpe_pairs"] == len(G) - 1


def test_ate_alignment_removes_rigid_transform():
    G = perturb_poses(line(800, spacing=1.2), seed=1, trans_sigma=0.05, rot_sigma_deg=0.3)
    A = transform((0.2, -0.5, 1.0), (10.0, -3.0, 7.0))
    P = A @ G
    r = evaluate_sequence(G, P)
    raw = np.sqrt(np.mean(np.sum((P[:, :3, 3] - G[:, :3, 3]) ** 2, axis=1)))
    assert r["ate_rmse"] == pytest.approx(raw, rel=1e-12) and raw > 5.0
    assert r["ate_rmse_aligned"] < 1e-9
    # relative metrics do not see a rigid change of world frame (r_rel: the devkit's acos of a
    # number within rounding of 1 has a floor of ~1e-8 rad)
    assert r["t_rel"] < 1e-9 and r["r_rel"] < 1e-5 and r["rpe_trans_rmse"] < 1e-9


def test_ate_constant_offset_by_hand():
    G = line(300)
    P = G.copy()
    P[:, 0, 3] += 1.0  # every position 1 m off sideways
    r = evaluate_sequence(G, P)
    assert r["ate_rmse"] == pytest.approx(1.0, rel=1e-12)
    assert r["ate_rmse_aligned"] < 1e-9


def test_umeyama_general_and_degenerate():
    rng = np.random.default_rng(0)
    R_true = Rotation.from_rotvec([0.3, -1.2, 2.0]).as_matrix()
    t_true = np.array([1.0, -2.0, 3.0])
    src = rng.normal(size=(50, 3)) * 10
    R, t = umeyama_se3(src, src @ R_true.T + t_true)
    assert np.abs(R - R_true).max() < 1e-10 and np.abs(t - t_true).max() < 1e-9
    # collinear (a straight drive): residual still 0, result a proper rotation
    src = np.outer(np.arange(100.0), [0, 0, 1])
    dst = src @ R_true.T + t_true
    R, t = umeyama_se3(src, dst)
    assert abs(np.linalg.det(R) - 1) < 1e-12
    assert np.abs(src @ R.T + t - dst).max() < 1e-9
    # a single point / no spread: pure translation
    R, t = umeyama_se3(np.ones((1, 3)), np.zeros((1, 3)))
    assert np.array_equal(R, np.eye(3)) and np.allclose(t, -1)
    R, t = umeyama_se3(np.zeros((5, 3)), np.zeros((5, 3)))
    assert np.array_equal(R, np.eye(3)) and np.all(np.isfinite(t))


def test_all_pools_segments_not_mean_of_means(tmp_path):
    gt, pred = tmp_path / "gt", tmp_path / "pred"
    long_, short = line(1001), line(301)
    P_long = long_.copy()
    P_long[:, 2, 3] *= 1.01
    write_poses(gt / "00.txt", long_)
    write_poses(gt / "01.txt", short)
    write_poses(pred / "00.txt", P_long)
    write_poses(pred / "01.txt", short)  # perfect on the short one
    res = evaluate_dirs(gt, {"m": pred})
    m = res["methods"]["m"]
    a, b = m["sequences"]["00"], m["sequences"]["01"]
    assert a["segments"] == 440 and b["segments"] == sum(segments_per_length_line(301).values()) == 30
    assert b["t_rel"] < 1e-6
    assert m["all"]["segments"] == 470
    assert m["all"]["t_rel"] == pytest.approx(a["t_rel"] * 440 / 470, rel=1e-6)
    assert abs(m["all"]["t_rel"] - 0.5 * (a["t_rel"] + b["t_rel"])) > 0.4


def test_matches_devkit_loop_on_real_perturbed(kitti_dir):
    G, _ = read_poses(kitti_dir / "poses" / "04.txt")
    P = perturb_poses(G, seed=7, trans_sigma=0.03, rot_sigma_deg=0.1, scale=1.02)
    r = evaluate_sequence(G, P)
    t_ref, r_ref, n_ref = devkit_reference(G, P)
    assert r["segments"] == n_ref > 0
    assert r["t_rel"] == pytest.approx(t_ref, rel=1e-9)
    assert r["r_rel"] == pytest.approx(r_ref, rel=1e-9)


def test_13_number_form_counts_only_present_ends():
    G = line(1001)
    P = G.copy()
    P[:, 2, 3] *= 1.01
    keep = np.arange(500)  # frames 0..499 predicted
    r = evaluate_sequence(G, P[keep], pred_indices=keep)
    # by hand: (f, L) needs f + L + 1 <= 499: L=100: f <= 398 -> 40, 200 -> 30, 300 -> 20, 400 -> 10
    assert r["segments"] == 100
    assert r["skipped_segments"] == 440 - 100
    expected = 100 * sum(c * 0.01 * (L + 1) / L for L, c in {100: 40, 200: 30, 300: 20, 400: 10}.items()) / 100
    assert r["t_rel"] == pytest.approx(expected, rel=1e-12)
    assert r["poses_pred"] == 500 and r["rpe_pairs"] == 499
    # one missing frame at a segment start: its 8 segments are skipped, 2 RPE pairs lost
    keep = np.delete(np.arange(1001), 10)
    r = evaluate_sequence(G, G[keep], pred_indices=keep)
    assert r["skipped_segments"] == 8 and r["segments"] == 432 and r["rpe_pairs"] == 998
    assert r["t_rel"] < 1e-12


def test_shape_mismatch_is_value_error():
    with pytest.raises(ValueError, match="poses"):
        evaluate_sequence(line(10), line(9))


def test_short_sequence_has_no_segments_and_null_json(tmp_path):
    write_poses(tmp_path / "gt" / "05.txt", line(50))
    write_poses(tmp_path / "p" / "05.txt", line(50))
    res = evaluate_dirs(tmp_path / "gt", [f"z={tmp_path / 'p'}"], out_dir=tmp_path / "out", plots=False)
    assert res["methods"]["z"]["sequences"]["05"]["segments"] == 0
    assert math.isnan(res["methods"]["z"]["sequences"]["05"]["t_rel"])
    data = json.loads((tmp_path / "out" / "metrics.json").read_text())  # valid JSON, no NaN
    assert data["methods"]["z"]["sequences"]["05"]["t_rel"] is None
    assert "n/a" in (tmp_path / "out" / "metrics.md").read_text()
    # shorter lengths make a short (e.g. simulated) sequence measurable
    res = evaluate_dirs(tmp_path / "gt", {"z": tmp_path / "p"}, lengths=(10, 20), step=5)
    assert res["methods"]["z"]["sequences"]["05"]["segments"] > 0


def test_parse_pred():
    assert parse_pred("kiss=/a/b") == ("kiss", __import__("pathlib").Path("/a/b"))
    assert parse_pred("/x/model_a")[0] == "model_a"
    assert parse_pred("runs/m1/")[0] == "m1"


def test_bench_evaluate_reports_numbers():
    b = bench_evaluate(repeats=1)
    assert b["poses"] == 4541 and b["segments"] > 0 and b["seconds"] > 0


# --------------------------------------------------------------------------- CLI


def _cli(args, capsys):
    rc = cli.main(["evaluate", *map(str, args)])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


@pytest.fixture
def real04(tmp_path, kitti_dir):
    """GT folder with the real sequence 04 and two perturbed copies of it."""
    G, _ = read_poses(kitti_dir / "poses" / "04.txt")
    write_poses(tmp_path / "gt" / "04.txt", G)
    write_poses(tmp_path / "noisy" / "04.txt", perturb_poses(G, seed=1))
    write_poses(tmp_path / "scaled" / "04.txt", perturb_poses(G, seed=2, scale=1.02, trans_sigma=0.0,
                                                               rot_sigma_deg=0.0))
    return tmp_path, G


def test_cli_end_to_end_real_seq04(real04, capsys):
    tmp, G = real04
    out = tmp / "out"
    rc, stdout, err = _cli(["--gt", tmp / "gt", "--pred", f"noisy={tmp / 'noisy'}", "--pred", tmp / "scaled",
                            "--out", out], capsys)
    assert rc == 0, err
    assert "noisy: t_rel" in stdout and "scaled: t_rel" in stdout
    data = json.loads((out / "metrics.json").read_text())
    assert set(data["methods"]) == {"noisy", "scaled"}
    for name in ("noisy", "scaled"):
        m = data["methods"][name]
        seq = m["sequences"]["04"]
        for k in ("t_rel", "r_rel", "segments", "ate_rmse", "ate_rmse_aligned", "rpe_trans_rmse", "rpe_rot_rmse_deg"):
            assert isinstance(seq[k], (int, float)), k
        for k in ("t_rel", "r_rel", "segments"):
            assert m["all"][k] == pytest.approx(seq[k])
        P, _ = read_poses(tmp / name / "04.txt")
        direct = evaluate_sequence(G, P)
        assert seq["t_rel"] == pytest.approx(direct["t_rel"], rel=1e-12)
        assert seq["segments"] == direct["segments"] > 0
    # a pure 2 % scale error reads as ~2 % and no rotation error
    scaled = data["methods"]["scaled"]["sequences"]["04"]
    assert 1.9 < scaled["t_rel"] < 2.2 and scaled["r_rel"] < 1e-6
    md = (out / "metrics.md").read_text()
    assert "| seq | noisy | scaled |" in md and "| 04 |" in md and "| all |" in md
    assert md.count("## ") == 8
    for f in ("04_trajectory.png", "04_errors_vs_length.png", "04_rpe.png", "all_errors_vs_length.png"):
        png = (out / "plots" / f).read_bytes()
        assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000, f
    # a second run into the same folder replaces the earlier evaluation
    rc, _, err = _cli(["--gt", tmp / "gt", "--pred", tmp / "noisy", "--out", out, "--no-plots"], capsys)
    assert rc == 0, err
    assert set(json.loads((out / "metrics.json").read_text())["methods"]) == {"noisy"}
    assert not (out / "plots").exists()


def _snapshot(root):
    return sorted((str(p.relative_to(root)), p.stat().st_size) for p in root.rglob("*"))


@pytest.mark.parametrize("case", ["fewer", "nan", "nonrigid", "ragged", "missing_pred", "missing_gt",
                                  "index_beyond", "text"])
def test_cli_refusals_write_nothing(real04, capsys, case):
    tmp, G = real04
    bad = tmp / "bad"
    bad.mkdir()
    text = format_poses(G).splitlines()
    expect = None
    if case == "fewer":
        (bad / "04.txt").write_text("\n".join(text[:100]) + "\n")
        expect = "has 100 poses"
    elif case == "nan":
        text[6] = " ".join(["nan"] + text[6].split()[1:])
        expect = "line 7"
    elif case == "nonrigid":
        T = G[2].copy()
        T[:3, :3] *= 1.001
        text[2] = format_poses(T[None]).strip()
        expect = "line 3"
    elif case == "ragged":
        text[4] = " ".join(text[4].split()[:11])
        expect = "line 5"
    elif case == "text":
        text[8] = text[8].replace(text[8].split()[3], "abc", 1)
        expect = "line 9"
    elif case == "index_beyond":
        rows = [f"{i} {text[i]}" for i in range(0, len(G), 2)] + [f"{len(G) + 5} {text[0]}"]
        text = rows
        expect = f"line {len(rows)}"
    if case not in ("missing_pred", "missing_gt", "fewer"):
        (bad / "04.txt").write_text("\n".join(text) + "\n")
    args = ["--gt", tmp / "gt", "--pred", f"bad={bad}", "--seqs", "04", "--out", tmp / "out"]
    if case == "missing_gt":
        (bad / "04.txt").write_text("\n".join(text) + "\n")
        args = ["--gt", tmp / "gt", "--pred", f"bad={bad}", "--seqs", "04", "05", "--out", tmp / "out"]
        expect = "05.txt"
    if case == "missing_pred":
        expect = "04.txt"
    before = _snapshot(tmp)
    rc, stdout, err = _cli(args, capsys)
    assert rc == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert expect in lines[0], lines[0]
    assert str(bad if case != "missing_gt" else tmp / "gt") in lines[0]
    assert not (tmp / "out").exists()
    assert _snapshot(tmp) == before


def test_cli_refuses_foreign_out_dir(real04, capsys):
    tmp, _ = real04
    out = tmp / "mine"
    out.mkdir()
    (out / "notes.txt").write_text("keep me")
    rc, _, err = _cli(["--gt", tmp / "gt", "--pred", tmp / "noisy", "--out", out], capsys)
    assert rc == 2 and "not an earlier evaluation" in err
    assert [p.name for p in out.iterdir()] == ["notes.txt"]


def test_13_number_prediction_via_cli(real04, capsys):
    tmp, G = real04
    keep = np.arange(0, len(G) - 60)
    write_poses(tmp / "partial" / "04.txt", G[keep], indices=keep)
    rc, _, err = _cli(["--gt", tmp / "gt", "--pred", tmp / "partial", "--out", tmp / "o", "--no-plots"], capsys)
    assert rc == 0, err
    seq = json.loads((tmp / "o" / "metrics.json").read_text())["methods"]["partial"]["sequences"]["04"]
    full = evaluate_sequence(G, G)
    assert seq["skipped_segments"] > 0
    assert seq["segments"] + seq["skipped_segments"] == full["segments"]
    assert seq["t_rel"] < 1e-9
    assert "skipped" in (tmp / "o" / "metrics.md").read_text()


def test_evaluate_poses_in_memory_matches_dirs(tmp_path):
    G = perturb_poses(line(1100), seed=4)
    P = perturb_poses(G, seed=5, scale=1.01)
    res = evaluate_poses({"3": G}, {"m": {"03": P}, "part": {"03": (P[:900], np.arange(900))}},
                         out_dir=tmp_path / "o")
    assert res["sequences"] == ["03"]
    assert res["methods"]["m"]["sequences"]["03"]["t_rel"] == pytest.approx(evaluate_sequence(G, P)["t_rel"])
    assert res["methods"]["part"]["all"]["skipped_segments"] > 0
    assert (tmp_path / "o" / "plots" / "03_trajectory.png").is_file()
    with pytest.raises(ValueError, match="no trajectory"):
        evaluate_poses({"03": G, "04": G}, {"m": {"03": P}})


def test_plots_survive_a_sequence_without_segments(tmp_path):
    res = evaluate_poses({"00": line(30)}, {"m": {"00": line(30)}}, out_dir=tmp_path / "o")
    assert res["methods"]["m"]["all"]["segments"] == 0
    assert (tmp_path / "o" / "plots" / "00_errors_vs_length.png").is_file()
