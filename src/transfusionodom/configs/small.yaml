# The paper's architecture scaled for a 2-core CPU (same structure: ResNet34 + ResNet18
# block counts, SMAF + T1..T4, four decoders): 32 x 256 images, widths / 4, token grids
# scaled to the smaller feature maps (8x64, 4x32, 2x16, 1x8).
base: paper.yaml
preprocess:
  height: 32
  width: 256
model:
  widths: [16, 32, 64, 128]
  stem_width: 16
  token_grids: [[8, 16], [4, 12], [2, 8], [1, 6]]
  head_width: 256                 # 128 + 128
  depth: 1                        # one encoder layer per T_l, not paper.yaml's 8: a 2-core CPU budget
optim:
  batch_size: 4
trainer:
  # fp32 on purpose, not `auto`: bf16 convolutions are slow on CPUs at these small widths
  # (docs/notes/2026-12-15-16-cpu-bench.md). On a GPU set trainer.precision=auto.
  precision: 32-true
