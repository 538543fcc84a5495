"""TransFusionOdom: Transformer-based LiDAR-inertial fusion odometry in PyTorch."""

__version__ = "0.1.0"
