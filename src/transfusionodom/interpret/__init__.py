"""Looking inside a trained model (paper Sec. IV.B) and at what it is sure of.

- :mod:`.attention`: ``tfodom attention``, the attention of T1..T4 over a sequence (capture, figures).
- :mod:`.cross_attention`: statistics of the attention matrices (blocks, top-k cross counts, overlays).
- :mod:`.smaf`: SMAF mask means against the motion (paper Fig. 8a).
- :mod:`.plots`: the figures of both, from arrays.
- :mod:`.reliance`: ``tfodom reliance``, which input each predicted axis follows.
- :mod:`.uncertainty`: ``tfodom uncertainty``, per-axis error against the predicted sigma, calibration.
"""
