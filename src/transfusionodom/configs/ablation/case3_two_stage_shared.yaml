# Not a paper row: ablation case (3), two-stage reading, WITH the shared vertex/normal
# backbone the paper added after case (3) overfitted. Beside case3_two_stage.yaml it shows
# what the sharing alone does to case (3).
base: ../paper.yaml
model:
  homogeneous_fusion: transformer
  heterogeneous_fusion: transformer
  transformer_mode: two_stage
  share_lidar_backbone: true
