"""``tfodom model-info --config CFG``: one JSON line describing a config's network
(:func:`transfusionodom.model.info.model_info`)."""

from __future__ import annotations

import argparse
import json
import sys

import torch

from transfusionodom.config import load_config
from transfusionodom.model.info import model_info


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", default="paper.yaml",
                        help="config YAML (a path, or a name under the packaged configs/, e.g. ablation/case7.yaml)")
    parser.add_argument("--override", "-o", action="append", default=[], metavar="KEY=VALUE",
                        help="config override, repeatable (e.g. -o model.depth=2)")
    parser.add_argument("--no-flops", action="store_true", help="skip the FLOP count (one extra forward)")


def run(args: argparse.Namespace) -> int:
    torch.set_num_threads(max(1, torch.get_num_threads()))
    cfg = load_config(args.config, args.override)
    print(json.dumps(model_info(cfg, flops=not args.no_flops)), file=sys.stdout)
    return 0
