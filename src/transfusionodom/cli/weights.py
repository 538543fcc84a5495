"""``tfodom weights --run RUN --out weights``: the shipped weights of a finished demo run
(:func:`transfusionodom.demo.weights.ship`; ``make weights`` runs the demo and then this)."""

from __future__ import annotations

import argparse
from pathlib import Path

from transfusionodom.demo.weights import MAX_BYTES, ship


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--run", required=True, help="a finished `tfodom demo --out RUN` folder")
    parser.add_argument("--out", default="weights", help="where the weights, logs and manifest go (default weights/)")


def run(args: argparse.Namespace) -> int:
    manifest = ship(Path(args.run), Path(args.out))
    for m, e in manifest["models"].items():
        print(f"{m}: {Path(args.out) / e['file']} ({e['bytes'] / 1e6:.1f} MB of at most {MAX_BYTES / 1e6:.0f}; "
              f"{e['steps']} steps; {e['log_rows']} log rows)")
    print(f"manifest: {Path(args.out) / 'manifest.json'}; evaluation of the run: {Path(args.out) / 'evaluation.md'}")
    return 0
