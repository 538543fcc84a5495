"""The simulator behind ``tfodom simulate``: seeded towns, LiDAR, IMU, RGB-D, KITTI/Gazebo layouts."""

from transfusionodom.sim.simulate import bench_simulator, ground_truth, simulate

__all__ = ["simulate", "ground_truth", "bench_simulator"]
