"""The ablation table (paper Table "Ablation study results", cases 1-7) and the overfitting plot.

Every ``configs/ablation/case*.yaml`` is a row; where the paper's case has two readings (case 3:
two-stage or joint Transformer; cases 4 and 5: which fusion comes first) both are run and both
carry the paper's numbers of that case. Case (3) runs without the shared vertex/normal backbone,
as in the paper (which added the sharing against case 3's overfitting). Extra rows the paper has
no numbers for (``paper case`` None): case (3) with sharing, and case (6) with the learnable IMU
enlargement that Sec. III.A.2 reports as worse than interpolation. The YAMLs are written against the paper config; only the
keys they set themselves are applied to the base config (``--config``, default small).
Train columns: the training worlds predicted by the trained model; test columns: the unseen
test worlds. t_rel in %, r_rel in deg/100 m (KITTI devkit, the project's evaluator).
"""

from __future__ import annotations

import math
from pathlib import Path

from transfusionodom.experiments.cases import Case
from transfusionodom.experiments.summary import cell, markdown_table
from transfusionodom.fsutil import atomic_path

NAME = "ablation"
TITLE = "Ablation study (paper Table: ablation study results)"
NEEDS_CAMERA = False
EVAL_TRAIN = True
KEEP_FRAMES = False

# paper case -> (train t_rel %, train r_rel deg/100m, test t_rel, test r_rel)
PAPER = {1: (10.82, 8.32, 11.25, 8.95), 2: (8.24, 6.12, 8.69, 6.47), 3: (0.49, 0.62, 3.52, 4.66),
         4: (4.67, 4.89, 4.72, 4.93), 5: (3.53, 3.72, 3.75, 3.98), 6: (0.52, 0.67, 0.61, 0.71),
         7: (2.97, 2.63, 3.12, 2.88)}
# (case name, config, paper case, description)
CASES = [
    ("case1", "ablation/case1.yaml", 1, "concat + concat"),
    ("case2", "ablation/case2.yaml", 2, "SMAF + SMAF"),
    ("case3_two_stage", "ablation/case3_two_stage.yaml", 3, "Transformer + Transformer (two stages)"),
    ("case3_joint", "ablation/case3_joint.yaml", 3, "one Transformer, three token sets"),
    ("case4_concat_smaf", "ablation/case4_concat_smaf.yaml", 4, "concat (v,n) + SMAF (L,I)"),
    ("case4_smaf_concat", "ablation/case4_smaf_concat.yaml", 4, "SMAF (v,n) + concat (L,I)"),
    ("case5_concat_transformer", "ablation/case5_concat_transformer.yaml", 5, "concat (v,n) + Transformer (L,I)"),
    ("case5_transformer_concat", "ablation/case5_transformer_concat.yaml", 5, "Transformer (v,n) + concat (L,I)"),
    ("case6", "ablation/case6.yaml", 6, "TransFusionOdom: SMAF + Transformer, multi-scale"),
    ("case7", "ablation/case7.yaml", 7, "SMAF + Transformer, fixed layer-4 token grid"),
    # not paper rows (no numbers): what sharing does to case 3; the learned IMU enlargement
    ("case3_two_stage_shared", "ablation/case3_two_stage_shared.yaml", None,
     "case 3 (two stages) with the shared vertex/normal backbone"),
    ("case3_joint_shared", "ablation/case3_joint_shared.yaml", None,
     "case 3 (joint) with the shared vertex/normal backbone"),
    ("imu_learned", "ablation/imu_learned.yaml", None,
     "TransFusionOdom, IMU image enlarged by a learned layer (paper: interpolation is better)"),
]
NO_PAPER = (None, None, None, None)

NOTE = ("Each case trains from scratch with the same seed, data and budget; the checkpoint is the one with "
        "the lowest validation t_rel (validation worlds), else the last. Paper cases 3, 4 and 5 are ambiguous "
        "about order / token sets, so both readings are rows. Overfitting shows as a validation loss that rises "
        "while the training loss falls (paper Fig. 'overfitting').")


def cases() -> list[Case]:
    out = []
    for name, yaml, k, desc in CASES:
        tr_t, tr_r, te_t, te_r = PAPER.get(k, NO_PAPER)
        out.append(Case(name, yaml, paper={"case": k, "train_t_rel": tr_t, "train_r_rel": tr_r,
                                           "test_t_rel": te_t, "test_r_rel": te_r},
                        label=f"({k}) {desc}" if k is not None else f"(extra) {desc}"))
    return out


def table(records) -> str:
    header = ["case", "fusion", "train t_rel % (paper)", "train r_rel (paper)", "test t_rel % (paper)",
              "test r_rel (paper)", "steps", "status"]
    rows = []
    for r in records:
        p = r["paper"]
        rows.append([r["case"], r["label"],
                     f"{cell(r, 'train_metrics', 't_rel')} ({_paper(p['train_t_rel'])})",
                     f"{cell(r, 'train_metrics', 'r_rel')} ({_paper(p['train_r_rel'])})",
                     f"{cell(r, 'test', 't_rel')} ({_paper(p['test_t_rel'])})",
                     f"{cell(r, 'test', 'r_rel')} ({_paper(p['test_r_rel'])})",
                     str(r.get("train", {}).get("steps", "")), r["status"]])
    txt = markdown_table(header, rows)
    ok = [r for r in records if r["status"] == "ok" and math.isfinite(_finite(r["test"]["all"]["t_rel"]))]
    if ok:
        best = min(ok, key=lambda r: _finite(r["test"]["all"]["t_rel"]))
        txt += (f"\nLowest test t_rel here: **{best['case']}**. The paper's best on test is case (6), "
                "TransFusionOdom (0.61 % / 0.71).\n")
    return txt


def _paper(v) -> str:
    """A paper number as printed beside ours; an extra row has none."""
    return "-" if v is None else str(v)


def _finite(v) -> float:
    return v if v is not None and math.isfinite(v) else math.inf


def _curve(rec, *tags):
    c = rec.get("curves", {})
    for t in tags:
        if c.get(t):
            return c[t]
    return []


def figures(records, out: Path) -> list[tuple[Path, str]]:
    """One panel per case: training loss (per step, and per epoch) and validation loss per epoch."""
    from matplotlib.figure import Figure

    recs = [r for r in records if r.get("curves")]
    if not recs:
        return []
    n = len(recs)
    cols = min(4, n)
    rows = (n + cols - 1) // cols
    fig = Figure(figsize=(4.2 * cols, 3.2 * rows), layout="constrained")
    axs = fig.subplots(rows, cols, squeeze=False)
    for ax, r in zip(axs.flat, recs):
        tr = _curve(r, "train/loss_step")
        tre = _curve(r, "train/loss_epoch")
        va = _curve(r, "val/loss", "val/loss_epoch")
        if tr:
            s, v = zip(*tr)
            ax.plot(s, v, color="C0", lw=0.7, alpha=0.6, label="train (step)")
        if tre:
            s, v = zip(*tre)
            ax.plot(s, v, "o-", color="C0", ms=3, label="train (epoch)")
        if va:
            s, v = zip(*va)
            ax.plot(s, v, "s--", color="C3", ms=3, label="validation")
        ax.set_title(f"{r['case']} [{r['status']}]", fontsize=9)
        ax.set_xlabel("step", fontsize=8)
        ax.set_ylabel("loss", fontsize=8)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6)
    for ax in list(axs.flat)[n:]:
        ax.set_visible(False)
    fig.suptitle("Training vs validation loss per ablation case (overfitting check)")
    path = Path(out) / "ablation_overfitting.png"
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=100)
    return [(path, "Training and validation loss per case: a validation loss that rises while the training "
                   "loss falls is overfitting (paper: case 3).")]
