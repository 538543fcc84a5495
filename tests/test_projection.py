"""Spherical projection (eq. 1), normal map (eq. 2) and `tfodom scan`."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from transfusionodom.cli import main
from transfusionodom.errors import UserError
from transfusionodom.io.formats import read_bin, write_bin
from transfusionodom.preprocess import PRESETS, ProjectionParams, normals, project, scan_maps
from transfusionodom.bench.preprocess import bench_preprocess, synthetic_scan

SCAN = Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti" / "scans" / "000000.bin"
H, W, UP, DOWN = 64, 720, 3.0, -25.0


def real_scan() -> np.ndarray:
    if not SCAN.is_file():
        pytest.skip(f"real KITTI scan not found at {SCAN} (the repo's sibling shared/ folder)")
    return read_bin(SCAN)


def point(az_deg: float, el_deg: float, r: float) -> list[float]:
    az, el = math.radians(az_deg), math.radians(el_deg)
    return [r * math.cos(el) * math.cos(az), r * math.cos(el) * math.sin(az), r * math.sin(el)]


def pixel_centre_rays(h=H, w=W, up=UP, down=DOWN):
    """Unit directions (h, w, 3) through the pixel centres of the projection."""
    cols = np.arange(w) + 0.5
    rows = np.arange(h) + 0.5
    az = np.pi * (1.0 - 2.0 * cols / w)                                         # inverse of u
    el = np.radians(down) + (1.0 - rows / h) * np.radians(up - down)             # inverse of v
    el, az = np.meshgrid(el, az, indexing="ij")
    return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=-1)


def plane_scan(normal, offset, az_range_deg=None, h=H, w=W):
    """Points where the pixel-centre rays hit the plane n . p = offset (in front of the sensor)."""
    d = pixel_centre_rays(h, w).reshape(-1, 3)
    n = np.asarray(normal, dtype=np.float64)
    with np.errstate(divide="ignore"):
        t = offset / (d @ n)
    keep = (t > 0) & (t < 100)
    if az_range_deg is not None:
        az = np.degrees(np.arctan2(d[:, 1], d[:, 0]))
        keep &= (az > az_range_deg[0]) & (az < az_range_deg[1])
    return (d[keep] * t[keep, None]).astype(np.float32)


# ---------------------------------------------------------------- projection


def test_points_at_known_azimuth_elevation_land_in_hand_computed_pixels():
    # u = floor(360 - 2 az_deg) for W = 720; v = floor(64 (3 - el_deg) / 28)
    pts = np.array([point(30.1, -10.2, 20.0),     # u = floor(299.8) = 299, v = floor(30.17) = 30
                    point(-90.3, 1.0, 7.0),       # u = floor(540.6) = 540, v = floor(4.57) = 4
                    point(0.2, -24.0, 3.0)],      # u = floor(359.6) = 359, v = floor(61.71) = 61
                   dtype=np.float32)
    vertex, rng, mask, index = project(pts, H, W, UP, DOWN, 1.0, 120.0)
    assert mask.sum() == 3
    for k, (v, u, r) in enumerate([(30, 299, 20.0), (4, 540, 7.0), (61, 359, 3.0)]):
        assert mask[v, u] and index[v, u] == k
        assert rng[v, u] == pytest.approx(r, rel=1e-6)
        np.testing.assert_allclose(vertex[v, u], pts[k], rtol=0, atol=0)
    assert vertex.dtype == np.float32 and rng.dtype == np.float32 and index.dtype == np.int64
    assert np.all(rng[~mask] == 0) and np.all(vertex[~mask] == 0) and np.all(index[~mask] == -1)


def test_closest_point_wins_in_a_shared_pixel_whatever_the_order():
    far, near = point(45.1, -5.1, 30.0), point(45.1, -5.1, 12.0)
    for order in ([far, near, far], [near, far]):
        pts = np.array(order, dtype=np.float32)
        _, rng, mask, index = project(pts, H, W, UP, DOWN, 1.0, 120.0)
        assert mask.sum() == 1
        (v,), (u,) = np.nonzero(mask)
        assert rng[v, u] == pytest.approx(12.0, rel=1e-6)
        assert index[v, u] == order.index(near)


def test_out_of_range_and_non_finite_points_are_dropped():
    pts = np.array([point(10.1, -2.1, 0.5),            # closer than min_range
                    point(20.1, -2.1, 150.0),          # beyond max_range
                    [np.nan, 1.0, 1.0], [np.inf, 0.0, 0.0], [1.0, -np.inf, 0.0],
                    [0.0, 0.0, 0.0],
                    point(30.1, -2.1, 50.0)], dtype=np.float32)
    _, rng, mask, index = project(pts, H, W, UP, DOWN, 1.0, 120.0)
    assert mask.sum() == 1 and index[mask][0] == 6
    # with wider limits the near and far points come back
    _, _, mask2, _ = project(pts, H, W, UP, DOWN, 0.1, 200.0)
    assert mask2.sum() == 3


def test_seam_azimuth_just_below_pi_and_just_above_minus_pi_land_in_first_and_last_column():
    eps = 1e-3
    pts = np.array([[-10.0 * math.cos(eps), 10.0 * math.sin(eps), -1.0],     # azimuth pi - eps
                    [-10.0 * math.cos(eps), -10.0 * math.sin(eps), -1.0],    # azimuth -pi + eps
                    [-10.0, -0.0, -3.0]], dtype=np.float32)                  # atan2 = -pi -> u = W, clipped
    _, _, mask, index = project(pts, H, W, UP, DOWN, 1.0, 120.0)
    cols = {int(index[v, u]): int(u) for v, u in zip(*np.nonzero(mask))}
    assert cols == {0: 0, 1: W - 1, 2: W - 1}


def test_elevations_outside_the_fov_are_clipped_to_the_first_and_last_row():
    pts = np.array([point(10.1, 20.0, 10.0), point(50.1, -60.0, 10.0)], dtype=np.float32)
    _, _, mask, index = project(pts, H, W, UP, DOWN, 1.0, 120.0)
    rows = {int(index[v, u]): v for v, u in zip(*np.nonzero(mask))}
    assert rows == {0: 0, 1: H - 1}


def test_empty_scan_gives_empty_maps_and_bad_shapes_raise():
    vertex, rng, mask, index = project(np.zeros((0, 4), np.float32), 8, 16)
    assert vertex.shape == (8, 16, 3) and not mask.any() and np.all(index == -1)
    assert not normals(vertex, rng, mask).any()
    with pytest.raises(ValueError):
        project(np.zeros((5, 2)), 8, 16)


def test_presets_and_refused_parameters():
    assert (PRESETS["paper"].height, PRESETS["paper"].width) == (60, 720)
    assert (PRESETS["hdl64"].height, PRESETS["hdl64"].width) == (64, 720)
    for p in PRESETS.values():
        assert (p.fov_up, p.fov_down) == (3.0, -25.0)
    for bad in (dict(height=0), dict(fov_up=-30.0), dict(min_range=5.0, max_range=2.0)):
        with pytest.raises(UserError):
            ProjectionParams(**bad)


# ---------------------------------------------------------------- normals


def normals_by_the_formula(vertex, rng, mask):
    """Eq. 2 written out pixel by pixel (independent of the numba kernel)."""
    h, w = mask.shape
    out = np.zeros((h, w, 3))
    for i in range(h):
        for j in range(w):
            if not mask[i, j]:
                continue
            nbrs = [(i - 1, j), (i, (j + 1) % w), (i + 1, j), (i, (j - 1) % w)]   # up right down left
            n = np.zeros(3)
            for k in range(4):
                (a, b), (c, d) = nbrs[k], nbrs[(k + 1) % 4]
                if not (0 <= a < h and 0 <= c < h and mask[a, b] and mask[c, d]):
                    continue
                wa = math.exp(-0.5 * abs(float(rng[a, b]) - float(rng[i, j])))
                wc = math.exp(-0.5 * abs(float(rng[c, d]) - float(rng[i, j])))
                n += np.cross(wa * (vertex[a, b] - vertex[i, j]), wc * (vertex[c, d] - vertex[i, j]))
            if np.linalg.norm(n) > 0:
                out[i, j] = n / np.linalg.norm(n)
    return out


def test_normals_match_eq2_written_out_on_a_random_map_with_holes():
    rs = np.random.default_rng(3)
    h, w = 9, 13
    vertex = rs.normal(0, 3, (h, w, 3)).astype(np.float32)
    mask = rs.uniform(size=(h, w)) < 0.7
    vertex[~mask] = 0
    rng = np.where(mask, np.linalg.norm(vertex, axis=-1), 0).astype(np.float32)
    got = normals(vertex, rng, mask)
    want = normals_by_the_formula(vertex, rng, mask)
    np.testing.assert_allclose(got, want, atol=2e-5)
    assert np.all(got[~mask] == 0)
    assert (np.linalg.norm(got, axis=-1) > 0.5).sum() > 0.3 * h * w   # the check is not vacuous


@pytest.mark.parametrize("normal, offset, expect, az", [
    ((1.0, 0.0, 0.0), 10.0, (1.0, 0.0, 0.0), (-40, 40)),     # wall 10 m ahead: n = +x (away from sensor)
    ((0.0, 1.0, 0.0), 6.0, (0.0, 1.0, 0.0), (50, 130)),      # wall 6 m to the left: n = +y
    ((0.0, 0.0, 1.0), -1.73, (0.0, 0.0, -1.0), None),        # road 1.73 m below: n = -z
])
def test_plane_gives_its_normal_everywhere_valid_pointing_away_from_the_sensor(normal, offset, expect, az):
    pts = plane_scan(normal, offset, az)
    vertex, rng, mask, _ = project(pts, H, W, UP, DOWN, 1.0, 120.0)
    assert mask.sum() > 2000
    n = normals(vertex, rng, mask)
    has = np.linalg.norm(n, axis=-1) > 0
    # every valid pixel with at least one valid neighbour pair has a normal
    assert has.sum() >= 0.95 * mask.sum()
    np.testing.assert_allclose(n[has], np.broadcast_to(expect, n[has].shape), atol=1e-4)
    assert np.all(np.einsum("ijk,ijk->ij", n, vertex)[has] > 0)


def test_normals_at_the_seam_use_the_wrapped_neighbour():
    # plane x = -10 behind the sensor, only the first and last columns kept: column 0's right
    # neighbour (1) is empty, so its only pairs are (down, left), (left, up) through column W-1
    pts = plane_scan((1.0, 0.0, 0.0), -10.0)
    vertex, rng, mask, _ = project(pts, H, W, UP, DOWN, 1.0, 120.0)
    keep = np.zeros_like(mask)
    keep[:, [0, W - 1]] = True
    mask = mask & keep
    vertex[~mask] = 0
    rng[~mask] = 0
    n = normals(vertex, rng, mask)
    inner = mask.copy()
    inner[[0, -1], :] = False
    assert inner[:, 0].sum() > 20 and inner[:, W - 1].sum() > 20
    np.testing.assert_allclose(n[inner], np.broadcast_to((-1.0, 0.0, 0.0), n[inner].shape), atol=1e-4)


def test_rows_do_not_wrap():
    # only the first and last rows are valid: with wrap-around, row 0's up neighbour would be
    # row H-1 and (left, up) / (up, right) would count; without it no pair counts anywhere
    h, w = 6, 40
    rays = pixel_centre_rays(h, w)
    vertex = (rays * 10.0).astype(np.float32)
    vertex[..., 2] += np.arange(h)[:, None] * 0.3                        # not degenerate
    mask = np.zeros((h, w), bool)
    mask[[0, h - 1], :] = True
    vertex[~mask] = 0
    rng = np.where(mask, np.linalg.norm(vertex, axis=-1), 0).astype(np.float32)
    assert not normals(vertex, rng, mask).any()
    # sanity: the same map with all rows valid does have normals in rows 0 and h-1
    full = normals((rays * 10.0).astype(np.float32), np.full((h, w), 10.0, np.float32), np.ones((h, w), bool))
    assert np.all(np.linalg.norm(full[[0, h - 1]], axis=-1) > 0.99)


# ---------------------------------------------------------------- real scan


def test_real_scan_projects_with_the_expected_number_of_valid_pixels():
    pts = real_scan()
    vertex, rng, mask, index = project(pts, H, W, UP, DOWN, 1.0, 120.0)
    # independent count: float64 pixel of every in-range point, number of distinct pixels
    p = pts[:, :3].astype(np.float64)
    r = np.linalg.norm(p, axis=1)
    ok = (r >= 1.0) & (r <= 120.0)
    u = np.clip(np.floor(0.5 * (1 - np.arctan2(p[ok, 1], p[ok, 0]) / np.pi) * W), 0, W - 1).astype(int)
    fov = math.radians(UP - DOWN)
    v = np.clip(np.floor((1 - (np.arcsin(p[ok, 2] / r[ok]) - math.radians(DOWN)) / fov) * H), 0, H - 1).astype(int)
    distinct = len(set(zip(v.tolist(), u.tolist())))
    # float32 vs float64 can move a point sitting on a pixel border by one pixel
    assert abs(int(mask.sum()) - distinct) <= 10, (int(mask.sum()), distinct)
    assert 30_000 < mask.sum() < 0.85 * H * W          # 124k points, 64 rings, ~2000 per ring
    # every valid pixel holds a real point of the scan, the closest of those in that pixel
    np.testing.assert_array_equal(vertex[mask], pts[index[mask], :3])
    np.testing.assert_allclose(rng[mask], np.linalg.norm(vertex[mask], axis=1), rtol=1e-6)
    best = np.full(H * W, np.inf)
    np.minimum.at(best, v * W + u, r[ok])
    both = mask.reshape(-1) & np.isfinite(best)
    agree = np.isclose(rng.reshape(-1)[both], best[both], rtol=1e-6)
    assert agree.mean() > 0.999


def test_real_scan_road_normals_point_down():
    m = scan_maps(real_scan())
    # the road straight ahead, below -15 deg elevation: rows >= 64 * 18 / 28 = 41, azimuth +-20 deg
    road = m.normal[45:, 320:400][m.mask[45:, 320:400]]
    assert road.shape[0] > 300
    assert np.median(road[:, 2]) < -0.95
    assert (np.linalg.norm(m.normal, axis=-1) > 0).sum() > 0.9 * m.mask.sum()


def test_bench_preprocess_reports_positive_timings():
    res = bench_preprocess(repeats=2, points=synthetic_scan(n_rings=16, n_azimuth=200))
    for key in ("project_ms", "normals_ms", "scan_total_ms", "imu_image_ms"):
        assert res[key] > 0
    assert res["points"] == 16 * 200 and res["valid_pixels"] > 0


@pytest.mark.slow
def test_projection_and_normals_of_the_real_scan_under_10_ms():
    res = bench_preprocess(repeats=30, points=real_scan())
    assert res["scan_total_ms"] < 10.0, res


# ---------------------------------------------------------------- tfodom scan


def test_scan_cli_end_to_end_on_a_synthetic_scan(tmp_path, capsys):
    scan = write_bin(tmp_path / "in" / "frame7.bin", synthetic_scan(n_rings=32, n_azimuth=900))
    out = tmp_path / "out"
    assert main(["scan", str(scan), "--out", str(out), "--preset", "paper", "--width", "360"]) == 0
    with np.load(out / "frame7.npz") as z:
        assert set(z.files) == {"vertex", "range", "mask", "normal"}
        assert z["vertex"].shape == (60, 360, 3) and z["normal"].shape == (60, 360, 3)
        assert z["range"].shape == (60, 360) and z["mask"].dtype == bool and z["mask"].sum() > 1000
        ref = scan_maps(read_bin(scan), ProjectionParams(60, 360))
        np.testing.assert_array_equal(z["range"], ref.range)
    assert (out / "frame7.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "valid pixels" in capsys.readouterr().out


def test_scan_cli_real_scan_default_is_hdl64(tmp_path):
    pts = real_scan()
    assert main(["scan", str(SCAN), "--out", str(tmp_path)]) == 0
    with np.load(tmp_path / "000000.npz") as z:
        assert z["mask"].shape == (64, 720)
        assert z["mask"].sum() == project(pts, H, W, UP, DOWN, 1.0, 120.0).mask.sum()
    assert (tmp_path / "000000.png").stat().st_size > 10_000


@pytest.mark.parametrize("content, fragment", [
    (b"\x00" * 20, "multiple of 16"),
    (b"", "empty"),
    (np.full((50, 4), np.nan, np.float32).tobytes(), "no finite point"),
    (np.array([[0.1, 0.0, 0.0, 0.0]], np.float32).tobytes(), "no point within"),
])
def test_scan_cli_refuses_bad_scans_with_one_line_and_writes_nothing(tmp_path, capsys, content, fragment):
    scan = tmp_path / "bad.bin"
    scan.write_bytes(content)
    out = tmp_path / "out"
    assert main(["scan", str(scan), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert fragment in err and "bad.bin" in err and len(err.splitlines()) == 1
    assert not out.exists() or not any(out.iterdir())


def test_scan_cli_refuses_bad_parameters(tmp_path, capsys):
    scan = write_bin(tmp_path / "s.bin", synthetic_scan(n_rings=4, n_azimuth=50))
    assert main(["scan", str(scan), "--out", str(tmp_path / "o"), "--fov-up", "-30"]) == 2
    assert "fov_up" in capsys.readouterr().err


def test_mirroring_the_scan_flips_the_columns_and_negates_y():
    """What data.augment_mirror assumes: the maps of the scan reflected in the x-z plane (y -> -y)
    are the original maps with the columns reversed and the y channel of vertex and normal negated."""
    pts = real_scan()
    a = scan_maps(pts)
    b = scan_maps(pts * np.array([1.0, -1.0, 1.0, 1.0], dtype=pts.dtype))
    flip = np.array([1.0, -1.0, 1.0], dtype=np.float32)
    va, na, ma = a.vertex[:, ::-1] * flip, a.normal[:, ::-1] * flip, a.mask[:, ::-1]
    assert (ma == b.mask).mean() > 0.999                       # measured: every pixel
    both = ma & b.mask
    # a point sitting on a column border (float32 atan2) may win another pixel: measured 0.014 %
    assert np.all(va[both] == b.vertex[both], axis=1).mean() > 0.999
    close = np.linalg.norm(na[both] - b.normal[both], axis=1) < 1e-6
    assert close.mean() > 0.998, close.mean()                  # and their neighbours' normals (0.07 %)
