"""IMU signal image (paper Sec. III.A, eq. 3).

Steps, in the order they are applied:

1. :func:`savgol_filter_stream` - Savitzky-Golay filter of the *whole* IMU stream of a
   sequence along time (before it is cut into scan intervals, so no interval has
   filter edge effects except the first and last of the stream).
2. :func:`resample_imu` - the samples between two scan times t0 < t1 are resampled
   by linear interpolation on time to ``gamma`` rows at ``linspace(t0, t1, gamma)``
   (both scan times included; KITTI has 10-13 raw samples per interval).
3. :class:`ImuNormalizer` - per-channel ``(x - mean) / std``, statistics fitted on the
   training split and stored with the model (``to_dict`` / ``from_dict``).
4. :func:`imu_image` - bilinear resize of the (gamma, 6) matrix to (H_IMU, W_IMU)
   (:func:`imu_image_size`). With ``model.imu_enlarge=learned`` the loader keeps the
   (gamma, 6) window instead (:func:`imu_input_size`) and the network enlarges it with a
   learned layer (``model.backbone.LearnedImuEnlarge``; the paper found interpolation better).

Orientation of the raw image I_IMU^{t,t+1} (eq. 3): one row per sample (time runs down
the image, row 0 = time t0), six columns ``[ax, ay, az, wx, wy, wz]`` (m/s^2 including
gravity, rad/s, IMU body frame). The resized image keeps that orientation: the height
axis is time, the width axis the six channels stretched to W_IMU.

On gamma: eq. 3 lists IMU_0 ... IMU_gamma. Here ``gamma`` is the number of rows
(``preprocess.imu_gamma``, default 10); ``gamma = 11`` reproduces the 11 rows per
interval (both ends) of the pre-aligned KITTI .mat files without interpolation error.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from transfusionodom.errors import UserError
from transfusionodom.fsutil import atomic_path

CHANNELS = ("ax", "ay", "az", "wx", "wy", "wz")


def resample_imu(t: np.ndarray, samples: np.ndarray, t0: float, t1: float, gamma: int = 10) -> np.ndarray:
    """Linearly interpolate IMU ``samples`` (K, 6) at times ``t`` (K,) [s] onto gamma times.

    The output rows are at ``np.linspace(t0, t1, gamma)`` (both ends included), shape
    (gamma, 6) float64. Refuses (UserError) timestamps that do not strictly increase
    and a stream that does not cover [t0, t1].
    """
    t = np.asarray(t, dtype=np.float64).reshape(-1)
    samples = np.asarray(samples, dtype=np.float64)
    if samples.ndim != 2 or samples.shape[0] != t.shape[0]:
        raise ValueError(f"samples must be (K, C) with K = len(t) = {t.shape[0]}, got {samples.shape}")
    if gamma < 2:
        raise UserError(f"preprocess.imu_gamma must be >= 2 (both scan times are rows), got {gamma}")
    if not t1 > t0:
        raise UserError(f"scan interval [{t0:.6f}, {t1:.6f}] s is empty or reversed")
    if t.size < 2:
        raise UserError(f"{t.size} IMU sample(s) cannot cover the scan interval [{t0:.6f}, {t1:.6f}] s")
    if np.any(np.diff(t) <= 0):
        k = int(np.nonzero(np.diff(t) <= 0)[0][0])
        raise UserError(f"IMU timestamps are not strictly increasing (sample {k + 1}: {t[k + 1]:.6f} s "
                        f"after {t[k]:.6f} s)")
    eps = 1e-9 * max(1.0, abs(t0), abs(t1))
    if t[0] > t0 + eps or t[-1] < t1 - eps:
        raise UserError(f"IMU samples cover [{t[0]:.6f}, {t[-1]:.6f}] s, not the scan interval "
                        f"[{t0:.6f}, {t1:.6f}] s")
    tq = np.linspace(t0, t1, int(gamma))
    k = np.clip(np.searchsorted(t, tq, side="right") - 1, 0, t.size - 2)   # (gamma,) left sample
    a = ((tq - t[k]) / (t[k + 1] - t[k]))[:, None]                          # (gamma, 1) in [0, 1]
    return (1.0 - a) * samples[k] + a * samples[k + 1]                      # (gamma, C)


SAVGOL_RATE_HZ = 100.0
"""The rate ``preprocess.savgol_window`` is counted in (KITTI extract's OXTS, the simulator's IMU)."""


SPARSE_IMU_HZ = 20.0
"""An IMU at or below this rate gives a pair (10 Hz scans) at most two or three samples (KITTI sync's OXTS:
one a scan): the pose head then uses its sparse-IMU gains (``model.heads.PoseHead.sparse_imu``)."""


def endpoint_ramp(windows: np.ndarray) -> np.ndarray:
    """(..., gamma, 6) resampled windows -> the same pairs as a one-sample-a-scan IMU gives them: each
    window the straight line between its first and last rows (the samples at the two scan times), which
    is what :func:`resample_imu` makes of a pair with no sample strictly inside it (KITTI sync)."""
    w = np.asarray(windows)
    gamma = w.shape[-2]
    s = np.linspace(0.0, 1.0, gamma, dtype=w.dtype).reshape((1,) * (w.ndim - 2) + (gamma, 1))
    first, last = w[..., :1, :], w[..., -1:, :]
    return first + s * (last - first)


def savgol_filter_stream(samples: np.ndarray, window: int = 11, order: int = 3) -> np.ndarray:
    """Savitzky-Golay filter (scipy.signal.savgol_filter) along time (axis 0) of a stream.

    ``samples`` is (K, 6) ``[ax..wz]`` or (K, 7) ``[t, ax..wz]`` (the time column is
    returned unchanged). ``window`` is in samples of a :data:`SAVGOL_RATE_HZ` stream (odd, > order),
    i.e. a span of time: with a time column it is scaled to the stream's own rate (1 / median spacing;
    rounded, then down to odd), so a 10 Hz stream (KITTI sync) is not smoothed over 1.1 s, which would
    remove the motion itself; a window that comes out no longer than ``order`` leaves the stream unfiltered.
    The filter assumes uniform sampling. A stream shorter than the window is filtered with the longest odd
    window that fits, and returned unfiltered if even that is not longer than ``order``.
    """
    from scipy.signal import savgol_filter

    window, order = int(window), int(order)
    if order < 0 or window < 1 or window % 2 == 0 or window <= order:
        raise UserError(f"Savitzky-Golay window {window} must be odd and larger than the order {order}")
    x = np.array(samples, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] not in (6, 7):
        raise ValueError(f"samples must be (K, 6) or (K, 7), got {x.shape}")
    first = x.shape[1] - 6                       # 1 when a time column leads
    K = x.shape[0]
    if first and K >= 2:
        dt = np.diff(x[:, 0])
        dt = dt[dt > 0]
        if dt.size:                                  # the same span of time at this stream's rate
            window = int(round(window / (SAVGOL_RATE_HZ * float(np.median(dt)))))
            window -= 0 if window % 2 else 1
    w = min(window, K if K % 2 else K - 1)
    if w <= order:
        return x
    x[:, first:] = savgol_filter(x[:, first:], w, order, axis=0, mode="interp")
    return x


@dataclass
class ImuNormalizer:
    """Per-channel standardisation ``(x - mean) / std`` of the six IMU channels.

    Fit on the training split (:meth:`fit`), store with the model (:meth:`to_dict`),
    restore with :meth:`from_dict`. A channel whose std is below ``1e-8`` is only
    centred (std treated as 1).
    """

    mean: np.ndarray  # (6,) float64
    std: np.ndarray   # (6,) float64, > 0

    @classmethod
    def fit(cls, windows) -> "ImuNormalizer":
        """Fit on an array (..., 6) or a list of such arrays (e.g. the resampled training windows)."""
        arrays = windows if isinstance(windows, (list, tuple)) else [windows]
        flat = [np.asarray(a, dtype=np.float64).reshape(-1, np.asarray(a).shape[-1]) for a in arrays]
        data = np.concatenate(flat, axis=0) if flat else np.zeros((0, 6))
        if data.shape[1] != 6:
            raise ValueError(f"IMU windows must end in 6 channels, got {data.shape[1]}")
        if data.shape[0] == 0:
            raise UserError("no IMU samples to fit the normaliser on (is the training split empty?)")
        mean = data.mean(axis=0)
        std = data.std(axis=0)
        std = np.where(std < 1e-8, 1.0, std)
        return cls(mean, std)

    @classmethod
    def identity(cls) -> "ImuNormalizer":
        return cls(np.zeros(6), np.ones(6))

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """Normalise (..., 6) -> (..., 6) float32."""
        return ((np.asarray(x, dtype=np.float64) - self.mean) / self.std).astype(np.float32)

    def inverse(self, x: np.ndarray) -> np.ndarray:
        return np.asarray(x, dtype=np.float64) * self.std + self.mean

    def to_dict(self) -> dict:
        return {"mean": [float(v) for v in self.mean], "std": [float(v) for v in self.std],
                "channels": list(CHANNELS)}

    @classmethod
    def from_dict(cls, d: dict) -> "ImuNormalizer":
        mean = np.asarray(d["mean"], dtype=np.float64)
        std = np.asarray(d["std"], dtype=np.float64)
        if mean.shape != (6,) or std.shape != (6,) or np.any(~np.isfinite(std)) or np.any(std <= 0):
            raise UserError("stored IMU normaliser must have 6 means and 6 positive stds")
        return cls(mean, std)


def imu_image_size(pcfg) -> tuple[int, int]:
    """(H_IMU, W_IMU) of the enlarged IMU image for a ``preprocess`` config (0 = the LiDAR size)."""
    return (int(pcfg.imu_height) or int(pcfg.height), int(pcfg.imu_width) or int(pcfg.width))


def imu_input_size(cfg) -> tuple[int, int]:
    """(H, W) of the IMU input the data loader hands the network, for a full Config.

    ``model.imu_enlarge=interpolate`` (default, the paper): the enlarged image
    :func:`imu_image_size`; ``learned``: the raw window (gamma, 6), enlarged inside the network
    (:func:`imu_image` to its own size is the identity, so the same loader code serves both).
    """
    if cfg.model.imu_enlarge == "learned":
        return (int(cfg.preprocess.imu_gamma), len(CHANNELS))
    return imu_image_size(cfg.preprocess)


def imu_image(window_samples: np.ndarray, height: int, width: int, channels: int = 1) -> np.ndarray:
    """Bilinear resize of IMU windows (..., gamma, 6) to images (..., C, H, W) float32.

    ``torch.nn.functional.interpolate(mode="bilinear", align_corners=False)``: time runs
    along the height, the six channels along the width; the single grey plane is
    repeated to ``channels`` (the paper's image has 3). Leading batch axes are kept:
    (P, gamma, 6) -> (P, C, H, W).
    """
    import torch
    import torch.nn.functional as F

    x = np.asarray(window_samples, dtype=np.float32)
    if x.ndim < 2 or x.shape[-1] != 6:
        raise ValueError(f"IMU windows must be (..., gamma, 6), got {x.shape}")
    lead = x.shape[:-2]
    t = torch.from_numpy(np.ascontiguousarray(x.reshape(-1, 1, x.shape[-2], 6)))    # (P, 1, gamma, 6)
    img = F.interpolate(t, size=(int(height), int(width)), mode="bilinear", align_corners=False)  # (P, 1, H, W)
    img = img.expand(-1, int(channels), -1, -1)                                      # (P, C, H, W)
    return np.ascontiguousarray(img.numpy()).reshape(*lead, int(channels), int(height), int(width))


def plot_imu_image(raw: np.ndarray, image: np.ndarray, path: str | Path, title: str | None = None,
                   dt: float | None = None, image_label: str = "image value") -> Path:
    """Figure like the paper's Fig. 3: the raw signal curves and the resized IMU image.

    ``raw`` (gamma, 6) ``[ax..wz]``; ``image`` (C, H, W) or (H, W) (the first plane is
    shown) with a colour bar; ``dt`` (s) labels the time axis in seconds instead of
    sample index. Written atomically to ``path`` (format from its suffix).
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    raw = np.asarray(raw, dtype=np.float64)
    img = np.asarray(image)
    img = img[0] if img.ndim == 3 else img
    steps = np.arange(raw.shape[0]) * (dt if dt else 1.0)
    xlabel = "time since scan t (s)" if dt else "sample"
    fig = plt.figure(figsize=(12, 6.5), constrained_layout=True)
    grid = fig.add_gridspec(2, 2, height_ratios=[1, 1.2])
    ax_a = fig.add_subplot(grid[0, 0])
    ax_w = fig.add_subplot(grid[0, 1])
    for k, name in enumerate(CHANNELS[:3]):
        ax_a.plot(steps, raw[:, k], marker=".", label=name)
    for k, name in enumerate(CHANNELS[3:]):
        ax_w.plot(steps, raw[:, 3 + k], marker=".", label=name)
    ax_a.set(title="linear acceleration", xlabel=xlabel, ylabel="m/s$^2$")
    ax_w.set(title="angular velocity", xlabel=xlabel, ylabel="rad/s")
    for ax in (ax_a, ax_w):
        ax.legend(loc="best", fontsize="small")
        ax.grid(alpha=0.3)
    ax_i = fig.add_subplot(grid[1, :])
    im = ax_i.imshow(img, aspect="auto", cmap="viridis", interpolation="nearest",
                     extent=(-0.5, 5.5, raw.shape[0] - 0.5, -0.5))
    ax_i.set_xticks(range(6), CHANNELS)
    ax_i.set(title=f"IMU image {img.shape[0]} x {img.shape[1]} (bilinear from {raw.shape[0]} x 6)",
             ylabel="sample (time)")
    fig.colorbar(im, ax=ax_i, label=image_label)
    if title:
        fig.suptitle(title)
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=100)
    plt.close(fig)
    return path
