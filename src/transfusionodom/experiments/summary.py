"""Writing an experiment's outputs: ``<name>.json``, ``<name>.md``, ``<name>.html`` and its figures."""

from __future__ import annotations

import json
import math
from pathlib import Path

from transfusionodom.evaluation.report import Section, fmt, markdown_table, write_report
from transfusionodom.experiments.run_context import machine_line
from transfusionodom.fsutil import write_text


def json_safe(x):
    """``x`` with NaN / inf as None, Paths as strings and every key a string (for ``json.dumps``)."""
    if isinstance(x, dict):
        return {str(k): json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [json_safe(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, Path):
        return str(x)
    return x


def write_json(out: Path, name: str, records, prov, budget, base, data, split, spec, stages) -> Path:
    doc = {"experiment": name, "budget_per_case": str(budget), "budget": {"kind": budget.kind, "value": budget.value},
           "base_config": base, "data": str(data), "split": split.to_dict(),
           "simulated": spec.to_dict() if spec is not None else None, "provenance": prov,
           "stage_seconds": {k: round(v, 2) for k, v in stages.durations.items()}, "cases": records}
    return write_text(Path(out) / f"{name}.json", json.dumps(json_safe(doc), indent=1) + "\n")


def scale_text(records, budget, base, data, split, spec, prov) -> str:
    """What the numbers were measured at (the paper trained 250 epochs on KITTI with a GV100)."""
    cfg = next((r["config"] for r in records if r.get("config")), None)
    lines = [f"- Budget per case: **{budget}** of training; base config `{base}`."]
    if cfg:
        p, m = cfg["preprocess"], cfg["model"]
        lines.append(f"- Inputs {p['height']} x {p['width']}, widths {m['widths']}, LiDAR blocks "
                     f"{m['lidar_layers']}, IMU blocks {m['imu_layers']}, window {cfg['data']['window']}, "
                     f"batch {cfg['optim']['batch_size']}, lr {cfg['optim']['lr']}.")
    steps = [r["train"]["steps"] for r in records if r.get("train")]
    if steps:
        lines.append(f"- Optimiser steps per case: {min(steps)}-{max(steps)}.")
    if spec is not None:
        lines.append(f"- Data: simulated (`{data}`), {spec.n_train} training worlds of {spec.frames_train} frames, "
                     f"{spec.n_val} validation world(s) of {spec.val_frames()} frames and {spec.n_test} unseen test "
                     f"worlds (other seed) of {spec.frames_test} frames; LiDAR {spec.lidar} with {spec.columns} columns"
                     + (", camera on" if spec.camera else "") + ".")
    else:
        lines.append(f"- Data: `{data}`.")
    lines.append(f"- Split: train {', '.join(split.train)}; validation {', '.join(split.val) or '(none)'} "
                 f"(chooses the checkpoint); test {', '.join(split.test)} (reported, never used for a choice).")
    lines.append(f"- Machine: {machine_line(prov)}.")
    lines.append("- The paper trained 250 epochs on KITTI 00-08 (test 09-10) on an NVIDIA GV100: its numbers are "
                 "printed beside ours for reference only; at this scale ours are not comparable in value, "
                 "only (at best) in ordering.")
    return "\n".join(lines)


def failures_text(records) -> str:
    bad = [r for r in records if r["status"] != "ok"]
    if not bad:
        return "Every case finished."
    return "\n".join(f"- **{r['case']}** failed: `{r.get('error', '?')}`" for r in bad)


def write_all(mod, out: Path, records, prov, budget, base, data, split, spec, stages) -> list[Path]:
    out = Path(out)
    name = mod.NAME
    figs = []
    try:
        figs = mod.figures(records, out)
    except Exception as exc:  # a figure must not lose the table
        figs = []
        print(f"warning: figures of {name} failed: {exc.__class__.__name__}: {exc}")
    sections = [
        Section("Results", mod.table(records)),
        Section("Figures", "", figs),
        Section("Failed cases", failures_text(records)),
        Section("Scale and set-up", scale_text(records, budget, base, data, split, spec, prov)),
        Section("What was run", mod.NOTE + "\n\nExact configs, overrides, seeds and versions: "
                f"`{name}.json`."),
    ]
    js = write_json(out, name, records, prov, budget, base, data, split, spec, stages)
    md, html = write_report(out, mod.TITLE, sections, stem=name)
    return [md, js, html, *[p for p, _ in figs]]


def cell(rec: dict, part: str, key: str, spec: str = "{:.2f}") -> str:
    if rec.get("status") != "ok" or part not in rec:
        return "failed" if rec.get("status") != "ok" else "n/a"
    return fmt(rec[part]["all"].get(key), spec)


__all__ = ["write_json", "write_all", "cell", "markdown_table", "fmt"]
