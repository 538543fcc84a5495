# Ablation case (7): as (6) but every layer uses the layer-4 token grid (no multi-scale).
base: ../paper.yaml
model:
  homogeneous_fusion: smaf
  heterogeneous_fusion: transformer
  fixed_token_grid: true
