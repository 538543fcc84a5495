# Uni-modal IMU (ResNet18 branch; T_l is self-attention over IMU tokens).
base: paper.yaml
data:
  modalities: [imu]
