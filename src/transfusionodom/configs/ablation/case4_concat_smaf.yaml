# Ablation case (4), order A: concatenate vertex and normal, then SMAF with IMU.
base: ../paper.yaml
model:
  homogeneous_fusion: concat
  heterogeneous_fusion: smaf
