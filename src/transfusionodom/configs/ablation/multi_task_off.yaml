# Switch: TransFusionOdom with the plain 6D pose regressor (no log-variance decoders).
base: ../paper.yaml
model:
  multi_task: false
loss:
  weighting: fixed
