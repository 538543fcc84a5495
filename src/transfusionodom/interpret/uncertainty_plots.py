"""The figures of ``tfodom uncertainty`` (:mod:`.uncertainty`): per-axis error against the predicted
+-1 sigma band, expected vs observed coverage, the reliability diagram (calibrated vs raw sigmas) and
the trajectory error against the predicted drift envelope."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from transfusionodom.axes import AXES
from transfusionodom.fsutil import atomic_path

UNITS = ("m", "m", "m", "deg", "deg", "deg")     # of the plotted errors (the angles in degrees)


def plot_errors(times: np.ndarray, errors: np.ndarray, sigmas: np.ndarray, title: str):
    """Six panels: error per axis over time with the +-1 sigma band. Returns the figure."""
    import matplotlib.pyplot as plt

    fig, axs = plt.subplots(3, 2, figsize=(12, 8), sharex=True)
    for j, name in enumerate(AXES):
        ax = axs[j % 3, j // 3]
        scale = 180.0 / np.pi if j >= 3 else 1.0
        ax.fill_between(times, -sigmas[:, j] * scale, sigmas[:, j] * scale, color="tab:orange",
                        alpha=0.35, lw=0, label="predicted ±1σ")
        ax.plot(times, errors[:, j] * scale, color="tab:blue", lw=0.9, label="error (pred − GT)")
        ax.axhline(0.0, color="k", lw=0.5)
        inside = float(np.mean(np.abs(errors[:, j]) <= sigmas[:, j])) * 100 if len(errors) else float("nan")
        ax.set_title(f"{name}  ({inside:.0f} % inside 1σ)")
        ax.set_ylabel(f"{name} error [{UNITS[j]}]")
        ax.grid(alpha=0.3)
    for ax in axs[-1]:
        ax.set_xlabel("time [s]")
    axs[0, 0].legend(loc="upper right", fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    return fig


def plot_calibration(cal: dict, title: str):
    """Left: fraction inside k sigma per axis vs the Gaussian; right: NLL per axis."""
    import matplotlib.pyplot as plt

    axes = [a for a in cal["axes"]]
    levels = cal["levels"]
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(13, 5), gridspec_kw={"width_ratios": [2, 1]})
    x = np.arange(len(axes))
    w = 0.8 / len(levels)
    colors = ["tab:blue", "tab:green", "tab:purple"]
    for i, k in enumerate(levels):
        vals = [100 * cal["inside"][a][str(k)] for a in axes]
        a1.bar(x + (i - (len(levels) - 1) / 2) * w, vals, w, color=colors[i % 3], label=f"inside {k}σ")
        a1.axhline(100 * cal["expected"][str(k)], color=colors[i % 3], ls="--", lw=1,
                   label=f"Gaussian {100 * cal['expected'][str(k)]:.1f} %")
    a1.set_xticks(x, axes)
    a1.set_ylim(0, 105)
    a1.set_ylabel("errors inside k·σ [%]")
    a1.set_title(f"coverage (n = {cal['n']} pairs)")
    a1.legend(fontsize=7, ncol=6, loc="upper center", bbox_to_anchor=(0.5, -0.08))
    a1.grid(axis="y", alpha=0.3)
    nll = [cal["nll"][a] for a in axes]
    a2.bar(x, nll, color="tab:red")
    a2.set_xticks(x, axes)
    a2.set_ylabel("mean Gaussian NLL [nats] (lower is better)")
    a2.set_title(f"negative log-likelihood (all: {cal['nll']['all']:.2f})")
    a2.grid(axis="y", alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    return fig


def plot_reliability(cal: dict, raw: dict | None, title: str):
    """Continuous reliability diagram per axis: observed vs expected coverage, calibrated (solid)
    and raw (dashed); the diagonal is perfect calibration."""
    import matplotlib.pyplot as plt

    fig, axs = plt.subplots(2, 3, figsize=(12, 7), sharex=True, sharey=True)
    p = np.asarray(cal["reliability"]["p"])
    for j, name in enumerate(cal["axes"]):
        ax = axs[j // 3, j % 3]
        ax.plot([0, 1], [0, 1], color="k", lw=0.7, ls=":", label="perfect")
        ax.plot(p, cal["reliability"][name], color="tab:blue", marker=".", label="calibrated")
        if raw is not None:
            ax.plot(p, raw["reliability"][name], color="tab:red", ls="--", marker=".", label="raw")
        ax.set_title(f"{name}: NLL {cal['nll'][name]:.2f}" + (f" (raw {raw['nll'][name]:.2f})" if raw else ""))
        ax.grid(alpha=0.3)
    for ax in axs[-1]:
        ax.set_xlabel("expected coverage p")
    for ax in axs[:, 0]:
        ax.set_ylabel("observed coverage")
    axs[0, 0].legend(fontsize=8, loc="upper left")
    fig.suptitle(title)
    fig.tight_layout()
    return fig


def plot_drift(drift: dict, title: str):
    """Position error of the chained trajectory against distance, with the predicted envelope."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.5))
    d, e, env = (np.asarray(drift[k]) for k in ("distance_m", "error_m", "envelope_m"))
    ax.fill_between(d, 0, 2 * env, color="tab:orange", alpha=0.2, lw=0, label="2x predicted RMS drift")
    ax.plot(d, env, color="tab:orange", label="predicted RMS drift sqrt(tr Σp)")
    ax.plot(d, e, color="tab:blue", label="position error |p_pred − p_gt|")
    ax.set_xlabel("distance travelled [m]")
    ax.set_ylabel("[m]")
    ax.set_title(f"{title}: error inside 1x / 2x envelope on {100 * drift['inside_1x']:.0f} / "
                 f"{100 * drift['inside_2x']:.0f} % of frames")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper left")
    fig.tight_layout()
    return fig


def save_figure(fig, path: Path, pdf: bool = False) -> list[Path]:
    """Save ``fig`` as PNG (and PDF) atomically, close it; return the paths written."""
    import matplotlib.pyplot as plt

    written = []
    for suffix in (".png", ".pdf") if pdf else (".png",):
        target = path.with_suffix(suffix)
        with atomic_path(target) as tmp:
            fig.savefig(tmp, dpi=120)
        written.append(target)
    plt.close(fig)
    return written
