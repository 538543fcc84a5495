"""Fuzz layer: every reader of a user file or string, fed random and structured-but-wrong input,
ends in a one-line UserError or succeeds (never another exception).

Hypothesis runs derandomized (the same examples every run) with few examples in ``make test`` (a few
seconds in all) and many more under ``make test-slow`` (the ``_long`` twins, marked slow).
"""

from __future__ import annotations

import io
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fake_kitti import make_kitti
from transfusionodom.config import load_config, to_dict
from transfusionodom.errors import UserError

_COMMON = dict(derandomize=True, deadline=None, database=None, print_blob=True,
               suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
FAST, SLOW = settings(max_examples=15, **_COMMON), settings(max_examples=400, **_COMMON)
_TMP = Path(tempfile.mkdtemp(prefix="tfodom-fuzz-"))


def fuzz(strategy, fast=FAST, slow=SLOW):
    """Two tests of ``check(example)``: a short one for ``make test``, a long one marked slow."""
    def deco(check):
        short = fast(given(strategy)(check))
        long = pytest.mark.slow(slow(given(strategy)(check)))
        return short, long
    return deco


def ends_well(fn, *args):
    """``fn(*args)`` succeeds or raises a UserError of one line; anything else fails the test."""
    try:
        return fn(*args)
    except UserError as exc:
        assert "\n" not in str(exc).strip(), str(exc)
        return None


def write(name: str, data: bytes | str) -> Path:
    p = _TMP / name
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_bytes(data.encode("utf-8", "surrogatepass") if isinstance(data, str) else data)
    return p


# --------------------------------------------------------------------------- strategies

numbers = st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=64), st.integers(-10**6, 10**6))
tokens = st.one_of(numbers.map(repr), st.sampled_from(["", "nan", "-", "1e", "0x1", "#", ":", "1,2", "\t", "Tr:"]),
                   st.text(max_size=4))
lines = st.lists(st.lists(tokens, max_size=14).map(" ".join), max_size=6).map("\n".join)
any_text = st.one_of(lines, st.text(max_size=200), st.binary(max_size=200).map(lambda b: b.decode("latin-1")))


# --------------------------------------------------------------------------- KITTI text files and scans


@st.composite
def bin_scans(draw):
    if draw(st.booleans()):
        return draw(st.binary(max_size=160))
    pts = draw(st.lists(st.floats(width=32, allow_nan=True, allow_infinity=True), max_size=48))
    return np.asarray(pts, "<f4").tobytes()


def _read_bin(data):
    from transfusionodom.io.formats import read_bin
    from transfusionodom.preprocess import scan_maps
    from transfusionodom.preprocess.projection import ProjectionParams

    pts = ends_well(read_bin, write("s.bin", data))
    if pts is not None and len(pts):
        ends_well(scan_maps, pts, ProjectionParams(height=8, width=16))


test_bin, test_bin_long = fuzz(bin_scans())(_read_bin)


def _read_poses(text):
    from transfusionodom.io.formats import read_poses

    ends_well(read_poses, write("poses.txt", text))


test_poses, test_poses_long = fuzz(any_text)(_read_poses)


def _read_times(text):
    from transfusionodom.io.formats import read_times

    ends_well(read_times, write("times.txt", text))


test_times, test_times_long = fuzz(any_text)(_read_times)

calib_text = st.lists(st.tuples(st.sampled_from(["P0", "P2", "Tr", "Tr_velo_to_cam", "", "Tr:", "x y"]),
                                st.lists(tokens, max_size=14)), max_size=5).map(
    lambda rows: "\n".join(f"{k}: {' '.join(v)}" for k, v in rows))


def _read_calib(text):
    from transfusionodom.io.formats import read_calib

    ends_well(read_calib, write("calib.txt", text))


test_calib, test_calib_long = fuzz(st.one_of(calib_text, any_text))(_read_calib)


@st.composite
def pcd_files(draw):
    if draw(st.integers(0, 3)) == 0:
        return draw(st.binary(max_size=200))
    fields = draw(st.sampled_from(["x y z intensity", "x y z", "x y", "x y z rgb", ""]))
    k = len(fields.split())
    size = " ".join(draw(st.sampled_from(["4", "8", "2", "1", "x"])) for _ in range(k))
    typ = " ".join(draw(st.sampled_from(["F", "I", "U", "Q"])) for _ in range(k))
    count = " ".join(draw(st.sampled_from(["1", "2", "0", "-1"])) for _ in range(k))
    n = draw(st.sampled_from(["0", "1", "3", "-2", "1e3", ""]))
    kind = draw(st.sampled_from(["ascii", "binary", "binary_compressed", "", "bogus"]))
    head = f"# .PCD v0.7\nVERSION 0.7\nFIELDS {fields}\nSIZE {size}\nTYPE {typ}\nCOUNT {count}\n" \
           f"WIDTH {n}\nHEIGHT 1\nPOINTS {n}\nDATA {kind}\n"
    body = draw(st.one_of(st.binary(max_size=64), lines.map(str.encode)))
    return head.encode() + body


def _read_pcd(data):
    from transfusionodom.io.clouds import read_scan

    ends_well(read_scan, write("c.pcd", data))


test_pcd, test_pcd_long = fuzz(pcd_files())(_read_pcd)


@st.composite
def ply_files(draw):
    if draw(st.booleans()):
        return draw(st.binary(max_size=200))
    fmt = draw(st.sampled_from(["ascii", "binary_little_endian", "binary_big_endian", "bogus"]))
    n = draw(st.sampled_from(["0", "2", "-1", "x", ""]))
    props = draw(st.lists(st.tuples(st.sampled_from(["float", "uchar", "int", "double", "list uchar int", "q"]),
                                    st.sampled_from(["x", "y", "z", "intensity", "a"])), max_size=5))
    head = f"ply\nformat {fmt} 1.0\nelement {draw(st.sampled_from(['vertex', 'face']))} {n}\n" + \
        "".join(f"property {t} {name}\n" for t, name in props) + "end_header\n"
    return head.encode() + draw(st.one_of(st.binary(max_size=64), lines.map(str.encode)))


def _read_ply(data):
    from transfusionodom.io.clouds import read_scan

    ends_well(read_scan, write("c.ply", data))


test_ply, test_ply_long = fuzz(ply_files())(_read_ply)


# --------------------------------------------------------------------------- OXTS and the aligned .mat IMU

_KITTI = None


def _kitti() -> Path:
    """One fake KITTI data set (odometry layout + raw OXTS + .mat) for the whole module."""
    global _KITTI
    if _KITTI is None:
        _KITTI = make_kitti(_TMP / "kitti", n=6, imu="both")
    return _KITTI


def _with_file(path: Path, data: bytes, fn):
    """Call ``fn`` with ``path`` replaced by ``data``, then put the original back."""
    keep = path.read_bytes()
    try:
        path.write_bytes(data)
        return fn()
    finally:
        path.write_bytes(keep)


def _open(imu_source):
    from transfusionodom.io.sources import open_sequence

    seq = open_sequence("kitti", _kitti(), "00", imu_source=imu_source)
    return seq.imu


oxts_targets = st.sampled_from(["oxts/timestamps.txt", "oxts/data/0000000001.txt", "velodyne_points/timestamps.txt"])
stamp_lines = st.lists(st.one_of(st.sampled_from(["2011-01-01 12:00:00.1", "2011-13-01 25:00:00", "12:00",
                                                  "2011-01-01 12:00:00.000000000 x", ""]), tokens),
                       max_size=8).map("\n".join)


def _oxts(args):
    target, text = args
    root = _kitti()
    drive = next((root / "raw").rglob("oxts")).parent
    ends_well(_with_file, drive / target, text.encode("utf-8", "surrogatepass"), lambda: _open("oxts"))


test_oxts, test_oxts_long = fuzz(st.tuples(oxts_targets, st.one_of(stamp_lines, lines, any_text)),
                                 settings(FAST, max_examples=10))(_oxts)


@st.composite
def mat_files(draw):
    import scipy.io

    if draw(st.booleans()):
        return draw(st.binary(max_size=200))
    shape = (draw(st.integers(0, 60)), draw(st.sampled_from([0, 1, 6, 7])))
    a = np.asarray(draw(st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=shape[0] * shape[1],
                                 max_size=shape[0] * shape[1])), dtype=np.float64).reshape(shape)
    key = draw(st.sampled_from(["imu_data_interp", "imu", "x"]))
    buf = io.BytesIO()
    scipy.io.savemat(buf, {key: a})
    return buf.getvalue()


def _mat(data):
    ends_well(_with_file, _kitti() / "imu" / "00.mat", data, lambda: _open("mat"))


test_mat, test_mat_long = fuzz(mat_files(), settings(FAST, max_examples=10))(_mat)


# --------------------------------------------------------------------------- configs and overrides

_KEYS = sorted(k for sec, d in to_dict(load_config("tiny.yaml")).items() if isinstance(d, dict)
               for k in (f"{sec}.{x}" for x in d))
yaml_values = st.recursive(st.one_of(st.none(), st.booleans(), numbers, st.text(max_size=8)),
                           lambda inner: st.one_of(st.lists(inner, max_size=4),
                                                   st.dictionaries(st.text(max_size=6), inner, max_size=3)),
                           max_leaves=8)


@st.composite
def config_files(draw):
    kind = draw(st.integers(0, 2))
    if kind == 0:
        return draw(any_text)
    d: dict = {}
    for key in draw(st.lists(st.one_of(st.sampled_from(_KEYS), st.text(max_size=8)), max_size=5)):
        sec, _, name = key.partition(".")
        value = draw(yaml_values)
        if name:
            d.setdefault(sec, {}) if isinstance(d.get(sec), dict) else d.__setitem__(sec, {})
            d[sec][name] = value
        else:
            d[sec] = value
    if kind == 2:
        d["base"] = draw(st.sampled_from(["tiny.yaml", "missing.yaml", "c.yaml", 3]))
    return yaml.safe_dump(d)


def _config(text):
    ends_well(load_config, write("c.yaml", text))


test_config_file, test_config_file_long = fuzz(config_files())(_config)

overrides = st.one_of(
    st.text(max_size=30),
    st.tuples(st.one_of(st.sampled_from(_KEYS), st.text(max_size=10)),
              st.one_of(numbers.map(str), st.text(max_size=10), yaml_values.map(lambda v: yaml.safe_dump(v).strip()),
                        st.sampled_from(["[", "{a: 1", "${oc.env:HOME}", "${missing}", "???", "[1,2", "'x"]))
              ).map("=".join))


def _override(ovs):
    ends_well(load_config, "tiny.yaml", ovs)


test_overrides, test_overrides_long = fuzz(st.lists(overrides, min_size=1, max_size=3))(_override)


# --------------------------------------------------------------------------- checkpoints

_BASE = None


def _base_checkpoint() -> dict:
    global _BASE
    if _BASE is None:
        from transfusionodom.training.checkpoints import DIGEST_KEY, weights_digest
        from transfusionodom.training.module import OdometryModule

        torch.manual_seed(0)
        m = OdometryModule(load_config("tiny.yaml"))
        sd = m.state_dict()
        _BASE = {"state_dict": sd, "hyper_parameters": dict(m.hparams), "global_step": 3,
                 DIGEST_KEY: weights_digest(sd)}
    return _BASE


@st.composite
def checkpoints(draw):
    kind = draw(st.integers(0, 5))
    if kind == 0:
        return draw(st.binary(max_size=300))
    ck = {k: v for k, v in _base_checkpoint().items()}
    buf = io.BytesIO()
    if kind == 1:      # a valid file cut short
        torch.save(ck, buf)
        raw = buf.getvalue()
        return raw[: draw(st.integers(0, len(raw) - 1))]
    if kind == 2:      # a stored config changed: a random key, value or section
        cfg = to_dict(load_config("tiny.yaml"))
        key = draw(st.one_of(st.sampled_from(_KEYS), st.text(max_size=6)))
        sec, _, name = key.partition(".")
        if name and isinstance(cfg.get(sec), dict):
            cfg[sec][name] = draw(yaml_values)
        else:
            cfg[sec] = draw(yaml_values)
        ck["hyper_parameters"] = dict(ck["hyper_parameters"], config=cfg)
    elif kind == 3:    # one weight changed in place, or a tensor of another shape
        sd = dict(ck["state_dict"])
        name = draw(st.sampled_from(sorted(sd)))
        sd[name] = sd[name].clone().reshape(-1)[:-1] if draw(st.booleans()) and sd[name].numel() > 1 \
            else sd[name].clone() + 1
        ck["state_dict"] = sd
    elif kind == 4:    # a part missing or of the wrong type
        key = draw(st.sampled_from(["state_dict", "hyper_parameters"]))
        ck[key] = draw(st.sampled_from([None, [], 3, "x", {}]))
    else:
        ck = draw(st.sampled_from([[], 3, "x", {"a": 1}, None]))
    torch.save(ck, buf)
    return buf.getvalue()


def _checkpoint(data):
    from transfusionodom.inference.predict import load_module

    ends_well(load_module, write("m.ckpt", data))


test_checkpoint, test_checkpoint_long = fuzz(checkpoints(), settings(FAST, max_examples=10),
                                             settings(SLOW, max_examples=150))(_checkpoint)


# --------------------------------------------------------------------------- output paths and names

path_parts = st.one_of(st.sampled_from(["", ".", "..", "f", "d", "loop", "dangling", "n" * 300, "a b", "-x", "~"]),
                       st.text(alphabet=st.characters(blacklist_characters="\0", blacklist_categories=("Cs",)),
                               max_size=12))


def _paths_world() -> Path:
    """A folder with a file ``f``, a folder ``d``, a link loop and a link to nothing."""
    w = _TMP / "paths"
    if not w.is_dir():
        (w / "d").mkdir(parents=True)
        (w / "f").write_text("x")
        os.symlink(w / "loop", w / "loop")
        os.symlink(w / "nothing", w / "dangling")
    return w


def _output_path(args):
    from transfusionodom.fsutil import check_name, check_output

    parts, kind, absolute = args
    w = _paths_world()
    raw = "/".join(parts)
    path = raw if absolute else str(w / raw) if raw else raw
    before = sorted(p.name for p in w.iterdir())
    got = ends_well(check_output, path, "--out", kind, [w / "d"])
    if got is not None:        # accepted: not inside the input, and nothing on the way is a file or a loop
        real = Path(os.path.realpath(got))
        assert not (real == (w / "d").resolve() or (w / "d").resolve() in real.parents)
    assert sorted(p.name for p in w.iterdir()) == before        # the guard creates nothing
    name = ends_well(check_name, raw)
    if name is not None:
        assert "/" not in name and name not in ("", ".", "..") and not name.startswith(".")


test_output_path, test_output_path_long = fuzz(st.tuples(st.lists(path_parts, max_size=4),
                                                         st.sampled_from(["folder", "file"]), st.booleans()))(_output_path)


# --------------------------------------------------------------------------- non-finite values

wild = st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=64), st.sampled_from([float("nan"), float("inf")]))


def _imu_table(rows):
    from transfusionodom.io.importers.clouds import read_imu_table

    text = "t,ax,ay,az,wx,wy,wz\n" + "".join(",".join(repr(v) for v in r) + "\n" for r in rows)
    got = ends_well(read_imu_table, write("imu.csv", text))
    if got is not None:
        assert np.isfinite(got).all()


test_imu_table, test_imu_table_long = fuzz(st.lists(st.lists(wild, min_size=7, max_size=7), max_size=6))(_imu_table)


def _nonfinite_stream(args):
    from transfusionodom.io.kitti import finite_stream, pair_validity

    cells, n = args
    t = np.arange(len(cells)) * 0.01
    samples = np.c_[t, np.asarray(cells, dtype=np.float64).reshape(len(cells), 6)]
    times = np.linspace(0.0, t[-1], n)
    stream = finite_stream(samples, times)
    assert np.isfinite(stream.samples).all()
    valid = pair_validity(times, stream)
    assert valid.shape == (n - 1,)
    bad = ~np.isfinite(samples).all(axis=1)
    for k in np.nonzero(bad)[0]:         # every pair whose interval holds a non-finite sample is invalid
        inside = (times[:-1] <= t[k]) & (times[1:] >= t[k])
        assert not valid[inside & (t[k] > times[:-1]) & (t[k] < times[1:])].any()


test_nonfinite_stream, test_nonfinite_stream_long = fuzz(st.tuples(
    st.lists(st.lists(st.one_of(st.floats(-10, 10), st.just(float("nan")), st.just(float("inf"))), min_size=6,
                      max_size=6), min_size=3, max_size=40), st.integers(2, 5)))(_nonfinite_stream)


@pytest.fixture(autouse=True, scope="module")
def _remove_tmp():
    yield
    shutil.rmtree(_TMP, ignore_errors=True)
