"""Sparse-IMU gains on 10 Hz worlds: a demo run's models with and without them, their priors alone,
and KISS-ICP, on simulated worlds whose IMU gives one OXTS sample a scan.

    .venv/bin/python docs/notes/sparse_imu_eval.py RUN_DIR WORLD_DIR [WORLD_DIR ...]

RUN_DIR is a ``tfodom demo --out`` folder (its runs/fused and runs/lidar_only checkpoints); each WORLD_DIR
a ``tfodom simulate --imu-rate 10`` dataset. Prints t_rel (%) and RPE rotation (deg, RMSE per frame)
per world and method. KISS-ICP comes from WORLD_DIR_kiss when that folder exists
(``tfodom baseline kiss-icp --data WORLD_DIR --out WORLD_DIR_kiss``).
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

from transfusionodom.evaluation.evaluate import evaluate_dirs
from transfusionodom.inference.checkpoint import load_module
from transfusionodom.inference.imu_rate import use_imu_regime
from transfusionodom.inference.predict import predict_dataset
from transfusionodom.inference.runner import model_pair_fn
from transfusionodom.io.sources import list_sequences


def predict(ckpt: Path, data: Path, out: Path, sparse: bool, priors_only: bool) -> Path:
    module = load_module(ckpt)
    seqs = list_sequences(module.cfg.data.source, data)
    use_imu_regime(module, data, seqs, quiet=True)
    if not sparse:
        module.model.head.sparse_imu = False
    fn = model_pair_fn(module, priors_only=priors_only)
    predict_dataset(module.cfg, module.hparams.get("norm_stats") or {}, data, seqs, out, fn, progress=False,
                    cache=str(out.parent / "cache"))
    return out


def main(run: Path, worlds: list[Path]) -> None:
    ck = {m: run / "runs" / m / "checkpoints" / "last.ckpt" for m in ("fused", "lidar_only")}
    cases = {"fused, sparse-IMU gains": ("fused", True, False),
             "fused, 100 Hz gains": ("fused", False, False),
             "fused priors alone, sparse-IMU gains": ("fused", True, True),
             "fused priors alone, 100 Hz gains": ("fused", False, True),
             "LiDAR-only": ("lidar_only", True, False),
             "LiDAR-only: ICP alone": ("lidar_only", True, True)}
    print("| world | method | t_rel % | RPE rot deg |\n|---|---|---:|---:|")
    for w in worlds:
        with tempfile.TemporaryDirectory() as tmp:
            preds = {name: predict(ck[m], w, Path(tmp) / f"p{i}", s, p) for i, (name, (m, s, p)) in enumerate(cases.items())}
            kiss = Path(str(w) + "_kiss")
            if kiss.is_dir():
                preds["KISS-ICP"] = kiss
            res = evaluate_dirs(w / "poses", preds, lengths=(50, 100, 150), plots=False)
        for name, r in res["methods"].items():
            a = r["all"]
            print(f"| {w.name} | {name} | {a['t_rel']:.3f} | {a['rpe_rot_rmse_deg']:.4f} |", flush=True)


if __name__ == "__main__":
    main(Path(sys.argv[1]), [Path(a) for a in sys.argv[2:]])
