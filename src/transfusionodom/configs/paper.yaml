# TransFusionOdom as in the paper (Sec. III, implementation table).
# Inputs: stacked vertex + normal maps (6 ch each) and the IMU image (1 ch), 64 x 720.
# (The paper's table says 60 x 720; 64 is the HDL-64's row count and keeps the
#  layer-1 feature map (16 x 180) above the T1 token grid (15 x 18).)
data:
  window: 8
  modalities: [vertex, normal, imu]
preprocess:
  height: 64
  width: 720
  imu_channels: 1
model:
  lidar_layers: [3, 4, 6, 3]      # ResNet34 layers 1-4, shared by vertex and normal
  imu_layers: [2, 2, 2, 2]        # ResNet18 layers 1-4
  widths: [64, 128, 256, 512]
  stem_width: 64
  share_lidar_backbone: true
  homogeneous_fusion: smaf        # vertex <-> normal
  heterogeneous_fusion: transformer  # LiDAR <-> IMU (T1..T4)
  multi_layer: true
  multi_task: true
  token_grids: [[15, 18], [12, 15], [10, 12], [6, 10]]
  fixed_token_grid: false
  # Transformer encoder of T1..T4. The paper takes "most of empirical hyperparameters" from
  # TransFuser (Prakash et al., CVPR 2021), whose published config (transfuser/config.py,
  # branch cvpr2021: n_layer = 8, n_head = 4, block_exp = 4, attn/resid/embd_pdrop = 0.1)
  # uses 8 encoder layers per fusion stage; docs/model.md gives sizes for depth 1 and 8.
  heads: 4
  depth: 8
  mlp_ratio: 4.0
  dropout: 0.1
  imu_enlarge: interpolate        # Sec. III.A.2: fixed interpolation beat a learnable layer
  head_width: 1024                # [SMAF_l4; IMU_l4] = 512 + 512
optim:
  batch_size: 16
