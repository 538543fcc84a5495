"""Figures of the fusion's attention (paper Fig. 10, 11, the cross-attention table), from arrays.

Each function returns a matplotlib Figure; :func:`save` writes PNG (and PDF) atomically and
:func:`save_npz` the numbers behind a figure, which the caller (:mod:`.attention`, :mod:`.smaf`) saves beside it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from transfusionodom.fsutil import atomic_path
from transfusionodom.interpret.cross_attention import Overlay, token_box, upsample_grid

BLOCK_LABELS = {"lidar_self": "LiDAR self", "lidar_to_imu": "LiDAR→IMU",
                "imu_to_lidar": "IMU→LiDAR", "imu_self": "IMU self"}


def save(fig, path: Path, pdf: bool = False) -> list[Path]:
    """PNG (+ PDF) next to each other, written atomically; closes the figure."""
    import matplotlib.pyplot as plt

    out = []
    for suffix in (".png", ".pdf") if pdf else (".png",):
        target = Path(path).with_suffix(suffix)
        with atomic_path(target) as tmp:
            fig.savefig(tmp, dpi=110)
        out.append(target)
    plt.close(fig)
    return out


def save_npz(path: Path, **arrays) -> Path:
    """The numbers behind a figure as ``path`` (.npz), written atomically."""
    with atomic_path(path) as tmp:
        np.savez(tmp, **arrays)
    return path


def attention_matrices(att: list[np.ndarray], token_counts: list[tuple[int, int]], heads: list[int],
                       title: str, stage_names: list[str] | None = None):
    """Grid of attention matrices: rows T1..T4, columns heads (paper Fig. 10).

    Args:
        att: per stage (heads, M, M) attention of one frame pair (row = query, column = key).
        token_counts: per stage (n_lidar, n_imu); the four blocks are outlined and named.
        heads: 0-based head indices to draw.
    """
    import matplotlib.pyplot as plt

    stage_names = stage_names or [f"T{s + 1}" for s in range(len(att))]
    rows, cols = len(att), len(heads)
    fig, axs = plt.subplots(rows, cols, figsize=(3.2 * cols + 0.6, 3.0 * rows + 0.6), squeeze=False)
    for s, (a, (nl, ni)) in enumerate(zip(att, token_counts)):
        M = nl + ni
        for c, h in enumerate(heads):
            ax = axs[s, c]
            im = ax.imshow(a[h], cmap="viridis", interpolation="nearest", vmin=0.0,
                           vmax=max(float(np.percentile(a[h], 99.5)), 1e-12))
            ax.axhline(nl - 0.5, color="w", lw=1.2)
            ax.axvline(nl - 0.5, color="w", lw=1.2)
            kw = dict(color="w", fontsize=7, ha="center", va="center",
                      bbox=dict(facecolor="k", alpha=0.45, lw=0, pad=1))
            ax.text(nl / 2, nl / 2, BLOCK_LABELS["lidar_self"], **kw)
            ax.text(nl + ni / 2, nl / 2, BLOCK_LABELS["lidar_to_imu"], **kw)
            ax.text(nl / 2, nl + ni / 2, BLOCK_LABELS["imu_to_lidar"], **kw)
            ax.text(nl + ni / 2, nl + ni / 2, BLOCK_LABELS["imu_self"], **kw)
            ax.set_xlim(-0.5, M - 0.5)
            ax.set_ylim(M - 0.5, -0.5)
            ax.set_title(f"{stage_names[s]} head {h + 1}  ({nl}+{ni} tokens)", fontsize=9)
            if c == 0:
                ax.set_ylabel("query token (LiDAR | IMU)")
            if s == rows - 1:
                ax.set_xlabel("key (attended) token")
            cb = fig.colorbar(im, ax=ax, fraction=0.046, pad=0.03)
            cb.ax.tick_params(labelsize=7)
            cb.set_label("attention weight", fontsize=7)
    fig.suptitle(title)
    fig.tight_layout()
    return fig


def _image_axes(ax, image: np.ndarray, kind: str):
    if kind == "lidar":   # pixels without a return in a pale grey; the range clipped at its 98th percentile
        img = np.ma.masked_less_equal(np.asarray(image, dtype=np.float64), 0.0)
        cmap = plt_colormap("gray").with_extremes(bad="#d9d9d9")
        top = float(np.percentile(img.compressed(), 98)) if img.count() else 1.0
        im = ax.imshow(img, cmap=cmap, aspect="auto", interpolation="nearest", vmin=0.0, vmax=max(top, 1e-6))
    else:
        im = ax.imshow(image, cmap="gray", aspect="auto", interpolation="nearest")
    if kind == "imu":
        H, W = image.shape
        ax.set_xticks([W / 12 + k * W / 6 for k in range(6)], ["ax", "ay", "az", "wx", "wy", "wz"])
        ax.set_ylabel("time in the pair (row)")
    else:
        ax.set_xlabel("azimuth column")
        ax.set_ylabel("elevation row")
    return im


def plt_colormap(name: str):
    from matplotlib import colormaps

    return colormaps[name]


def attention_layer(ax, values: np.ndarray, shape: tuple[int, int], grid: tuple[int, int], cmap: str = "plasma"):
    """The attention of one token grid over an image of ``shape``: each token's colour on the colour map and
    its opacity growing with its weight (clear at the least, 80 % at the most), so the image stays visible
    where attention is low; thin lines mark the token grid. Returns a mappable for the colour bar."""
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize

    lo = float(values.min())
    hi = max(float(values.max()), lo + 1e-12)
    n = (upsample_grid(values, shape) - lo) / (hi - lo)
    rgba = plt_colormap(cmap)(n)
    rgba[..., 3] = 0.8 * n
    ax.imshow(rgba, aspect="auto", interpolation="nearest")
    H, W = shape
    h, w = grid
    for r in range(1, h):
        ax.axhline(r * H / h - 0.5, color="w", lw=0.4, alpha=0.5)
    for c in range(1, w):
        ax.axvline(c * W / w - 0.5, color="w", lw=0.4, alpha=0.5)
    return ScalarMappable(Normalize(lo, hi), plt_colormap(cmap))


def overlay_figure(ov: Overlay, images: dict[str, np.ndarray], grids: dict[str, tuple[int, int]], title: str):
    """Fig. 11: the query's modality with the query token boxed in red (and its own-modality
    attention), and the attention over the other modality, upsampled onto that modality's image.

    Args:
        ov: from :func:`.cross_attention.overlay`.
        images: {"lidar": range image (H, W) m, "imu": IMU image (H_i, W_i)}.
        grids: {"lidar": (h, w), "imu": (h, w)} token grids of the stage.
    """
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    own, other = ov.modality, "imu" if ov.modality == "lidar" else "lidar"
    names = {"lidar": "LiDAR range image", "imu": "IMU image"}
    label_of = {"lidar": "LiDAR", "imu": "IMU"}
    wide = {k: images[k].shape[1] / images[k].shape[0] > 3 for k in images}
    heights = [1.4 if k == "lidar" else 1.0 for k in (own, other)]
    fig, axs = plt.subplots(2, 1 if all(wide.values()) else 2,
                            figsize=(11, 7) if all(wide.values()) else (12, 4.5), squeeze=False,
                            gridspec_kw={"height_ratios": heights} if all(wide.values()) else None)
    axs = axs.ravel()
    for ax, kind, values, label in ((axs[0], own, ov.own, f"attention inside own modality (sum {ov.own_sum:.2f})"),
                                    (axs[1], other, ov.other, f"attention over the {label_of[other]} tokens "
                                                                f"(sum {1 - ov.own_sum:.2f})")):
        img = images[kind]
        im = _image_axes(ax, img, kind)
        cb = fig.colorbar(im, ax=ax, fraction=0.04, pad=0.08, location="left")
        cb.set_label("range [m]" if kind == "lidar" else "IMU image value", fontsize=8)
        hm = attention_layer(ax, values, img.shape, grids[kind])
        cb2 = fig.colorbar(hm, ax=ax, fraction=0.04, pad=0.01)
        cb2.set_label("attention weight", fontsize=8)
        ax.set_title(f"{names[kind]}: {label}", fontsize=9)
        if kind == own:
            x0, y0, w, h = token_box(ov.index, grids[own], img.shape)
            ax.add_patch(Rectangle((x0 - 0.5, y0 - 0.5), w, h, fill=False, edgecolor="#00e5ff", lw=2.5,
                                   label=f"query token {ov.index}"))
            ax.legend(loc="upper right", fontsize=7)
    fig.suptitle(title)
    fig.tight_layout()
    return fig


def cross_table_figure(stats: dict, title: str):
    """The cross-attention table as a heat map: rows heads, columns T1..T4 x (L_t, I_t), in %."""
    import matplotlib.pyplot as plt

    L = np.asarray(stats["L_t"])   # (stages, heads)
    I = np.asarray(stats["I_t"])
    grid = np.stack([L, I], axis=-1).transpose(1, 0, 2).reshape(L.shape[1], -1)   # (heads, stages*2)
    fig, ax = plt.subplots(figsize=(1.1 * grid.shape[1] + 2, 0.6 * grid.shape[0] + 1.6))
    im = ax.imshow(grid, cmap="Blues", vmin=0, vmax=100, aspect="auto")
    for (r, c), v in np.ndenumerate(grid):
        ax.text(c, r, f"{v:.1f}", ha="center", va="center", fontsize=8, color="k" if v < 60 else "w")
    ax.set_xticks(range(grid.shape[1]), [f"{s}\n{m}" for s in stats["stages"] for m in ("L_t", "I_t")])
    ax.set_yticks(range(grid.shape[0]), [f"head {h}" for h in stats["heads"]])
    cb = fig.colorbar(im, ax=ax)
    cb.set_label(f"% tokens with ≥{stats['min_other']} of top-{stats['k']} in other modality")
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    return fig
