# Ablation case (3), one reading: ONE Transformer per layer with vertex, normal and IMU
# as three token sets. Without the shared vertex/normal backbone, as the paper ran it: it
# introduced the sharing afterwards "to overcome the overfitting problem" of case (3)
# (case3_joint_shared.yaml is the same case with sharing, an extra row).
base: ../paper.yaml
model:
  homogeneous_fusion: transformer
  heterogeneous_fusion: transformer
  transformer_mode: joint
  share_lidar_backbone: false
