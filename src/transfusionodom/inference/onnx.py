"""ONNX Runtime inference: :class:`OnnxModel`, a model written by ``tfodom export``.

``model.onnx`` holds the network in float32, one input per modality and three outputs
(:data:`OUTPUTS`); the checkpoint's config and IMU normalisation statistics travel in its metadata,
so ``tfodom predict --onnx`` and ``Predictor.from_onnx`` need nothing else. ``onnx`` and
``onnxruntime`` are the optional ``onnx`` extra, imported only when used.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch

from transfusionodom import config as config_mod
from transfusionodom.errors import UserError, first_line
from transfusionodom.training.loss import OdometryLoss
from transfusionodom.training.module import flatten_inputs

OUTPUTS = ("translation", "rotation", "log_var")
META_CONFIG, META_STATS = "transfusionodom.config", "transfusionodom.norm_stats"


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
    (N,3|4), log_var (N,6)} torch tensors; :meth:`pair_fn` gives a :data:`~transfusionodom.inference.runner.PairFn`.
    """

    def __init__(self, source: str | Path | bytes, threads: int = 0):
        _, ort = require_onnx()
        where = "ONNX model" if isinstance(source, bytes) else Path(source)
        if not isinstance(source, bytes) and not Path(source).is_file():
            raise UserError("ONNX model not found", source)
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads or torch.get_num_threads()
        opts.log_severity_level = 3
        try:
            self.session = ort.InferenceSession(source if isinstance(source, bytes) else str(source), opts,
                                                providers=["CPUExecutionProvider"])
            meta = self.session.get_modelmeta().custom_metadata_map
            self.cfg = config_mod.from_dict(json.loads(meta[META_CONFIG]))
            self.norm_stats = json.loads(meta.get(META_STATS, "{}"))
        except KeyError:
            raise UserError("not a transfusionodom ONNX model (no config in its metadata; "
                            "make it with tfodom export)", where) from None
        except Exception as exc:  # truncated or foreign file
            raise UserError(f"cannot read ONNX model ({first_line(exc)})",
                            where) from None
        self.input_names = [i.name for i in self.session.get_inputs()]
        self.hparams = {"config": json.loads(meta[META_CONFIG]), "norm_stats": self.norm_stats}
        self.where = where
        extra = [n for n in self.input_names if n not in self.cfg.data.modalities]
        outs = [o.name for o in self.session.get_outputs()]
        if extra or sorted(outs) != sorted(OUTPUTS):
            raise UserError(f"the graph's inputs {self.input_names} / outputs {outs} disagree with its metadata "
                            f"(modalities {list(self.cfg.data.modalities)}, outputs {list(OUTPUTS)}); export it again "
                            "with tfodom export", where)

    def __call__(self, inputs: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        feed = {k: inputs[k].detach().float().contiguous().cpu().numpy() for k in self.input_names}
        try:
            got = self.session.run(list(OUTPUTS), feed)
        except Exception as exc:   # onnxruntime's own error types: the graph does not take these inputs
            shapes = {k: list(v.shape[1:]) for k, v in feed.items()}
            raise UserError(f"the graph does not take the inputs its metadata's config gives {shapes} "
                            f"({first_line(exc, 160)}); export it again with tfodom export",
                            getattr(self, "where", "ONNX model")) from None
        out = {k: torch.from_numpy(v) for k, v in zip(OUTPUTS, got)}
        rot = int(self.cfg.model.rotation_dim)
        if out["rotation"].shape[-1] != rot or out["translation"].shape[-1] != 3 or out["log_var"].shape[-1] != 6:
            raise UserError(f"the graph's outputs {[list(v.shape[1:]) for v in out.values()]} disagree with its "
                            f"metadata (rotation_dim {rot}); export it again with tfodom export",
                            getattr(self, "where", "ONNX model"))
        return out

    def pair_fn(self):
        """(batch) -> relative poses (B, 4, 4) float64, bounded log-variances (B, 6), as
        :func:`transfusionodom.inference.runner.model_pair_fn` does for a PyTorch model."""
        criterion = OdometryLoss(self.cfg.loss)

        def fn(batch: dict):
            out = self(flatten_inputs(batch["inputs"]))                          # (B*1, ...)
            return criterion.relative_poses(out, torch.float64), criterion.log_var(out)

        return fn
