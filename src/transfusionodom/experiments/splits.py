"""Which worlds train, validate (checkpoint choice) and test: :class:`Split` and how to get one.

- :func:`default_split`: sorted sequences, the last two test, the one before validates.
- :func:`split_from_args`: the split given on the command line, or the default of a dataset.
- :func:`usable_split`: without validation worlds too short to score (``path_length``, m).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from transfusionodom.config import normalize_seq
from transfusionodom.errors import UserError
from transfusionodom.io.formats import read_poses
from transfusionodom.io.sources import list_sequences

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
    return list_sequences("kitti", data)


def split_from_args(data: Path, train=None, val=None, test=None) -> Split:
    """The split given on the command line, or :func:`default_split` of the dataset's sequences."""
    d = default_split(list_dataset_seqs(data))
    pick = lambda given, dflt: [normalize_seq(s) for s in given] if given is not None else dflt  # noqa: E731
    sp = Split(pick(train, d.train), pick(val, d.val), pick(test, d.test))
    overlap = set(sp.test) & (set(sp.train) | set(sp.val))
    if overlap:
        raise UserError(f"test sequences {sorted(overlap)} are also training/validation sequences", data)
    return sp


def path_length(data: Path, seq: str) -> float:
    """Ground-truth path length (m) of one sequence of a KITTI-layout dataset."""
    P = read_poses(Path(data) / "poses" / f"{seq}.txt")[0]
    return float(np.sum(np.linalg.norm(np.diff(P[:, :3, 3], axis=0), axis=1)))


def usable_split(data: Path, split: Split, min_length: float = 1.0, log=print) -> Split:
    """``split`` without validation worlds that drive less than ``min_length`` m.

    Training picks the checkpoint by ``val/t_rel``, which a world standing still cannot give
    (Lightning would stop with "could not find the monitored key"); such worlds are dropped
    (then the last checkpoint is used). Shorter-than-100 m worlds are scored by train/module.py on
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

