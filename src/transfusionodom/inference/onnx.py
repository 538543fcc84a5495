"""ONNX Runtime inference: :class:`OnnxModel`, a model written by ``tfodom export``.

``model.onnx`` holds the network in float32, one input per modality and three outputs
(:data:`OUTPUTS`), plus the ICP prior's estimate and Gauss-Newton sigmas (:data:`ICP_OUTPUTS`) for a model
with ``model.lidar_prior``. The checkpoint's config, IMU normalisation statistics and sigma calibration
(gyro-bias estimate included) travel in its metadata, so ``tfodom predict --onnx`` and
``Predictor.from_onnx`` give what the checkpoint gives, with nothing else. ``onnx`` and ``onnxruntime``
are the optional ``onnx`` extra, imported only when used.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch

from transfusionodom import config as config_mod
from transfusionodom.errors import UserError, first_line
from transfusionodom.training.loss import OdometryLoss
from transfusionodom.training.module import flatten_inputs
from transfusionodom.uncertainty.calibration import Calibration

OUTPUTS = ("translation", "rotation", "log_var")
ICP_OUTPUTS = ("lidar_prior", "lidar_prior_sigma")
"""The ICP prior's (B, 6) estimate [t, theta] and its Gauss-Newton sigmas: the reference of the gyro-bias
estimate and a feature of the sigma calibration (:func:`transfusionodom.inference.runner.model_pair_fn`)."""
META_CONFIG, META_STATS = "transfusionodom.config", "transfusionodom.norm_stats"
META_CALIBRATION = "transfusionodom.calibration"


def require_onnx():
    try:
        import onnx
        import onnxruntime
    except ImportError as exc:
        raise UserError(f"ONNX support needs the onnx extra: pip install -e '.[onnx]' ({exc})") from None
    return onnx, onnxruntime


class OnnxModel:
    """An exported model run by ONNX Runtime (CPU), with the config and IMU statistics it carries.

    ``model(inputs)`` maps {modality: (N, C, H, W) float32} to {translation (N,3), rotation
    (N,3|4), log_var (N,6)} torch tensors (and the :data:`ICP_OUTPUTS` where the graph has them);
    :meth:`pair_fn` gives a :data:`~transfusionodom.inference.runner.PairFn`. ``calibration`` is the
    checkpoint's (the identity for a graph exported without one).
    """

    def __init__(self, source: str | Path | bytes, threads: int = 0):
        _, ort = require_onnx()
        where = "ONNX model" if isinstance(source, bytes) else Path(source)
        if not isinstance(source, bytes) and not Path(source).is_file():
            raise UserError("ONNX model not found", source)
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads or torch.get_num_threads()
        opts.log_severity_level = 3
        # no busy-waiting between runs: the caller's pre-processing (and torch) needs those cores; measured on
        # drive 0048's streaming path (2-core AMD EPYC): 27-41 frames/s spinning, 43-50 without
        opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
        try:
            self.session = ort.InferenceSession(source if isinstance(source, bytes) else str(source), opts,
                                                providers=["CPUExecutionProvider"])
            meta = self.session.get_modelmeta().custom_metadata_map
            self.cfg = config_mod.from_dict(json.loads(meta[META_CONFIG]))
            self.norm_stats = json.loads(meta.get(META_STATS, "{}"))
            self.calibration = Calibration.from_dict(json.loads(meta.get(META_CALIBRATION, "null")))
        except KeyError:
            raise UserError("not a transfusionodom ONNX model (no config in its metadata; "
                            "make it with tfodom export)", where) from None
        except ValueError as exc:   # a calibration entry that does not parse
            raise UserError(f"bad calibration in the ONNX model's metadata ({first_line(exc)})", where) from None
        except Exception as exc:  # truncated or foreign file
            raise UserError(f"cannot read ONNX model ({first_line(exc)})",
                            where) from None
        self.input_names = [i.name for i in self.session.get_inputs()]
        self.hparams = {"config": json.loads(meta[META_CONFIG]), "norm_stats": self.norm_stats}
        self.where = where
        extra = [n for n in self.input_names if n not in self.cfg.data.modalities]
        outs = [o.name for o in self.session.get_outputs()]
        self.outputs = OUTPUTS + (ICP_OUTPUTS if set(ICP_OUTPUTS) <= set(outs) else ())
        if extra or sorted(outs) != sorted(self.outputs):
            raise UserError(f"the graph's inputs {self.input_names} / outputs {outs} disagree with its metadata "
                            f"(modalities {list(self.cfg.data.modalities)}, outputs {list(OUTPUTS)}); export it again "
                            "with tfodom export", where)
        if self.calibration.needs_icp and not self.has_icp:
            raise UserError("the calibration in its metadata reads the ICP prior's sigmas, which the graph does not "
                            "output; export it again with tfodom export", where)

    @property
    def has_icp(self) -> bool:
        """The graph outputs the ICP prior's estimate and sigmas (a model with ``model.lidar_prior``)."""
        return self.outputs[len(OUTPUTS):] == ICP_OUTPUTS

    def __call__(self, inputs: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        feed = {k: inputs[k].detach().float().contiguous().cpu().numpy() for k in self.input_names}
        try:
            got = self.session.run(list(self.outputs), feed)
        except Exception as exc:   # onnxruntime's own error types: the graph does not take these inputs
            shapes = {k: list(v.shape[1:]) for k, v in feed.items()}
            raise UserError(f"the graph does not take the inputs its metadata's config gives {shapes} "
                            f"({first_line(exc, 160)}); export it again with tfodom export",
                            getattr(self, "where", "ONNX model")) from None
        out = {k: torch.from_numpy(v) for k, v in zip(self.outputs, got)}
        rot = int(self.cfg.model.rotation_dim)
        if out["rotation"].shape[-1] != rot or out["translation"].shape[-1] != 3 or out["log_var"].shape[-1] != 6 \
                or any(out[k].shape[-1] != 6 for k in self.outputs[len(OUTPUTS):]):
            raise UserError(f"the graph's outputs {[list(v.shape[1:]) for v in out.values()]} disagree with its "
                            f"metadata (rotation_dim {rot}); export it again with tfodom export",
                            getattr(self, "where", "ONNX model"))
        return out

    def pair_fn(self):
        """(batch) -> relative poses (B, 4, 4) float64, bounded log-variances (B, 6) and, for a graph with
        the ICP outputs, the ICP prior's ``{"theta", "t", "sigma"}``, as
        :func:`transfusionodom.inference.runner.model_pair_fn` does for a PyTorch model."""
        criterion = OdometryLoss(self.cfg.loss)

        def fn(batch: dict):
            out = self(flatten_inputs(batch["inputs"]))                          # (B*1, ...)
            T, s = criterion.relative_poses(out, torch.float64), criterion.log_var(out)
            if not self.has_icp:
                return T, s
            lidar = out["lidar_prior"]
            return T, s, {"theta": lidar[:, 3:].float(), "t": lidar[:, :3].float(), "sigma": out["lidar_prior_sigma"].float()}

        return fn
