"""Ranges and agreements of config values, checked when a config is loaded (:func:`check_values`).

Every rule names its key, the value found and what is allowed, in one line (a :class:`UserError`):
``optim.lr=-1.0 is out of range: must be a finite number > 0``. The config file, an override and
the config stored in a checkpoint all pass through here (:func:`transfusionodom.config.validate`).
"""

from __future__ import annotations

import math
import re

from transfusionodom.errors import UserError

# (section, key) -> (lower bound, lower inclusive, upper bound, upper inclusive); None: unbounded
_RANGES: dict[tuple[str, str], tuple] = {
    ("data", "window"): (1, True, None, False),
    ("data", "stride"): (1, True, None, False),
    ("data", "imu_dropout"): (0.0, True, 1.0, False),
    ("data", "num_workers"): (0, True, None, False),
    ("preprocess", "height"): (1, True, None, False),
    ("preprocess", "width"): (1, True, None, False),
    ("preprocess", "fov_up"): (-90.0, True, 90.0, True),
    ("preprocess", "fov_down"): (-90.0, True, 90.0, True),
    ("preprocess", "min_range"): (0.0, True, None, False),
    ("preprocess", "max_range"): (0.0, False, None, False),
    ("preprocess", "imu_gamma"): (2, True, None, False),
    ("preprocess", "savgol_window"): (1, True, None, False),
    ("preprocess", "savgol_order"): (0, True, None, False),
    ("preprocess", "imu_height"): (0, True, None, False),
    ("preprocess", "imu_width"): (0, True, None, False),
    ("preprocess", "image_height"): (0, True, None, False),
    ("preprocess", "image_width"): (0, True, None, False),
    ("model", "stem_width"): (1, True, None, False),
    ("model", "heads"): (1, True, None, False),
    ("model", "depth"): (1, True, None, False),
    ("model", "mlp_ratio"): (0.0, False, None, False),
    ("model", "dropout"): (0.0, True, 1.0, False),
    ("model", "head_width"): (1, True, None, False),
    ("loss", "beta"): (0.0, True, None, False),
    ("loss", "f2g_weight"): (0.0, True, None, False),
    ("loss", "log_var_min"): (None, False, None, False),
    ("loss", "log_var_max"): (None, False, None, False),
    ("loss", "nll_beta"): (0.0, True, 1.0, True),
    ("optim", "lr"): (0.0, False, None, False),
    ("optim", "weight_decay"): (0.0, True, None, False),
    ("optim", "warmup_steps"): (0, True, None, False),
    ("optim", "batch_size"): (1, True, None, False),
    ("optim", "grad_clip"): (0.0, True, None, False),
    ("optim", "ema_decay"): (0.0, True, 1.0, False),
    ("calibration", "turn_pairs"): (0, True, None, False),
    ("calibration", "train_worlds"): (0, True, None, False),
    ("calibration", "bin_quantile"): (0.0, True, 1.0, False),
    ("trainer", "num_nodes"): (1, True, None, False),
    ("trainer", "max_epochs"): (-1, True, None, False),
    ("trainer", "max_steps"): (-1, True, None, False),
    ("trainer", "log_every_n_steps"): (1, True, None, False),
    ("trainer", "check_val_every_n_epoch"): (1, True, None, False),
    ("trainer", "checkpoint_every_n_steps"): (1, True, None, False),
}
_CHOICES_MORE = {
    ("optim", "optimizer"): ("adamw",),
    ("optim", "scheduler"): ("cosine", "none"),
    ("preprocess", "imu_channels"): (1, 3),
    ("trainer", "accelerator"): ("auto", "cpu", "gpu", "cuda", "mps", "tpu", "hpu"),
}
_MAX_TIME = re.compile(r"^\d+:\d{1,2}:\d{1,2}:\d{1,2}$")


def _range_text(lo, lo_in, hi, hi_in) -> str:
    parts = []
    if lo is not None:
        parts.append(f"{'>=' if lo_in else '>'} {lo}")
    if hi is not None:
        parts.append(f"{'<=' if hi_in else '<'} {hi}")
    return " and ".join(parts)


def _fail(key: str, value, allowed: str, where: str):
    raise UserError(f"{key}={value!r} is out of range: must be {allowed}", where)


def _in_range(value, lo, lo_in, hi, hi_in) -> bool:
    if lo is not None and (value < lo or (value == lo and not lo_in)):
        return False
    return not (hi is not None and (value > hi or (value == hi and not hi_in)))


def check_values(cfg, where: str = "config") -> None:
    """Refuse (UserError, one line) a value outside its range or keys that disagree."""
    for (sec, key), (lo, lo_in, hi, hi_in) in _RANGES.items():
        value = getattr(getattr(cfg, sec), key)
        name = f"{sec}.{key}"
        kind = "a finite number" if isinstance(value, float) else "an integer"
        bounds = _range_text(lo, lo_in, hi, hi_in)
        if (isinstance(value, float) and not math.isfinite(value)) or not _in_range(value, lo, lo_in, hi, hi_in):
            _fail(name, value, f"{kind} {bounds}".strip(), where)
    for (sec, key), choices in _CHOICES_MORE.items():
        value = getattr(getattr(cfg, sec), key)
        if value not in choices:
            raise UserError(f"{sec}.{key}={value!r} is not one of {', '.join(map(str, choices))}", where)
    _check_agreement(cfg, where)
    _check_trainer(cfg.trainer, where)


def _check_agreement(cfg, where: str) -> None:
    p, m, lo = cfg.preprocess, cfg.model, cfg.loss
    if p.fov_up <= p.fov_down:
        _fail("preprocess.fov_up", p.fov_up, f"> preprocess.fov_down={p.fov_down!r}", where)
    if p.max_range <= p.min_range:
        _fail("preprocess.max_range", p.max_range, f"> preprocess.min_range={p.min_range!r}", where)
    if p.savgol_order >= p.savgol_window:
        _fail("preprocess.savgol_order", p.savgol_order, f"< preprocess.savgol_window={p.savgol_window!r}", where)
    if lo.log_var_min >= lo.log_var_max:
        _fail("loss.log_var_min", lo.log_var_min, f"< loss.log_var_max={lo.log_var_max!r}", where)
    for key in ("lidar_layers", "imu_layers", "widths"):
        vals = list(getattr(m, key))
        if len(vals) != 4 or any(not isinstance(v, int) or v < 1 for v in vals):
            _fail(f"model.{key}", vals, "four integers >= 1 (one per ResNet layer)", where)
    if any(not isinstance(v, int) or v < 1 for g in m.token_grids for v in g):
        _fail("model.token_grids", [list(g) for g in m.token_grids], "four [h, w] pairs of integers >= 1", where)
    bad = [w for w in m.widths if w % m.heads]
    if bad:
        _fail("model.heads", m.heads, f"a divisor of every model.widths entry {list(m.widths)} "
                                      "(the token dimension of each Transformer)", where)


def _check_trainer(t, where: str) -> None:
    d = t.devices
    ok = (d == "auto" or (isinstance(d, int) and not isinstance(d, bool) and d >= -1)
          or (isinstance(d, str) and re.fullmatch(r"-1|\d+|(\d+,)+\d*", d.strip()) is not None)
          or (isinstance(d, (list, tuple)) and d and all(isinstance(x, int) and x >= 0 for x in d)))
    if not ok:
        _fail("trainer.devices", d, "'auto', a count (-1: all), a list of device indices or '0,1'", where)
    if t.val_check_interval is not None and t.val_check_interval < 1:
        _fail("trainer.val_check_interval", t.val_check_interval, "null or an integer >= 1 (optimiser steps)", where)
    if t.max_time is not None and not _MAX_TIME.match(str(t.max_time)):
        _fail("trainer.max_time", t.max_time, "null or 'DD:HH:MM:SS'", where)
    if t.max_epochs == -1 and t.max_steps == -1 and t.max_time is None:
        raise UserError("trainer.max_epochs=-1 and trainer.max_steps=-1 with no trainer.max_time: "
                        "the run would never end; set one of them", where)
