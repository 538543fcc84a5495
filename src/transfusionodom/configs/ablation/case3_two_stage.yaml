# Ablation case (3), other reading: a Transformer fuses vertex and normal into LiDAR,
# then a second Transformer fuses LiDAR with IMU (two stages per layer). Without the shared
# vertex/normal backbone, as the paper ran it: it introduced the sharing afterwards "to
# overcome the overfitting problem" of case (3) (case3_two_stage_shared.yaml: with sharing).
base: ../paper.yaml
model:
  homogeneous_fusion: transformer
  heterogeneous_fusion: transformer
  transformer_mode: two_stage
  share_lidar_backbone: false
