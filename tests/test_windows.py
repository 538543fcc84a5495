"""Windows over the cache: targets compose back to the GT, inputs stack the right frames, splits, loaders."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from fake_kitti import make_kitti
from transfusionodom.config import load_config
from transfusionodom.data import SequencePairs, WindowDataset, collate_windows, fit_normalizer, relative_targets
from transfusionodom.errors import UserError
from transfusionodom.geometry import chain
from transfusionodom.io.sources import DataWarning
from transfusionodom.preprocess.cache import load_cache, preprocess
from transfusionodom.preprocess.imu_image import ImuNormalizer, imu_image

SMALL = ["preprocess.height=8", "preprocess.width=48", "preprocess.image_height=6", "preprocess.image_width=20"]


def _cfg(root, cache, *extra):
    return load_config(None, [f"data.root={root}", f"data.cache={cache}", *SMALL, "data.train_seqs=[00,01]",
                              "data.val_seqs=[02]", "data.window=3", "data.stride=2", "optim.batch_size=2", *extra])


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("win")
    root = make_kitti(tmp / "d", seqs=("00", "01", "02"), n=12, images=True, drop=[(0.75, 1.0)])
    cfg = _cfg(root, tmp / "c")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DataWarning)
        preprocess(cfg, tmp / "c", progress=False)
    return cfg, load_cache(tmp / "c", cfg)


def test_window_targets_compose_back_to_the_ground_truth(data):
    _, c = data
    ds = WindowDataset(c, window=4, stride=1, drop_invalid=False)
    for k in (0, 5, len(ds) - 1):
        item = ds[k]
        T = c[item["seq"]].poses
        s = item["start"]
        f2f, f2g = item["f2f"].double(), item["f2g"].double()
        # chaining the f2f steps gives the f2g poses ...
        np.testing.assert_allclose(chain(f2f)[1:].numpy(), f2g.numpy(), atol=1e-5)
        # ... which are inv(T_s) T_{i+1} of the ground truth
        for i in range(4):
            np.testing.assert_allclose(f2g[i].numpy(), np.linalg.inv(T[s]) @ T[s + i + 1], atol=1e-5)
            np.testing.assert_allclose(f2f[i].numpy(), np.linalg.inv(T[s + i]) @ T[s + i + 1], atol=1e-5)
        # and the forward drive is +x in the LiDAR frame
        assert torch.all(f2f[:, 0, 3] > 0.7)


def test_relative_targets_first_f2g_is_the_first_f2f():
    T = np.tile(np.eye(4), (5, 1, 1))
    T[:, 0, 3] = [0, 1, 3, 6, 10]
    f2f, f2g = relative_targets(T, 1, 3)
    np.testing.assert_allclose(f2f[:, 0, 3], [2, 3, 4])
    np.testing.assert_allclose(f2g[:, 0, 3], [2, 5, 9])


def test_inputs_stack_frames_i_and_i_plus_1_channels_first(data):
    cfg, c = data
    ds = WindowDataset(c, window=3, stride=1, modalities=("vertex", "normal", "imu", "rgb", "depth"),
                       drop_invalid=False, imu_size=(5, 7), imu_channels=3)
    item = ds[4]
    cs, s = c[item["seq"]], item["start"]
    v, n = item["inputs"]["vertex"], item["inputs"]["normal"]
    assert v.shape == (3, 6, 8, 48) and v.dtype == torch.float32 and n.shape == (3, 6, 8, 48)
    for i in range(3):
        np.testing.assert_array_equal(v[i, :3].numpy(), cs.vertex[s + i].astype(np.float32))
        np.testing.assert_array_equal(v[i, 3:].numpy(), cs.vertex[s + i + 1].astype(np.float32))
        np.testing.assert_array_equal(n[i, 3:].numpy(), cs.normal[s + i + 1].astype(np.float32))
    rgb, depth = item["inputs"]["rgb"], item["inputs"]["depth"]
    assert rgb.shape == (3, 6, 6, 20) and depth.shape == (3, 2, 6, 20)
    np.testing.assert_allclose(rgb[1, 3:].numpy(), cs.rgb[s + 2] / 255.0, atol=1e-7)
    np.testing.assert_array_equal(depth[2, 0].numpy(), cs.depth[s + 2].astype(np.float32))
    # IMU image: the normalised window of each pair resized to (5, 7), 3 planes
    imu = item["inputs"]["imu"]
    assert imu.shape == (3, 3, 5, 7)
    want = imu_image(ds.normalizer(cs.imu[s:s + 3]), 5, 7, 3)
    np.testing.assert_allclose(imu.numpy(), want, atol=1e-6)


def test_training_windows_leave_out_pairs_without_imu(data):
    _, c = data
    valid = {k: v.imu_valid for k, v in c.items()}
    assert not valid["00"].all()
    ds = WindowDataset(c, window=3, stride=1)
    assert ds.dropped > 0 and len(ds) > 0
    for name, s in ds.index:
        assert valid[name][s:s + 3].all()
    every = WindowDataset(c, window=3, stride=1, drop_invalid=False)
    assert len(every) == len(ds) + ds.dropped == 3 * (11 - 3 + 1)
    bad = [k for k, (name, s) in enumerate(every.index) if not valid[name][s:s + 3].all()]
    assert not every[bad[0]]["valid"].all()
    # without the IMU modality nothing is dropped
    assert len(WindowDataset(c, window=3, stride=1, modalities=("vertex",))) == len(every)


def test_stride_and_tail(data):
    _, c = data
    ds = WindowDataset({"02": c["02"]}, window=4, stride=3, drop_invalid=False)
    assert [s for _, s in ds.index] == [0, 3, 6]
    tail = WindowDataset({"02": c["02"]}, window=4, stride=3, drop_invalid=False, tail=True)
    assert [s for _, s in tail.index] == [0, 3, 6, 7]


def test_default_collate_and_the_batched_path_give_the_same_batch(data):
    _, c = data
    mods = ("vertex", "normal", "imu", "depth")
    a = WindowDataset(c, window=3, stride=2, modalities=mods)
    b = WindowDataset(c, window=3, stride=2, modalities=mods, normalizer=a.normalizer, batched=True)
    ba = next(iter(DataLoader(a, batch_size=3)))
    bb = next(iter(DataLoader(b, batch_size=3, collate_fn=collate_windows)))
    assert set(ba) == set(bb) == {"inputs", "f2f", "f2g", "valid", "seq", "start"}
    assert ba["inputs"]["vertex"].shape == (3, 3, 6, 8, 48) and ba["start"].dtype == torch.int64
    assert bb["seq"] == ba["seq"] and isinstance(bb["seq"], list)
    for k in ("f2f", "f2g", "valid", "start"):
        assert torch.equal(ba[k], bb[k])
    for m in mods:
        assert torch.equal(ba["inputs"][m], bb["inputs"][m])


def test_a_held_batch_is_never_written_over_by_later_batches(data):
    _, c = data
    ds = WindowDataset(c, window=3, stride=1, drop_invalid=False, batched=True)
    b1 = ds.get_batch([0, 1])
    held = b1["inputs"]["vertex"].clone()
    b2 = ds.get_batch([5, 6])
    del b2
    b3 = ds.get_batch([9, 10])
    assert torch.equal(b1["inputs"]["vertex"], held)
    plain = WindowDataset(c, window=3, stride=1, drop_invalid=False)
    assert torch.equal(b3["inputs"]["vertex"], torch.stack([plain[9]["inputs"]["vertex"], plain[10]["inputs"]["vertex"]]))


def test_sequence_pairs_cover_every_pair_in_order(data):
    _, c = data
    ds = SequencePairs(c["00"], normalizer=ImuNormalizer.identity())
    assert len(ds) == 11
    item = ds[7]
    assert item["inputs"]["vertex"].shape == (1, 6, 8, 48) and item["start"] == 7
    np.testing.assert_allclose(item["f2f"][0].numpy(), np.linalg.inv(c["00"].poses[7]) @ c["00"].poses[8], atol=1e-5)
    assert [int(ds[i]["valid"][0]) for i in range(11)] == [int(v) for v in c["00"].imu_valid]


def test_missing_modality_and_ground_truth_are_refused(data, tmp_path):
    _, c = data
    root = make_kitti(tmp_path / "d", seqs=("00",), n=5)
    (root / "poses" / "00.txt").unlink()
    cfg = load_config(None, [f"data.root={root}", *SMALL])
    preprocess(cfg, tmp_path / "c", progress=False)
    nogt = load_cache(tmp_path / "c")
    with pytest.raises(UserError, match="no ground-truth poses"):
        WindowDataset(nogt, window=2)
    pairs = SequencePairs(nogt["00"])
    assert torch.isnan(pairs[0]["f2f"]).all()
    with pytest.raises(UserError, match="modality 'rgb' asked for but sequence 00 .* has no rgb"):
        WindowDataset(nogt, window=2, modalities=("rgb",), require_poses=False)


def test_normaliser_is_fitted_on_the_training_split_only(data):
    cfg, c = data
    from transfusionodom.data import CacheSplits
    from transfusionodom.data.loaders import build_data

    dm = CacheSplits(cfg)
    dm.setup()
    want = fit_normalizer([c["00"], c["01"]])
    np.testing.assert_allclose(dm.normalization_stats["mean"], want.mean)
    np.testing.assert_allclose(dm.normalization_stats["std"], want.std)
    other = fit_normalizer([c["02"]])
    assert not np.allclose(other.mean, want.mean)
    data, stats = build_data(cfg)
    assert stats == dm.normalization_stats
    batch = next(iter(data.train_dataloader()))
    assert batch["inputs"]["vertex"].shape == (2, 3, 6, 8, 48)
    assert batch["inputs"]["imu"].shape == (2, 3, 1, 8, 48)
    assert batch["valid"].all()                                  # invalid windows left out of training
    assert set(dm.train_seqs) == {"00", "01"} and dm.val_set.stride == 3
    val = next(iter(data.val_dataloader()[0]))
    assert set(val["seq"]) == {"02"}
    # given stats (from a checkpoint) win over fitting
    dm2 = CacheSplits(cfg, normalization_stats=other.to_dict())
    dm2.setup()
    np.testing.assert_allclose(dm2.normalization_stats["mean"], other.mean)
    # the stats travel in the data module's state
    dm3 = CacheSplits(cfg)
    dm3.load_state_dict(dm2.state_dict())
    dm3.setup()
    np.testing.assert_allclose(dm3.normalization_stats["std"], other.std)
    pl = [dm.pairs_dataset(s) for s in dm.val_seqs]
    assert len(pl) == 1 and len(pl[0]) == 11


def test_data_module_refuses_a_stale_cache(data):
    cfg, _ = data
    from transfusionodom.data import CacheSplits

    stale = load_config(None, [f"data.root={cfg.data.root}", f"data.cache={cfg.data.cache}",
                               "preprocess.height=16", "preprocess.width=48"])
    with pytest.raises(UserError, match="re-run `tfodom preprocess`"):
        CacheSplits(stale).setup()


def test_ensure_cache_builds_a_missing_cache(tmp_path):
    from transfusionodom.preprocess.cache import ensure_cache

    root = make_kitti(tmp_path / "d", seqs=("00",), n=5)
    cfg = load_config(None, [f"data.root={root}", *SMALL, "data.train_seqs=[00]", "data.val_seqs=[]"])
    out = ensure_cache(cfg, ["00"], progress=False)
    assert out == root / "cache" / out.name and (out / "manifest.json").is_file()
    assert ensure_cache(cfg, ["00"], progress=False) == out
    assert load_cache(out, cfg)["00"].vertex.shape == (5, 3, 8, 48)


def test_bench_loader_reports_pairs_per_second(data):
    from transfusionodom.bench.loader import bench_loader

    cfg, _ = data
    rate = bench_loader(cfg.data.cache, window=3, batch_size=2, seconds=0.5, max_batches=5)
    assert math.isfinite(rate) and rate > 0


def test_reversed_windows_play_the_forward_window_backwards(data):
    _, c = data
    fwd = WindowDataset(c, window=3, stride=2, drop_invalid=False)
    both = WindowDataset(c, window=3, stride=2, drop_invalid=False, reverse=True)
    n = len(fwd)
    assert len(both) == 2 * n and both.reversed == [False] * n + [True] * n
    for k in (0, n - 1):
        a, b = both[k], both[k + n]
        assert (a["seq"], a["start"]) == (b["seq"], b["start"])
        cs, s = c[a["seq"]], a["start"]
        for j in range(3):
            # pair j of the backward window stacks frames s+3-j and s+2-j ...
            np.testing.assert_array_equal(b["inputs"]["vertex"][j, :3].numpy(), cs.vertex[s + 3 - j].astype(np.float32))
            np.testing.assert_array_equal(b["inputs"]["normal"][j, 3:].numpy(), cs.normal[s + 2 - j].astype(np.float32))
            # ... and its motion is the inverse of the forward pair 2-j
            np.testing.assert_allclose(b["f2f"][j].double().numpy(), np.linalg.inv(a["f2f"][2 - j].double().numpy()),
                                       atol=1e-5)
        np.testing.assert_allclose(chain(b["f2f"].double())[1:].numpy(), b["f2g"].double().numpy(), atol=1e-5)
        # backwards, the last f2g pose leads from frame s+3 to frame s: the inverse of the forward one
        np.testing.assert_allclose(b["f2g"][-1].double().numpy(), np.linalg.inv(a["f2g"][-1].double().numpy()),
                                   atol=1e-5)
        # IMU: time reversed, gyro negated, accelerometer kept
        raw = np.asarray(cs.imu[s:s + 3])[::-1, ::-1] * np.array([1, 1, 1, -1, -1, -1.0])
        want = imu_image(both.normalizer(raw), *both.imu_size, both.imu_channels)
        np.testing.assert_allclose(b["inputs"]["imu"].numpy(), want, atol=1e-6)
        np.testing.assert_array_equal(b["valid"].numpy(), a["valid"].numpy()[::-1])
    # the targets the head prior is fitted on are the samples' targets, reversed ones included
    targets = both.f2f_targets()
    np.testing.assert_allclose(targets[n], both[n]["f2f"].double().numpy(), atol=1e-6)
    assert targets.shape == (2 * n, 3, 4, 4)
    # backwards driving is -x
    assert np.all(targets[n:, :, 0, 3] < -0.7) and np.all(targets[:n, :, 0, 3] > 0.7)


def test_mirrored_windows_reflect_inputs_imu_and_targets(data):
    from transfusionodom.data.windows import MIRROR

    _, c = data
    fwd = WindowDataset(c, window=3, stride=2, drop_invalid=False)
    both = WindowDataset(c, window=3, stride=2, drop_invalid=False, mirror=True)
    n = len(fwd)
    assert len(both) == 2 * n and both.mirrored == [False] * n + [True] * n and not any(both.reversed)
    flip_y = torch.tensor([1.0, -1.0, 1.0, 1.0, -1.0, 1.0]).view(1, 6, 1, 1)
    for k in (0, n - 1):
        a, b = both[k], both[k + n]
        assert (a["seq"], a["start"]) == (b["seq"], b["start"])
        for m in ("vertex", "normal"):
            torch.testing.assert_close(b["inputs"][m], a["inputs"][m].flip(-1) * flip_y, rtol=0, atol=0)
        cs, s = c[a["seq"]], a["start"]
        raw = np.asarray(cs.imu[s:s + 3]) * np.array([1, -1, 1, -1, 1, -1.0])   # ay, wx, wz change sign
        want = imu_image(both.normalizer(raw), *both.imu_size, both.imu_channels)
        np.testing.assert_allclose(b["inputs"]["imu"].numpy(), want, atol=1e-6)
        for key in ("f2f", "f2g"):
            np.testing.assert_allclose(b[key].double().numpy(), MIRROR @ a[key].double().numpy() @ MIRROR, atol=1e-6)
        np.testing.assert_allclose(chain(b["f2f"].double())[1:].numpy(), b["f2g"].double().numpy(), atol=1e-5)
    t = both.f2f_targets()
    # a mirrored turn turns the other way and drifts to the other side; speed and height are kept
    np.testing.assert_allclose(t[n:, :, 1, 3], -t[:n, :, 1, 3], atol=1e-9)
    np.testing.assert_allclose(t[n:, :, 0, 3], t[:n, :, 0, 3], atol=1e-9)
    np.testing.assert_allclose(t[n:, :, 1, 0], -t[:n, :, 1, 0], atol=1e-9)    # yaw: R[1, 0] changes sign
    # with reverse as well: every window forwards / backwards, plain / mirrored
    four = WindowDataset(c, window=3, stride=2, drop_invalid=False, reverse=True, mirror=True)
    assert len(four) == 4 * n and sum(four.reversed) == sum(four.mirrored) == 2 * n
    assert sum(r and m for r, m in zip(four.reversed, four.mirrored)) == n


def test_mirror_refuses_camera_modalities(data):
    _, c = data
    with pytest.raises(UserError, match="augment_mirror"):
        WindowDataset(c, window=3, stride=2, drop_invalid=False, modalities=("vertex", "rgb"), mirror=True)
