# Ablation case (4), order B: SMAF of vertex and normal, then concatenate with IMU.
base: ../paper.yaml
model:
  homogeneous_fusion: smaf
  heterogeneous_fusion: concat
