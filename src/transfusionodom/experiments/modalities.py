"""The generalisation table (paper Table "Generalization experiments on synthetic multi-modal dataset").

The paper trained each modality combination on its Gazebo dataset and reports position RMSE (m)
and attitude RMSE (deg). Here the worlds come from the project's simulator with the camera on
(RGB + depth) and every ``configs/modalities/*.yaml`` is a row. Position RMSE is the ATE RMSE
without alignment (both trajectories start at the identity), attitude RMSE the RMS of the
absolute rotation error angle over the frames; both are averaged over the test worlds.
"""

from __future__ import annotations

from pathlib import Path

from transfusionodom.experiments.cases import Case
from transfusionodom.experiments.summary import cell, markdown_table
from transfusionodom.fsutil import atomic_path

NAME = "modalities"
TITLE = "Generalisation across modalities (paper Table 'Generalization experiments')"
NEEDS_CAMERA = True
EVAL_TRAIN = False
KEEP_FRAMES = False

# (case, config, paper row, LiDAR, RGB, depth, IMU, paper position RMSE m, paper attitude RMSE deg)
ROWS = [
    ("L", "modalities/L.yaml", "LiDAR-based", 1, 0, 0, 0, 10.32, 8.19),
    ("L_rgb", "modalities/L_rgb.yaml", "L-(2)", 1, 1, 0, 0, 7.32, 6.73),
    ("L_depth", "modalities/L_depth.yaml", "L-(3)", 1, 0, 1, 0, 8.94, 7.59),
    ("L_imu", "modalities/L_imu.yaml", "L-(4)", 1, 0, 0, 1, 4.67, 2.83),
    ("rgb", "modalities/rgb.yaml", "RGB-based", 0, 1, 0, 0, 13.47, 10.76),
    ("rgb_depth", "modalities/rgb_depth.yaml", "R-(2)", 0, 1, 1, 0, 9.32, 8.17),
    ("rgb_imu", "modalities/rgb_imu.yaml", "R-(3)", 0, 1, 0, 1, 6.33, 3.72),
    ("rgb_depth_imu", "modalities/rgb_depth_imu.yaml", "R-(4)", 0, 1, 1, 1, 4.06, 2.99),
]

NOTE = ("Each row's YAML sets `data.modalities` (and nothing else of the base config); same-kind modalities are "
        "fused by SMAF, the groups by the Transformers T1..T4. Same seed, data and budget for every row. "
        "The paper's dataset is Gazebo's (VLP-16, RealSense RGB-D, IMU); ours is the project's simulator.")


def cases() -> list[Case]:
    return [Case(name, yaml, paper={"row": row, "position_rmse": pos, "attitude_rmse": att,
                                    "modalities": {"LiDAR": l, "RGB": r, "Depth": d, "IMU": i}},
                 label=row) for name, yaml, row, l, r, d, i, pos, att in ROWS]


def _tick(v) -> str:
    return "x" if v else ""


def table(records) -> str:
    header = ["case", "paper row", "LiDAR", "RGB", "Depth", "IMU", "position RMSE m (paper)",
              "attitude RMSE deg (paper)", "test t_rel %", "steps", "status"]
    rows = []
    for r in records:
        p, m = r["paper"], r["paper"]["modalities"]
        rows.append([r["case"], p["row"], _tick(m["LiDAR"]), _tick(m["RGB"]), _tick(m["Depth"]), _tick(m["IMU"]),
                     f"{cell(r, 'test', 'ate_rmse')} ({p['position_rmse']})",
                     f"{cell(r, 'test', 'attitude_rmse_deg')} ({p['attitude_rmse']})",
                     cell(r, "test", "t_rel"), str(r.get("train", {}).get("steps", "")), r["status"]])
    txt = markdown_table(header, rows)
    ok = {r["case"]: r for r in records if r["status"] == "ok"}
    notes = []
    for with_imu, without in (("L_imu", "L"), ("rgb_imu", "rgb"), ("rgb_depth_imu", "rgb_depth")):
        if with_imu in ok and without in ok:
            a, b = ok[with_imu]["test"]["all"]["ate_rmse"], ok[without]["test"]["all"]["ate_rmse"]
            notes.append(f"{with_imu} {'beats' if a < b else 'does not beat'} {without} in position RMSE "
                         f"({a:.2f} vs {b:.2f} m)")
    if notes:
        txt += "\nAdding the IMU (the paper: always helps): " + "; ".join(notes) + ".\n"
    return txt


def figures(records, out: Path) -> list[tuple[Path, str]]:
    """Bars: our position / attitude RMSE per row beside the paper's."""
    import numpy as np
    from matplotlib.figure import Figure

    if not records:
        return []
    fig = Figure(figsize=(11, 4), layout="constrained")
    axs = fig.subplots(1, 2)
    x = np.arange(len(records))
    for ax, key, pkey, unit in ((axs[0], "ate_rmse", "position_rmse", "m"),
                                (axs[1], "attitude_rmse_deg", "attitude_rmse", "deg")):
        ours = [r["test"]["all"][key] if r["status"] == "ok" else np.nan for r in records]
        paper = [r["paper"][pkey] for r in records]
        ax.bar(x - 0.2, ours, 0.4, label="ours (simulated, CPU scale)")
        ax.bar(x + 0.2, paper, 0.4, label="paper (Gazebo, 250 epochs)", alpha=0.6)
        ax.set_xticks(x, [r["case"] for r in records], rotation=30, fontsize=8)
        ax.set_ylabel(f"{'position' if unit == 'm' else 'attitude'} RMSE ({unit})")
        ax.grid(axis="y", alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle("Generalisation across modalities")
    path = Path(out) / "modalities_rmse.png"
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110)
    return [(path, "Position and attitude RMSE per modality combination, ours beside the paper's.")]
