"""Uncertainty on arrays: nothing here runs a model (:mod:`transfusionodom.inference.calibrate` does).

- :mod:`.calibration`: the per-axis sigma maps (:class:`~.calibration.Calibration`) and their stored form;
- :mod:`.fits`: the fits on arrays (isotonic, variance scale, quantile bins, the ICP score);
- :mod:`.bias`: the gyro-bias estimate from the ICP; :mod:`.turn_rate`: the turn term;
- :mod:`.covariance`: per-pair covariances, their propagation along the trajectory, their files;
- :mod:`.poses`: relative poses and their six components (the quantities the sigmas are for).
"""
