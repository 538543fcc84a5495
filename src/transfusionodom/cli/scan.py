"""``tfodom scan``: project one scan (.bin, .pcd, .ply) to vertex / range / mask / normal maps.

Writes ``DIR/<name>.npz`` (arrays ``vertex`` (H,W,3), ``range`` (H,W), ``mask`` (H,W),
``normal`` (H,W,3)) and ``DIR/<name>.png`` (range image with a colour bar over the normal
image shown as RGB = (n + 1) / 2). Both files appear together or not at all.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from transfusionodom.config import PreprocessConfig, load_config
from transfusionodom.errors import UserError
from transfusionodom.fsutil import atomic_path
from transfusionodom.io.clouds import read_scan
from transfusionodom.preprocess import scan_maps
from transfusionodom.preprocess.projection import PRESETS, ProjectionParams

_FIELDS = ("height", "width", "fov_up", "fov_down", "min_range", "max_range")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scan", type=Path, help="one scan: KITTI .bin (float32 x y z reflectance), .pcd (ascii/binary) or .ply")
    parser.add_argument("--out", type=Path, required=True, help="output folder (created if missing)")
    base = parser.add_mutually_exclusive_group()
    base.add_argument("--preset", choices=sorted(PRESETS), default=None,
                      help="image size and field of view: paper = 60 x 720, hdl64 = 64 x 720 "
                           "(both fov +3 / -25 deg; default: the config defaults, = hdl64)")
    base.add_argument("--config", default=None,
                      help="take the projection from this config's preprocess section")
    parser.add_argument("--height", type=int, help="rows H")
    parser.add_argument("--width", type=int, help="columns W")
    parser.add_argument("--fov-up", type=float, help="upper elevation limit, degrees")
    parser.add_argument("--fov-down", type=float, help="lower elevation limit, degrees (negative down)")
    parser.add_argument("--min-range", type=float, help="drop points closer than this, metres")
    parser.add_argument("--max-range", type=float, help="drop points farther than this, metres")


def params_from_args(args: argparse.Namespace) -> ProjectionParams:
    """Config defaults <- --preset or --config <- the single-value flags."""
    if args.config is not None:
        base = ProjectionParams.from_config(load_config(args.config).preprocess)
    elif args.preset is not None:
        base = PRESETS[args.preset]
    else:
        base = ProjectionParams.from_config(PreprocessConfig())
    values = {f: getattr(base, f) for f in _FIELDS}
    for f in _FIELDS:
        v = getattr(args, f, None)
        if v is not None:
            values[f] = v
    return ProjectionParams(**values)


def save_figure(path: Path, rng: np.ndarray, mask: np.ndarray, normal: np.ndarray, title: str,
                params: ProjectionParams) -> None:
    """Range image (colour bar, m) over the normal image (RGB = (n+1)/2, black where empty)."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    H, W = rng.shape
    shown = np.ma.masked_where(~mask, rng)
    rgb = np.where(mask[..., None], (normal + 1.0) * 0.5, 0.0).clip(0.0, 1.0)
    fig_w = 16.0
    img_h = fig_w * 0.82 * H / W * 2.0          # pixels stretched x2 vertically for legibility
    fig, axes = plt.subplots(2, 1, figsize=(fig_w, 2 * img_h + 1.6), constrained_layout=True)
    cmap = plt.get_cmap("turbo").with_extremes(bad="black")
    extent = (180.0, -180.0, params.fov_down, params.fov_up)   # azimuth (deg) left to right, elevation
    im = axes[0].imshow(shown, cmap=cmap, aspect="auto", interpolation="nearest", extent=extent)
    fig.colorbar(im, ax=axes[0], label="range (m)", pad=0.01, fraction=0.03)
    axes[0].set(title=f"{title}: range ({int(mask.sum())} of {H * W} pixels valid, black = empty)",
                ylabel="elevation (deg)")
    axes[1].imshow(rgb, aspect="auto", interpolation="nearest", extent=extent)
    axes[1].set(title="normal (R, G, B) = (n + 1) / 2 of (x, y, z); black = empty, grey = valid but no pair counts",
                xlabel="azimuth (deg, +x ahead at 0)", ylabel="elevation (deg)")
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=100)
    plt.close(fig)


def run(args: argparse.Namespace) -> int:
    params = params_from_args(args)
    points = read_scan(args.scan)                                  # by extension; refuses bad files
    if points.shape[0] == 0:
        raise UserError("scan is empty (0 points)", args.scan)
    finite = np.isfinite(points[:, :3]).all(axis=1)
    if not finite.any():
        raise UserError(f"scan has no finite point (all {points.shape[0]} are NaN or inf)", args.scan)
    maps = scan_maps(points, params)
    if not maps.mask.any():
        raise UserError(f"no point within [{params.min_range}, {params.max_range}] m", args.scan)
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise UserError("--out exists and is not a folder", out)
    name = args.scan.stem
    npz_path, png_path = out / f"{name}.npz", out / f"{name}.png"
    # nested atomic writes: the png lands first, the npz last; a failure in either leaves neither
    with atomic_path(npz_path) as tmp_npz:
        np.savez_compressed(tmp_npz, vertex=maps.vertex, range=maps.range, mask=maps.mask, normal=maps.normal)
        save_figure(png_path, maps.range, maps.mask, maps.normal, name, params)
    n_norm = int((np.abs(maps.normal).sum(axis=-1) > 0).sum())
    print(f"{args.scan}: {points.shape[0]} points ({int((~finite).sum())} non-finite) -> "
          f"{params.height} x {params.width}, {int(maps.mask.sum())} valid pixels, {n_norm} with a normal")
    print(f"wrote {npz_path} and {png_path}")
    return 0
