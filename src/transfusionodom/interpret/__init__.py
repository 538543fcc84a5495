"""Looking inside a trained model (paper Sec. IV.B) and at what it is sure of.

- :mod:`.attention`: ``tfodom attention``, the attention of T1..T4 over a sequence (capture, figures).
- :mod:`.cross_attention`: statistics of the attention matrices (blocks, top-k cross counts, overlays).
- :mod:`.smaf`: SMAF mask means against the motion and their figure (paper Fig. 8a).
- :mod:`.plots`: the attention figures, from arrays, and how figures are saved.
- :mod:`.reliance`: ``tfodom reliance``, which input each predicted axis follows.
- :mod:`.uncertainty`: ``tfodom uncertainty``, per-axis error against the predicted sigma, calibration.
"""
