"""Inference: running a trained model.

- :mod:`.checkpoint`: :func:`~.checkpoint.load_module` (a checkpoint with its sigma calibration);
- :mod:`.runner`: a model as a function of a batch of pairs, run over a dataset's sequences;
- :mod:`.predict`: whole sequences into KITTI trajectories and the uncertainty files (``tfodom predict``);
- :mod:`.outputs`: those files (sigmas, covariances) and reading them back;
- :mod:`.stream`: the streaming :class:`~.stream.Predictor`;
- :mod:`.onnx`, :mod:`.export`: ONNX Runtime inference and ``tfodom export``;
- :mod:`.calibrate`: the calibration pass that runs a model (``tfodom calibrate``, after training).
"""
