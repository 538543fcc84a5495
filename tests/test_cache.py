"""The pre-processing cache: round trip, staleness, atomic writes, CLI refusals (exit 2), skipped sequences."""

from __future__ import annotations

import json
import os
import warnings

import numpy as np
import pytest

from fake_kitti import make_kitti
from transfusionodom.cli import main
from transfusionodom.config import load_config
from transfusionodom.errors import UserError
from transfusionodom.io import formats
from transfusionodom.io.sources import DataWarning, open_sequence
from transfusionodom.preprocess.cache import load_cache, preprocess
from transfusionodom.preprocess.frames import imu_windows
from transfusionodom.preprocess.manifest import MANIFEST, read_manifest
from transfusionodom.preprocess.imu_image import resample_imu, savgol_filter_stream
from transfusionodom.preprocess.normals import normals
from transfusionodom.preprocess.projection import project

SMALL = ["preprocess.height=16", "preprocess.width=90", "preprocess.image_height=12", "preprocess.image_width=40"]


def _cfg(root, *extra):
    return load_config(None, [f"data.root={root}", *SMALL, *extra])


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """A fake data set with images and an IMU hole, and its cache (built once for the module)."""
    tmp = tmp_path_factory.mktemp("cache")
    root = make_kitti(tmp / "data", seqs=("00", "01"), n=10, images=True, drop=[(0.45, 0.7)])
    cfg = _cfg(root)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DataWarning)
        rep = preprocess(cfg, tmp / "cache", workers=1, progress=False)
    return root, cfg, tmp / "cache", rep


def test_cache_round_trip_equals_direct_preprocessing(built):
    root, cfg, cache, rep = built
    assert rep.built == ["00", "01"] and rep.frames == 20
    c = load_cache(cache, cfg)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DataWarning)
        seq = open_sequence("kitti", root, "01")
    cs = c["01"]
    assert cs.vertex.shape == (10, 3, 16, 90) and cs.vertex.dtype == np.float16
    assert cs.normal.shape == (10, 3, 16, 90) and cs.mask.shape == (10, 16, 90)
    p = cfg.preprocess
    for i in (0, 7):
        ri = project(seq.scan(i), p.height, p.width, p.fov_up, p.fov_down, p.min_range, p.max_range)
        n = normals(ri.vertex, ri.range, ri.mask)
        np.testing.assert_array_equal(cs.mask[i], ri.mask)
        np.testing.assert_array_equal(cs.vertex[i], ri.vertex.transpose(2, 0, 1).astype(np.float16))
        np.testing.assert_array_equal(cs.normal[i], n.transpose(2, 0, 1).astype(np.float16))
    np.testing.assert_array_equal(cs.times, seq.times)
    np.testing.assert_array_equal(cs.poses, seq.poses)
    np.testing.assert_array_equal(cs.imu_valid, seq.imu_valid)
    assert not cs.imu_valid.all() and cs.imu_valid.any()
    # IMU windows: SG filter of the stream segment, then resampling on [t_i, t_i+1]
    i = int(np.nonzero(cs.imu_valid)[0][0])
    a, b = seq.info["imu_holes"][0]
    seg = seq.imu[seq.imu[:, 0] <= a]
    filt = savgol_filter_stream(seg, p.savgol_window, p.savgol_order)
    want = resample_imu(filt[:, 0], filt[:, 1:], seq.times[i], seq.times[i + 1], p.imu_gamma)
    np.testing.assert_allclose(cs.imu[i], want, rtol=1e-6, atol=1e-6)
    assert cs.imu.dtype == np.float32 and cs.imu.shape == (9, p.imu_gamma, 6)
    np.testing.assert_array_equal(cs.imu[~cs.imu_valid], 0)
    # images resized to the configured size, channels first
    assert cs.rgb.shape == (10, 3, 12, 40) and cs.rgb.dtype == np.uint8
    assert cs.depth.shape == (10, 12, 40) and cs.depth.dtype == np.float16
    np.testing.assert_allclose(cs.depth[3, :, 0], 5 + 3 + 0.1, atol=0.01)   # nearest of columns 0, 1 of 5 + i + 0.1 x m


def test_manifest_records_config_sources_and_stats(built):
    _, cfg, cache, _ = built
    m = read_manifest(cache)
    assert m["preprocess"]["height"] == 16 and "imu_height" not in m["preprocess"]
    assert m["source"] == "kitti" and m["imu_source"] == "oxts" and m["vertex_dtype"] == "float16"
    s = m["sequences"]["00"]
    assert s["frames"] == 10 and s["has_poses"] and s["images"] == ["rgb", "depth"]
    assert s["fingerprint"]["files"] > 10 and len(s["imu_holes"]) == 1
    assert s["imu_stats"]["count"] == s["pairs_valid"] * cfg.preprocess.imu_gamma
    assert any(g.get("suffix") == ".bin" for g in s["inputs"])


def test_imu_window_of_linear_signal_is_exact(tmp_path):
    from fake_kitti import imu_signal

    root = make_kitti(tmp_path, seqs=("00",), n=6)
    seq = open_sequence("kitti", root, "00")
    cfg = _cfg(root)
    win, valid = imu_windows(seq, cfg.preprocess)
    assert valid.all()
    for i in range(5):
        t = np.linspace(seq.times[i], seq.times[i + 1], cfg.preprocess.imu_gamma)
        np.testing.assert_allclose(win[i], imu_signal(t), atol=1e-5)


def test_stale_cache_is_refused_after_config_or_source_change(built, tmp_path):
    root, cfg, cache, _ = built
    with pytest.raises(UserError, match=r"preprocess.height: cache 16, config 32.*re-run `tfodom preprocess`"):
        load_cache(cache, _cfg(root, "preprocess.height=32"))
    with pytest.raises(UserError, match="made with imu_source 'oxts', config says 'mat'"):
        load_cache(cache, _cfg(root, "data.imu_source=mat"))
    # the IMU image size is applied when reading: no rebuild needed
    load_cache(cache, _cfg(root, "preprocess.imu_height=8"))
    # a changed input file makes the cache stale
    import shutil

    root2 = tmp_path / "data"
    shutil.copytree(root, root2)
    cfg2 = _cfg(root2)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DataWarning)
        preprocess(cfg2, tmp_path / "c2", seqs=["00"], progress=False)
    load_cache(tmp_path / "c2", cfg2)
    scan = root2 / "sequences" / "00" / "velodyne" / "000003.bin"
    formats.write_bin(scan, formats.read_bin(scan)[:-7])
    with pytest.raises(UserError, match=r"input files of sequence 00 .* changed .* re-run `tfodom preprocess`"):
        load_cache(tmp_path / "c2", cfg2)


def test_cache_version_and_missing_sequence_refused(built, tmp_path):
    root, cfg, cache, _ = built
    with pytest.raises(UserError, match="sequences \\['05'\\] are not in the cache"):
        load_cache(cache, cfg, ["00", "05"])
    import shutil

    c = tmp_path / "old"
    shutil.copytree(cache, c)
    m = json.loads((c / MANIFEST).read_text())
    m["version"] = 0
    (c / MANIFEST).write_text(json.dumps(m))
    with pytest.raises(UserError, match="cache version 0 .* re-run `tfodom preprocess`"):
        load_cache(c, cfg)
    with pytest.raises(UserError, match="no pre-processed cache here"):
        load_cache(tmp_path / "nothing", cfg)


def test_rerun_keeps_fresh_sequences_and_adds_new_ones(tmp_path):
    root = make_kitti(tmp_path / "d", seqs=("00", "01"), n=6)
    cfg = _cfg(root)
    out = tmp_path / "c"
    assert preprocess(cfg, out, seqs=["00"], progress=False).built == ["00"]
    ino = os.stat(out / "00" / "vertex.npy").st_ino
    rep = preprocess(cfg, out, seqs=["01"], progress=False)
    assert rep.built == ["01"] and rep.reused == ["00"]
    assert sorted(read_manifest(out)["sequences"]) == ["00", "01"]
    assert os.stat(out / "00" / "vertex.npy").st_ino == ino        # hard-linked, not recomputed
    assert preprocess(cfg, out, progress=False).up_to_date
    # --force rebuilds what --seqs names and everything the cache already held: it never shrinks
    assert preprocess(cfg, out, seqs=["00"], progress=False, force=True).built == ["00", "01"]
    assert sorted(read_manifest(out)["sequences"]) == ["00", "01"]


def test_parallel_workers_write_the_same_cache(tmp_path):
    root = make_kitti(tmp_path / "d", seqs=("00", "01"), n=6)
    cfg = _cfg(root)
    preprocess(cfg, tmp_path / "one", workers=1, progress=False)
    preprocess(cfg, tmp_path / "two", workers=2, progress=False)
    a, b = load_cache(tmp_path / "one", cfg), load_cache(tmp_path / "two", cfg)
    for s in ("00", "01"):
        for key in ("vertex", "normal", "mask", "imu", "imu_valid", "poses", "times"):
            np.testing.assert_array_equal(getattr(a[s], key), getattr(b[s], key))


def test_sequence_without_imu_is_skipped_with_a_warning(tmp_path):
    root = make_kitti(tmp_path / "d", seqs=("00", "03"), n=6)
    table = json.loads((root / "raw" / "drives.json").read_text())
    del table["03"]
    (root / "raw" / "drives.json").write_text(json.dumps(table))
    with pytest.warns(DataWarning, match="sequence 03 skipped"):
        rep = preprocess(_cfg(root), tmp_path / "c", progress=False)
    assert rep.built == ["00"] and rep.skipped == ["03"]
    assert read_manifest(tmp_path / "c")["skipped"] == ["03"]
    # without IMU it is pre-processed
    rep = preprocess(_cfg(root, "data.imu_source=none"), tmp_path / "c_none", progress=False)
    assert rep.built == ["00", "03"]
    assert not load_cache(tmp_path / "c_none")["03"].imu_valid.any()


def test_all_nan_scan_inside_a_sequence_warns_and_gives_an_empty_map(tmp_path):
    root = make_kitti(tmp_path / "d", seqs=("00",), n=6, empty_scan=2)
    with pytest.warns(DataWarning, match=r"000002.bin: all-NaN scan; its vertex and normal maps are empty"):
        preprocess(_cfg(root), tmp_path / "c", progress=False)
    c = load_cache(tmp_path / "c")["00"]
    assert not c.mask[2].any() and not np.any(c.vertex[2]) and not np.any(c.normal[2])
    assert c.mask[1].any()
    assert read_manifest(tmp_path / "c")["sequences"]["00"]["empty_scans"] == [2]


def test_float16_vertex_error_on_the_real_scan_is_under_3_2_cm(kitti_dir):
    pts = formats.read_bin(kitti_dir / "scans" / "000000.bin")
    ri = project(pts, 64, 720, 3.0, -25.0, 1.0, 120.0)
    v = ri.vertex[ri.mask]
    err = np.abs(v.astype(np.float16).astype(np.float32) - v)
    r = ri.range[ri.mask]
    assert err.max() <= 0.03125 + 1e-6                     # half a float16 step at 64..128 m
    assert err[r < 32].max() <= 0.0079                     # 0.8 cm within 32 m
    assert np.percentile(err, 50) < 0.003


# --------------------------------------------------------------------------- the CLI

def test_cli_preprocess_builds_then_reports_up_to_date(tmp_path, capsys):
    root = make_kitti(tmp_path / "d", seqs=("00",), n=6)
    args = ["preprocess", "--data", str(root), "--out", str(tmp_path / "c"), "--workers", "1", "--no-progress",
            *SMALL]
    assert main(args) == 0
    assert "built 00 (6 frames" in capsys.readouterr().out
    assert main(args) == 0
    assert "up to date" in capsys.readouterr().out
    assert load_cache(tmp_path / "c", _cfg(root))["00"].vertex.shape == (6, 3, 16, 90)


def _break(root, problem):
    sd = root / "sequences" / "00"
    if problem == "pose_count":
        poses, _ = formats.read_poses(root / "poses" / "00.txt")
        formats.write_poses(root / "poses" / "00.txt", poses[:4])
        return "00.txt: 4 poses but 6 scans"
    if problem == "times_order":
        formats.write_times(sd / "times.txt", np.array([0, 0.1, 0.2, 0.15, 0.4, 0.5]))
        return "times.txt: line 4: timestamps are not strictly increasing"
    if problem == "calib":
        (sd / "calib.txt").unlink()
        return "calib.txt: calibration file not found"
    if problem == "imu_cover":
        ts = root / "raw" / "2011_01_01_drive_0001" / "oxts" / "timestamps.txt"
        lines = ts.read_text().splitlines(keepends=True)
        ts.write_text("".join(lines[:30]))
        for f in sorted((ts.parent / "data").glob("*.txt"))[30:]:
            f.unlink()
        return "timestamps.txt: IMU does not cover every scan interval"
    if problem == "bin_size":
        (sd / "velodyne" / "000004.bin").write_bytes(b"\0" * 20)
        return "000004.bin: size 20 bytes is not a multiple of 16"
    if problem == "oxts_order":
        ts = root / "raw" / "2011_01_01_drive_0001" / "oxts" / "timestamps.txt"
        lines = ts.read_text().splitlines(keepends=True)
        lines[10], lines[11] = lines[11], lines[10]
        ts.write_text("".join(lines))
        return "timestamps.txt: line 12: timestamps are not monotonic"
    raise AssertionError(problem)


@pytest.mark.parametrize("problem", ["pose_count", "times_order", "calib", "imu_cover", "bin_size", "oxts_order"])
def test_cli_refuses_bad_input_with_exit_2_and_leaves_the_old_cache(tmp_path, capsys, problem):
    root = make_kitti(tmp_path / "d", seqs=("00",), n=6)
    out = tmp_path / "c"
    args = ["preprocess", "--data", str(root), "--out", str(out), "--workers", "1", "--no-progress", *SMALL]
    assert main(args) == 0
    before = (out / MANIFEST).read_text()
    capsys.readouterr()
    msg = _break(root, problem)
    assert main([*args, "--force"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len([e for e in err if "error" in e]) == 1 and msg in err[-1] and err[-1].startswith("tfodom preprocess: error:")
    assert (out / MANIFEST).read_text() == before                  # untouched
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".c")] == []   # no temporary left


def test_cli_refuses_to_overwrite_a_folder_that_is_not_a_cache(tmp_path, capsys):
    root = make_kitti(tmp_path / "d", seqs=("00",), n=4)
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "thesis.tex").write_text("x")
    assert main(["preprocess", "--data", str(root), "--out", str(tmp_path / "mine"), "--no-progress"]) == 2
    assert "is not a tfodom cache" in capsys.readouterr().err
    assert (tmp_path / "mine" / "thesis.tex").is_file()


def test_simulator_output_reads_the_same_through_both_layouts(tmp_path):
    """`tfodom simulate` in the KITTI layout (+ OXTS) and the Gazebo layout give the same cache content."""
    from transfusionodom.sim import simulate

    simulate(tmp_path / "k", seqs=("00",), frames=8, camera=True, columns=360)
    simulate(tmp_path / "g", seqs=("00",), frames=8, camera=True, columns=360, layout="gazebo", lidar="hdl64")
    ck, cg = _cfg(tmp_path / "k"), _cfg(tmp_path / "g", "data.source=gazebo")
    preprocess(ck, tmp_path / "ck", progress=False)
    preprocess(cg, tmp_path / "cg", progress=False)
    a, b = load_cache(tmp_path / "ck", ck)["00"], load_cache(tmp_path / "cg", cg)["00"]
    assert a.imu_valid.all() and b.imu_valid.all() and a.rgb.shape == b.rgb.shape == (8, 3, 12, 40)
    np.testing.assert_allclose(a.poses, b.poses, atol=1e-5)
    np.testing.assert_allclose(a.imu, b.imu, atol=2e-3)                   # text rounding of the two formats
    np.testing.assert_array_equal(a.mask, b.mask)
    np.testing.assert_allclose(a.vertex.astype(np.float32), b.vertex.astype(np.float32), atol=1e-2)


def _pathlib_fingerprint(files, root):
    """The freshness hash as first written, with pathlib (caches made then must stay fresh)."""
    import hashlib
    from pathlib import Path

    def rel(p):
        try:
            return str(p.resolve().relative_to(root.resolve()))
        except ValueError:
            return str(p.resolve())

    h = hashlib.sha1()
    for p in sorted(Path(f) for f in files):
        try:
            st = p.stat()
        except FileNotFoundError:
            h.update(f"{rel(p)}\0missing\n".encode())
            continue
        h.update(f"{rel(p)}\0{st.st_size}\0{st.st_mtime_ns}\n".encode())
    return h.hexdigest()


def test_fingerprint_on_strings_hashes_as_the_pathlib_one(tmp_path):
    """Names that sort differently as strings and as path components, a linked file, a linked folder,
    a file outside the root, a missing file: the same hash, so existing caches stay fresh."""
    from transfusionodom.preprocess.manifest import expand_groups, file_groups, fingerprint

    root = tmp_path / "data"
    for d in ("a", "a-c", "a/b", "seq/velodyne"):
        (root / d).mkdir(parents=True, exist_ok=True)
    files = [root / "a" / "x.bin", root / "a-c" / "y.bin", root / "a" / "b" / "z.bin", root / "seq" / "poses.txt"]
    files += [root / "seq" / "velodyne" / f"{i:06d}.bin" for i in range(5)]
    for k, f in enumerate(files):
        f.write_bytes(b"x" * (k + 1))
    outside = tmp_path / "elsewhere.txt"
    outside.write_text("o")
    (root / "seq" / "link.txt").symlink_to(outside)
    (root / "linked").symlink_to(root / "seq" / "velodyne")
    files += [root / "seq" / "link.txt", root / "linked" / "000001.bin", outside, root / "seq" / "gone.bin"]
    assert fingerprint(files, root)["sha1"] == _pathlib_fingerprint(files, root)
    assert fingerprint([str(f) for f in files], root)["sha1"] == _pathlib_fingerprint(files, root)
    velo = sorted((root / "seq" / "velodyne").glob("*.bin"))
    groups = file_groups(velo + [root / "seq" / "poses.txt"], root)
    assert groups[-1] == {"dir": "seq/velodyne", "suffix": ".bin"}
    assert expand_groups(groups, root) == [str(p) for p in [root / "seq" / "poses.txt", *velo]]
    linked = sorted((root / "linked").glob("*.bin"))                  # a group in a folder that is a link
    assert file_groups(linked, root) == [{"dir": "seq/velodyne", "suffix": ".bin"}]   # as pathlib's resolve()
    before = fingerprint(velo, root)["sha1"]
    velo[2].write_bytes(b"changed")
    assert fingerprint(velo, root)["sha1"] != before
