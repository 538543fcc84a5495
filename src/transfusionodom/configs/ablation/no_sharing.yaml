# Switch: vertex and normal branches with separate ResNet34 weights (Sec. IV.C: sharing
# was introduced against the overfitting of case 3).
base: ../paper.yaml
model:
  share_lidar_backbone: false
