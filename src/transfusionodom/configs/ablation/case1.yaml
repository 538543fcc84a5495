# Ablation case (1): concatenation everywhere (vertex<->normal and LiDAR<->IMU).
base: ../paper.yaml
model:
  homogeneous_fusion: concat
  heterogeneous_fusion: concat
