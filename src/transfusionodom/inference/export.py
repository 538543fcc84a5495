"""ONNX export: ``model.onnx`` and ``export.json`` (the check of ONNX Runtime against PyTorch).

:func:`export` (``tfodom export``) writes

- ``OUT/model.onnx``: the network in float32 (opset 17, legacy TorchScript exporter), one input
  per modality of the checkpoint (``vertex`` (N,6,H,W), ``normal`` (N,6,H,W), ``imu``
  (N,C,Hi,Wi), ...; N = pairs, the dynamic axis) and three outputs ``translation`` (N,3),
  ``rotation`` (N,3|4), ``log_var`` (N,6) (raw, before bounding), plus ``lidar_prior`` (N,6) and
  ``lidar_prior_sigma`` (N,6) for a model with the ICP prior. The checkpoint's config, IMU
  normalisation statistics and sigma calibration travel in the model's metadata
  (:class:`~transfusionodom.inference.onnx.OnnxModel` reads them).
- ``OUT/export.json``: the largest absolute difference between ONNX Runtime and PyTorch on each
  output, over real pairs (the first ``n_pairs`` of a sequence: the caller's ``data`` / ``seq``, or
  what its ``sample_data`` gives; ``tfodom export`` without ``--data`` simulates a short sequence), and
  the speed of both (pairs/s, same batches, same thread count), also as % of a 4096^2 fp32 matmul
  timed in the same run (FLOPs per pair from ``model-info``).

Both files are written only once the comparison has run (atomically, temp file + rename).
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import time
from pathlib import Path
from typing import Callable, ContextManager, Iterator, Optional

import torch

from transfusionodom import config as config_mod
from transfusionodom.data.windows import collate_windows
from transfusionodom.errors import UserError
from transfusionodom.fsutil import atomic_path, write_text
from transfusionodom.inference.checkpoint import load_module
from transfusionodom.inference.onnx import (ICP_OUTPUTS, META_CALIBRATION, META_CONFIG, META_STATS, OUTPUTS, OnnxModel,
                                            require_onnx)
from transfusionodom.inference.runner import sequence_pairs
from transfusionodom.inference.imu_rate import dataset_imu_rate, set_imu_regime
from transfusionodom.model.info import model_info
from transfusionodom.precision import matmul_gflops
from transfusionodom.training.module import flatten_inputs

TOLERANCE = 1e-4        # max |ONNX - PyTorch| accepted on every output
OPSET = 17

# (config) -> a context manager yielding (dataset root, sequence, description) of the pairs to compare on
SampleData = Callable[[object], ContextManager[tuple[Path, str, str]]]


def graph_outputs(module) -> tuple[str, ...]:
    """The outputs ``module``'s graph gets: the pose outputs, and the ICP prior's where the model has it."""
    return OUTPUTS + (ICP_OUTPUTS if getattr(module.model, "lidar_prior", "none") != "none" else ())


class _PoseOutputs(torch.nn.Module):
    """The network with positional inputs (ONNX has no dict inputs) and the outputs ``outputs``."""

    def __init__(self, net: torch.nn.Module, names: list[str], outputs: tuple[str, ...]):
        super().__init__()
        self.net, self.names, self.outputs = net, list(names), tuple(outputs)

    def forward(self, *inputs: torch.Tensor) -> tuple[torch.Tensor, ...]:
        out = self.net(dict(zip(self.names, inputs)))
        return tuple(out[k] for k in self.outputs)


def _pool_matrix(n_in: int, n_out: int) -> torch.Tensor:
    """(n_out, n_in) matrix of adaptive average pooling along one axis (PyTorch's bins)."""
    m = torch.zeros(n_out, n_in)
    for i in range(n_out):
        lo, hi = (i * n_in) // n_out, -((-(i + 1) * n_in) // n_out)
        m[i, lo:hi] = 1.0 / (hi - lo)
    return m


@contextlib.contextmanager
def _exportable_pooling() -> Iterator[None]:
    """Adaptive average pooling as two matrix products while tracing.

    The legacy exporter cannot export ``adaptive_avg_pool2d`` to a grid that does not divide the
    map (the paper's token grids, e.g. 16x180 -> 15x18). ``P_h @ x @ P_w^T`` computes the same
    bins; the map sizes are fixed by the config, so they become constants of the graph.
    """
    original = torch.nn.functional.adaptive_avg_pool2d

    def pool(x: torch.Tensor, output_size) -> torch.Tensor:
        h, w = int(x.shape[-2]), int(x.shape[-1])
        gh, gw = (output_size, output_size) if isinstance(output_size, int) else output_size
        gh, gw = h if gh is None else int(gh), w if gw is None else int(gw)
        ph, pw = _pool_matrix(h, gh).to(x), _pool_matrix(w, gw).to(x)
        return ph @ (x @ pw.T)                                   # (N, C, gh, gw)

    torch.nn.functional.adaptive_avg_pool2d = pool
    try:
        yield
    finally:
        torch.nn.functional.adaptive_avg_pool2d = original


def onnx_bytes(module, example: dict[str, torch.Tensor]) -> bytes:
    """Trace ``module.model`` (an OdometryModule's network, eval mode, float32) on ``example``
    ({modality: (N, C, H, W)}, N >= 2) -> the bytes of model.onnx, config, stats and calibration in its
    metadata."""
    import warnings

    onnx, _ = require_onnx()
    names = [m for m in module.cfg.data.modalities if m in example]
    outputs = graph_outputs(module)
    wrapper = _PoseOutputs(module.model.eval(), names, outputs).eval()
    axes = {k: {0: "pairs"} for k in (*names, *outputs)}
    buf = io.BytesIO()
    with torch.no_grad(), _exportable_pooling(), warnings.catch_warnings():
        warnings.simplefilter("ignore")   # tracer warnings about sizes turned into constants (intended)
        torch.onnx.export(wrapper, tuple(example[k] for k in names), buf, input_names=names,
                          output_names=list(outputs), dynamic_axes=axes, opset_version=OPSET, dynamo=False)
    model = onnx.load_from_string(buf.getvalue())
    meta = {META_CONFIG: json.dumps(config_mod.to_dict(module.cfg)),
            META_STATS: json.dumps(module.hparams.get("norm_stats") or {})}
    cal = getattr(module, "calibration", None)
    if cal is not None and not cal.is_identity:
        meta[META_CALIBRATION] = json.dumps(cal.to_dict())
    onnx.helper.set_model_props(model, meta)
    return model.SerializeToString()


def compare(module, onnx_model: OnnxModel, batches: list[dict[str, torch.Tensor]]) -> dict:
    """PyTorch (float32, eval) against ONNX Runtime on the same batches of {modality: (N, C, H, W)}.

    Returns ``max_abs_diff`` per output, ``pairs`` and ``pairs_per_s`` of both (first batch
    excluded from the timing as warm-up when there are several).
    """
    diffs = {k: 0.0 for k in onnx_model.outputs}
    seconds = {"pytorch": 0.0, "onnxruntime": 0.0}
    timed = 0
    for i, x in enumerate(batches):
        t0 = time.perf_counter()
        with torch.no_grad():
            ref = module.model(x)
        t1 = time.perf_counter()
        got = onnx_model(x)
        t2 = time.perf_counter()
        for k in onnx_model.outputs:
            diffs[k] = max(diffs[k], float((got[k] - ref[k].float()).abs().max()))
        if i > 0 or len(batches) == 1:
            seconds["pytorch"] += t1 - t0
            seconds["onnxruntime"] += t2 - t1
            timed += next(iter(x.values())).shape[0]
    return {"max_abs_diff": diffs, "pairs": sum(next(iter(x.values())).shape[0] for x in batches),
            "pairs_per_s": {k: round(timed / max(s, 1e-9), 2) for k, s in seconds.items()}}


def speed_in_matmul_terms(cfg, pairs_per_s: dict[str, float]) -> dict:
    """GFLOP per pair of ``cfg`` (``model-info``'s count), a 4096^2 fp32 matmul timed now, and
    each speed as % of it (what ``tfodom bench`` reports for its own timings)."""
    gflop = float(model_info(cfg)["gflops_per_pair"])
    matmul = matmul_gflops(torch.float32, 4096, 3)
    return {"gflops_per_pair": gflop, "matmul4096_fp32_gflops": round(matmul, 1),
            "percent_of_fp32_matmul": {k: round(100 * v * gflop / matmul, 1) for k, v in pairs_per_s.items()}}


def _pair_batches(pairs, n_pairs: int, batch_size: int) -> list[dict[str, torch.Tensor]]:
    n = min(n_pairs, len(pairs))
    return [flatten_inputs(collate_windows(pairs.__getitems__(list(range(s, min(s + batch_size, n)))))["inputs"])
            for s in range(0, n, batch_size)]


@contextlib.contextmanager
def _evaluation_data(cfg, data: str | None, seq: str | None,
                     sample_data: Optional[SampleData]) -> Iterator[tuple[Path, str, str]]:
    """(dataset root, sequence, description): the given one, else ``sample_data(cfg)``'s."""
    if data:
        yield Path(data), seq or "00", f"{data} sequence {seq or '00'}"
        return
    if sample_data is None:
        raise UserError("no data to compare the ONNX model on: give a dataset folder (tfodom export --data)")
    with sample_data(cfg) as found:
        yield found


def _check_out_dir(out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise UserError("--out exists and is not a folder", out)
    probe = out if out.exists() else next((p for p in out.parents if p.exists()), Path("."))
    if not probe.is_dir():
        raise UserError(f"cannot create --out {out}: this is a file, not a folder", probe)
    if not os.access(probe, os.W_OK | os.X_OK):
        raise UserError("cannot write there (permission denied)", probe)


def export(checkpoint: str | Path, out: str | Path, data: str | None = None, seq: str | None = None,
           n_pairs: int = 32, batch_size: int = 8, log=print, sample_data: Optional[SampleData] = None) -> dict:
    """``tfodom export``: write ``out/model.onnx`` and ``out/export.json``; returns the JSON content.

    The comparison runs on the first ``n_pairs`` pairs of sequence ``seq`` (default 00) of the dataset
    folder ``data``; without ``data``, on those ``sample_data(cfg)`` yields (a context manager of
    (dataset root, sequence, description), entered once the checkpoint is loaded; ``cfg`` is its config)."""
    out = Path(out)
    _check_out_dir(out)
    require_onnx()
    module = load_module(checkpoint)
    with _evaluation_data(module.cfg, data, seq, sample_data) as (root, name, described):
        pairs = sequence_pairs(module.cfg, module.hparams.get("norm_stats") or {}, root, [name],
                               progress=False)[name]
        batches = _pair_batches(pairs, n_pairs, batch_size)
        hz = dataset_imu_rate(module.cfg, root, [name])
    sparse = set_imu_regime(module.model, hz)   # the gains tfodom predict --checkpoint uses on this data
    if not batches:
        raise UserError(f"sequence {name} has no pairs to compare on", root)
    example = {k: torch.cat([v, v])[:2] for k, v in batches[0].items()}   # N = 2: no batch-1 special case
    blob = onnx_bytes(module, example)
    result = {"onnx": "model.onnx", "checkpoint": str(checkpoint), "opset": OPSET, "compared_on": described,
              "inputs": {k: ["pairs", *v.shape[1:]] for k, v in example.items()},
              "outputs": {"translation": ["pairs", 3], "rotation": ["pairs", int(module.cfg.model.rotation_dim)],
                          "log_var": ["pairs", 6], **{k: ["pairs", 6] for k in graph_outputs(module)[len(OUTPUTS):]}},
              "calibration": "none" if getattr(module, "calibration", None) is None or module.calibration.is_identity
              else "the checkpoint's, in the metadata",
              "batch_size": batch_size, "threads": torch.get_num_threads(), "tolerance": TOLERANCE}
    if bool(float(getattr(module.model.head, "sparse_fitted", 0.0))):
        result["imu_gains"] = (f"sparse-IMU (the compared data's IMU runs at {hz:.3g} Hz)" if sparse else
                               "as recorded (100 Hz-class IMU); for a <= 20 Hz IMU (KITTI sync) export with --data "
                               "on such a recording, which bakes the sparse-IMU gains into the graph")
    if getattr(module.model.head, "weighted", False):
        result["gyro_stats"] = ("fixed: the training values (model.prior_fusion=inverse_variance; tfodom predict and "
                                "the Predictor estimate them on each recording, so their poses differ)")
    result.update(compare(module, OnnxModel(blob), batches))
    result["within_tolerance"] = all(v <= TOLERANCE for v in result["max_abs_diff"].values())
    result.update(speed_in_matmul_terms(module.cfg, result["pairs_per_s"]))
    with atomic_path(out / "model.onnx") as tmp:
        tmp.write_bytes(blob)
    write_text(out / "export.json", json.dumps(result, indent=1) + "\n")
    d, s = result["max_abs_diff"], result["pairs_per_s"]
    log(f"wrote {out / 'model.onnx'} and {out / 'export.json'}: max |ONNX - PyTorch| on {result['pairs']} pairs: "
        f"translation {d['translation']:.2e}, rotation {d['rotation']:.2e}, log_var {d['log_var']:.2e}; "
        f"pairs/s: PyTorch {s['pytorch']}, ONNX Runtime {s['onnxruntime']}")
    if "imu_gains" in result:
        log(f"the graph's prior gains: {result['imu_gains']}")
    if "gyro_stats" in result:
        log(f"note: the graph weighs its priors with the gyro's bias and variance of the training data, {result['gyro_stats'][7:]}")
    return result
