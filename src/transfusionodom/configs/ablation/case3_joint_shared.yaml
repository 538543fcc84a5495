# Not a paper row: ablation case (3), joint reading (one Transformer, three token sets),
# WITH the shared vertex/normal backbone the paper added after case (3) overfitted. Beside
# case3_joint.yaml it shows what the sharing alone does to case (3).
base: ../paper.yaml
model:
  homogeneous_fusion: transformer
  heterogeneous_fusion: transformer
  transformer_mode: joint
  share_lidar_backbone: true
