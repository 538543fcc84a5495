# Ablation case (5), order A: concatenate vertex and normal, then the Transformer with IMU.
base: ../paper.yaml
model:
  homogeneous_fusion: concat
  heterogeneous_fusion: transformer
