"""Checkpoints of ``tfodom train``: config checks, reading, atomic writing.

- :func:`check_same_config` / :func:`config_differences`: a checkpoint's config against the one
  that loads it, runtime keys (:data:`RUNTIME_KEYS`: where and how the run executes) ignored.
- :func:`read_checkpoint`: ``torch.load(weights_only=True)`` with a :class:`UserError` for a bad file
  (empty, truncated, foreign, a stored config that does not load, weights changed since saved).
- :func:`weights_digest`: the SHA-256 of the weights, stored as ``weights_sha256`` at save time.
- :func:`load_weights`: weights into a module, a :class:`UserError` when they do not fit its config.
- :class:`AtomicCheckpointIO`: every checkpoint written to a temporary file and renamed onto the target.
- :class:`LastCheckpoint`: ``last.ckpt`` every N steps and after every validation, only where a
  resume is exact; :func:`newest_checkpoint`: the checkpoint ``--resume`` continues from.

Checkpoints hold only tensors and plain Python containers (the config as a dict, normalisation
statistics as lists): ``torch.load(path, weights_only=True)`` reads them.
"""

from __future__ import annotations

import errno
import hashlib
import os
from pathlib import Path
from typing import Any, Iterable

import torch
from lightning.pytorch.callbacks import Callback
from lightning.pytorch.plugins.io import TorchCheckpointIO

from transfusionodom import config as config_mod
from transfusionodom.config import Config
from transfusionodom.errors import UserError, first_line
from transfusionodom.fsutil import atomic_path, full_disk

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


def check_same_model(ckpt_cfg: dict, cfg: dict, path: object) -> None:
    """``tfodom train --init``: refuse (UserError, one line) a checkpoint whose network differs from
    ``cfg``'s (a ``model.*`` key); data, training and calibration keys may differ."""
    fa, fb = flatten(ckpt_cfg), flatten(cfg)
    defaults = flatten(config_mod.to_dict(Config()))
    diff = [k for k in sorted(set(fa) | set(fb)) if k.startswith("model.")
            and fa.get(k, defaults.get(k)) != fb.get(k, defaults.get(k))]
    if diff:
        shown = "; ".join(f"{k}: checkpoint {fa.get(k, defaults.get(k))!r} vs config {fb.get(k, defaults.get(k))!r}"
                          for k in diff[:4])
        more = f" (+{len(diff) - 4} more)" if len(diff) > 4 else ""
        raise UserError(f"--init checkpoint has another network than the config ({shown}{more}); start from a "
                        "config with its model keys, e.g. --config RUN_DIR/config.yaml", path)


DIGEST_KEY = "weights_sha256"


def weights_digest(state_dict: dict) -> str:
    """SHA-256 over every entry of a state dict: name, dtype, shape and the raw bytes of each tensor."""
    h = hashlib.sha256()
    for name in sorted(state_dict):
        t = state_dict[name]
        if isinstance(t, torch.Tensor):
            t = t.detach().cpu().contiguous()
            h.update(f"{name}\0{t.dtype}\0{tuple(t.shape)}\0".encode())
            h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
        else:
            h.update(f"{name}\0{t!r}\0".encode())
    return h.hexdigest()


def read_checkpoint(path: str | Path, check_digest: bool = True) -> dict:
    """``torch.load(weights_only=True)`` of a checkpoint, with a one-line UserError for a missing or bad
    file: unreadable, not a tfodom checkpoint, a stored config that does not load (unknown key, value
    out of range), or weights that no longer match the SHA-256 stored when it was written."""
    path = Path(path)
    if not path.is_file():
        raise UserError("checkpoint not found", path)
    if path.stat().st_size == 0:
        raise UserError("checkpoint is empty (0 bytes)", path)
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # truncated file, pickled code, not a checkpoint
        raise UserError(f"cannot read checkpoint ({first_line(exc)})", path) from None
    if (not isinstance(ckpt, dict) or not isinstance(ckpt.get("state_dict"), dict)
            or not isinstance(ckpt.get("hyper_parameters"), dict) or "config" not in ckpt["hyper_parameters"]):
        raise UserError("not a transfusionodom checkpoint (no state_dict / hyper_parameters.config)", path)
    config_mod.from_dict(ckpt["hyper_parameters"]["config"], where=str(path))  # unknown keys, ranges
    if check_digest and DIGEST_KEY in ckpt and weights_digest(ckpt["state_dict"]) != ckpt[DIGEST_KEY]:
        raise UserError("weights changed since the checkpoint was written (SHA-256 of the weights differs "
                        "from the one stored in it): the file is damaged or was edited", path)
    return ckpt


def load_weights(module: torch.nn.Module, state_dict: dict, path: object) -> None:
    """``module.load_state_dict(state_dict)``; weights that do not fit the module's config are a UserError."""
    try:
        module.load_state_dict(state_dict)
    except RuntimeError as exc:
        detail = [ln.strip() for ln in str(exc).splitlines()[1:] if ln.strip()]
        raise UserError("weights do not fit the config stored with them"
                        f" ({detail[0][:200] if detail else first_line(exc)}"
                        f"{f'; +{len(detail) - 1} more' if len(detail) > 1 else ''})", path) from None


def newest_checkpoint(run_dir: str | Path, warn=print) -> Path:
    """The checkpoint of ``run_dir/checkpoints`` that ``--resume`` continues from: the readable one with
    the most optimiser steps (``last.ckpt`` first on a tie). Found by reading the folder as it is now, so a
    run folder that was moved or copied resumes from its own files. Unreadable ones are skipped with a note."""
    ckdir = Path(run_dir) / "checkpoints"
    names = sorted(ckdir.glob("*.ckpt"), key=lambda p: (p.name != "last.ckpt", p.name)) if ckdir.is_dir() else []
    names = [p for p in names if not p.name.startswith(".")]
    best: tuple[int, Path] | None = None
    for p in names:
        try:
            step = int(read_checkpoint(p, check_digest=False).get("global_step", 0))
        except UserError as exc:
            warn(f"tfodom: warning: {exc}; not resuming from it")
            continue
        if best is None or step > best[0]:
            best = (step, p)
    if best is None:
        raise UserError("--resume: no readable checkpoint in checkpoints/ (a run killed before its first "
                        "checkpoint starts again without --resume)", run_dir)
    return best[1]


def remove_partial_writes(ckdir: str | Path) -> list[Path]:
    """Delete temporary files a killed writer left in ``ckdir`` (``.NAME.xxxx.ckpt``); returns them."""
    gone = [p for p in Path(ckdir).glob(".*.ckpt") if p.is_file()] if Path(ckdir).is_dir() else []
    for p in gone:
        p.unlink(missing_ok=True)
    return gone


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
        if isinstance(checkpoint.get("state_dict"), dict):
            checkpoint[DIGEST_KEY] = weights_digest(checkpoint["state_dict"])
        with atomic_path(path) as tmp:
            try:
                torch.save(checkpoint, tmp)
            except RuntimeError as exc:   # torch's zip writer: "file write failed" / "unexpected pos"
                if full_disk(Path(path).parent):
                    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(Path(path).parent)) from None
                raise


class LastCheckpoint(Callback):
    """``checkpoints/last.ckpt`` every ``every_n_steps`` optimiser steps, after every validation and at
    the end of training, written only where resuming from it is exact.

    Measured with Lightning 2.6 (tests/test_faults.py): a checkpoint taken on the batch that a validation
    follows resumes after that validation (skipped, the RNG it drew is missing: the losses diverge), and
    one taken in ``on_train_epoch_end`` restarts the epoch's data order. So a step save that falls on a
    batch a validation follows is taken right after the validation instead (``on_validation_end``, exact),
    and nothing is written in ``on_train_epoch_end``.
    """

    def __init__(self, path: str | Path, every_n_steps: int):
        self.path, self.every = Path(path), max(int(every_n_steps), 1)
        self._saved_step = -1
        self._pending = False

    def _save(self, trainer) -> None:
        trainer.save_checkpoint(str(self.path), weights_only=False)   # full state: --resume continues from it
        self._saved_step, self._pending = trainer.global_step, False

    @staticmethod
    def _validation_follows(trainer) -> bool:
        loop = trainer.fit_loop.epoch_loop
        try:
            return bool(trainer.enable_validation and loop._should_check_val_fx(trainer.fit_loop._data_fetcher))
        except AttributeError:  # another Lightning: assume a validation ends every epoch
            return bool(trainer.enable_validation and loop.batch_progress.is_last_batch)

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        if trainer.global_step % self.every == 0 and trainer.global_step != self._saved_step:
            if self._validation_follows(trainer):
                self._pending = True          # written after the validation
            else:
                self._save(trainer)

    def on_validation_end(self, trainer, pl_module) -> None:
        if not trainer.sanity_checking and trainer.state.fn == "fit":
            self._save(trainer)

    def on_train_end(self, trainer, pl_module) -> None:
        if trainer.global_step != self._saved_step or self._pending or not self.path.is_file():
            self._save(trainer)
