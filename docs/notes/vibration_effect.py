"""The body vibration's effect on the ICP alone, KISS-ICP and a demo run's learned models, on one world
simulated twice (without and with ``--vibration``). Used by notes/2026-12-22-reference-noise-and-compiled-stream.md.

    .venv/bin/python docs/notes/vibration_effect.py RUN_DIR WORK_DIR [SEED] [SEQ]

RUN_DIR: a ``tfodom demo --out`` folder (its runs/fused and runs/lidar_only checkpoints); WORK_DIR: where the two
worlds (600 frames, 512 columns; default seed 7363, world 17) and the predictions go. Prints t_rel % (KITTI
lengths 100-500 m) and the RPE rotation (deg, RMSE per frame) per method and world.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from transfusionodom.evaluation.evaluate import evaluate_dirs
from transfusionodom.experiments.cases import predict_case

VENV = Path(sys.executable).parent


def main(run: Path, work: Path, seed: str = "7363", seq: str = "17") -> None:
    rows = []
    for name, extra in (("without", []), ("with --vibration", ["--vibration"])):
        data = work / ("vib" if extra else "novib")
        if not (data / "dataset.json").is_file():
            subprocess.run([str(VENV / "tfodom"), "simulate", "--out", str(data), "--seqs", seq, "--frames", "600",
                            "--seed", seed, "--columns", "512", *extra], check=True)
        pred = work / f"pred_{data.name}"
        preds = {}
        for model, prior in (("fused", "fused: priors alone"), ("lidar_only", "LiDAR-only: ICP alone")):
            ck = run / "runs" / model / "checkpoints" / "last.ckpt"
            preds[model] = predict_case(ck, data, [seq], pred / model, priors_out=pred / f"{model}_prior")
            preds[prior] = pred / f"{model}_prior"
        kiss = pred / "kiss-icp"
        if not (kiss / f"{seq}.txt").is_file():
            subprocess.run([str(VENV / "tfodom"), "baseline", "kiss-icp", "--data", str(data), "--seqs", seq,
                            "--out", str(kiss), "--threads", "1"], check=True)
        preds["KISS-ICP"] = kiss
        res = evaluate_dirs(data / "poses", preds, [seq], lengths=(100, 200, 300, 400, 500), plots=False)
        for method, r in res["methods"].items():
            a = r["all"]
            rows.append(f"| {name} | {method} | {a['t_rel']:.3f} | {a['rpe_rot_rmse_deg']:.4f} |")
    print("| world | method | t_rel % | RPE rot deg |\n|---|---|---:|---:|\n" + "\n".join(rows))


if __name__ == "__main__":
    main(Path(sys.argv[1]), Path(sys.argv[2]), *sys.argv[3:5])
