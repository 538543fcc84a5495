"""A KITTI raw drive as KITTI ships it -> scans, times, calibration and the OXTS trajectory.

Layout read (sync and extract drives alike)::

    DATE/calib_imu_to_velo.txt, calib_velo_to_cam.txt (R, T), calib_cam_to_cam.txt (R_rect_00, P_rect_0k)
    DATE/DATE_drive_NNNN_{sync,extract}/velodyne_points/{timestamps.txt, data/*.bin (sync) | *.txt (extract)}
    DATE/DATE_drive_NNNN_{sync,extract}/oxts/{timestamps.txt, dataformat.txt, data/*.txt}

Poses follow the raw devkit's ``convertOxtsToPose``: Mercator scale ``cos(lat)`` of the
first fix, ``t = (scale lon pi r / 180, scale r log(tan((90 + lat) pi / 360)), alt)``,
``R = Rz(yaw) Ry(pitch) Rx(roll)``, every pose relative to the first. A sync drive has one
OXTS record a scan (the devkit's "closest to the reference frame"); an extract drive's 100 Hz
records are interpolated at the scan times (linear translation, slerp rotation). A frame
without an OXTS record or without its scan gets no pose in the devkit (``pose{i} = []``);
here it is dropped, and said in one line.

``Tr`` (Velodyne -> rectified cam0, the odometry benchmark's calib.txt ``Tr``) is
``R_rect_00 [R T]_velo_to_cam``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from transfusionodom.errors import UserError
from transfusionodom.io.kitti import read_datetimes

EARTH_RADIUS = 6378137.0   # m, the devkit's er
OXTS_FIELDS = ("lat lon alt roll pitch yaw vn ve vf vl vu ax ay az af al au wx wy wz wf wl wu "
               "pos_accuracy vel_accuracy navstat numsats posmode velmode orimode").split()   # dataformat.txt
OXTS_NUMBERS = len(OXTS_FIELDS)
_IMU_FIELDS = [11, 12, 13, 17, 18, 19]   # ax ay az wx wy wz
CALIB_FILES = ("calib_imu_to_velo.txt", "calib_velo_to_cam.txt", "calib_cam_to_cam.txt")


@dataclass
class RawDrive:
    """What an import needs from one raw drive; frames already thinned to those with a scan and a pose."""

    folder: Path
    kind: str                       # "sync" | "extract"
    name: str                       # "2011_09_26_drive_0048"
    scan_files: list[Path]          # (N,) kept scans
    scan_stamps: list[str]          # (N,) their velodyne timestamps.txt lines
    times: np.ndarray               # (N,) s since midnight of the first stamp's day
    T_imu_world: np.ndarray         # (N, 4, 4) devkit OXTS poses at the scans, relative to OXTS record 0
    Tr: np.ndarray                  # (4, 4) Velodyne -> rectified cam0
    T_velo_imu: np.ndarray          # (4, 4) IMU -> Velodyne
    P: list[np.ndarray]             # P_rect_00.. present in calib_cam_to_cam.txt
    oxts_stamps: list[str]          # kept OXTS timestamps.txt lines
    oxts_lines: list[str]           # their records, one line of 30 numbers each
    calib_files: list[Path]
    dropped: dict[str, list[int]] = field(default_factory=dict)   # why -> raw frame numbers
    notes: list[str] = field(default_factory=list)


# --------------------------------------------------------------------------- calibration

def read_calib_kv(path: Path, need: tuple[str, ...]) -> dict[str, np.ndarray]:
    """A raw-drive calibration file (``key: numbers`` lines; text values such as calib_time skipped)."""
    if not path.is_file():
        raise UserError("calibration file not found (a raw drive needs it beside the drive folder)", path)
    out = {}
    for line in path.read_text().splitlines():
        key, _, rest = line.partition(":")
        try:
            out[key.strip()] = np.array([float(v) for v in rest.split()])
        except ValueError:
            continue
    for key, size in ((k, 12 if k.startswith("P_rect") else 9 if k.startswith("R") else 3) for k in need):
        if key not in out:
            raise UserError(f"no '{key}:' line with numbers", path)
        if out[key].size != size:
            raise UserError(f"{key} has {out[key].size} numbers, expected {size}", path)
    return out


def rigid(R: np.ndarray, T: np.ndarray) -> np.ndarray:
    M = np.eye(4)
    M[:3, :3] = np.asarray(R).reshape(3, 3)
    M[:3, 3] = np.asarray(T).reshape(3)
    return M


def read_drive_calib(date_dir: Path) -> tuple[np.ndarray, np.ndarray, list[np.ndarray], list[Path]]:
    """``(Tr velo->rect cam0, T_velo_imu, [P_rect_00, ...], files)`` from a date folder."""
    files = [date_dir / n for n in CALIB_FILES]
    imu_velo = read_calib_kv(files[0], ("R", "T"))
    velo_cam = read_calib_kv(files[1], ("R", "T"))
    cam = read_calib_kv(files[2], ("R_rect_00",))
    R_rect = np.eye(4)
    R_rect[:3, :3] = cam["R_rect_00"].reshape(3, 3)
    Tr = R_rect @ rigid(velo_cam["R"], velo_cam["T"])
    P = [cam[f"P_rect_0{k}"].reshape(3, 4) for k in range(4) if cam.get(f"P_rect_0{k}", np.zeros(0)).size == 12]
    return Tr, rigid(imu_velo["R"], imu_velo["T"]), P, files


# --------------------------------------------------------------------------- OXTS -> poses

def oxts_to_poses(oxts: np.ndarray) -> np.ndarray:
    """(K, >=6) OXTS records (lat, lon, alt, roll, pitch, yaw, ...) -> (K, 4, 4) IMU poses, the devkit's way.

    Scale and origin are those of the first record; pose k maps points of the IMU frame at
    record k into the IMU frame of record 0.
    """
    from scipy.spatial.transform import Rotation

    lat, lon, alt = oxts[:, 0], oxts[:, 1], oxts[:, 2]
    scale = np.cos(np.deg2rad(lat[0]))
    T = np.tile(np.eye(4), (len(oxts), 1, 1))
    T[:, 0, 3] = scale * lon * np.pi * EARTH_RADIUS / 180.0
    T[:, 1, 3] = scale * EARTH_RADIUS * np.log(np.tan((90.0 + lat) * np.pi / 360.0))
    T[:, 2, 3] = alt
    # extrinsic x, y, z = Rz(yaw) Ry(pitch) Rx(roll)
    T[:, :3, :3] = Rotation.from_euler("xyz", oxts[:, 3:6]).as_matrix()
    return np.linalg.inv(T[0]) @ T


def interpolate_poses(t_src: np.ndarray, T_src: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(K, 4, 4) poses at increasing ``t_src`` -> poses at ``t`` (linear translation, slerp rotation)."""
    from scipy.spatial.transform import Rotation, Slerp

    out = np.tile(np.eye(4), (len(t), 1, 1))
    tq = np.clip(t, t_src[0], t_src[-1])
    out[:, :3, :3] = Slerp(t_src, Rotation.from_matrix(T_src[:, :3, :3]))(tq).as_matrix()
    for k in range(3):
        out[:, k, 3] = np.interp(tq, t_src, T_src[:, k, 3])
    return out


def _stamp_lines(path: Path) -> list[str]:
    return [ln.strip() for ln in path.read_text().splitlines() if ln.strip()]


def _oxts_record(path: Path) -> np.ndarray | None:
    """One OXTS file -> (30,) or None when missing, short or not finite (the devkit's empty record)."""
    if not path.is_file():
        return None
    try:
        vals = np.array([float(v) for v in path.read_text().split()])
    except ValueError:
        return None
    if vals.size < OXTS_NUMBERS or not np.all(np.isfinite(vals[:6])):
        return None
    return vals[:OXTS_NUMBERS]


# --------------------------------------------------------------------------- the drive

def find_drive(folder: Path) -> tuple[Path, str]:
    """Accept the drive folder (``..._sync`` / ``..._extract``) or a date folder holding exactly one drive."""
    folder = Path(folder)
    if not folder.is_dir():
        raise UserError("drive folder not found", folder)
    if not (folder / "velodyne_points").is_dir():
        drives = sorted(p for p in folder.iterdir() if (p / "velodyne_points").is_dir())
        if len(drives) != 1:
            raise UserError("not a KITTI raw drive (no velodyne_points/ folder"
                            + (f"; it holds {len(drives)} drives: name one)" if drives else ")"), folder)
        folder = drives[0]
    kind = "extract" if folder.name.endswith("_extract") else "sync"
    for sub in ("velodyne_points", "oxts"):
        if not (folder / sub / "timestamps.txt").is_file():
            raise UserError(f"{sub}/timestamps.txt not found (a raw drive has velodyne_points and oxts)", folder)
    return folder, kind


def read_raw_drive(folder: Path) -> RawDrive:
    """Read a raw drive (module docstring); refuses missing calibration, scans or timestamps."""
    folder, kind = find_drive(folder)
    date_dir = folder.parent
    if not (date_dir / CALIB_FILES[0]).is_file() and (folder / CALIB_FILES[0]).is_file():
        date_dir = folder
    Tr, T_velo_imu, P, calib_files = read_drive_calib(date_dir)
    name = folder.name.rsplit("_", 1)[0] if folder.name.endswith(("_sync", "_extract")) else folder.name

    vts_path = folder / "velodyne_points" / "timestamps.txt"
    ots_path = folder / "oxts" / "timestamps.txt"
    vstamps, ostamps = _stamp_lines(vts_path), _stamp_lines(ots_path)
    if not vstamps:
        raise UserError("timestamps file is empty", vts_path)
    vdata = folder / "velodyne_points" / "data"
    suffix = ".txt" if kind == "extract" and not any(vdata.glob("*.bin")) else ".bin"
    scans = [vdata / f"{k:010d}{suffix}" for k in range(len(vstamps))]
    have_scan = np.array([p.is_file() for p in scans])
    if not have_scan.any():
        raise UserError(f"no {suffix} scans named 0000000000{suffix}.. (one a timestamps.txt line)", vdata)
    records = [_oxts_record(folder / "oxts" / "data" / f"{k:010d}.txt") for k in range(len(ostamps))]
    have_oxts = np.array([r is not None for r in records])
    if not have_oxts.any():
        raise UserError("no readable OXTS record (30 numbers a file)", folder / "oxts" / "data")
    oxts_lines = [(folder / "oxts" / "data" / f"{k:010d}.txt").read_text().strip() if have_oxts[k] else ""
                  for k in range(len(records))]
    t_oxts_all = read_datetimes(ots_path)
    t_scan_all = read_datetimes(vts_path)
    _check_increasing(t_scan_all, vts_path)
    _check_increasing(t_oxts_all[have_oxts], ots_path)
    dropped: dict[str, list[int]] = {}
    notes: list[str] = []

    oxts_ok = np.nonzero(have_oxts)[0]
    T_oxts = oxts_to_poses(np.stack([records[k] for k in oxts_ok]))
    if kind == "sync":
        if len(ostamps) != len(vstamps):
            raise UserError(f"{len(ostamps)} OXTS timestamps but {len(vstamps)} scan timestamps "
                            f"(a sync drive has one record a scan)", ots_path)
        keep = have_scan & have_oxts
        dropped_oxts = np.nonzero(have_scan & ~have_oxts)[0]
        T_all = np.full((len(vstamps), 4, 4), np.nan)
        T_all[oxts_ok] = T_oxts
        T_scan = T_all[keep]
    else:
        t_ok = t_oxts_all[oxts_ok]
        inside = (t_scan_all >= t_ok[0]) & (t_scan_all <= t_ok[-1])
        keep = have_scan & inside
        dropped_oxts = np.nonzero(have_scan & ~inside)[0]
        T_scan = interpolate_poses(t_ok, T_oxts, t_scan_all[keep])
        gaps = np.diff(t_ok)
        far = [int(k) for k in np.nonzero(keep)[0]
               if gaps[min(max(np.searchsorted(t_ok, t_scan_all[k]) - 1, 0), len(gaps) - 1)] > 0.1]
        if far:
            notes.append(f"{len(far)} scans fall in OXTS gaps over 0.1 s: their poses are interpolated across the gap")
    if (~have_scan).any():
        dropped["no scan file"] = [int(k) for k in np.nonzero(~have_scan)[0]]
    if len(dropped_oxts):
        dropped["no OXTS record" if kind == "sync" else "outside the OXTS records"] = [int(k) for k in dropped_oxts]
    if keep.sum() < 2:
        raise UserError(f"only {int(keep.sum())} frames have both a scan and an OXTS pose", folder)
    for why, frames in dropped.items():
        notes.append(f"{len(frames)} frames dropped ({why}; the devkit gives them no pose): raw frames "
                     + ", ".join(map(str, frames[:8])) + (" ..." if len(frames) > 8 else ""))
    bad_imu = sum(1 for k in oxts_ok if not np.isfinite(records[k][_IMU_FIELDS]).all())
    if bad_imu:
        notes.append(f"{bad_imu} OXTS records have a non-finite acceleration or angular rate: read as IMU holes "
                     "(the scan pairs they touch are marked invalid)")
    dt = np.diff(t_scan_all[keep])
    if dt.size > 2 and (dt > 1.5 * np.median(dt)).any():
        notes.append(f"{int((dt > 1.5 * np.median(dt)).sum())} scan intervals longer than 1.5x the median "
                     f"{np.median(dt) * 1e3:.0f} ms (frames the recorder dropped)")
    idx = np.nonzero(keep)[0]
    T_scan = np.linalg.inv(T_scan[0]) @ T_scan          # relative to the first kept frame (I when it is record 0)
    return RawDrive(folder=folder, kind=kind, name=name, scan_files=[scans[k] for k in idx],
                    scan_stamps=[vstamps[k] for k in idx], times=t_scan_all[keep], T_imu_world=T_scan,
                    Tr=Tr, T_velo_imu=T_velo_imu, P=P,
                    oxts_stamps=[ostamps[k] for k in oxts_ok], oxts_lines=[oxts_lines[k] for k in oxts_ok],
                    calib_files=calib_files, dropped=dropped, notes=notes)


def _check_increasing(t: np.ndarray, path: Path) -> None:
    bad = np.nonzero(np.diff(t) <= 0)[0]
    if bad.size:
        raise UserError(f"line {bad[0] + 2}: timestamps are not strictly increasing (time goes back "
                        f"{-np.diff(t)[bad[0]]:.3f} s)", path)


def cam0_poses(drive: RawDrive) -> np.ndarray:
    """The drive's OXTS poses as KITTI odometry ground truth: rectified cam0 of frame k in cam0 of frame 0.

    ``P_k = T_cam_imu inv(T_imu_0) T_imu_k inv(T_cam_imu)`` with ``T_cam_imu = Tr T_velo_imu``;
    a reader applying ``inv(Tr) P_k Tr`` gets the Velodyne poses ``T_velo_imu T_k inv(T_velo_imu)``.
    """
    T_cam_imu = drive.Tr @ drive.T_velo_imu
    return T_cam_imu @ drive.T_imu_world @ np.linalg.inv(T_cam_imu)
