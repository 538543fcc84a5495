"""The evaluation's figures (``OUT_DIR/plots/*.png`` of ``tfodom evaluate``), from trajectories and their errors.

Per sequence: the top view (x-z, cam0) of every method against the ground truth, t_rel / r_rel
against the segment length, the frame-to-frame RPE; and the pooled errors against segment length.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from transfusionodom.evaluation.metrics import RAD2DEG, SequenceErrors, relative_summary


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
        # Top view: x right, z forward (KITTI cam0: y points down).
        fig = Figure(figsize=(7, 6.5), layout="constrained")
        ax = fig.add_subplot()
        ax.plot(G[:, 0, 3], G[:, 2, 3], color="k", lw=2, label="ground truth")
        for n in names:
            P, idx = loaded[n][s]
            ax.plot(P[:, 0, 3], P[:, 2, 3], color=colors[n], lw=1.2, label=n)
        ax.plot(G[0, 0, 3], G[0, 2, 3], "ko", ms=6, label="start")
        ax.set_aspect("equal", adjustable="datalim")
        ax.set(xlabel="x (m)", ylabel="z (m)", title=f"Sequence {s}: top view (cam0 x-z)")
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize=8)
        save(fig, f"{s}_trajectory.png")

        save(_length_figure({n: [errors[n][s]] for n in names}, colors, f"Sequence {s}"),
             f"{s}_errors_vs_length.png")

        fig = Figure(figsize=(9, 5), layout="constrained")
        ax_t, ax_r = fig.subplots(2, 1, sharex=True)
        for n in names:
            e = errors[n][s]
            for a, v in ((ax_t, e.rpe_trans), (ax_r, e.rpe_rot * RAD2DEG)):
                a.plot(e.rpe_frame, v, color=colors[n], lw=0.6, alpha=0.35)
                a.plot(e.rpe_frame, _running_mean(v, 25), color=colors[n], lw=1.6, label=f"{n} (mean of 25)")
        ax_t.set(ylabel="translation (m)", title=f"Sequence {s}: frame-to-frame RPE")
        ax_r.set(ylabel="rotation (deg)", xlabel="frame i (pair i -> i+1)")
        for a in (ax_t, ax_r):
            a.grid(alpha=0.3)
        ax_t.legend(loc="upper right", fontsize=8)
        save(fig, f"{s}_rpe.png")

    save(_length_figure({n: list(errors[n].values()) for n in names}, colors,
                        f"All sequences ({', '.join(gts)})"), "all_errors_vs_length.png")
    return written


def _running_mean(v: np.ndarray, k: int) -> np.ndarray:
    """Centred running mean over ``k`` samples (shorter at the ends), same length as ``v``."""
    if len(v) == 0:
        return v
    c = np.concatenate([[0.0], np.cumsum(v)])
    i = np.arange(len(v))
    lo, hi = np.maximum(i - k // 2, 0), np.minimum(i + k // 2 + 1, len(v))
    return (c[hi] - c[lo]) / (hi - lo)


def _length_figure(errs_by_method: dict[str, list[SequenceErrors]], colors: dict, title: str):
    from matplotlib.figure import Figure

    fig = Figure(figsize=(10, 4), layout="constrained")
    ax_t, ax_r = fig.subplots(1, 2)
    for n, errs in errs_by_method.items():
        per = relative_summary(errs)["per_length"]
        L = [float(k) for k in per]
        t = [per[k]["t_rel"] for k in per]
        r = [per[k]["r_rel"] for k in per]
        ax_t.plot(L, t, "o-", color=colors[n], label=n)
        ax_r.plot(L, r, "o-", color=colors[n], label=n)
    ax_t.set(xlabel="path length (m)", ylabel="translation error (%)", title=f"{title}: translation")
    ax_r.set(xlabel="path length (m)", ylabel="rotation error (deg/100 m)", title=f"{title}: rotation")
    lengths = next(iter(errs_by_method.values()))[0].lengths if errs_by_method else ()
    for a in (ax_t, ax_r):
        a.grid(alpha=0.3)
        a.set_ylim(bottom=0)
        if lengths:
            a.set_xticks(lengths)
    ax_t.legend(fontsize=8)
    return fig
