"""``tfodom import kitti-raw``: a KITTI raw drive -> the KITTI-odometry layout (:mod:`.layout`).

Scans are linked (``--copy``: copied; an extract drive's text scans are always written as
.bin), ``times.txt`` is the Velodyne timestamps from the first scan, ``calib.txt`` holds
``Tr = R_rect_00 [R T]_velo_to_cam`` and the ``P_rect_0k`` found, ``poses/NN.txt`` the
devkit's OXTS poses in rectified cam0 (:func:`~transfusionodom.io.kitti_raw.cam0_poses`),
and the OXTS records of the frames kept go to ``raw/<drive>/oxts`` where the ``kitti``
source reads its IMU.
"""

from __future__ import annotations

import shutil
from pathlib import Path

from tqdm import tqdm

from transfusionodom.io.importers.layout import staged
from transfusionodom.io.clouds import read_txt
from transfusionodom.io.kitti_raw import cam0_poses, read_raw_drive


def import_kitti_raw(drive_dir: Path, out: Path, seq: str = "00", copy: bool = False, force: bool = False,
                     progress: bool = True) -> dict:
    """Import one raw drive as sequence ``seq`` of ``out``; returns the provenance written to dataset.json."""
    drive = read_raw_drive(Path(drive_dir))
    folder = f"{drive.name}_{drive.kind}"
    with staged(out, seq, folder) as st:
        files = tqdm(drive.scan_files, desc=f"scans of {folder}", unit="scan", disable=not progress, leave=False)
        if drive.kind == "extract" and drive.scan_files[0].suffix == ".txt":
            for i, f in enumerate(files):
                st.write_scan(i, read_txt(f))
        elif copy:
            for i, f in enumerate(files):
                shutil.copyfile(f, st.scan_path(i))
        else:
            st.link_scans(files)
        st.write_frames(drive.times, drive.Tr, cam0_poses(drive), drive.P)
        st.write_oxts(drive.oxts_stamps, drive.oxts_lines, drive.scan_stamps)
        prov = {
            "importer": "kitti-raw",
            "source": str(drive.folder.resolve()),
            "drive": drive.name, "kind": drive.kind, "frames": len(drive.scan_files),
            "scans": "copied" if copy or drive.kind == "extract" else "linked",
            "calibration": [str(p.resolve()) for p in drive.calib_files],
            "Tr": "R_rect_00 [R T] of calib_velo_to_cam.txt (Velodyne -> rectified cam0)",
            "poses": "KITTI raw devkit convertOxtsToPose (Mercator scale of the first fix, R = Rz(yaw) Ry(pitch) "
                     "Rx(roll)), IMU -> Velodyne (calib_imu_to_velo) -> cam0 (Tr), frame 0 = identity"
                     + ("; interpolated at the scan times" if drive.kind == "extract" else ""),
            "imu": f"raw/{folder}/oxts ({len(drive.oxts_lines)} records)",
            "dropped_frames": drive.dropped, "notes": drive.notes,
        }
        st.install(out, prov, force=force)
    return prov
