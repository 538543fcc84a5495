# The demo's learned LiDAR-only baseline: the fused model's recipe without the IMU.
base: fused.yaml
data:
  modalities: [vertex, normal]
model:
  imu_prior: none                 # no IMU to integrate
