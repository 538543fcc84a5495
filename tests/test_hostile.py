"""The 17 rows of issue 34: hostile input to the newer commands ends in one line and exit 2 (or a one-line
warning), with nothing overwritten, escaped or half-written. One test (or a few) a row; fast."""

from __future__ import annotations

import hashlib
import json
import os
import re
from pathlib import Path

import numpy as np
import pytest
import torch

import bag_writer
from bag_writer import write_bag
from test_import_clouds import _clouds_folder
from test_import_kitti_raw import write_raw_drive
from transfusionodom.cli import main
from transfusionodom.errors import UserError
from transfusionodom.io.sources import open_sequence

TOPICS = ["--lidar-topic", "/velodyne_points", "--imu-topic", "/imu"]


def one_line(capsys) -> str:
    """The one line of the error (progress bars aside), asserting there is no other."""
    err = [ln for ln in capsys.readouterr().err.strip().splitlines()
           if ln.strip() and not re.search(r"\d+%\|", ln)]
    assert len(err) == 1, err
    return err[0]


def md5(path: Path) -> str:
    return hashlib.md5(Path(path).read_bytes()).hexdigest()


def tree(path: Path) -> list[str]:
    return sorted(str(p.relative_to(path)) for p in Path(path).rglob("*"))


def clouds_args(tmp_path, out, *extra):
    return ["import", "clouds", "--scans", str(tmp_path / "scans"), "--poses", str(tmp_path / "gt.txt"),
            "--imu", str(tmp_path / "imu.csv"), "--out", str(out), "--no-progress", *extra]


def set_imu_cell(tmp_path, line: int, col: int, value: str) -> None:
    lines = (tmp_path / "imu.csv").read_text().splitlines()
    cells = lines[line - 1].split(",")
    cells[col - 1] = value
    lines[line - 1] = ",".join(cells)
    (tmp_path / "imu.csv").write_text("\n".join(lines) + "\n")


# --------------------------------------------------------------------------- row 1: NaN / inf IMU


@pytest.mark.parametrize("value", ["nan", "inf"])
def test_row1_clouds_imu_nan_is_refused_with_line_and_column(tmp_path, capsys, value):
    _clouds_folder(tmp_path)
    set_imu_cell(tmp_path, 9, 5, value)                  # header t,wx,wy,wz,ax,...: column 5 is ax
    assert main(clouds_args(tmp_path, tmp_path / "ds")) == 2
    line = one_line(capsys)
    assert "imu.csv: line 9, column 5 (ax)" in line and "not a finite number" in line
    assert not (tmp_path / "ds").exists()


def test_row1_kitti_raw_oxts_nan_becomes_an_imu_hole_counted_by_inspect(tmp_path, capsys):
    drive, *_ = write_raw_drive(tmp_path / "raw", n=12)
    rec = drive / "oxts" / "data" / "0000000005.txt"
    vals = rec.read_text().split()
    vals[11] = "nan"                                     # ax
    rec.write_text(" ".join(vals) + "\n")
    assert main(["import", "kitti-raw", "--drive", str(drive), "--out", str(tmp_path / "ds"), "--no-progress"]) == 0
    assert "non-finite acceleration or angular rate" in capsys.readouterr().out
    with pytest.warns(UserWarning, match="non-finite"):
        seq = open_sequence("kitti", tmp_path / "ds", "00")
    assert np.isfinite(seq.imu).all() and seq.info["imu_nonfinite"] == 1
    assert not seq.imu_valid[4] and not seq.imu_valid[5] and seq.imu_valid[:4].all() and seq.imu_valid[6:].all()
    assert main(["inspect", str(tmp_path / "ds")]) == 0
    assert "1 non-finite samples (NaN / inf) read as holes" in capsys.readouterr().out


def test_row1_imu_windows_of_a_non_finite_stream_are_finite_and_invalid():
    from transfusionodom.config import load_config
    from transfusionodom.io.kitti import finite_stream
    from transfusionodom.io.sources import Sequence
    from transfusionodom.preprocess.frames import imu_windows

    times = np.arange(8) * 0.1
    t = np.arange(0.0, 0.72, 0.01)
    imu = np.c_[t, np.sin(t)[:, None] * np.ones(6)]
    imu[25, 2] = np.nan                                  # inside pair 2
    imu[0, 4] = np.inf                                   # the first sample
    stream = finite_stream(imu, times)
    assert stream.nonfinite == 2 and np.isfinite(stream.samples).all()
    from transfusionodom.io.kitti import pair_validity

    valid = pair_validity(times, stream)
    assert not valid[0] and not valid[2] and valid[1] and valid[3:].all()
    seq = Sequence("00", times, [Path(f"{k}.bin") for k in range(8)], lambda p: None, imu=stream.samples,
                   imu_valid=valid, info={"imu_holes": stream.holes})
    win, ok = imu_windows(seq, load_config("tiny.yaml").preprocess)
    assert np.isfinite(win).all() and not ok[0] and not ok[2] and ok[3:].all()


def test_row1_bag_imu_nan_is_dropped_as_a_hole_with_a_note(tmp_path, capsys, monkeypatch):
    real = bag_writer.imu_signal

    def with_nan(t):
        v = real(t)
        v[37, 1] = np.nan
        return v

    monkeypatch.setattr(bag_writer, "imu_signal", with_nan)
    write_bag(tmp_path / "b.bag", n=8)
    assert main(["import", "bag", "--bag", str(tmp_path / "b.bag"), *TOPICS, "--gt-topic", "/odom",
                 "--out", str(tmp_path / "ds"), "--no-progress"]) == 0
    assert "1 IMU messages with a NaN or inf value dropped (first: message 38)" in capsys.readouterr().out
    seq = open_sequence("kitti", tmp_path / "ds", "00")
    assert np.isfinite(seq.imu).all() and seq.imu_valid.sum() >= 6


def test_row1_a_non_finite_prediction_is_refused_not_written(tmp_path, tiny_checkpoint, capsys):
    from transfusionodom.inference.checkpoint import load_module
    from transfusionodom.inference.predict import predict_dataset
    from transfusionodom.inference.runner import model_pair_fn

    root, ckpt = tiny_checkpoint
    module = load_module(ckpt)
    fn = model_pair_fn(module)

    def nan_fn(batch):
        T, s, icp = fn(batch)
        T[1] = float("nan")
        return T, s, icp

    with pytest.raises(UserError, match="not finite"):
        predict_dataset(module.cfg, module.hparams.get("norm_stats") or {}, root, ["00"], tmp_path / "p", nan_fn,
                        progress=False)
    assert not (tmp_path / "p" / "00.txt").exists()


# --------------------------------------------------------------------------- row 2: calibrate without GT


def test_row2_calibrate_refuses_data_without_ground_truth_and_keeps_the_checkpoint(tiny_checkpoint, capsys):
    root, ckpt = tiny_checkpoint
    (root / "poses" / "00.txt").unlink()
    before = md5(ckpt)
    assert main(["calibrate", "--checkpoint", str(ckpt), "--data", str(root), "--seqs", "00"]) == 2
    assert "sequence 00 has no ground truth" in one_line(capsys)
    assert md5(ckpt) == before


def test_row2_an_identity_fit_never_replaces_a_calibration(tiny_checkpoint, monkeypatch):
    from transfusionodom.inference import calibrate
    from transfusionodom.uncertainty.calibration import Calibration

    root, ckpt = tiny_checkpoint
    good = Calibration(method="variance_scale", variance_scale=np.full(6, 2.0))
    calibrate.write_calibrated(ckpt, good)
    before = md5(ckpt)
    monkeypatch.setattr(calibrate, "calibrate_module", lambda *a, **k: Calibration())
    with pytest.raises(UserError, match="calibration is kept"):
        calibrate.calibrate_checkpoint(ckpt, root, ["00"], progress=False)
    assert md5(ckpt) == before


# --------------------------------------------------------------------------- row 3: overwriting


def test_row3_predict_into_the_ground_truth_or_another_models_folder_is_refused(tiny_checkpoint, tmp_path, capsys):
    root, ckpt = tiny_checkpoint
    gt = md5(root / "poses" / "00.txt")
    args = ["predict", "--checkpoint", str(ckpt), "--data", str(root), "--seqs", "00", "--precision", "fp32"]
    assert main([*args, "--out", str(root / "poses")]) == 2
    assert "inside the input" in one_line(capsys)
    assert md5(root / "poses" / "00.txt") == gt
    pred = tmp_path / "pred"
    assert main([*args, "--out", str(pred)]) == 0
    assert json.loads((pred / "predict.json").read_text())["model"] == os.path.realpath(ckpt)
    capsys.readouterr()
    assert main([*args, "--out", str(pred)]) == 0                 # the same model again: fine
    other = tmp_path / "other.ckpt"
    other.write_bytes(ckpt.read_bytes())
    mine = md5(pred / "00.txt")
    assert main([*args[:2], str(other), *args[3:], "--out", str(pred)]) == 2
    assert "holds the predictions of" in one_line(capsys) and md5(pred / "00.txt") == mine
    assert main([*args[:2], str(other), *args[3:], "--out", str(pred), "--force"]) == 0


def test_row3_export_into_another_checkpoints_export_is_refused(tmp_path):
    from transfusionodom.cli.export import check_export_folder

    out = tmp_path / "onnx"
    out.mkdir()
    (out / "export.json").write_text(json.dumps({"checkpoint": str(tmp_path / "a.ckpt")}))
    check_export_folder(str(out), str(tmp_path / "a.ckpt"), None, False)          # its own: fine
    with pytest.raises(UserError, match="holds the export of"):
        check_export_folder(str(out), str(tmp_path / "b.ckpt"), None, False)
    check_export_folder(str(out), str(tmp_path / "b.ckpt"), None, True)
    (tmp_path / "pred").mkdir()
    (tmp_path / "pred" / "00_sigma_raw.txt").write_text("")
    with pytest.raises(UserError, match="holds the predictions of an unknown model"):
        check_export_folder(str(tmp_path / "pred"), str(tmp_path / "b.ckpt"), None, False)


# --------------------------------------------------------------------------- rows 4-6: kitti-raw and --seq


def test_row4_a_second_copy_of_a_drive_never_replaces_another_sequences_raw(tmp_path, capsys):
    drive, *_ = write_raw_drive(tmp_path / "a")
    copy, *_ = write_raw_drive(tmp_path / "b")
    out = tmp_path / "ds"
    assert main(["import", "kitti-raw", "--drive", str(drive), "--out", str(out), "--no-progress"]) == 0
    raw = out / "raw" / drive.name
    before = {p: md5(p) for p in raw.rglob("*") if p.is_file()}
    assert main(["import", "kitti-raw", "--drive", str(copy), "--out", str(out), "--seq", "01", "--force",
                 "--no-progress"]) == 2
    assert "holds the OXTS of sequence 00" in one_line(capsys)
    assert {p: md5(p) for p in raw.rglob("*") if p.is_file()} == before
    assert main(["inspect", str(out)]) == 0


@pytest.mark.parametrize("seq", ["../../escape", "/abs/x", "", "..", ".hidden", "a/b"])
def test_row5_seq_names_that_leave_the_output_folder_are_refused(tmp_path, capsys, seq):
    _clouds_folder(tmp_path)
    before = tree(tmp_path)
    assert main(clouds_args(tmp_path, tmp_path / "w" / "ds", "--seq", seq)) == 2
    assert "is not a plain name" in one_line(capsys)
    assert tree(tmp_path) == before


def test_row5_bag_seq_escape_is_refused(tmp_path, capsys):
    write_bag(tmp_path / "b.bag", n=4)
    before = tree(tmp_path)
    assert main(["import", "bag", "--bag", str(tmp_path / "b.bag"), *TOPICS, "--out", str(tmp_path / "w" / "ds"),
                 "--seq", "../../escape"]) == 2
    assert "--seq" in one_line(capsys) and tree(tmp_path) == before


@pytest.mark.parametrize("where", [".", "sub/ds", "velodyne_points/ds"])
def test_row6_import_into_the_source_drive_is_refused(tmp_path, capsys, where):
    drive, *_ = write_raw_drive(tmp_path / "raw")
    before = tree(tmp_path)
    assert main(["import", "kitti-raw", "--drive", str(drive), "--out", str(drive / where)]) == 2
    assert "lies inside the input" in one_line(capsys)
    assert tree(tmp_path) == before


# --------------------------------------------------------------------------- rows 7-8: OS errors on --out


def _bad_paths(tmp_path) -> dict[str, Path]:
    (tmp_path / "afile").write_text("x")
    (tmp_path / "adir").mkdir()
    os.symlink(tmp_path / "loop", tmp_path / "loop")
    return {"file": tmp_path / "afile", "under a file": tmp_path / "afile" / "x", "loop": tmp_path / "loop",
            "long": tmp_path / ("n" * 300), "dir": tmp_path / "adir"}


def _command(name, tmp_path, root, ckpt, out):
    return {
        "import": ["import", "clouds", "--scans", str(tmp_path), "--poses", str(tmp_path / "p"), "--imu",
                   str(tmp_path / "i"), "--out", str(out)],
        "calibrate": ["calibrate", "--checkpoint", str(ckpt), "--data", str(root), "--seqs", "00", "--out", str(out)],
        "uncertainty": ["uncertainty", "--pred", str(tmp_path), "--gt", str(root / "poses"), "--seq", "00",
                        "--out", str(out)],
        "attention": ["attention", "--checkpoint", str(ckpt), "--data", str(root), "--seq", "00", "--out", str(out)],
        "bench": ["bench", "--what", "model", "--out", str(out)],
        "predict": ["predict", "--checkpoint", str(ckpt), "--data", str(root), "--seqs", "00", "--out", str(out)],
        "simulate": ["simulate", "--out", str(out), "--frames", "2"],
        "train": ["train", "--config", "tiny.yaml", "--out", str(out)],
        "export": ["export", "--checkpoint", str(ckpt), "--out", str(out)],
    }[name]


@pytest.mark.parametrize("name", ["import", "calibrate", "uncertainty", "attention", "bench", "predict", "simulate",
                                  "train", "export"])
def test_rows7_8_a_bad_output_path_is_one_line_exit_2(tiny_checkpoint, tmp_path, capsys, name):
    root, ckpt = tiny_checkpoint
    (tmp_path / "bad").mkdir()
    bad = _bad_paths(tmp_path / "bad")
    file_out = name in ("calibrate", "bench")
    kinds = ["under a file", "loop", "long"] + (["dir"] if file_out else ["file"])
    for kind in kinds:
        before = md5(ckpt)
        assert main(_command(name, tmp_path, root, ckpt, bad[kind])) == 2, kind
        line = one_line(capsys)
        assert "--out" in line or "name too long" in line, (kind, line)
        assert md5(ckpt) == before
    assert sorted(p.name for p in (tmp_path / "bad").iterdir()) == ["adir", "afile", "loop"]


def test_row7_an_os_error_deep_inside_is_one_line():
    import errno

    from transfusionodom.errors import os_error_line

    for code in (errno.EEXIST, errno.EISDIR, errno.ENOTDIR, errno.ENAMETOOLONG, errno.ELOOP):
        line = os_error_line(OSError(code, os.strerror(code), "/x/y"))
        assert line is not None and line.startswith("/x/y: ") and "\n" not in line


# --------------------------------------------------------------------------- rows 9-10: bag topics, NaN times


@pytest.mark.parametrize("flag, topic, want", [("--imu-topic", "/velodyne_points", "sensor_msgs/Imu"),
                                               ("--rgb-topic", "/velodyne_points", "sensor_msgs/Image"),
                                               ("--lidar-topic", "/imu", "sensor_msgs/PointCloud2")])
def test_row9_a_topic_of_the_wrong_type_is_one_line(tmp_path, capsys, flag, topic, want):
    write_bag(tmp_path / "b.bag", n=4)
    args = {"--lidar-topic": "/velodyne_points", "--imu-topic": "/imu"}
    args[flag] = topic
    assert main(["import", "bag", "--bag", str(tmp_path / "b.bag"), *[x for kv in args.items() for x in kv],
                 "--out", str(tmp_path / "ds"), "--no-progress"]) == 2
    line = one_line(capsys)
    assert f"{flag} {topic} is" in line and want in line and not (tmp_path / "ds").exists()


def test_row10_clouds_nan_in_the_imu_time_column(tmp_path, capsys):
    _clouds_folder(tmp_path)
    set_imu_cell(tmp_path, 4, 1, "nan")
    assert main(clouds_args(tmp_path, tmp_path / "ds")) == 2
    assert "imu.csv: line 4, column 1 (t)" in one_line(capsys) and not (tmp_path / "ds").exists()


def test_row10_non_finite_times_and_poses_in_text_files_name_the_line(tmp_path):
    from transfusionodom.io.formats import read_times
    from transfusionodom.io.gazebo import TUM_COLUMNS, read_table

    (tmp_path / "t.txt").write_text("0.0\n0.1\n\nnan\n0.3\n")
    with pytest.raises(UserError, match="line 4: time nan is not a finite number"):
        read_times(tmp_path / "t.txt")
    (tmp_path / "gt.txt").write_text("# t x y z qx qy qz qw\n0 0 0 0 0 0 0 1\n1 inf 0 0 0 0 0 1\n")
    with pytest.raises(UserError, match=r"line 3, column 2 \(tx\)"):
        read_table(tmp_path / "gt.txt", 8, TUM_COLUMNS)


# --------------------------------------------------------------------------- row 11: a foreign ONNX graph


def test_row11_onnx_whose_metadata_disagrees_with_its_graph_is_one_line(tiny_checkpoint, tmp_path, capsys):
    pytest.importorskip("onnxruntime")
    onnx = pytest.importorskip("onnx")
    import io

    from transfusionodom.inference.checkpoint import load_module
    from transfusionodom.inference.onnx import META_CONFIG, META_STATS

    root, ckpt = tiny_checkpoint
    module = load_module(ckpt)

    class Odd(torch.nn.Module):
        def forward(self, x):
            f = x.flatten(1).mean(1, keepdim=True)
            return f.repeat(1, 3), f.repeat(1, 3), f.repeat(1, 6)

    buf = io.BytesIO()
    torch.onnx.export(Odd(), (torch.zeros(2, 6, 3, 3),), buf, input_names=["vertex"],
                      output_names=["translation", "rotation", "log_var"], dynamic_axes={"vertex": {0: "n"}},
                      opset_version=17, dynamo=False)
    model = onnx.load_from_string(buf.getvalue())
    onnx.helper.set_model_props(model, {META_CONFIG: json.dumps(module.hparams["config"]), META_STATS: "{}"})
    (tmp_path / "odd.onnx").write_bytes(model.SerializeToString())
    assert main(["predict", "--onnx", str(tmp_path / "odd.onnx"), "--data", str(root), "--seqs", "00",
                 "--out", str(tmp_path / "p")]) == 2
    assert "the graph does not take the inputs its metadata's config gives" in one_line(capsys)
    assert not (tmp_path / "p" / "00.txt").exists()


# --------------------------------------------------------------------------- rows 12-13: counts


@pytest.mark.parametrize("value", ["-1", "0"])
def test_row12_bench_batches_below_one_is_refused(capsys, value):
    assert main(["bench", "--what", "model", "--batches", value]) == 2
    assert f"--batches {value}: must be >= 1" in one_line(capsys)


def test_row13_negative_seeds_are_refused_before_any_run(tmp_path, capsys, monkeypatch):
    from transfusionodom.experiments import learning_curve

    monkeypatch.setattr(learning_curve, "run_learning_curve", lambda *a, **k: pytest.fail("a run started"))
    out = tmp_path / "lc"
    assert main(["experiment", "learning-curve", "--seeds", "0", "-1", "--out", str(out)]) == 2
    assert "seed -1 is negative" in one_line(capsys) and not out.exists()


# --------------------------------------------------------------------------- row 14: options that cannot apply


@pytest.mark.parametrize("extra, want", [
    (["--family", "laplace", "--method", "isotonic"], "--family applies to --method variance_scale"),
    (["--bins", "7", "--method", "variance_scale"], "--bins applies to --method isotonic"),
    (["--bin-quantile", "0.9", "--method", "variance_scale"], "--bin-quantile applies to --method isotonic"),
    (["--offset-seqs", "00"], "--offset-seqs: this model has no gyro-bias estimate"),
])
def test_row14_calibrate_options_that_cannot_apply_are_refused(tiny_checkpoint, capsys, extra, want):
    root, ckpt = tiny_checkpoint
    before = md5(ckpt)
    assert main(["calibrate", "--checkpoint", str(ckpt), "--data", str(root), "--seqs", "00", *extra]) == 2
    assert want in one_line(capsys) and md5(ckpt) == before
    assert not (root / "cache").exists()                # refused before any pre-processing


# --------------------------------------------------------------------------- row 15: empty leftovers


def test_row15_a_refused_preprocess_leaves_no_empty_cache_folder(tmp_path, capsys):
    drive, *_ = write_raw_drive(tmp_path / "raw")
    assert main(["import", "kitti-raw", "--drive", str(drive), "--out", str(tmp_path / "ds"), "--no-progress"]) == 0
    (tmp_path / "ds" / "sequences" / "00" / "times.txt").write_text("0\n0.1\nx\n")
    capsys.readouterr()
    assert main(["preprocess", "--data", str(tmp_path / "ds"), "--config", "tiny.yaml", "--no-progress"]) == 2
    one_line(capsys)
    assert not (tmp_path / "ds" / "cache").exists()


def test_row15_an_interrupted_demo_leaves_no_empty_out(tmp_path, monkeypatch, capsys):
    from transfusionodom.demo import pipeline

    def interrupted(out, *a, **k):
        (Path(out) / "data" / "x").mkdir(parents=True)
        raise KeyboardInterrupt

    monkeypatch.setattr(pipeline, "demo", interrupted)
    assert main(["demo", "--out", str(tmp_path / "d" / "demo")]) == 130
    assert not (tmp_path / "d").exists()


# --------------------------------------------------------------------------- row 16: late checks


def test_row16_configs_and_overrides_are_checked_before_any_simulation(tmp_path, capsys, monkeypatch):
    from transfusionodom.demo import pipeline
    from transfusionodom.experiments import learning_curve

    monkeypatch.setattr(pipeline, "demo", lambda *a, **k: pytest.fail("the demo started"))
    monkeypatch.setattr(learning_curve, "run_learning_curve", lambda *a, **k: pytest.fail("the curve started"))
    assert main(["demo", "--out", str(tmp_path / "d"), "model.depth=abc"]) == 2
    assert "model.depth" in one_line(capsys)
    assert main(["experiment", "learning-curve", "--config", "/nonexistent.yaml", "--out", str(tmp_path / "lc")]) == 2
    assert "nonexistent.yaml" in one_line(capsys)
    assert main(["experiment", "learning-curve", "--out", str(tmp_path / "lc"), "model.depth=abc"]) == 2
    assert "model.depth" in one_line(capsys)
    assert sorted(p.name for p in tmp_path.iterdir()) == []


# --------------------------------------------------------------------------- row 17: messages


def test_row17_a_broken_ros2_metadata_is_one_line(tmp_path, capsys):
    write_bag(tmp_path / "b", ros=2, n=4)
    meta = tmp_path / "b" / "metadata.yaml"
    meta.write_text(meta.read_text()[:200] + "\n  : [unclosed\n")
    assert main(["import", "bag", "--bag", str(tmp_path / "b"), *TOPICS, "--out", str(tmp_path / "ds")]) == 2
    assert "not a readable ROS bag" in one_line(capsys)


def test_row17_nan_in_a_bag_ground_truth_position_is_named_as_such(tmp_path, capsys, monkeypatch):
    real = bag_writer.odom_msg
    calls = []

    def odd(ts, ns, T, ros1):
        calls.append(1)
        if len(calls) == 5:
            T = T.copy()
            T[1, 3] = np.nan
        return real(ts, ns, T, ros1)

    monkeypatch.setattr(bag_writer, "odom_msg", odd)
    write_bag(tmp_path / "b.bag", n=6)
    assert main(["import", "bag", "--bag", str(tmp_path / "b.bag"), *TOPICS, "--gt-topic", "/odom",
                 "--out", str(tmp_path / "ds")]) == 2
    line = one_line(capsys)
    assert "topic /odom: ground-truth message 5" in line and "non-finite position" in line


def test_row17_a_failed_or_interrupted_stage_is_never_done(capsys):
    from transfusionodom.experiments.run_context import Stages

    st = Stages("t")
    assert st.run("ok", lambda: 3) == 3

    def boom():
        raise RuntimeError("x")

    def stop():
        raise KeyboardInterrupt

    with pytest.raises(RuntimeError):
        st.run("boom", boom)
    with pytest.raises(KeyboardInterrupt):
        st.run("stop", stop)
    out = capsys.readouterr().out
    assert "stage 1: ok done in" in out and "stage 2: boom failed after" in out
    assert "stage 3: stop interrupted after" in out and "boom done" not in out and "stop done" not in out
