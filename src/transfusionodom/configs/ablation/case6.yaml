# Ablation case (6) = TransFusionOdom: SMAF (vertex<->normal) + Transformer (LiDAR<->IMU),
# multi-scale token grids.
base: ../paper.yaml
model:
  homogeneous_fusion: smaf
  heterogeneous_fusion: transformer
  fixed_token_grid: false
