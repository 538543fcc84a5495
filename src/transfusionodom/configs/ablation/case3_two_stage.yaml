# Ablation case (3), other reading: a Transformer fuses vertex and normal into LiDAR,
# then a second Transformer fuses LiDAR with IMU (two stages per layer).
base: ../paper.yaml
model:
  homogeneous_fusion: transformer
  heterogeneous_fusion: transformer
  transformer_mode: two_stage
