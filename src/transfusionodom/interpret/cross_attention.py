"""Statistics of the fusion's cross-attention (paper Sec. IV.B), on plain arrays.

Token layout (ARCHITECTURE.md, model output): the Transformer T_l of fusion stage l sees
``M = n_lidar + n_imu`` tokens, LiDAR first; ``attention[l]`` is (N, heads, M, M), row =
query token, column = key (attended) token, each row sums to 1. Each modality's tokens
are its pooled feature map of grid (h, w) flattened row-major (token ``r * w + c``).

The four blocks of an attention matrix (paper Fig. 10):

    rows LiDAR, cols LiDAR  -> "lidar_self"       rows LiDAR, cols IMU  -> "lidar_to_imu"
    rows IMU,   cols LiDAR  -> "imu_to_lidar"     rows IMU,   cols IMU  -> "imu_self"

Nothing here imports torch or matplotlib; every function takes NumPy arrays.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

BLOCKS = ("lidar_self", "lidar_to_imu", "imu_to_lidar", "imu_self")
QUERY_RULES = ("max_acc", "min_gyro", "max_gyro", "lidar_corner")


# ----------------------------------------------------------------------------- blocks
def split_blocks(att: np.ndarray, n_lidar: int, n_imu: int) -> dict[str, np.ndarray]:
    """Split (..., M, M) attention into the four self / cross blocks (views, no copy)."""
    M = att.shape[-1]
    if att.shape[-2] != M or n_lidar + n_imu != M:
        raise ValueError(f"attention {att.shape} does not hold {n_lidar} LiDAR + {n_imu} IMU tokens")
    L = n_lidar
    return {
        "lidar_self": att[..., :L, :L],
        "lidar_to_imu": att[..., :L, L:],
        "imu_to_lidar": att[..., L:, :L],
        "imu_self": att[..., L:, L:],
    }


def block_mass(att: np.ndarray, n_lidar: int, n_imu: int) -> dict[str, float]:
    """Mean attention mass a query gives to each block's keys (rows of a block summed, averaged).

    ``lidar_self + lidar_to_imu = 1`` and ``imu_to_lidar + imu_self = 1`` for softmax rows.
    """
    b = split_blocks(att, n_lidar, n_imu)
    return {k: float(v.sum(-1).mean()) for k, v in b.items()}


# ----------------------------------------------------------------------------- cross-attention table
def cross_topk_counts(att: np.ndarray, n_lidar: int, k: int = 5, min_other: int = 3) -> np.ndarray:
    """Count query tokens whose top-k attended tokens hold at least ``min_other`` of the other modality.

    Args:
        att: (N, heads, M, M) attention of one Transformer, LiDAR tokens first.
        n_lidar: number of LiDAR tokens (the rest are IMU tokens).
    Returns:
        (heads, 2) int64: [count over LiDAR query tokens, count over IMU query tokens],
        summed over the N samples. Ties are broken by the lower key index.
    """
    att = np.asarray(att)
    if att.ndim == 3:
        att = att[None]
    N, H, M, M2 = att.shape
    if M != M2 or not 0 < n_lidar < M:
        raise ValueError(f"attention {att.shape} with n_lidar={n_lidar}")
    k = min(k, M)
    # top-k key indices per query row; a stable argsort of -att breaks ties by index
    top = np.argsort(-att, axis=-1, kind="stable")[..., :k]           # (N, H, M, k)
    key_is_imu = top >= n_lidar                                       # (N, H, M, k)
    query_is_imu = (np.arange(M) >= n_lidar)[None, None, :, None]     # (1, 1, M, 1)
    other = (key_is_imu != query_is_imu).sum(-1)                      # (N, H, M)
    hit = other >= min_other
    return np.stack([hit[:, :, :n_lidar].sum((0, 2)), hit[:, :, n_lidar:].sum((0, 2))], axis=-1).astype(np.int64)


@dataclass
class CrossAttentionStats:
    """Accumulates :func:`cross_topk_counts` over the frames of a sequence, for T1..T4.

    ``update(attention, token_counts)`` with the model's lists; ``percentages()`` gives
    (stages, heads, 2) percent of LiDAR (L_t) and IMU (I_t) tokens with at least
    ``min_other`` of their top-``k`` attended tokens in the other modality (paper's table).
    """

    k: int = 5
    min_other: int = 3
    hits: list = field(default_factory=list)      # per stage (heads, 2) int64
    totals: list = field(default_factory=list)    # per stage (2,) query tokens seen: LiDAR, IMU
    frames: int = 0

    def update(self, attention: list, token_counts: list) -> None:
        if not self.hits:
            self.hits = [None] * len(attention)
            self.totals = [np.zeros(2, np.int64) for _ in attention]
        for s, (att, (nl, ni)) in enumerate(zip(attention, token_counts)):
            att = np.asarray(att)
            c = cross_topk_counts(att, int(nl), self.k, self.min_other)
            self.hits[s] = c if self.hits[s] is None else self.hits[s] + c
            self.totals[s] += np.array([int(nl), int(ni)]) * att.shape[0]
        self.frames += int(np.asarray(attention[0]).shape[0])

    def percentages(self) -> np.ndarray:
        """(stages, heads, 2) in percent: [..., 0] LiDAR tokens (L_t), [..., 1] IMU tokens (I_t)."""
        return np.stack([100.0 * h / np.maximum(t, 1)[None, :] for h, t in zip(self.hits, self.totals)])

    def to_dict(self) -> dict:
        pct = self.percentages()
        return {
            "rule": f"percent of query tokens with >= {self.min_other} of their top-{self.k} attended tokens "
                    "in the other modality",
            "k": self.k, "min_other": self.min_other, "frames": self.frames,
            "stages": [f"T{s + 1}" for s in range(pct.shape[0])],
            "heads": list(range(1, pct.shape[1] + 1)),
            "L_t": pct[:, :, 0].round(3).tolist(),   # [stage][head]
            "I_t": pct[:, :, 1].round(3).tolist(),
            "hits": [h.tolist() for h in self.hits],
            "query_tokens": [t.tolist() for t in self.totals],
        }


def markdown_table(stats: dict, digits: int = 1) -> str:
    """The paper's table: rows = heads, columns = T1..T4 x (L_t, I_t), percentages."""
    stages = stats["stages"]
    head = "| Head | " + " | ".join(f"{s} L_t | {s} I_t" for s in stages) + " |"
    rule = "|---" * (1 + 2 * len(stages)) + "|"
    rows = []
    for h_i, h in enumerate(stats["heads"]):
        cells = []
        for s_i in range(len(stages)):
            cells += [f"{stats['L_t'][s_i][h_i]:.{digits}f}", f"{stats['I_t'][s_i][h_i]:.{digits}f}"]
        rows.append(f"| {h} | " + " | ".join(cells) + " |")
    note = (f"\n{stats['rule']}, over {stats['frames']} frame pairs. "
            "L_t: LiDAR tokens, I_t: IMU tokens.\n")
    return "\n".join([head, rule, *rows]) + "\n" + note


# ----------------------------------------------------------------------------- token grids
def pool_to_grid(image: np.ndarray, grid: tuple[int, int]) -> np.ndarray:
    """Adaptive average pooling of (H, W) to (h, w), bins as torch's AdaptiveAvgPool2d."""
    H, W = image.shape
    h, w = grid
    out = np.empty((h, w), dtype=np.float64)
    for i in range(h):
        r0, r1 = (i * H) // h, -((-(i + 1) * H) // h)
        for j in range(w):
            c0, c1 = (j * W) // w, -((-(j + 1) * W) // w)
            out[i, j] = image[r0:r1, c0:c1].mean()
    return out


def upsample_grid(values: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Nearest-neighbour upsampling of a (h, w) token grid to an image (H, W): each token a patch."""
    h, w = values.shape
    H, W = shape
    rows = np.minimum((np.arange(H) * h) // H, h - 1)
    cols = np.minimum((np.arange(W) * w) // W, w - 1)
    return values[rows][:, cols]


def token_box(index: int, grid: tuple[int, int], shape: tuple[int, int]) -> tuple[float, float, float, float]:
    """Pixel box (x0, y0, width, height) of token ``index`` of a (h, w) grid over an (H, W) image."""
    h, w = grid
    H, W = shape
    r, c = divmod(int(index), w)
    return c * W / w, r * H / h, W / w, H / h


def range_gradient(range_image: np.ndarray) -> np.ndarray:
    """|grad| of a range image (H, W) in metres per pixel; pixels next to empty (<= 0) ones get 0."""
    r = np.asarray(range_image, dtype=np.float64)
    gy, gx = np.gradient(r)
    g = np.hypot(gx, gy)
    valid = r > 0
    nb = valid.copy()
    nb[1:] &= valid[:-1]
    nb[:-1] &= valid[1:]
    nb[:, 1:] &= valid[:, :-1]
    nb[:, :-1] &= valid[:, 1:]
    return np.where(nb, g, 0.0)


def pick_query(rule: str, grid: tuple[int, int], imu_image: np.ndarray | None = None,
               range_image: np.ndarray | None = None, acc_fraction: float = 0.5) -> tuple[str, int]:
    """Choose a query token as the paper's Fig. 11 does. Returns (modality, token index).

    - ``max_acc``: the IMU token of highest pooled value among the linear-acceleration columns
      (the left ``acc_fraction`` of the IMU image's width);
    - ``min_gyro`` / ``max_gyro``: the IMU token of lowest / highest value among the
      angular-velocity columns (the rest of the width);
    - ``lidar_corner``: the LiDAR token with the highest mean range gradient.
    """
    h, w = grid
    if rule == "lidar_corner":
        if range_image is None:
            raise ValueError("lidar_corner needs the range image")
        return "lidar", int(np.argmax(pool_to_grid(range_gradient(range_image), grid)))
    if rule not in QUERY_RULES:
        raise ValueError(f"unknown query rule {rule!r} (choose from {', '.join(QUERY_RULES)})")
    if imu_image is None:
        raise ValueError(f"{rule} needs the IMU image")
    pooled = pool_to_grid(np.asarray(imu_image, dtype=np.float64), grid)
    split = int(round(acc_fraction * w))
    acc_cols = np.arange(w) < max(1, min(split, w - 1))
    mask = acc_cols if rule == "max_acc" else ~acc_cols
    vals = np.where(mask[None, :], pooled, np.nan)
    idx = np.nanargmin(vals) if rule == "min_gyro" else np.nanargmax(vals)
    return "imu", int(idx)


@dataclass
class Overlay:
    """Attention of one query token, split by modality and laid on token grids."""
    modality: str                 # the query's modality: "lidar" | "imu"
    index: int                    # token index within its modality
    other: np.ndarray             # (h, w) attention over the other modality's tokens
    own: np.ndarray               # (h, w) attention over the query's own modality's tokens
    own_sum: float                # total attention inside the query's own modality


def overlay(att: np.ndarray, modality: str, index: int, n_lidar: int,
            grid_lidar: tuple[int, int], grid_imu: tuple[int, int]) -> Overlay:
    """Attention of the query (modality, index) of one (M, M) head, reshaped to both token grids."""
    att = np.asarray(att, dtype=np.float64)
    row = att[index if modality == "lidar" else n_lidar + index]   # (M,)
    lid = row[:n_lidar].reshape(grid_lidar)
    imu = row[n_lidar:].reshape(grid_imu)
    own, other = (lid, imu) if modality == "lidar" else (imu, lid)
    return Overlay(modality, int(index), other, own, float(own.sum()))
