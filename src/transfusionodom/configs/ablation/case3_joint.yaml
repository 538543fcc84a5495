# Ablation case (3), one reading: ONE Transformer per layer with vertex, normal and IMU
# as three token sets.
base: ../paper.yaml
model:
  homogeneous_fusion: transformer
  heterogeneous_fusion: transformer
  transformer_mode: joint
