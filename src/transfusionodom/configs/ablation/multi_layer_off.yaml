# Switch: TransFusionOdom fusing after ResNet layer 4 only (no multi-layer fusion).
base: ../paper.yaml
model:
  multi_layer: false
