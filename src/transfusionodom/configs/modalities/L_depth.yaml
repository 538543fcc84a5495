# Generalisation table (Sec. IV.E), L-(3) LiDAR + depth.
# Same-kind modalities (vertex/normal, rgb/depth) are fused by SMAF, groups by T1..T4.
base: ../paper.yaml
data:
  modalities: [vertex, normal, depth]
