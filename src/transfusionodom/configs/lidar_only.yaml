# Uni-modal LiDAR (vertex + normal fused by SMAF; T_l is self-attention over LiDAR tokens).
base: paper.yaml
data:
  modalities: [vertex, normal]
