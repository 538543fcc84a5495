"""The small simulated dataset of the demo and the experiments: training worlds + unseen test worlds.

:class:`SimSpec` describes one, :func:`simulate_dataset` makes (or reuses) it, :func:`default_spec` is
the demo's (16 training worlds, one validation world, two long test worlds; the learning curve trains on
them too).

``transfusionodom.sim.simulate`` writes one dataset of equally long sequences from one seed. The
demo wants training and validation worlds from one seed and longer test worlds from another, in
one KITTI-layout root; so each part is simulated into its own folder and the parts are merged
(sequences/, poses/, raw/ drives and a combined dataset.json that lists every part's seed).
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Optional

from transfusionodom.experiments.splits import Split
from transfusionodom.fsutil import atomic_dir, write_text

TEST_SEED_OFFSET = 1000


@dataclass
class SimSpec:
    """A small simulated dataset: ``n_train`` + ``n_val`` + ``n_test`` worlds (one sequence each).

    The test worlds are simulated with another seed (:func:`test_seed`: ``test_seed``, else
    ``seed + 1000``) than the training and validation worlds, so they are unseen places. Test worlds have ``frames_test`` frames, training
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
    realism: Optional[dict] = None      # the simulator's realism switches (docs/simulator.md); None: all off

    def val_frames(self) -> int:
        return self.frames_test if self.frames_val is None else int(self.frames_val)

    def split(self) -> Split:
        names = [f"{i:02d}" for i in range(self.n_train + self.n_val + self.n_test)]
        a, b = self.n_train, self.n_train + self.n_val
        return Split(names[:a], names[a:b], names[b:])

    def to_dict(self) -> dict:
        d = asdict(self)
        if d["realism"] is None:     # absent when off: datasets made before the switch are still reused
            del d["realism"]
        return d


def simulate_dataset(out: Path, spec: SimSpec, progress: bool = True, fresh: bool = False) -> tuple[Path, Split, bool]:
    """Simulate ``spec`` into ``out`` unless a matching one is there; returns (out, split, reused).

    A dataset is reused when ``out/spec.json`` equals ``spec`` and ``out/dataset.json`` exists
    (the simulator writes it last); otherwise (or with ``fresh``) it is simulated again.
    """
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
    simulate_worlds(out, split, spec, progress=progress)
    write_text(marker, json.dumps(want, indent=1) + "\n")
    return out, split, False


# The test worlds are longer than 800 m, the devkit's longest segment (a short KITTI sequence has
# 1101 frames); validation is predicted every epoch, so it stays short.
TEST_FRAMES = 1300
VAL_FRAMES = 400


DEMO_REALISM = {"vibration": True}
"""The realism switches of the demo's worlds (docs/simulator.md): the body vibration, which a 10 Hz gyro
aliases, so that the sparse-IMU gains learn what KITTI sync's one OXTS sample a scan misses."""


def default_spec() -> SimSpec:
    """The demo's worlds: 16 training worlds of 300 frames, one validation world, two unseen test worlds,
    with :data:`DEMO_REALISM`."""
    return SimSpec(n_train=16, n_val=1, n_test=2, frames_train=300, frames_test=TEST_FRAMES,
                   frames_val=VAL_FRAMES, seed=7, columns=512, realism=dict(DEMO_REALISM))


def test_seed(spec) -> int:
    """The seed of ``spec``'s test worlds: ``spec.test_seed``, else ``spec.seed + TEST_SEED_OFFSET``."""
    return int(spec.seed + TEST_SEED_OFFSET if spec.test_seed is None else spec.test_seed)


def simulate_worlds(out: Path, split, spec, progress: bool = True) -> dict:
    """Simulate into ``out`` (replaced): ``split.train`` (seed ``spec.seed``, ``spec.frames_train``
    frames), ``split.val`` (same seed, other worlds, ``spec.val_frames()`` frames: long enough for a
    100 m KITTI segment, which validation t_rel needs) and ``split.test`` (:func:`test_seed`,
    ``spec.frames_test`` frames)."""
    from transfusionodom.sim import simulate   # numba: imported where needed, not by `tfodom demo --help`

    out = Path(out)
    parts = [(list(split.train), spec.seed, spec.frames_train, "train"),
             (list(split.val), spec.seed, spec.val_frames(), "val"),
             (list(split.test), test_seed(spec), spec.frames_test, "test")]
    workers = max(1, min(2, os.cpu_count() or 1))
    with atomic_dir(out, overwrite=True) as tmp:
        metas = []
        for k, (seqs, seed, frames, role) in enumerate(parts):
            if not seqs:
                continue
            part = tmp / f".part{k}"
            meta = simulate(part, seqs=seqs, frames=frames, seed=seed, lidar=spec.lidar, camera=spec.camera,
                            columns=spec.columns, workers=workers, progress=progress,
                            realism=getattr(spec, "realism", None))
            meta["role"] = role
            meta["seqs"] = seqs
            metas.append(meta)
            _merge(part, tmp)
            shutil.rmtree(part)
        merged = dict(metas[0])
        merged["sequences"] = {s: v for m in metas for s, v in m["sequences"].items()}
        merged["seq_to_drive"] = {s: v for m in metas for s, v in (m.get("seq_to_drive") or {}).items()}
        merged["parts"] = [{"role": m["role"], "seqs": m["seqs"], "seed": m["seed"], "frames": m["frames"]}
                           for m in metas]
        merged.pop("elapsed_s", None)
        merged["seed"] = spec.seed
        merged["frames"] = {s: m["frames"] for m in metas for s in m["seqs"]}
        write_text(tmp / "dataset.json", json.dumps(merged, indent=2, sort_keys=True) + "\n")
    return merged


def _merge(part: Path, root: Path) -> None:
    """Move one simulated dataset's sequences, poses and raw drives into ``root``."""
    for sub in ("sequences", "poses"):
        (root / sub).mkdir(parents=True, exist_ok=True)
        for p in sorted((part / sub).iterdir()):
            os.replace(p, root / sub / p.name)
    raw = part / "raw"
    if raw.is_dir():
        (root / "raw").mkdir(exist_ok=True)
        drives_path = root / "raw" / "drives.json"
        drives = json.loads(drives_path.read_text()) if drives_path.is_file() else {}
        for p in sorted(raw.iterdir()):
            if p.name == "drives.json":
                drives.update(json.loads(p.read_text()))
            else:
                os.replace(p, root / "raw" / p.name)
        write_text(drives_path, json.dumps(drives, indent=2, sort_keys=True) + "\n")
