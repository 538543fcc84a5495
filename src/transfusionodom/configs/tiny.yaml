# For tests only: one block per layer, tiny widths, 16 x 64 images; one Transformer encoder
# layer per T_l (model.depth: 1, from small.yaml; paper.yaml has 8).
base: small.yaml
data:
  window: 2
preprocess:
  height: 16
  width: 64
model:
  lidar_layers: [1, 1, 1, 1]
  imu_layers: [1, 1, 1, 1]
  widths: [8, 16, 16, 32]
  stem_width: 8
  token_grids: [[4, 8], [2, 4], [2, 4], [1, 2]]
  head_width: 64
optim:
  batch_size: 2
