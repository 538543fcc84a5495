# Not a paper row: TransFusionOdom (case 6) with a learnable layer that enlarges the raw
# gamma x 6 IMU window to the IMU image size (a transposed convolution) instead of the fixed
# bilinear interpolation. Sec. III.A.2: "We conducted the experiments to compare the
# performance using learnable layer to enlarge the image and a fixed linear interpolation.
# The results show that the latter solution is better."
base: ../paper.yaml
model:
  homogeneous_fusion: smaf
  heterogeneous_fusion: transformer
  imu_enlarge: learned
