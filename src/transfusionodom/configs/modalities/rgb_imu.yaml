# Generalisation table (Sec. IV.E), R-(3) RGB + IMU.
# Same-kind modalities (vertex/normal, rgb/depth) are fused by SMAF, groups by T1..T4.
base: ../paper.yaml
data:
  modalities: [rgb, imu]
