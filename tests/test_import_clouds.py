"""Single-scan readers by extension (.pcd, .ply, .bin), tfodom scan on them, and tfodom import clouds."""

from __future__ import annotations

import numpy as np
import pytest
from plyfile import PlyData, PlyElement
from scipy.spatial.transform import Rotation

from fake_kitti import imu_signal, scan_at, velo_poses
from transfusionodom.cli import main
from transfusionodom.errors import UserError
from transfusionodom.io.clouds import read_scan, write_pcd
from transfusionodom.io.sources import open_sequence


def _pts(n=200):
    return scan_at(velo_poses(1)[0], beams=16, cols=90)[:n]


def write_ply(path, pts, text=False, with_intensity=True):
    names = [("x", "f4"), ("y", "f4"), ("z", "f4")] + ([("intensity", "f4")] if with_intensity else [])
    v = np.zeros(len(pts), dtype=names)
    for k, (nm, _) in enumerate(names):
        v[nm] = pts[:, k]
    PlyData([PlyElement.describe(v, "vertex")], text=text, byte_order="<").write(str(path))


def write_ascii_pcd(path, pts):
    head = ("VERSION 0.7\nFIELDS intensity x y z\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\n"
            f"WIDTH {len(pts)}\nHEIGHT 1\nPOINTS {len(pts)}\nDATA ascii\n")
    path.write_text(head + "".join(f"{p[3]:.9g} {p[0]:.9g} {p[1]:.9g} {p[2]:.9g}\n" for p in pts))


@pytest.mark.parametrize("kind", ["pcd-binary", "pcd-ascii", "ply-binary", "ply-ascii", "bin"])
def test_read_scan_by_extension_returns_xyz_intensity(tmp_path, kind):
    pts = _pts()
    path = tmp_path / f"s.{kind.split('-')[0]}"
    {"pcd-binary": lambda: write_pcd(path, pts), "pcd-ascii": lambda: write_ascii_pcd(path, pts),
     "ply-binary": lambda: write_ply(path, pts), "ply-ascii": lambda: write_ply(path, pts, text=True),
     "bin": lambda: pts.tofile(path)}[kind]()
    np.testing.assert_allclose(read_scan(path), pts, atol=1e-6)


def test_ply_without_intensity_and_ply_without_xyz(tmp_path):
    pts = _pts(10)
    write_ply(tmp_path / "a.ply", pts, with_intensity=False)
    got = read_scan(tmp_path / "a.ply")
    np.testing.assert_array_equal(got[:, :3], pts[:, :3]) and np.testing.assert_array_equal(got[:, 3], 0)
    v = np.zeros(3, dtype=[("a", "f4"), ("b", "f4")])
    PlyData([PlyElement.describe(v, "vertex")]).write(str(tmp_path / "b.ply"))
    with pytest.raises(UserError, match="no x y z"):
        read_scan(tmp_path / "b.ply")
    with pytest.raises(UserError, match="unknown point-cloud extension '.xyz'"):
        read_scan(tmp_path / "c.xyz")


@pytest.mark.parametrize("ext", ["pcd", "ply"])
def test_tfodom_scan_takes_pcd_and_ply(tmp_path, ext, capsys):
    pts = scan_at(velo_poses(1)[0])
    path = tmp_path / f"scan.{ext}"
    write_pcd(path, pts) if ext == "pcd" else write_ply(path, pts)
    assert main(["scan", str(path), "--out", str(tmp_path / "o"), "--height", "16", "--width", "90"]) == 0
    assert f"{len(pts)} points" in capsys.readouterr().out
    with np.load(tmp_path / "o" / "scan.npz") as z:
        assert z["mask"].sum() > 0.8 * 16 * 90


def _clouds_folder(tmp_path, n=6, ext="pcd"):
    d = tmp_path / "scans"
    d.mkdir()
    poses = velo_poses(n)
    t = 1_650_000_000.0 + 0.1 * np.arange(n)
    for k, T in enumerate(poses):
        p = d / f"{t[k]:.6f}.{ext}"
        pts = scan_at(T)
        write_pcd(p, pts) if ext == "pcd" else write_ply(p, pts)
    q = Rotation.from_matrix(poses[:, :3, :3]).as_quat()
    (tmp_path / "gt.txt").write_text("".join(f"{tk:.6f} {T[0, 3]} {T[1, 3]} {T[2, 3]} {a} {b} {c} {e}\n"
                                             for tk, T, (a, b, c, e) in zip(t, poses, q)))
    ti = np.arange(t[0] - 0.02, t[-1] + 0.03, 0.01)
    rows = np.c_[ti, imu_signal(ti - t[0])]
    (tmp_path / "imu.csv").write_text("timestamp,wx,wy,wz,ax,ay,az\n" + "".join(
        ",".join(f"{v:.9f}" for v in (r[0], *r[4:7], *r[1:4])) + "\n" for r in rows))
    return d, poses, rows


@pytest.mark.parametrize("ext", ["pcd", "ply"])
def test_import_clouds_reads_back_scans_poses_and_imu(tmp_path, ext):
    d, poses, rows = _clouds_folder(tmp_path, ext=ext)
    assert main(["import", "clouds", "--scans", str(d), "--poses", str(tmp_path / "gt.txt"), "--imu",
                 str(tmp_path / "imu.csv"), "--out", str(tmp_path / "ds"), "--no-progress"]) == 0
    seq = open_sequence("kitti", tmp_path / "ds", "00")
    np.testing.assert_allclose(seq.times, 0.1 * np.arange(6), atol=1e-6)
    np.testing.assert_allclose(seq.poses, poses, atol=1e-6)
    np.testing.assert_allclose(seq.imu[:, 1:], rows[:, 1:], atol=1e-8)   # reordered by the header
    assert seq.imu_valid.all() and len(seq.scan(2)) == len(scan_at(poses[2]))


def test_import_clouds_refuses_backwards_imu_and_writes_nothing(tmp_path, capsys):
    d, *_ = _clouds_folder(tmp_path)
    lines = (tmp_path / "imu.csv").read_text().splitlines()
    lines[5], lines[6] = lines[6], lines[5]
    (tmp_path / "imu.csv").write_text("\n".join(lines) + "\n")
    assert main(["import", "clouds", "--scans", str(d), "--poses", str(tmp_path / "gt.txt"), "--imu",
                 str(tmp_path / "imu.csv"), "--out", str(tmp_path / "ds")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "imu.csv: line 7: IMU timestamps go backwards or repeat" in err[0]
    assert not (tmp_path / "ds").exists()
