"""Rotation representations x distance (paper Table "All combinations" and Fig. 9 box plot).

The 16 combinations of the paper's table (numbered as there: 1-4 both the same, then each mixed
pair and its opposite) x L1 / L2 = 32 cases, set with ``loss.f2f_rotation``, ``loss.f2g_rotation``
and ``loss.distance`` on the base config. Score: the frame-to-frame rotation error (deg) of every
pair of the test worlds; the five combinations with the lowest mean are drawn as box plots (Fig. 9).
The paper reports no numbers, only the winner: Euler (f2f) + se3 (f2g) with L2 (its combination 9).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from transfusionodom.experiments.cases import Case
from transfusionodom.experiments.summary import cell, markdown_table
from transfusionodom.fsutil import atomic_path

NAME = "rotation"
TITLE = "Rotation representation and distance (paper Table 'All combinations', Fig. 9)"
NEEDS_CAMERA = False
EVAL_TRAIN = False
KEEP_FRAMES = True

_SHORT = {"euler": "Euler", "axis_angle": "Axis-angle", "quaternion": "Quaternion", "se3": "se3"}


def combinations() -> list[tuple[int, str, str]]:
    """(paper number, f2f representation, f2g representation), numbered as the paper's table."""
    reps = ["euler", "axis_angle", "quaternion", "se3"]
    out = [(k + 1, r, r) for k, r in enumerate(reps)]
    n = 5
    for i in range(4):
        for j in range(i + 1, 4):
            out.append((n, reps[i], reps[j]))
            out.append((n + 1, reps[j], reps[i]))
            n += 2
    return out


NOTE = ("Every case is the base config with `loss.f2f_rotation`, `loss.f2g_rotation` and `loss.distance` set; "
        "same seed, data and budget. The ranking uses the test worlds, as the paper's Fig. 9 does; nothing "
        "else in the project is chosen from it (the default stays the paper's Euler + se3 + L2).")


def cases() -> list[Case]:
    out = []
    for num, f2f, f2g in combinations():
        for dist in ("l1", "l2"):
            winner = num == 9 and dist == "l2"
            out.append(Case(f"c{num:02d}_{dist}", None,
                            overrides=[f"loss.f2f_rotation={f2f}", f"loss.f2g_rotation={f2g}", f"loss.distance={dist}"],
                            paper={"combination": num, "f2f": f2f, "f2g": f2g, "distance": dist,
                                   "paper_best": winner},
                            label=f"{num}: {_SHORT[f2f]} (f2f) + {_SHORT[f2g]} (f2g), {dist.upper()}"))
    return out


def _frames(r) -> np.ndarray:
    return np.asarray(r.get("rot_err_deg") or [], dtype=float)


def ranked(records) -> list[dict]:
    ok = [r for r in records if r["status"] == "ok" and len(_frames(r))]
    return sorted(ok, key=lambda r: float(np.mean(_frames(r))))


def table(records) -> str:
    order = {r["case"]: k + 1 for k, r in enumerate(ranked(records))}
    header = ["case", "combination", "mean rot. err (deg/frame)", "median", "test r_rel (deg/100m)",
              "test t_rel %", "rank", "status"]
    rows = []
    for r in records:
        e = _frames(r)
        mean = f"{e.mean():.4f}" if len(e) else ("failed" if r["status"] != "ok" else "n/a")
        med = f"{np.median(e):.4f}" if len(e) else ""
        rows.append([r["case"], r["label"] + (" (paper's best)" if r["paper"].get("paper_best") else ""), mean, med,
                     cell(r, "test", "r_rel"), cell(r, "test", "t_rel"), str(order.get(r["case"], "")), r["status"]])
    txt = markdown_table(header, rows)
    top = ranked(records)[:5]
    if top:
        txt += "\nBest five here: " + ", ".join(f"**{r['case']}**" for r in top) + \
               ". The paper's best: combination 9 with L2 (Euler f2f + se3 f2g).\n"
        l1 = [float(np.mean(_frames(r))) for r in ranked(records) if r["paper"]["distance"] == "l1"]
        l2 = [float(np.mean(_frames(r))) for r in ranked(records) if r["paper"]["distance"] == "l2"]
        if l1 and l2:
            txt += (f"\nMean over combinations: L1 {np.mean(l1):.4f}, L2 {np.mean(l2):.4f} deg/frame "
                    f"(paper: L2 better in most combinations).\n")
    return txt


def figures(records, out: Path) -> list[tuple[Path, str]]:
    from matplotlib.figure import Figure

    top = ranked(records)[:5]
    if not top:
        return []
    fig = Figure(figsize=(8, 4.5), layout="constrained")
    ax = fig.add_subplot()
    ax.boxplot([_frames(r) for r in top], showmeans=True)
    ax.set_xticks(range(1, len(top) + 1), [r["label"].replace(" + ", "\n+ ").replace(", ", "\n") for r in top],
                  fontsize=7)
    ax.set_ylabel("frame-to-frame rotation error (deg)")
    ax.set_title("Top-5 rotation representation x distance (test worlds), cf. paper Fig. 9")
    ax.grid(axis="y", alpha=0.3)
    path = Path(out) / "rotation_boxplot.png"
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110)
    return [(path, "Per-frame rotation error of the five best combinations (box: quartiles, triangle: mean).")]


__all__ = ["NAME", "cases", "combinations", "table", "figures"]
