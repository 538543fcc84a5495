"""What every experiment (and the demo) does with one case: train under a budget, predict, evaluate.

- :class:`Budget` / :func:`parse_budget`: ``"2m"`` minutes, ``"90s"`` seconds, ``"3e"`` epochs,
  ``"200st"`` optimiser steps per case, turned into Lightning Trainer limits.
- :class:`Split`: which simulated worlds train, validate (checkpoint choice) and test.
- :func:`prepare_data`: simulate a small dataset (or take ``--data``) and the split.
- :func:`case_config`: a base config (``small``) plus the *differences* a case YAML makes to the
  paper config (``configs/ablation/case2.yaml`` without its ``base:``) plus overrides, so a case
  defined against the paper's scale runs at any scale.
- :func:`ensure_cache`: the pre-processed cache of a config for the given sequences.
- :func:`train_case`, :func:`predict_case`: ``train.fit`` and prediction into KITTI files.
- :func:`run_case`: all of it; returns a record (dict) and never raises: a case that fails is
  recorded with ``status: "failed"`` and its error, so the other cases go on.
- :func:`provenance`: versions (torch, lightning, package), git commit, machine.
- :class:`Stages`: one progress line per stage with the elapsed time; their durations.
"""

from __future__ import annotations

import json
import math
import os
import platform
import re
import subprocess
import sys
import time
import traceback
from dataclasses import dataclass, field
from datetime import timedelta
from pathlib import Path
from typing import Callable, Optional, Sequence

import numpy as np

from transfusionodom.errors import UserError
from transfusionodom.fsutil import write_text

# --------------------------------------------------------------------------- progress


class Stages:
    """Prints ``[name] stage k: title ...`` / ``... done in X s (total Y s)`` and keeps the durations."""

    def __init__(self, name: str, stream=None):
        self.name, self.t0 = name, time.perf_counter()
        self.stream = stream or sys.stdout
        self.durations: dict[str, float] = {}
        self._k = 0

    def elapsed(self) -> float:
        return time.perf_counter() - self.t0

    def log(self, msg: str) -> None:
        print(f"[{self.name} {self.elapsed():7.1f} s] {msg}", file=self.stream, flush=True)

    def run(self, title: str, fn: Callable, *args, **kwargs):
        self._k += 1
        self.log(f"stage {self._k}: {title} ...")
        t = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            dt = time.perf_counter() - t
            self.durations[title] = self.durations.get(title, 0.0) + dt
            self.log(f"stage {self._k}: {title} done in {dt:.1f} s")


def quiet_lightning() -> None:
    """Keep Lightning's info lines (GPU available, tips) and known harmless warnings off the stage log."""
    import logging
    import warnings

    import lightning.pytorch  # noqa: F401  (it sets its loggers to INFO on import: import first)

    for name in ("lightning.pytorch", "lightning.fabric", "lightning"):
        logging.getLogger(name).setLevel(logging.WARNING)
    for pat in (".*smaller than the logging interval.*", ".*LeafSpec.*", ".*Total length of .* across ranks is zero.*",
                ".*does not have many workers.*"):
        warnings.filterwarnings("ignore", message=pat)


# --------------------------------------------------------------------------- budgets

_BUDGET = re.compile(r"^\s*([0-9]*\.?[0-9]+(?:e[0-9]+)?)\s*(m|min|s|sec|e|ep|epochs?|st|steps?)\s*$", re.I)


@dataclass(frozen=True)
class Budget:
    """Training budget per case: ``kind`` in seconds | epochs | steps, and its ``value``.

    ``cap_s`` (seconds, optional) bounds any budget in wall-clock time as a safety net.
    """

    kind: str
    value: float
    cap_s: Optional[float] = None

    def __str__(self) -> str:
        if self.kind == "seconds":
            return f"{self.value / 60:.3g} min" if self.value >= 60 else f"{self.value:.3g} s"
        cap = f", at most {self.cap_s:.0f} s" if self.cap_s else ""
        return f"{int(self.value)} {self.kind}{cap}"

    def trainer_overrides(self) -> dict:
        """Keyword arguments for ``lightning.Trainer`` (through ``train.fit``)."""
        kw: dict = {}
        cap = self.cap_s
        if self.kind == "seconds":
            kw.update(max_time=timedelta(seconds=float(self.value)), max_epochs=-1, max_steps=-1)
        elif self.kind == "epochs":
            kw.update(max_epochs=int(self.value), max_steps=-1)
        elif self.kind == "steps":
            kw.update(max_steps=int(self.value), max_epochs=-1)
        if cap is not None and self.kind != "seconds":
            kw["max_time"] = timedelta(seconds=float(cap))
        return kw


def parse_budget(text: str) -> Budget:
    """``2m`` / ``1.5min`` minutes, ``90s`` seconds, ``3e`` / ``3epochs`` epochs, ``200st`` / ``200steps``."""
    m = _BUDGET.match(str(text))
    if not m:
        raise UserError(f"budget {text!r} is not like 2m (minutes), 90s (seconds), 3e (epochs) or 200st (steps)")
    v, unit = float(m.group(1)), m.group(2).lower()
    if v <= 0:
        raise UserError(f"budget {text!r} must be positive")
    if unit in ("m", "min"):
        return Budget("seconds", v * 60.0)
    if unit in ("s", "sec"):
        return Budget("seconds", v)
    if unit.startswith("e"):
        return Budget("epochs", max(1, int(round(v))))
    return Budget("steps", max(1, int(round(v))))


# --------------------------------------------------------------------------- provenance


def git_commit(start: Path | None = None) -> Optional[str]:
    """The git commit of the source tree (with ``+dirty`` when it has changes), or None."""
    start = start or Path(__file__).resolve().parent
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=start, capture_output=True, text=True, timeout=10)
        if head.returncode != 0:
            return None
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=start,
                               capture_output=True, text=True, timeout=10)
        return head.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return None


def machine() -> dict:
    """CPU model, cores, memory and GPU of this machine."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    mem_gb = None
    try:
        mem_gb = round(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30, 1)
    except (ValueError, OSError, AttributeError):
        pass
    gpu = None
    try:
        import torch

        if torch.cuda.is_available():
            gpu = f"{torch.cuda.device_count()} x {torch.cuda.get_device_name(0)}"
    except Exception:
        pass
    return {"cpu": cpu, "cores": os.cpu_count(), "memory_gb": mem_gb, "gpu": gpu,
            "platform": platform.platform(), "python": platform.python_version(),
            "omp_num_threads": os.environ.get("OMP_NUM_THREADS")}


def provenance() -> dict:
    import lightning
    import torch

    from transfusionodom import __version__

    return {"transfusionodom": __version__, "torch": torch.__version__, "lightning": lightning.__version__,
            "numpy": np.__version__, "git_commit": git_commit(), "machine": machine(),
            "torch_threads": torch.get_num_threads(), "command": " ".join(sys.argv),
            "started": time.strftime("%Y-%m-%dT%H:%M:%S%z")}


def machine_line(p: dict) -> str:
    m = p["machine"]
    dev = m["gpu"] or "no GPU"
    return (f"{m['cpu']}, {m['cores']} cores, {m['memory_gb']} GiB, {dev}; torch {p['torch']} "
            f"({p['torch_threads']} threads), lightning {p['lightning']}, transfusionodom {p['transfusionodom']}, "
            f"commit {p['git_commit'] or 'unknown'}")


# --------------------------------------------------------------------------- data


@dataclass
class Split:
    """Sequence roles. ``val`` chooses the checkpoint (never the test worlds); ``test`` is reported."""

    train: list[str]
    val: list[str]
    test: list[str]

    def all(self) -> list[str]:
        return list(dict.fromkeys(self.train + self.val + self.test))

    def to_dict(self) -> dict:
        return {"train": self.train, "val": self.val, "test": self.test}


def default_split(seqs: Sequence[str]) -> Split:
    """Sorted sequences: the last two test, the one before validates, the rest train."""
    seqs = sorted(seqs)
    if len(seqs) < 2:
        raise UserError(f"need at least 2 sequences (train + test), found {seqs}")
    if len(seqs) == 2:
        return Split([seqs[0]], [], [seqs[1]])
    if len(seqs) == 3:
        return Split([seqs[0]], [], seqs[1:])
    return Split(seqs[:-3], [seqs[-3]], seqs[-2:])


def list_dataset_seqs(data: Path) -> list[str]:
    from transfusionodom.io.sources import list_sequences

    return list_sequences("kitti", data)


def split_from_args(data: Path, train=None, val=None, test=None) -> Split:
    """The split given on the command line, or :func:`default_split` of the dataset's sequences."""
    from transfusionodom.config import normalize_seq

    d = default_split(list_dataset_seqs(data))
    pick = lambda given, dflt: [normalize_seq(s) for s in given] if given is not None else dflt  # noqa: E731
    sp = Split(pick(train, d.train), pick(val, d.val), pick(test, d.test))
    overlap = set(sp.test) & (set(sp.train) | set(sp.val))
    if overlap:
        raise UserError(f"test sequences {sorted(overlap)} are also training/validation sequences", data)
    return sp


def path_length(data: Path, seq: str) -> float:
    """Ground-truth path length (m) of one sequence of a KITTI-layout dataset."""
    from transfusionodom.io.formats import read_poses

    P = read_poses(Path(data) / "poses" / f"{seq}.txt")[0]
    return float(np.sum(np.linalg.norm(np.diff(P[:, :3, 3], axis=0), axis=1)))


def usable_split(data: Path, split: Split, min_length: float = 1.0, log=print) -> Split:
    """``split`` without validation worlds that drive less than ``min_length`` m.

    Training picks the checkpoint by ``val/t_rel``, which a world standing still cannot give
    (Lightning would stop with "could not find the monitored key"); such worlds are dropped
    (then the last checkpoint is used). Shorter-than-100 m worlds are scored by train.py on
    shorter segments.
    """
    keep = []
    for s in split.val:
        L = path_length(data, s)
        if L >= min_length:
            keep.append(s)
        else:
            log(f"validation world {s} drives {L:.1f} m: not used for checkpoint choice (the last "
                "checkpoint is used)")
    return Split(list(split.train), keep, list(split.test))


def busy_cores(interval: float = 0.5) -> float:
    """Cores kept busy by other processes right now: the machine's CPU time over ``interval``
    seconds (``/proc/stat``; this process is idle meanwhile), or the 1-minute load average where
    there is no ``/proc/stat``. The load average lags by about a minute (a finished job or
    ``pip install`` still counts), so it is only the fallback."""

    def sample():
        with open("/proc/stat") as f:
            v = [float(x) for x in f.readline().split()[1:]]
        idle = v[3] + (v[4] if len(v) > 4 else 0.0)          # idle + iowait
        return sum(v[:8]) - idle, sum(v[:8])

    try:
        b0, t0 = sample()
        time.sleep(interval)
        b1, t1 = sample()
        return (os.cpu_count() or 1) * (b1 - b0) / max(t1 - t0, 1e-9)
    except (OSError, ValueError, IndexError):
        try:
            return float(os.getloadavg()[0])
        except OSError:
            return 0.0


def set_threads(threads: int | None = None) -> int:
    """torch intra-op threads: ``threads``, or (None / 0) the cores other processes leave free
    (:func:`busy_cores`, at least one). On this 2-core machine a ``small`` step under others'
    heavy load took 6.4 s with 2 threads against 1.5 s with one (spinning OpenMP waits), and at
    load 1.2 with passive waits 0.48 s against 0.43 s."""
    import torch

    cores = os.cpu_count() or 1
    if not threads:
        threads = max(1, cores - int(round(busy_cores())))
    torch.set_num_threads(int(threads))
    return int(threads)


@dataclass
class SimSpec:
    """A small simulated dataset: ``n_train`` + ``n_val`` + ``n_test`` worlds (one sequence each).

    The test worlds are simulated with another seed (``seed + 1000``) than the training and
    validation worlds, so they are unseen places. Test worlds have ``frames_test`` frames, training
    worlds ``frames_train``, validation worlds ``frames_val`` (None: ``frames_test``).
    """

    n_train: int = 4
    n_val: int = 1
    n_test: int = 2
    frames_train: int = 300
    frames_test: int = 400
    seed: int = 7
    lidar: str = "hdl64"
    columns: Optional[int] = 1024
    camera: bool = False
    frames_val: Optional[int] = None
    test_seed: Optional[int] = None     # None: seed + TEST_SEED_OFFSET (the demo's unseen worlds)

    def val_frames(self) -> int:
        return self.frames_test if self.frames_val is None else int(self.frames_val)

    def split(self) -> Split:
        names = [f"{i:02d}" for i in range(self.n_train + self.n_val + self.n_test)]
        a, b = self.n_train, self.n_train + self.n_val
        return Split(names[:a], names[a:b], names[b:])

    def to_dict(self) -> dict:
        from dataclasses import asdict

        return asdict(self)


def simulate_dataset(out: Path, spec: SimSpec, progress: bool = True, fresh: bool = False) -> tuple[Path, Split, bool]:
    """Simulate ``spec`` into ``out`` unless a matching one is there; returns (out, split, reused).

    A dataset is reused when ``out/spec.json`` equals ``spec`` and ``out/dataset.json`` exists
    (the simulator writes it last); otherwise (or with ``fresh``) it is simulated again.
    """
    from transfusionodom.experiments import simulate as sim_adapter

    out = Path(out)
    split = spec.split()
    want = spec.to_dict()
    marker = out / "spec.json"
    if not fresh and marker.is_file() and (out / "dataset.json").is_file():
        try:
            if json.loads(marker.read_text()) == want:
                return out, split, True
        except ValueError:
            pass
    sim_adapter.simulate_worlds(out, split, spec, progress=progress)
    write_text(marker, json.dumps(want, indent=1) + "\n")
    return out, split, False


# --------------------------------------------------------------------------- configs


def _flat(node: dict, prefix: str = "") -> list[tuple[str, object]]:
    out = []
    for k, v in node.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out += _flat(v, key + ".")
        else:
            out.append((key, v))
    return out


def yaml_overrides(path: str | Path) -> list[str]:
    """The keys a config YAML sets itself (its ``base:`` left out) as ``key=value`` overrides."""
    import yaml

    from transfusionodom.config import resolve_config_path

    p = resolve_config_path(path)
    node = yaml.safe_load(p.read_text()) or {}
    node.pop("base", None)
    return [f"{k}={json.dumps(v)}" for k, v in _flat(node)]


def resolve_base(name: str) -> str:
    """``small`` -> ``small.yaml``; paths as given."""
    return name if name.endswith((".yaml", ".yml")) else f"{name}.yaml"


def case_config(base: str, case_yaml: str | Path | None, split: Split, data: Path, overrides: Sequence[str] = (),
                seed: int | None = None):
    """``base`` config + the case YAML's own keys + data/split + ``overrides`` -> (Config, overrides used)."""
    from transfusionodom.config import load_config

    ovs = list(yaml_overrides(case_yaml)) if case_yaml else []
    ovs += [f"data.root={json.dumps(str(Path(data).resolve()))}", "data.source=kitti",
            f"data.train_seqs={json.dumps(split.train)}", f"data.val_seqs={json.dumps(split.val)}"]
    if seed is not None:
        ovs.append(f"seed={int(seed)}")
    ovs += list(overrides)
    return load_config(resolve_base(base), ovs), ovs


def cpu_overrides() -> list[str]:
    """Trainer settings for a machine without a GPU (none when one is there).

    Full fp32 instead of the configs' bf16 autocast: on this 2-core Xeon (no AMX) a ``small``
    step took 1.5 s in fp32 and 2.1 s with bf16-mixed (measured under load, 1 thread).
    """
    try:
        import torch

        if torch.cuda.is_available():
            return []
    except Exception:
        pass
    return ["trainer.accelerator=cpu", "trainer.devices=1", "trainer.precision=32-true"]


# --------------------------------------------------------------------------- cache


def ensure_cache(cfg, seqs: Sequence[str], progress: bool = True, workers: int = 1) -> Path:
    """The cache folder of ``cfg`` holding fresh copies of ``seqs`` (built or completed here)."""
    from transfusionodom.preprocess.cache import cache_dir_for, is_fresh, preprocess

    out = cache_dir_for(cfg)
    seqs = list(dict.fromkeys(seqs))
    if not is_fresh(out, cfg, seqs):
        preprocess(cfg, out, seqs, workers=workers, progress=progress)
    return out


# --------------------------------------------------------------------------- training


class StepTimer:
    """Lightning callback: wall time of each optimiser step (for budgets and reports)."""

    def __new__(cls, *a, **k):  # built lazily so importing this module does not import lightning
        from lightning.pytorch.callbacks import Callback

        class _StepTimer(Callback):
            def __init__(self):
                self.times: list[float] = []
                self._t = None

            def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
                self._t = time.perf_counter()

            def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
                if self._t is not None:
                    self.times.append(time.perf_counter() - self._t)

        return _StepTimer()


@dataclass
class TrainResult:
    run_dir: Path
    checkpoint: Path
    steps: int
    epochs: int
    seconds: float
    step_seconds: float                 # median wall time of an optimiser step
    stopped_by: str
    budget: str = ""                    # the step budget actually run (time budgets are converted)


def time_to_steps(cfg, run_dir: Path, seconds: float, probe_steps: int = 4,
                  data=None, norm_stats: Optional[dict] = None) -> tuple[Budget, float]:
    """A time budget as a step budget: time ``probe_steps`` steps, then fit the rest of ``seconds``.

    The cosine schedule of train.py needs the run's step count; a bare Lightning ``max_time``
    leaves it none (the rate would fall to 0 after the first step). The probe trains into
    ``run_dir/probe`` (removed afterwards) and is paid from the budget. Returns the step budget
    (capped at the remaining seconds) and the measured seconds per step. ``data`` /
    ``norm_stats``: the data module to probe with (built from ``cfg`` when not given).
    """
    import shutil

    from transfusionodom import train

    t0 = time.perf_counter()
    timer = StepTimer()
    if data is None:
        data, norm_stats = _build_data(cfg)
    probe = Path(run_dir) / "probe"
    train.fit(cfg, probe, data, norm_stats, callbacks=[timer], logger=False, max_steps=probe_steps, max_epochs=-1,
              max_time=None, enable_progress_bar=False)
    shutil.rmtree(probe, ignore_errors=True)
    step_s = float(np.median(timer.times[1:] or timer.times)) if timer.times else 1.0
    left = float(seconds) - (time.perf_counter() - t0)
    # up to 10 s for Lightning's set-up and the final checkpoint, 15 % for validation epochs
    steps = max(1, int((left - min(10.0, 0.25 * left)) / (1.15 * step_s)))
    return Budget("steps", steps, cap_s=max(left, 1.0)), step_s


VALIDATIONS = 8


def train_case(cfg, run_dir: Path, budget: Budget, progress: bool = True, checkpoint: str = "best",
               data=None, norm_stats: Optional[dict] = None) -> TrainResult:
    """``train.fit`` of ``cfg`` into ``run_dir`` within ``budget``; the checkpoint to predict with.

    A time budget is turned into a step count first (:func:`time_to_steps`) so the learning-rate
    schedule spans the run. A step budget validates :data:`VALIDATIONS` times, evenly spread
    (an epoch over many worlds can be longer than the whole run). ``checkpoint="best"``:
    ``best.ckpt`` (lowest ``val/t_rel`` on the validation worlds) when one was written, else
    ``last.ckpt``; ``"last"``: always ``last.ckpt`` (the end of the cosine schedule). ``data`` /
    ``norm_stats``: an already built data module to train with (built from ``cfg`` when not given).
    """
    from transfusionodom import train

    if checkpoint not in ("best", "last"):
        raise ValueError(f"checkpoint must be 'best' or 'last', got {checkpoint!r}")
    run_dir = Path(run_dir)
    t0 = time.perf_counter()
    if data is None:
        data, norm_stats = _build_data(cfg)
    if budget.kind == "seconds":
        budget, _ = time_to_steps(cfg, run_dir, budget.value, data=data, norm_stats=norm_stats)
    timer = StepTimer()
    kw = budget.trainer_overrides()
    kw["enable_progress_bar"] = progress
    if budget.kind == "steps":
        kw.update(val_check_interval=max(1, math.ceil(budget.value / VALIDATIONS)), check_val_every_n_epoch=None)
    module, trainer = train.fit(cfg, run_dir, data, norm_stats, callbacks=[timer], **kw)
    secs = time.perf_counter() - t0
    ckdir = run_dir / "checkpoints"
    best, last = ckdir / "best.ckpt", ckdir / "last.ckpt"
    if not last.is_file():   # the last checkpoint is written every N steps; make sure one exists at the end
        trainer.save_checkpoint(str(last))
    ckpt = best if checkpoint == "best" and best.is_file() else last
    steps = int(trainer.global_step)
    if budget.kind == "steps":
        stopped = "steps" if steps >= budget.value else "time cap"
    else:
        stopped = budget.kind
    return TrainResult(run_dir, ckpt, steps, int(trainer.current_epoch), secs,
                       float(np.median(timer.times)) if timer.times else float("nan"), stopped, str(budget))


def _build_data(cfg):
    """(data module, IMU normalisation stats) for ``cfg`` (``train.build_data``; builds the cache if needed)."""
    from transfusionodom import train

    data, norm_stats = train.build_data(cfg)[:2]
    return data, norm_stats


# --------------------------------------------------------------------------- prediction


def predict_case(checkpoint: Path, data: Path, seqs: Sequence[str], out: Path, progress: bool = False) -> Path:
    """``tfodom predict``'s work: ``out/NN.txt`` (cam0, chained from the identity) + ``out/NN_sigma.txt``."""
    from transfusionodom import predict

    module = predict.load_module(checkpoint)
    predict.predict_dataset(module.cfg, module.hparams.get("norm_stats") or {}, data, list(seqs), out,
                            predict.model_pair_fn(module), progress=progress)
    return Path(out)


# --------------------------------------------------------------------------- evaluation


def load_gt(data: Path, seqs: Sequence[str]) -> dict[str, np.ndarray]:
    from transfusionodom.io.formats import read_poses

    return {s: read_poses(Path(data) / "poses" / f"{s}.txt")[0] for s in seqs}


def load_pred(pred_dir: Path, seqs: Sequence[str]) -> dict[str, np.ndarray]:
    from transfusionodom.io.formats import read_poses

    return {s: read_poses(Path(pred_dir) / f"{s}.txt")[0] for s in seqs}


def attitude_rmse_deg(gt: np.ndarray, pred: np.ndarray) -> float:
    """RMS over frames of the absolute rotation error angle (deg), both trajectories from the identity."""
    from transfusionodom.metrics import rotation_angle

    R = np.einsum("nji,njk->nik", gt[:, :3, :3], pred[:, :3, :3])
    return float(np.degrees(np.sqrt(np.mean(rotation_angle(R) ** 2))))


def summarize(gts: dict, preds: dict) -> dict:
    """t_rel / r_rel pooled over the sequences, ATE (raw, m), attitude RMSE (deg), RPE; per sequence too."""
    from transfusionodom.evaluate import evaluate_poses

    res = evaluate_poses(gts, {"m": preds}, plots=False)["methods"]["m"]
    out = {"all": {k: res["all"][k] for k in ("t_rel", "r_rel", "segments", "rpe_trans_rmse", "rpe_rot_rmse_deg")}}
    ates = [res["sequences"][s]["ate_rmse"] for s in gts]
    atts = [attitude_rmse_deg(gts[s], preds[s]) for s in gts]
    out["all"]["ate_rmse"] = float(np.mean(ates))
    out["all"]["attitude_rmse_deg"] = float(np.mean(atts))
    out["sequences"] = {}
    for s, att in zip(gts, atts):
        e = res["sequences"][s]
        out["sequences"][s] = {k: e[k] for k in ("t_rel", "r_rel", "segments", "ate_rmse", "rpe_trans_rmse",
                                                 "rpe_rot_rmse_deg")}
        out["sequences"][s]["attitude_rmse_deg"] = att
    return out


def per_frame_rotation_error_deg(gts: dict, preds: dict) -> np.ndarray:
    """Frame-to-frame rotation error (deg) of every pair of every sequence, concatenated."""
    from transfusionodom.metrics import sequence_errors

    return np.concatenate([np.degrees(sequence_errors(gts[s], preds[s]).rpe_rot) for s in gts])


# --------------------------------------------------------------------------- one case


@dataclass
class Case:
    """One row of an experiment: a name, the case YAML (or None) and extra overrides."""

    name: str
    yaml: Optional[str] = None
    overrides: list[str] = field(default_factory=list)
    paper: dict = field(default_factory=dict)          # the paper's numbers for this row
    label: str = ""


def run_case(case: Case, base: str, data: Path, split: Split, budget: Budget, out: Path,
             eval_train: bool = False, seed: int = 0, extra_overrides: Sequence[str] = (),
             progress: bool = False, keep_frames: bool = False) -> dict:
    """Train, predict and evaluate one case into ``out/<case.name>``; a record, ``status`` ok|failed.

    ``eval_train`` also predicts and scores the training worlds (the ablation's train columns).
    ``keep_frames`` keeps the per-frame rotation errors of the test worlds (rotation box plot).
    """
    rec: dict = {"case": case.name, "label": case.label or case.name, "yaml": case.yaml,
                 "paper": case.paper, "status": "failed", "seed": seed}
    t0 = time.perf_counter()
    case_dir = Path(out) / case.name
    try:
        split = usable_split(data, split, log=lambda m: None)
        cfg, ovs = case_config(base, case.yaml, split, data,
                               [*cpu_overrides(), "trainer.log_every_n_steps=2", *extra_overrides, *case.overrides],
                               seed=seed)
        from transfusionodom import config as config_mod

        rec["overrides"] = ovs
        rec["config"] = config_mod.to_dict(cfg)
        run_dir = case_dir / "run"
        if run_dir.exists():
            import shutil

            shutil.rmtree(run_dir)     # a case re-run starts afresh (no stale checkpoints)
        ensure_cache(cfg, split.all(), progress=progress)
        tr = train_case(cfg, run_dir, budget, progress=progress)
        rec["train"] = {"steps": tr.steps, "epochs": tr.epochs, "seconds": round(tr.seconds, 2),
                        "step_seconds": tr.step_seconds, "checkpoint": str(tr.checkpoint), "stopped_by": tr.stopped_by,
                        "budget_run": tr.budget}
        pred_dir = case_dir / "pred"
        seqs = list(split.test) + (list(split.train) if eval_train else [])
        predict_case(tr.checkpoint, data, seqs, pred_dir, progress=progress)
        gts = load_gt(data, seqs)
        preds = load_pred(pred_dir, seqs)
        rec["test"] = summarize({s: gts[s] for s in split.test}, {s: preds[s] for s in split.test})
        if eval_train:
            rec["train_metrics"] = summarize({s: gts[s] for s in split.train}, {s: preds[s] for s in split.train})
        if keep_frames:
            rec["rot_err_deg"] = per_frame_rotation_error_deg({s: gts[s] for s in split.test},
                                                              {s: preds[s] for s in split.test}).tolist()
        from transfusionodom.report import read_scalars

        sc = read_scalars(run_dir)
        rec["curves"] = {k: sc[k] for k in ("train/loss_step", "train/loss_epoch", "val/loss", "val/loss_epoch",
                                            "val/t_rel") if k in sc}
        finite = all(np.isfinite(v) for v in (rec["test"]["all"]["ate_rmse"], rec["test"]["all"]["attitude_rmse_deg"]))
        rec["status"] = "ok" if finite else "failed"
        if not finite:
            rec["error"] = "non-finite metrics"
    except KeyboardInterrupt:
        raise
    except BaseException as exc:   # a failing case is recorded and the experiment goes on
        rec["error"] = f"{exc.__class__.__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"[:500]
        rec["traceback"] = traceback.format_exc(limit=8)
    rec["seconds"] = round(time.perf_counter() - t0, 2)
    return rec
