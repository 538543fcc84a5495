"""The demo's learned models, shared by ``tfodom demo`` and ``tfodom experiment learning-curve``: their
configs (the worlds they train on: :func:`transfusionodom.experiments.simulate.default_spec`).

- :data:`LEARNED` / :data:`CONFIGS`: the fused model and the learned uni-modal baselines, and their YAMLs
  ``configs/demo/<name>.yaml`` (the small config plus the demo's training recipe; ``tfodom train
  --config configs/demo/fused.yaml`` trains one on its own).
- :func:`recipe_overrides`: what a model's ``configs/demo/`` YAMLs set, as overrides of any base config.
- :func:`learned_config`: a model's config on a base config (``--config``, default small), a split and a dataset.
"""

from __future__ import annotations

from pathlib import Path

from transfusionodom.config import CONFIG_DIR
from transfusionodom.experiments.cases import case_config, cpu_overrides, yaml_overrides

LEARNED = ("fused", "lidar_only", "imu_only")
DEMO_CONFIGS = CONFIG_DIR / "demo"
CONFIGS = {name: DEMO_CONFIGS / f"{name}.yaml" for name in LEARNED}


def recipe_overrides(name: str) -> list[str]:
    """``key=value`` overrides of everything learned model ``name``'s YAMLs in ``configs/demo/`` set
    (``lidar_only.yaml``: its own keys after those of ``fused.yaml``), to apply on any base config."""
    return yaml_overrides(CONFIGS[name], within=DEMO_CONFIGS)


def learned_config(name: str, base: str, split, data: Path, extra=()):
    """(Config, overrides used) of learned model ``name``: ``base`` + data / split + this machine's
    trainer settings + :func:`recipe_overrides` + ``extra``."""
    return case_config(base, None, split, data, [*cpu_overrides(), *recipe_overrides(name), *extra])
