"""The simulator behind ``tfodom simulate``: seeded towns, LiDAR, IMU, RGB-D, KITTI/Gazebo layouts."""

from transfusionodom.sim.bench import bench_simulator
from transfusionodom.sim.realism import Realism
from transfusionodom.sim.simulate import ground_truth, simulate

__all__ = ["simulate", "ground_truth", "bench_simulator", "Realism"]
