"""KITTI's Velodyne-to-cam0 extrinsics (``Tr`` in each sequence's calib.txt).

Sequences recorded on the same day share one ``Tr``. The values are KITTI's
(odometry devkit calib files); they let the project convert the real ground
truth in ../shared/data/kitti/poses (cam0) into the Velodyne frame when no
calib.txt is at hand. A dataset's own calib.txt always wins.
"""

from __future__ import annotations

import numpy as np

_TR_BY_DATE = {
    "2011_10_03": [4.276802385584e-04, -9.999672484946e-01, -8.084491683471e-03, -1.198459927713e-02,
                   -7.210626507497e-03, 8.081198471645e-03, -9.999413164504e-01, -5.403984729748e-02,
                   9.999738645903e-01, 4.859485810390e-04, -7.206933692422e-03, -2.921968648686e-01],
    "2011_09_30": [-1.857739385241e-03, -9.999659513510e-01, -8.039975204516e-03, -4.784029760483e-03,
                   -6.481465826011e-03, 8.051860151134e-03, -9.999466081774e-01, -7.337429464231e-02,
                   9.999773098287e-01, -1.805528627661e-03, -6.496203536139e-03, -3.339968064433e-01],
    "2011_09_26": [2.347736981471e-04, -9.999441545438e-01, -1.056347781105e-02, -2.796816941295e-03,
                   1.044940741659e-02, 1.056535364138e-02, -9.998895741176e-01, -7.510879138296e-02,
                   9.999453885620e-01, 1.243653783865e-04, 1.045130299567e-02, -2.721327964059e-01],
}

# odometry sequence -> (raw drive, first raw frame, last raw frame); KITTI odometry devkit readme.
SEQUENCE_TO_DRIVE = {
    "00": ("2011_10_03_drive_0027", 0, 4540),
    "01": ("2011_10_03_drive_0042", 0, 1100),
    "02": ("2011_10_03_drive_0034", 0, 4660),
    "03": ("2011_09_26_drive_0067", 0, 800),  # raw drive never published: no IMU
    "04": ("2011_09_30_drive_0016", 0, 270),
    "05": ("2011_09_30_drive_0018", 0, 2760),
    "06": ("2011_09_30_drive_0020", 0, 1100),
    "07": ("2011_09_30_drive_0027", 0, 1100),
    "08": ("2011_09_30_drive_0028", 1100, 5170),
    "09": ("2011_09_30_drive_0033", 0, 1590),
    "10": ("2011_09_30_drive_0034", 0, 1200),
}


def kitti_tr(sequence: str) -> np.ndarray:
    """The 4x4 Velodyne-to-cam0 transform ``Tr`` of KITTI odometry sequence 00-10."""
    if sequence not in SEQUENCE_TO_DRIVE:
        raise KeyError(f"no KITTI calibration known for sequence {sequence!r} (00-10 only)")
    date = SEQUENCE_TO_DRIVE[sequence][0][:10]
    T = np.eye(4)
    T[:3, :4] = np.asarray(_TR_BY_DATE[date]).reshape(3, 4)
    return T
