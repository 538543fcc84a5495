# Ablation case (2): SMAF everywhere.
base: ../paper.yaml
model:
  homogeneous_fusion: smaf
  heterogeneous_fusion: smaf
