"""``tfodom predict --map OUT.ply --bag-out DIR --rerun OUT.rrd``: the checks made before predicting and the
exports made after, from the prediction folder (:mod:`transfusionodom.inference.exports`,
:mod:`transfusionodom.inference.rerun_export`)."""

from __future__ import annotations

from pathlib import Path

from transfusionodom.errors import UserError
from transfusionodom.inference.exports import accumulate_map, load_run, write_bag, write_map_ply
from transfusionodom.inference.rerun_export import write_rerun


def map_paths(map_path: str | Path, seqs: list[str]) -> dict[str, Path]:
    """``--map OUT.ply``: that file for one sequence, ``OUT_NN.ply`` for each of several."""
    p = Path(map_path)
    return {seqs[0]: p} if len(seqs) == 1 else {s: p.with_name(f"{p.stem}_{s}{p.suffix or '.ply'}") for s in seqs}


def check_exports(map_path=None, bag_dir=None, rerun_path=None) -> None:
    """Refuse, before anything is predicted, outputs that cannot be written (UserError, one line)."""
    if map_path is not None and Path(map_path).suffix.lower() != ".ply":
        raise UserError("--map writes a .ply file (give OUT.ply)", map_path)
    if bag_dir is not None and Path(bag_dir).exists():
        raise UserError("--bag-out folder exists already (a ROS 2 bag is written into a new folder)", bag_dir)
    if rerun_path is not None:
        if Path(rerun_path).suffix.lower() != ".rrd":
            raise UserError("--rerun writes a .rrd recording (give OUT.rrd)", rerun_path)
        try:
            import rerun  # noqa: F401
        except ImportError:
            raise UserError("--rerun needs rerun-sdk: pip install -e '.[viewer]' (or make install)",
                            rerun_path) from None


def write_exports(cfg, data, seqs: list[str], pred_dir, map_path=None, bag_dir=None, rerun_path=None,
                  voxel: float = 0.2, every: int = 1, log=print) -> list[Path]:
    """The exports ``tfodom predict`` asked for, from its prediction folder; returns the paths written."""
    if map_path is None and bag_dir is None and rerun_path is None:
        return []
    runs = [load_run(cfg, data, pred_dir, s) for s in seqs]
    written = []
    if map_path is not None:
        for run, (s, p) in zip(runs, map_paths(map_path, seqs).items()):
            pts = accumulate_map(run, voxel, every)
            written.append(write_map_ply(p, pts))
            log(f"{s}: map {p} ({len(pts)} points, voxel {voxel:g} m, {len(range(0, len(run.index), every))} scans "
                "along the predicted trajectory)")
    if bag_dir is not None:
        written.append(write_bag(bag_dir, runs))
        log(f"ROS 2 bag {bag_dir}: nav_msgs/Odometry with covariance, /tf and nav_msgs/Path of {', '.join(seqs)}")
    if rerun_path is not None:
        written.append(write_rerun(rerun_path, runs, voxel, every))
        log(f"Rerun recording {rerun_path}: open it with `rerun {rerun_path}`")
    return written
