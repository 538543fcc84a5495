"""Checkpoints of ``tfodom train``: config checks, reading, atomic writing.

- :func:`check_same_config` / :func:`config_differences`: a checkpoint's config against the one
  that loads it, runtime keys (:data:`RUNTIME_KEYS`: where and how the run executes) ignored.
- :func:`read_checkpoint`: ``torch.load(weights_only=True)`` with a :class:`UserError` for a bad file.
- :class:`AtomicCheckpointIO`: every checkpoint written to a temporary file and renamed onto the target.

Checkpoints hold only tensors and plain Python containers (the config as a dict, normalisation
statistics as lists): ``torch.load(path, weights_only=True)`` reads them.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Iterable

import torch
from lightning.pytorch.plugins.io import TorchCheckpointIO

from transfusionodom import config as config_mod
from transfusionodom.config import Config
from transfusionodom.errors import UserError
from transfusionodom.fsutil import atomic_path

# Config keys that may differ between a checkpoint and the config that loads it: where and how
# the run executes, not what is learned.
RUNTIME_KEYS = ("trainer.", "data.root", "data.cache", "data.imu_root", "data.num_workers")


# --------------------------------------------------------------------------- config / checkpoints


def flatten(d: dict, prefix: str = "") -> dict[str, Any]:
    """Nested dict -> {"a.b.c": value}."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flatten(v, key + "."))
        else:
            out[key] = v
    return out


def config_differences(a: dict, b: dict, ignore: Iterable[str] = RUNTIME_KEYS) -> list[str]:
    """Keys (dotted) whose values differ between two config dicts, runtime keys ignored.

    A key present in only one of them (a config key added to tfodom after a checkpoint was
    written) counts as equal when the other side holds that key's default value.
    """
    fa, fb = flatten(a), flatten(b)
    defaults = flatten(config_mod.to_dict(Config()))
    ignore = tuple(ignore)
    keys = sorted(set(fa) | set(fb))
    out = []
    for k in keys:
        if k.startswith(ignore):
            continue
        va, vb = fa.get(k, defaults.get(k, "<missing>")), fb.get(k, defaults.get(k, "<missing>"))
        if va != vb:
            out.append(k)
    return out


def check_same_config(ckpt_cfg: dict, cfg: dict, path: object) -> None:
    """Refuse (UserError) a checkpoint whose config differs from ``cfg`` in a non-runtime key."""
    diff = config_differences(ckpt_cfg, cfg)
    if diff:
        fa, fb = flatten(ckpt_cfg), flatten(cfg)
        shown = "; ".join(f"{k}: checkpoint {fa.get(k, '<missing>')!r} vs config {fb.get(k, '<missing>')!r}"
                          for k in diff[:8])
        more = f" (+{len(diff) - 8} more)" if len(diff) > 8 else ""
        raise UserError(f"checkpoint was trained with another config; differing keys: {shown}{more}", path)


def read_checkpoint(path: str | Path) -> dict:
    """``torch.load(weights_only=True)`` of a checkpoint, with a UserError for a missing/bad file."""
    path = Path(path)
    if not path.is_file():
        raise UserError("checkpoint not found", path)
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # truncated file, pickled code, not a checkpoint
        raise UserError(f"cannot read checkpoint ({exc.__class__.__name__}: {str(exc).splitlines()[0][:200]})",
                        path) from None
    if "state_dict" not in ckpt or "config" not in ckpt.get("hyper_parameters", {}):
        raise UserError("not a transfusionodom checkpoint (no state_dict / hyper_parameters.config)", path)
    return ckpt


class AtomicCheckpointIO(TorchCheckpointIO):
    """Checkpoints written to a temporary file beside the target and renamed onto it.

    Lightning 2.6's ``_atomic_save`` writes through an fsspec transaction whose temporary file
    lives in the system temp folder and is *moved* (a copy when /tmp is another file system), so
    a kill can leave a truncated ``last.ckpt``. Here the rename is on the same file system and
    therefore atomic.
    """

    def save_checkpoint(self, checkpoint: dict, path, storage_options=None) -> None:
        if storage_options is not None:
            raise TypeError("AtomicCheckpointIO takes no storage_options")
        with atomic_path(path) as tmp:
            torch.save(checkpoint, tmp)
