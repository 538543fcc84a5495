"""The evaluation's figures (``OUT_DIR/plots/*.png`` of ``tfodom evaluate``), from trajectories and their errors.

Per sequence: the top view (x-z, cam0) of every method against the ground truth, t_rel / r_rel
against the segment length, the frame-to-frame RPE; and the pooled errors against segment length.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from transfusionodom.evaluation.metrics import RAD2DEG, SequenceErrors, relative_summary
from transfusionodom.evaluation.report import running_mean


def write_plots(plot_dir: Path, gts: dict, loaded: dict, errors: dict) -> list[Path]:
    """PNG plots: per sequence the top view (x-z, cam0), errors against segment length and the
    frame-to-frame RPE; plus the pooled errors against segment length."""
    from matplotlib.figure import Figure  # no pyplot: no GUI backend, safe in threads

    plot_dir.mkdir(parents=True, exist_ok=True)
    names = list(errors)
    colors = {n: f"C{k % 10}" for k, n in enumerate(names)}
    written = []

    def save(fig, fname):
        path = plot_dir / fname
        fig.savefig(path, dpi=110)
        written.append(path)

    for s, G in gts.items():
        save(_trajectory_figure(s, G, {n: loaded[n][s] for n in names}, {n: errors[n][s] for n in names}, colors),
             f"{s}_trajectory.png")

        save(_length_figure({n: [errors[n][s]] for n in names}, colors, f"Sequence {s}"),
             f"{s}_errors_vs_length.png")

        fig = Figure(figsize=(9, 5), layout="constrained")
        ax_t, ax_r = fig.subplots(2, 1, sharex=True)
        for n in names:
            e = errors[n][s]
            for a, v in ((ax_t, e.rpe_trans), (ax_r, e.rpe_rot * RAD2DEG)):
                a.plot(e.rpe_frame, v, color=colors[n], lw=0.6, alpha=0.35)
                a.plot(e.rpe_frame, running_mean(v, 25), color=colors[n], lw=1.6, label=f"{n} (mean of 25)")
        ax_t.set(ylabel="translation (m)", title=f"Sequence {s}: frame-to-frame RPE")
        ax_r.set(ylabel="rotation (deg)", xlabel="frame i (pair i -> i+1)")
        for a in (ax_t, ax_r):
            a.grid(alpha=0.3)
        ax_t.legend(loc="upper right", fontsize=8)
        save(fig, f"{s}_rpe.png")

    save(_length_figure({n: list(errors[n].values()) for n in names}, colors,
                        f"All sequences ({', '.join(gts)})"), "all_errors_vs_length.png")
    return written


def _fmt(v: float, fmt: str) -> str:
    return fmt.format(v) if np.isfinite(v) else "n/a"


def frame_bounds(G: np.ndarray, margin: float = 0.15, min_margin_m: float = 5.0) -> tuple[tuple, tuple]:
    """Top-view limits ``((x0, x1), (z0, z1))`` of the ground truth plus a margin: ``margin`` of
    the larger extent, at least ``min_margin_m`` metres, so a straight drive is not a line."""
    x, z = G[:, 0, 3], G[:, 2, 3]
    span = max(np.ptp(x), np.ptp(z))
    pad = max(margin * span, min_margin_m)
    # The narrower axis is widened about its centre to at least 60 % of the wider one.
    half = [max(np.ptp(v), 0.6 * span) / 2 + pad for v in (x, z)]
    mid = [(v.min() + v.max()) / 2 for v in (x, z)]
    return ((float(mid[0] - half[0]), float(mid[0] + half[0])),
            (float(mid[1] - half[1]), float(mid[1] + half[1])))


def trajectory_labels(G: np.ndarray, loaded: dict, errors: dict, bounds) -> dict[str, str]:
    """Legend text of each method: its t_rel (or ATE where no segment was scored) and, for a
    method whose path leaves the frame, that fact and its end error (m)."""
    (x0, x1), (z0, z1) = bounds
    out = {}
    for n, (P, idx) in loaded.items():
        e = errors[n]
        t_rel = relative_summary([e])["t_rel"]
        label = f"{n}: t_rel {t_rel:.2f} %" if np.isfinite(t_rel) else f"{n}: ATE {_fmt(e.ate_rmse, '{:.2f}')} m"
        x, z = P[:, 0, 3], P[:, 2, 3]
        if len(P) and (x.min() < x0 or x.max() > x1 or z.min() < z0 or z.max() > z1):
            g_end = G[idx[-1] if idx is not None else len(P) - 1]
            end_err = float(np.linalg.norm(P[-1, :3, 3] - g_end[:3, 3]))
            label += f" (leaves the frame, end error {end_err:.0f} m)"
        out[n] = label
    return out


def _trajectory_figure(s: str, G: np.ndarray, loaded: dict, errors: dict, colors: dict):
    """Top view (x right, z forward; KITTI cam0 has y down), bounded by the ground truth."""
    from matplotlib.figure import Figure

    bounds = frame_bounds(G)
    labels = trajectory_labels(G, loaded, errors, bounds)
    (x0, x1), (z0, z1) = bounds
    height = float(np.clip(6.5 * (z1 - z0) / max(x1 - x0, 1e-9), 3.5, 8.0)) + 0.3 * (len(loaded) + 3) / 2 + 0.8
    fig = Figure(figsize=(7.5, height), layout="constrained")   # the figure follows the frame's aspect
    ax = fig.add_subplot()
    ax.plot(G[:, 0, 3], G[:, 2, 3], color="k", lw=2.2, label="ground truth", zorder=3)
    for n, (P, _) in loaded.items():
        ax.plot(P[:, 0, 3], P[:, 2, 3], color=colors[n], lw=1.2, label=labels[n])
        if len(P):
            ax.plot(P[-1, 0, 3], P[-1, 2, 3], "x", color=colors[n], ms=7, mew=1.8)
    ax.plot(G[0, 0, 3], G[0, 2, 3], "o", color="k", ms=7, label="start", zorder=4)
    ax.plot(G[-1, 0, 3], G[-1, 2, 3], "s", color="k", mfc="w", mew=1.8, ms=7,
            label="end (x: each method's end)", zorder=4)
    ax.set_xlim(*bounds[0])
    ax.set_ylim(*bounds[1])
    ax.set_aspect("equal", adjustable="box")
    ax.set(xlabel="x (m)", ylabel="z (m)", title=f"Sequence {s}: top view (cam0 x-z)")
    ax.grid(alpha=0.3)
    fig.legend(loc="outside lower center", ncols=2, fontsize=8)
    return fig


def scored_lengths(errs_by_method: dict[str, list[SequenceErrors]]) -> list[float]:
    """The segment lengths (m) with at least one scored segment, in any method."""
    got = set()
    for errs in errs_by_method.values():
        for e in errs:
            got.update(float(v) for v in np.unique(e.length))
    return sorted(got)


def _length_figure(errs_by_method: dict[str, list[SequenceErrors]], colors: dict, title: str):
    """t_rel and r_rel against segment length: log y, ticks only at scored lengths; a sentence
    in place of the axes when no segment exists (a drive shorter than the shortest length)."""
    from matplotlib.figure import Figure

    lengths = scored_lengths(errs_by_method)
    fig = Figure(figsize=(10, 4), layout="constrained")
    if not lengths:
        nominal = next((e.lengths for errs in errs_by_method.values() for e in errs), ())
        shortest = f"{min(nominal):g} m" if nominal else "the shortest segment length"
        fig.text(0.5, 0.5, f"{title}: no segment scored.\nThe path is shorter than {shortest}, the "
                 "shortest segment length,\nso t_rel and r_rel are undefined here; see the ATE and RPE.",
                 ha="center", va="center", fontsize=12)
        return fig
    ax_t, ax_r = fig.subplots(1, 2)
    for n, errs in errs_by_method.items():
        per = relative_summary(errs)["per_length"]
        keys = [k for k in per if per[k]["segments"] > 0]
        L = [float(k) for k in keys]
        ax_t.plot(L, [max(per[k]["t_rel"], 1e-6) for k in keys], "o-", color=colors[n], label=n)
        ax_r.plot(L, [max(per[k]["r_rel"], 1e-6) for k in keys], "o-", color=colors[n], label=n)
    ax_t.set(xlabel="path length (m)", ylabel="translation error (%, log)", title=f"{title}: translation")
    ax_r.set(xlabel="path length (m)", ylabel="rotation error (deg/100 m, log)", title=f"{title}: rotation")
    for a in (ax_t, ax_r):
        a.set_yscale("log")
        a.grid(alpha=0.3, which="both")
        a.set_xticks(lengths)
        a.set_xticklabels([f"{v:g}" for v in lengths])
        if len(lengths) == 1:
            a.set_xlim(lengths[0] - 50, lengths[0] + 50)
    ax_t.legend(fontsize=8)
    return fig
