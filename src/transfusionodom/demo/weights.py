"""Shipped weights of the demo's models (``make weights``): written from a long demo run, read by the demo.

``make weights`` runs ``tfodom demo`` with a long budget on training worlds of its own seed (not the
demo's test seed) and then ``tfodom weights --run RUN --out weights``, which calls :func:`ship`. For
every learned model of the run, ``weights/`` then holds:

- ``<model>.ckpt``: the last checkpoint without its optimiser and loop state: weights, config, IMU
  statistics, correction gate and sigma calibration, and the weights' SHA-256 (checked at load, as every
  checkpoint is: ``training.checkpoints.read_checkpoint``). At most :data:`MAX_BYTES` each;
- ``<model>_training_log.csv``: its TensorBoard scalars as ``tag,step,value`` rows;

and, once for the run, ``evaluation.md`` (the run's own report without its figures: its test worlds, seed
``seed + 1000``)
and ``manifest.json`` (seed, steps, budget, machine, commit, digests, bytes).

:func:`shipped` lists the files of a weights folder whose manifest names them; the demo predicts them
beside the models it trains (rows ":data:`SUFFIX`", e.g. ``fused_shipped``).
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import torch

from transfusionodom.errors import UserError
from transfusionodom.evaluation.report import read_scalars
from transfusionodom.experiments.recipe import LEARNED
from transfusionodom.experiments.simulate import TEST_SEED_OFFSET
from transfusionodom.fsutil import atomic_path, write_text
from transfusionodom.training.checkpoints import DIGEST_KEY, read_checkpoint

MAX_BYTES = 10_000_000               # the limit per shipped model
SUFFIX = "_shipped"
KEEP = ("state_dict", "hyper_parameters", DIGEST_KEY, "correction_gate", "calibration", "global_step", "epoch",
        "pytorch-lightning_version")
REPO_WEIGHTS = Path(__file__).resolve().parents[3] / "weights"   # a checkout's weights/ (absent when installed)


def strip_checkpoint(src: Path, dst: Path) -> tuple[int, str | None]:
    """Write ``src`` (a training checkpoint) to ``dst`` with :data:`KEEP` only; returns its size in bytes and
    the weights' digest. A result over :data:`MAX_BYTES` is refused (nothing written)."""
    ckpt = read_checkpoint(src)
    slim = {k: ckpt[k] for k in KEEP if k in ckpt}
    with atomic_path(dst) as tmp:
        torch.save(slim, tmp)
        size = Path(tmp).stat().st_size
        if size > MAX_BYTES:
            raise UserError(f"the weights of {src} take {size / 1e6:.1f} MB, over the {MAX_BYTES / 1e6:.0f} MB "
                            "a shipped model may take", dst)
    return size, slim.get(DIGEST_KEY)


def write_log(run_dir: Path, dst: Path) -> int:
    """A run's TensorBoard scalars as ``tag,step,value`` CSV rows into ``dst``; returns the row count."""
    rows = [(tag, step, value) for tag, points in sorted(read_scalars(run_dir).items()) for step, value in points]
    with atomic_path(dst) as tmp, open(tmp, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["tag", "step", "value"])
        w.writerows(rows)
    return len(rows)


def evaluation_text(report: str) -> str:
    """The run's report.md without its figure lines (the figures stay with the run, not in ``weights/``)."""
    return "".join(line for line in report.splitlines(keepends=True) if not line.startswith("!["))


def ship(run: Path, out: Path) -> dict:
    """Write the shipped weights of the demo run ``run`` (a ``tfodom demo --out`` folder) into ``out``;
    returns the manifest. A run without ``demo.json`` or without any trained model is refused."""
    run, out = Path(run), Path(out)
    state_path = run / "demo.json"
    if not state_path.is_file():
        raise UserError("not a finished demo run (no demo.json): run `tfodom demo --out RUN` first", run)
    state = json.loads(state_path.read_text())
    training = state.get("training") or {}
    models = [m for m in LEARNED if (training.get(m) or {}).get("status") == "ok"
              and (run / "runs" / m / "checkpoints" / "last.ckpt").is_file()]
    if not models:
        raise UserError("the run has no trained model to ship", run)
    out.mkdir(parents=True, exist_ok=True)
    spec = json.loads((run / "data" / "spec.json").read_text()) if (run / "data" / "spec.json").is_file() else {}
    seed = spec.get("seed")
    test = spec.get("test_seed") if spec.get("test_seed") is not None else (
        None if seed is None else int(seed) + TEST_SEED_OFFSET)
    manifest: dict = {"run": str(run.resolve()), "seed": seed, "test_seed": test,
                      "realism": spec.get("realism"), "provenance": state.get("provenance"),
                      "budget_s": state.get("budget_s"), "data": state.get("data_text"), "models": {}}
    for m in models:
        size, digest = strip_checkpoint(run / "runs" / m / "checkpoints" / "last.ckpt", out / f"{m}.ckpt")
        rows = write_log(run / "runs" / m, out / f"{m}_training_log.csv")
        manifest["models"][m] = {"file": f"{m}.ckpt", "bytes": size, "sha256": digest,
                                 "steps": training[m].get("steps"), "log_rows": rows}
    if (run / "report.md").is_file():
        write_text(out / "evaluation.md", evaluation_text((run / "report.md").read_text()))
    write_text(out / "manifest.json", json.dumps(manifest, indent=1) + "\n")
    return manifest


def shipped(folder: Path | None = None) -> dict[str, Path]:
    """``{model: path}`` of the shipped weights in ``folder`` (default: the checkout's ``weights/``) that
    its manifest names; {} when there are none. A named file that is missing is a user error."""
    folder = Path(folder) if folder is not None else REPO_WEIGHTS
    path = folder / "manifest.json"
    if not path.is_file():
        return {}
    try:
        models = json.loads(path.read_text())["models"]
    except (ValueError, KeyError, TypeError):
        raise UserError("not a weights manifest (expected {\"models\": {...}})", path) from None
    found = {}
    for m, entry in models.items():
        f = folder / str(entry.get("file", f"{m}.ckpt"))
        if not f.is_file():
            raise UserError(f"the manifest names {f.name}, which is missing", folder)
        found[m] = f
    return found
