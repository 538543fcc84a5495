# Ablation case (5), order B: a Transformer fuses vertex and normal, then concatenate with IMU.
base: ../paper.yaml
model:
  homogeneous_fusion: transformer
  heterogeneous_fusion: concat
  transformer_mode: two_stage
