# The demo's learned IMU-only baseline: the fused model's recipe without the LiDAR.
base: fused.yaml
data:
  modalities: [imu]
model:
  lidar_prior: none               # no scans to register
