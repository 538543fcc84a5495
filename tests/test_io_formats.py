"""KITTI file formats (io/formats.py) and the built-in KITTI calibrations (io/kitti_calib.py)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from transfusionodom.errors import UserError
from transfusionodom.io import formats as F
from transfusionodom.io.kitti_calib import SEQUENCE_TO_DRIVE, kitti_tr


def _poses(n=5, seed=0):
    rng = np.random.default_rng(seed)
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = Rotation.from_rotvec(rng.normal(size=(n, 3))).as_matrix()
    T[:, :3, 3] = rng.normal(size=(n, 3)) * 100
    return T


# --------------------------------------------------------------------------- poses


def test_poses_round_trip_12_and_13(tmp_path):
    T = _poses()
    F.write_poses(tmp_path / "a.txt", T)
    back, idx = F.read_poses(tmp_path / "a.txt")
    assert idx is None and np.abs(back - T).max() < 1e-6
    assert len((tmp_path / "a.txt").read_text().splitlines()[0].split()) == 12
    F.write_poses(tmp_path / "b.txt", T, indices=np.array([0, 2, 3, 7, 9]))
    back, idx = F.read_poses(tmp_path / "b.txt")
    assert np.array_equal(idx, [0, 2, 3, 7, 9]) and np.abs(back - T).max() < 1e-6
    assert (tmp_path / "b.txt").read_text().splitlines()[1].split()[0] == "2"


def test_read_poses_skips_blank_lines(tmp_path):
    T = _poses(3)
    text = F.format_poses(T).replace("\n", "\n\n", 1)
    (tmp_path / "p.txt").write_text(text + "\n")
    back, _ = F.read_poses(tmp_path / "p.txt")
    assert len(back) == 3


@pytest.mark.parametrize("mutate, message", [
    (lambda rows: rows.__setitem__(2, " ".join(rows[2].split()[:11])), "line 3: ragged"),
    (lambda rows: rows.__setitem__(1, rows[1].replace(rows[1].split()[0], "x1", 1)), "line 2: not a number"),
    (lambda rows: rows.__setitem__(3, "nan " + " ".join(rows[3].split()[1:])), "line 4: pose is not finite"),
    (lambda rows: rows.__setitem__(0, " ".join(["1.01"] + rows[0].split()[1:])), "line 1: rotation is not rigid"),
    (lambda rows: rows.__setitem__(slice(None), [r + " 1 2" for r in rows]), "line 1: expected 12 or 13"),
])
def test_read_poses_refusals_name_the_line(tmp_path, mutate, message):
    rows = F.format_poses(np.tile(np.eye(4), (5, 1, 1))).splitlines()
    mutate(rows)
    path = tmp_path / "bad.txt"
    path.write_text("\n".join(rows) + "\n")
    with pytest.raises(UserError) as exc:
        F.read_poses(path)
    assert message in str(exc.value) and str(path) in str(exc.value)


def test_read_poses_other_refusals(tmp_path):
    with pytest.raises(UserError, match="not found"):
        F.read_poses(tmp_path / "none.txt")
    (tmp_path / "empty.txt").write_text("\n\n")
    with pytest.raises(UserError, match="empty"):
        F.read_poses(tmp_path / "empty.txt")
    F.write_poses(tmp_path / "dec.txt", _poses(3), indices=np.array([0, 5, 5]))
    with pytest.raises(UserError, match="strictly increasing"):
        F.read_poses(tmp_path / "dec.txt")
    F.write_poses(tmp_path / "neg.txt", _poses(2), indices=np.array([-1, 0]))
    with pytest.raises(UserError, match="line 1: frame index"):
        F.read_poses(tmp_path / "neg.txt")
    # non-rigid poses can be read on purpose
    rows = F.format_poses(np.eye(4)[None]).split()
    rows[0] = "2.0"
    (tmp_path / "scaled.txt").write_text(" ".join(rows) + "\n")
    T, _ = F.read_poses(tmp_path / "scaled.txt", check=False)
    assert T[0, 0, 0] == 2.0


def test_real_poses_frame_counts(kitti_dir):
    counts = {"00": 4541, "01": 1101, "02": 4661, "03": 801, "04": 271, "05": 2761,
              "06": 1101, "07": 1101, "08": 4071, "09": 1591, "10": 1201}
    for seq in ("00", "04", "10"):
        T, idx = F.read_poses(kitti_dir / "poses" / f"{seq}.txt")
        assert idx is None and T.shape == (counts[seq], 4, 4)
        assert np.abs(T[0] - np.eye(4)).max() < 1e-5
        assert np.array_equal(T[:, 3], np.tile([0, 0, 0, 1.0], (len(T), 1)))


# --------------------------------------------------------------------------- calib, times, bin


def test_calib_round_trip_and_refusals(tmp_path):
    Tr = kitti_tr("00")
    F.write_calib(tmp_path / "calib.txt", Tr)
    c = F.read_calib(tmp_path / "calib.txt")
    assert set(c) == {"P0", "P1", "P2", "P3", "Tr"}
    assert c["Tr"].shape == (4, 4) and np.abs(c["Tr"] - Tr).max() < 1e-12
    assert c["P0"].shape == (3, 4)
    (tmp_path / "noTr.txt").write_text("P0: " + " ".join(["1"] * 12) + "\n")
    with pytest.raises(UserError, match="Tr"):
        F.read_calib(tmp_path / "noTr.txt")
    (tmp_path / "short.txt").write_text("Tr: 1 2 3\n")
    with pytest.raises(UserError, match="line 1: Tr has 3 numbers"):
        F.read_calib(tmp_path / "short.txt")
    with pytest.raises(UserError, match="not found"):
        F.read_calib(tmp_path / "missing.txt")


def test_times_round_trip_and_refusals(tmp_path):
    t = np.arange(10) * 0.1036 + 0.5
    F.write_times(tmp_path / "times.txt", t)
    assert np.abs(F.read_times(tmp_path / "times.txt") - t).max() < 1e-6
    (tmp_path / "bad.txt").write_text("0.0\n0.1\n0.1\n")
    with pytest.raises(UserError, match="line 3"):
        F.read_times(tmp_path / "bad.txt")
    (tmp_path / "txt.txt").write_text("0.0\nabc\n")
    with pytest.raises(UserError, match="not a column"):
        F.read_times(tmp_path / "txt.txt")
    (tmp_path / "empty.txt").write_text("")
    with pytest.raises(UserError, match="empty"):
        F.read_times(tmp_path / "empty.txt")


def test_bin_round_trip_and_refusals(tmp_path):
    pts = np.random.default_rng(0).normal(size=(100, 4)).astype(np.float32)
    F.write_bin(tmp_path / "s.bin", pts)
    assert np.array_equal(F.read_bin(tmp_path / "s.bin"), pts)
    (tmp_path / "odd.bin").write_bytes(b"\0" * 17)
    with pytest.raises(UserError, match="multiple of 16"):
        F.read_bin(tmp_path / "odd.bin")


def test_real_scan(kitti_dir):
    pts = F.read_bin(kitti_dir / "scans" / "000000.bin")
    assert pts.shape == (124668, 4) and pts.dtype == np.float32
    r = np.linalg.norm(pts[:, :3], axis=1)
    assert 1.0 < np.median(r) < 50.0           # metres, a street scene
    assert 0.0 <= pts[:, 3].min() and pts[:, 3].max() <= 1.0  # reflectance


# --------------------------------------------------------------------------- KITTI Tr


def test_kitti_tr_all_sequences():
    for seq in SEQUENCE_TO_DRIVE:
        Tr = kitti_tr(seq)
        R = Tr[:3, :3]
        assert np.abs(R.T @ R - np.eye(3)).max() < 1e-5 and abs(np.linalg.det(R) - 1) < 1e-5
        # Velodyne x (forward) maps onto cam0 z (forward); Velodyne z (up) onto cam0 -y (down)
        assert R[2, 0] > 0.999 and R[1, 2] < -0.999
        assert np.array_equal(Tr[3], [0, 0, 0, 1])
    assert np.array_equal(kitti_tr("04"), kitti_tr("05"))      # same recording day
    assert not np.array_equal(kitti_tr("00"), kitti_tr("04"))
    with pytest.raises(KeyError):
        kitti_tr("11")
