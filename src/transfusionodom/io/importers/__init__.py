"""Real recordings -> the KITTI-odometry layout every command reads (``tfodom import``, :mod:`transfusionodom.cli.import_recordings`).

- :mod:`.layout`: the staged, all-or-nothing writing of one sequence.
- :func:`.kitti_raw.import_kitti_raw`: a KITTI raw drive (sync or extract).
- :func:`.bag.import_bag`: a ROS 1 ``.bag`` or a ROS 2 bag folder (``.db3`` / ``.mcap``).
- :func:`.clouds.import_clouds`: a folder of ``.pcd`` / ``.ply`` / ``.bin`` scans + poses + an IMU table.
"""
