"""One screen on a dataset (``tfodom inspect DS``, :mod:`transfusionodom.cli.inspect`), so a user sees at once
what an import produced: :func:`inspect_dataset` yields its lines.

Per sequence: frames, duration and scan rate, ground-truth path length, points in a few
scans, the IMU (samples, rate, holes, pairs it does not cover), images, and where the
sequence came from (``dataset.json`` of ``tfodom import``).
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path
from typing import Iterator

import numpy as np

from transfusionodom.errors import UserError
from transfusionodom.io.kitti import NoImuError
from transfusionodom.io.sources import list_sequences, open_sequence

SAMPLED_SCANS = 5


def _open(source: str, root: Path, seq: str):
    no_imu = {"kitti": {"imu_source": "none"}, "gazebo": {"imu": False}}[source]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            return open_sequence(source, root, seq), None
        except NoImuError as exc:
            return open_sequence(source, root, seq, **no_imu), str(exc)


def describe(source: str, root: Path, seq: str) -> list[str]:
    """The lines of one sequence."""
    s, no_imu = _open(source, root, seq)
    n, t = len(s), s.times
    dur = float(t[-1] - t[0]) if n > 1 else 0.0
    rate = (n - 1) / dur if dur > 0 else float("nan")
    lines = [f"sequence {seq}: {n} frames, {dur:.1f} s, {rate:.2f} Hz scans"]
    if s.poses is not None:
        length = float(np.linalg.norm(np.diff(s.poses[:, :3, 3], axis=0), axis=1).sum())
        lines.append(f"  ground truth: {length:.1f} m path, {length / max(n - 1, 1):.2f} m a frame"
                     + ("" if length >= 100 else " (shorter than KITTI's 100 m segments: evaluate gives ATE/RPE)"))
    else:
        lines.append("  ground truth: none")
    pick = sorted(set(np.linspace(0, n - 1, min(SAMPLED_SCANS, n)).round().astype(int)))
    sizes = [len(s.scan(int(i))) for i in pick]
    lines.append(f"  scans: {min(sizes)}..{max(sizes)} points (frames {', '.join(map(str, pick))}), "
                 f"{s.scan_files[0].suffix} files under {s.scan_files[0].parent}")
    if s.imu is None:
        lines.append(f"  IMU: none ({no_imu})" if no_imu else "  IMU: none")
    else:
        dt = np.diff(s.imu[:, 0])
        holes = s.info.get("imu_holes", [])
        per_pair = len(s.imu) / max(n - 1, 1)
        lines.append(f"  IMU: {len(s.imu)} samples, {1 / np.median(dt):.1f} Hz (~{per_pair:.1f} a scan interval), "
                     f"largest gap {dt.max() * 1e3:.0f} ms, {len(holes)} holes, "
                     f"{int((~s.imu_valid).sum())}/{len(s.imu_valid)} pairs not covered"
                     + (f", {s.info['imu_filled']} samples filled" if s.info.get("imu_filled") else "")
                     + (f", {s.info['imu_nonfinite']} non-finite samples (NaN / inf) read as holes"
                        if s.info.get("imu_nonfinite") else ""))
    lines.append(f"  images: {', '.join(s.image_kinds) or 'none'}")
    return lines


def _provenance(root: Path) -> dict:
    p = root / "dataset.json"
    if not p.is_file():
        return {}
    try:
        return json.loads(p.read_text()).get("sequences", {})
    except (ValueError, AttributeError):
        raise UserError("not a valid dataset.json", p) from None


def inspect_dataset(root: str | Path, source: str | None = None, seqs: list[str] | None = None) -> Iterator[str]:
    """The lines of ``tfodom inspect``: the dataset at ``root`` (``source`` default: kitti when
    ``root/sequences`` exists, else gazebo), then each of ``seqs`` (default: all) and where it came from."""
    root = Path(root)
    if not root.is_dir():
        raise UserError("dataset folder not found", root)
    source = source or ("kitti" if (root / "sequences").is_dir() else "gazebo")
    seqs = seqs or list_sequences(source, root)
    if not seqs:
        raise UserError(f"no sequence found ({source} layout)", root)
    prov = _provenance(root)
    yield f"{root}: {source} layout, {len(seqs)} sequence(s)"
    for seq in seqs:
        yield "\n".join(describe(source, root, seq))
        if seq in prov:
            p = prov[seq]
            yield f"  from: {p.get('importer', '?')} {p.get('source', '?')}"
            for note in p.get("notes", []):
                yield f"  note: {note}"
