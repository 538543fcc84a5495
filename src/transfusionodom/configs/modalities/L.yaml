# Generalisation table (Sec. IV.E), LiDAR only (vertex + normal by SMAF; LiDAR-based row).
# Same-kind modalities (vertex/normal, rgb/depth) are fused by SMAF, groups by T1..T4.
base: ../paper.yaml
data:
  modalities: [vertex, normal]
