"""IMU image (eq. 3): resampling on time, Savitzky-Golay filter, normaliser, bilinear resize, plot."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from transfusionodom.errors import UserError
from transfusionodom.preprocess import (ImuNormalizer, imu_image, plot_imu_image, resample_imu,
                                        savgol_filter_stream)

FREQS = np.array([0.5, 1.0, 1.5, 2.0, 2.5, 3.0])      # Hz, one per channel
PHASES = np.arange(6) * 0.7


def sines(t):
    return np.sin(2 * np.pi * FREQS * np.asarray(t)[:, None] + PHASES)     # (K, 6)


def jittered_times(n=120, rate=100.0, seed=0):
    rs = np.random.default_rng(seed)
    return np.arange(n) / rate + rs.uniform(-0.002, 0.002, n)


def test_resample_is_linear_interpolation_of_the_samples_and_close_to_the_sine():
    t = jittered_times()
    x = sines(t)
    t0, t1, gamma = 0.2031, 0.3017, 10
    got = resample_imu(t, x, t0, t1, gamma)
    assert got.shape == (gamma, 6)
    tq = t0 + (t1 - t0) * np.arange(gamma) / (gamma - 1)                 # both ends included
    for g, tg in enumerate(tq):
        k = max(i for i in range(len(t)) if t[i] <= tg)                  # left neighbour
        a = (tg - t[k]) / (t[k + 1] - t[k])
        np.testing.assert_allclose(got[g], (1 - a) * x[k] + a * x[k + 1], rtol=0, atol=1e-12)
    # linear interpolation error bound of a sine: h^2 / 8 * max|f''| = h^2 / 8 * (2 pi f)^2
    h = np.diff(t).max()
    bound = h * h / 8 * (2 * np.pi * FREQS) ** 2
    err = np.abs(got - sines(tq)).max(axis=0)
    assert np.all(err <= bound + 1e-12) and err.max() > 0


def test_resample_reproduces_a_linear_signal_exactly_and_passes_matching_samples_through():
    t = jittered_times()
    lin = 3.0 * t[:, None] * np.arange(1, 7) - 1.0
    tq = np.linspace(0.31, 0.52, 7)
    np.testing.assert_allclose(resample_imu(t, lin, 0.31, 0.52, 7), 3.0 * tq[:, None] * np.arange(1, 7) - 1.0,
                               atol=1e-12)
    # gamma = 11 on samples exactly at linspace(t0, t1, 11) (the KITTI .mat layout): unchanged
    t11 = np.linspace(1.0, 1.1, 11)
    x = sines(t11)
    np.testing.assert_allclose(resample_imu(t11, x, 1.0, 1.1, 11), x, atol=1e-12)


@pytest.mark.parametrize("t, t0, t1, gamma, fragment", [
    (np.linspace(0, 1, 101), 0.5, 1.2, 10, "cover"),
    (np.linspace(0, 1, 101), -0.1, 0.5, 10, "cover"),
    (np.r_[0.0, 0.1, 0.1, 0.3], 0.0, 0.2, 10, "strictly increasing"),
    (np.linspace(0, 1, 101), 0.5, 0.5, 10, "empty"),
    (np.linspace(0, 1, 101), 0.2, 0.3, 1, "imu_gamma"),
])
def test_resample_refuses_bad_streams(t, t0, t1, gamma, fragment):
    with pytest.raises(UserError, match=fragment):
        resample_imu(t, np.zeros((len(t), 6)), t0, t1, gamma)


def test_savgol_reduces_noise_on_a_noisy_sine_and_keeps_cubics():
    t = np.arange(1000) / 100.0
    clean = sines(t)
    noisy = clean + np.random.default_rng(1).normal(0, 0.1, clean.shape)
    out = savgol_filter_stream(noisy, window=11, order=3)
    before = np.sqrt(((noisy - clean) ** 2).mean())
    after = np.sqrt(((out - clean) ** 2).mean())
    assert after < 0.6 * before, (before, after)
    # a polynomial of degree <= order passes through unchanged
    cubic = np.column_stack([(t - 5) ** 3 * k for k in range(1, 7)])
    np.testing.assert_allclose(savgol_filter_stream(cubic, 11, 3), cubic, atol=1e-8 * np.abs(cubic).max())


def test_savgol_keeps_the_time_column_and_handles_short_streams():
    t = np.arange(50) / 100.0
    x = np.column_stack([t, sines(t) + np.random.default_rng(2).normal(0, 0.1, (50, 6))])
    out = savgol_filter_stream(x, 11, 3)
    np.testing.assert_array_equal(out[:, 0], t)
    assert not np.allclose(out[:, 1:], x[:, 1:])
    short = savgol_filter_stream(x[:6], 11, 3)                # window shrinks to 5
    assert short.shape == (6, 7) and np.all(np.isfinite(short))
    np.testing.assert_array_equal(savgol_filter_stream(x[:3], 11, 3), x[:3])   # too short: unchanged
    with pytest.raises(UserError, match="odd"):
        savgol_filter_stream(x, 10, 3)
    with pytest.raises(UserError):
        savgol_filter_stream(x, 3, 3)


def test_savgol_window_is_a_span_of_time_whatever_the_rate():
    """11 samples of a 100 Hz stream are 0.11 s: a 10 Hz stream (KITTI sync) is left as it is, instead of a
    cubic fitted over 1.1 s flattening a 2 Hz roll oscillation; a 50 Hz stream gets 5 samples."""
    t10 = np.arange(60) / 10.0
    wobble = np.column_stack([t10, *[np.sin(2 * np.pi * 2.0 * t10 + k) for k in range(6)]])
    np.testing.assert_array_equal(savgol_filter_stream(wobble, 11, 3), wobble)
    t100 = np.arange(300) / 100.0
    x = np.column_stack([t100, sines(t100) + np.random.default_rng(3).normal(0, 0.1, (300, 6))])
    from scipy.signal import savgol_filter

    np.testing.assert_allclose(savgol_filter_stream(x, 11, 3)[:, 1:], savgol_filter(x[:, 1:], 11, 3, axis=0, mode="interp"))
    half = x[::2]                                             # 50 Hz: the same 0.1 s span is 5 samples
    np.testing.assert_allclose(savgol_filter_stream(half, 11, 3)[:, 1:],
                               savgol_filter(half[:, 1:], 5, 3, axis=0, mode="interp"))
    # without a time column the window stays in samples
    assert not np.allclose(savgol_filter_stream(wobble[:, 1:], 11, 3), wobble[:, 1:])


def test_normaliser_standardises_and_round_trips_through_json():
    rs = np.random.default_rng(4)
    mean, std = np.array([0.1, -0.2, 9.81, 0.0, 0.01, -0.3]), np.array([0.5, 0.4, 0.2, 0.01, 0.02, 0.05])
    train = rs.normal(mean, std, (400, 10, 6))                          # (windows, gamma, 6)
    norm = ImuNormalizer.fit(train)
    z = norm(train)
    assert z.dtype == np.float32
    np.testing.assert_allclose(z.reshape(-1, 6).mean(axis=0), 0, atol=1e-5)
    np.testing.assert_allclose(z.reshape(-1, 6).std(axis=0), 1, atol=1e-4)
    np.testing.assert_allclose(norm.std, std, rtol=0.05)
    back = ImuNormalizer.from_dict(json.loads(json.dumps(norm.to_dict())))
    np.testing.assert_array_equal(back(train[:3]), z[:3])
    np.testing.assert_allclose(norm.inverse(z[:3]), train[:3], atol=1e-5)
    # a list of windows gives the same statistics as the stacked array
    listed = ImuNormalizer.fit([train[:100], train[100:]])
    np.testing.assert_allclose(listed.mean, norm.mean, atol=1e-12)


def test_normaliser_constant_channel_and_bad_dicts():
    x = np.random.default_rng(5).normal(size=(50, 6))
    x[:, 2] = 9.81
    norm = ImuNormalizer.fit(x)
    assert norm.std[2] == 1.0 and np.allclose(norm(x)[:, 2], 0)
    with pytest.raises(UserError):
        ImuNormalizer.from_dict({"mean": [0] * 6, "std": [1, 1, 0, 1, 1, 1]})
    with pytest.raises(UserError):
        ImuNormalizer.fit(np.zeros((0, 6)))


def bilinear_reference(src, h, w):
    """Half-pixel-centre bilinear resize (align_corners=False), written out."""
    sh, sw = src.shape
    out = np.zeros((h, w))
    for i in range(h):
        y = max((i + 0.5) * sh / h - 0.5, 0.0)
        y0 = min(int(math.floor(y)), sh - 1)
        y1, ay = min(y0 + 1, sh - 1), y - y0
        for j in range(w):
            x = max((j + 0.5) * sw / w - 0.5, 0.0)
            x0 = min(int(math.floor(x)), sw - 1)
            x1, ax = min(x0 + 1, sw - 1), x - x0
            out[i, j] = ((1 - ay) * ((1 - ax) * src[y0, x0] + ax * src[y0, x1])
                         + ay * ((1 - ax) * src[y1, x0] + ax * src[y1, x1]))
    return out


def test_imu_image_is_a_bilinear_resize_with_time_down_and_channels_across():
    raw = np.random.default_rng(6).normal(size=(10, 6)).astype(np.float32)
    img = imu_image(raw, 24, 40, channels=3)
    assert img.shape == (3, 24, 40) and img.dtype == np.float32
    np.testing.assert_allclose(img[0], bilinear_reference(raw.astype(np.float64), 24, 40), atol=1e-5)
    np.testing.assert_array_equal(img[0], img[2])
    # orientation: a ramp in time varies only down the image, a ramp across channels only across
    t_ramp = np.repeat(np.arange(10.0)[:, None], 6, axis=1)
    c_ramp = np.repeat(np.arange(6.0)[None, :], 10, axis=0)
    ti, ci = imu_image(t_ramp, 64, 720)[0], imu_image(c_ramp, 64, 720)[0]
    assert np.ptp(ti, axis=1).max() < 1e-5 and np.all(np.diff(ti[:, 0]) >= 0) and ti[-1, 0] - ti[0, 0] > 8.9
    assert np.ptp(ci, axis=0).max() < 1e-5 and np.all(np.diff(ci[0]) >= 0) and ci[0, -1] - ci[0, 0] > 4.9


def test_imu_image_keeps_batch_axes_and_matches_single_calls():
    batch = np.random.default_rng(7).normal(size=(2, 3, 10, 6))
    imgs = imu_image(batch, 16, 30, channels=1)
    assert imgs.shape == (2, 3, 1, 16, 30)
    np.testing.assert_allclose(imgs[1, 2], imu_image(batch[1, 2], 16, 30), atol=0)
    with pytest.raises(ValueError):
        imu_image(np.zeros((10, 5)), 16, 30)


def test_plot_imu_image_writes_a_png(tmp_path):
    t = np.linspace(0, 0.1, 10)
    raw = sines(t)
    path = plot_imu_image(raw, imu_image(raw, 64, 720), tmp_path / "imu.png", title="pair 0", dt=t[1] - t[0])
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and path.stat().st_size > 10_000
    assert [p.name for p in tmp_path.iterdir()] == ["imu.png"]            # no temporary left behind
