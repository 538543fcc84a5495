"""ONNX export and ONNX Runtime inference.

``tfodom export --checkpoint CKPT --out DIR [--data DIR --seq NN] [--pairs 32] [--batch-size 8]``
writes

- ``DIR/model.onnx``: the network in float32 (opset 17, legacy TorchScript exporter), one input
  per modality of the checkpoint (``vertex`` (N,6,H,W), ``normal`` (N,6,H,W), ``imu``
  (N,C,Hi,Wi), ...; N = pairs, the dynamic axis) and three outputs ``translation`` (N,3),
  ``rotation`` (N,3|4), ``log_var`` (N,6) (raw, before bounding). The checkpoint's config and IMU
  normalisation statistics travel in the model's metadata, so ``tfodom predict --onnx
  DIR/model.onnx`` and ``Predictor.from_onnx`` need nothing else.
- ``DIR/export.json``: the largest absolute difference between ONNX Runtime and PyTorch on each
  output, over real pairs (the first ``--pairs`` of sequence ``--seq`` of ``--data``; without
  ``--data`` a short sequence is simulated in a temporary folder and removed again), and the
  speed of both (pairs/s, same batches, same thread count), also as % of a 4096^2 fp32 matmul
  timed in the same run (FLOPs per pair from ``model-info``).

Both files are written only once the comparison has run (atomically, temp file + rename).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import tempfile
import time
from pathlib import Path
from typing import Iterator

import numpy as np
import torch

from transfusionodom.errors import UserError, first_line

OUTPUTS = ("translation", "rotation", "log_var")
TOLERANCE = 1e-4        # max |ONNX - PyTorch| accepted on every output
OPSET = 17
_META_CONFIG, _META_STATS = "transfusionodom.config", "transfusionodom.norm_stats"


class _PoseOutputs(torch.nn.Module):
    """The network with positional inputs (ONNX has no dict inputs) and the three pose outputs."""

    def __init__(self, net: torch.nn.Module, names: list[str]):
        super().__init__()
        self.net, self.names = net, list(names)

    def forward(self, *inputs: torch.Tensor) -> tuple[torch.Tensor, ...]:
        out = self.net(dict(zip(self.names, inputs)))
        return tuple(out[k] for k in OUTPUTS)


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


def _require_onnx():
    try:
        import onnx
        import onnxruntime
    except ImportError as exc:
        raise UserError(f"ONNX support needs the onnx extra: pip install -e '.[onnx]' ({exc})") from None
    return onnx, onnxruntime


def onnx_bytes(module, example: dict[str, torch.Tensor]) -> bytes:
    """Trace ``module.model`` (an OdometryModule's network, eval mode, float32) on ``example``
    ({modality: (N, C, H, W)}, N >= 2) -> the bytes of model.onnx, config and stats in its metadata."""
    import warnings

    onnx, _ = _require_onnx()
    from transfusionodom import config as config_mod

    names = [m for m in module.cfg.data.modalities if m in example]
    wrapper = _PoseOutputs(module.model.eval(), names).eval()
    axes = {k: {0: "pairs"} for k in (*names, *OUTPUTS)}
    buf = io.BytesIO()
    with torch.no_grad(), _exportable_pooling(), warnings.catch_warnings():
        warnings.simplefilter("ignore")   # tracer warnings about sizes turned into constants (intended)
        torch.onnx.export(wrapper, tuple(example[k] for k in names), buf, input_names=names,
                          output_names=list(OUTPUTS), dynamic_axes=axes, opset_version=OPSET, dynamo=False)
    model = onnx.load_from_string(buf.getvalue())
    meta = {_META_CONFIG: json.dumps(config_mod.to_dict(module.cfg)),
            _META_STATS: json.dumps(module.hparams.get("norm_stats") or {})}
    onnx.helper.set_model_props(model, meta)
    return model.SerializeToString()


class OnnxModel:
    """An exported model run by ONNX Runtime (CPU), with the config and IMU statistics it carries.

    ``model(inputs)`` maps {modality: (N, C, H, W) float32} to {translation (N,3), rotation
    (N,3|4), log_var (N,6)} torch tensors; :meth:`pair_fn` gives a :data:`predict.PairFn`.
    """

    def __init__(self, source: str | Path | bytes, threads: int = 0):
        from transfusionodom import config as config_mod

        _, ort = _require_onnx()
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
            self.cfg = config_mod.from_dict(json.loads(meta[_META_CONFIG]))
            self.norm_stats = json.loads(meta.get(_META_STATS, "{}"))
        except KeyError:
            raise UserError("not a transfusionodom ONNX model (no config in its metadata; "
                            "make it with tfodom export)", where) from None
        except Exception as exc:  # truncated or foreign file
            raise UserError(f"cannot read ONNX model ({first_line(exc)})",
                            where) from None
        self.input_names = [i.name for i in self.session.get_inputs()]
        self.hparams = {"config": json.loads(meta[_META_CONFIG]), "norm_stats": self.norm_stats}

    def __call__(self, inputs: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        feed = {k: inputs[k].detach().float().contiguous().cpu().numpy() for k in self.input_names}
        return {k: torch.from_numpy(v) for k, v in zip(OUTPUTS, self.session.run(list(OUTPUTS), feed))}

    def pair_fn(self):
        """(batch) -> relative poses (B, 4, 4) float64, bounded log-variances (B, 6), as
        :func:`transfusionodom.inference.predict.model_pair_fn` does for a PyTorch model."""
        from transfusionodom.training.loss import OdometryLoss
        from transfusionodom.training.module import flatten_inputs

        criterion = OdometryLoss(self.cfg.loss)

        def fn(batch: dict):
            out = self(flatten_inputs(batch["inputs"]))                          # (B*1, ...)
            return criterion.relative_poses(out, torch.float64), criterion.log_var(out)

        return fn


def compare(module, onnx_model: OnnxModel, batches: list[dict[str, torch.Tensor]]) -> dict:
    """PyTorch (float32, eval) against ONNX Runtime on the same batches of {modality: (N, C, H, W)}.

    Returns ``max_abs_diff`` per output, ``pairs`` and ``pairs_per_s`` of both (first batch
    excluded from the timing as warm-up when there are several).
    """
    diffs = {k: 0.0 for k in OUTPUTS}
    seconds = {"pytorch": 0.0, "onnxruntime": 0.0}
    timed = 0
    for i, x in enumerate(batches):
        t0 = time.perf_counter()
        with torch.no_grad():
            ref = module.model(x)
        t1 = time.perf_counter()
        got = onnx_model(x)
        t2 = time.perf_counter()
        for k in OUTPUTS:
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
    from transfusionodom.model.info import model_info
    from transfusionodom.precision import matmul_gflops

    gflop = float(model_info(cfg)["gflops_per_pair"])
    matmul = matmul_gflops(torch.float32, 4096, 3)
    return {"gflops_per_pair": gflop, "matmul4096_fp32_gflops": round(matmul, 1),
            "percent_of_fp32_matmul": {k: round(100 * v * gflop / matmul, 1) for k, v in pairs_per_s.items()}}


def _pair_batches(pairs, n_pairs: int, batch_size: int) -> list[dict[str, torch.Tensor]]:
    from transfusionodom.data.windows import collate_windows
    from transfusionodom.training.module import flatten_inputs

    n = min(n_pairs, len(pairs))
    return [flatten_inputs(collate_windows(pairs.__getitems__(list(range(s, min(s + batch_size, n)))))["inputs"])
            for s in range(0, n, batch_size)]


@contextlib.contextmanager
def _evaluation_data(cfg, data: str | None, seq: str | None, frames: int) -> Iterator[tuple[Path, str, str]]:
    """(dataset root, sequence, description): the given one, or a short simulated sequence in a
    temporary folder (removed afterwards)."""
    if data:
        yield Path(data), seq or "00", f"{data} sequence {seq or '00'}"
        return
    from transfusionodom.sim.simulate import simulate

    with tempfile.TemporaryDirectory(prefix="tfodom-export-") as tmp:
        root = Path(tmp) / "sim"
        camera = any(m in cfg.data.modalities for m in ("rgb", "depth"))
        simulate(root, seqs=("00",), frames=frames, seed=0, camera=camera)
        yield root, "00", f"simulated sequence ({frames} frames, town preset, seed 0)"


def _check_out_dir(out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise UserError("--out exists and is not a folder", out)
    probe = out if out.exists() else next((p for p in out.parents if p.exists()), Path("."))
    if not probe.is_dir():
        raise UserError(f"cannot create --out {out}: this is a file, not a folder", probe)
    if not os.access(probe, os.W_OK | os.X_OK):
        raise UserError("cannot write there (permission denied)", probe)


def export(checkpoint: str | Path, out: str | Path, data: str | None = None, seq: str | None = None,
           n_pairs: int = 32, batch_size: int = 8, frames: int = 12, log=print) -> dict:
    """``tfodom export``: write ``out/model.onnx`` and ``out/export.json``; returns the JSON content."""
    from transfusionodom.fsutil import atomic_path, write_text
    from transfusionodom.inference.predict import load_module, sequence_pairs

    out = Path(out)
    _check_out_dir(out)
    _require_onnx()
    module = load_module(checkpoint)
    with _evaluation_data(module.cfg, data, seq, frames) as (root, name, described):
        pairs = sequence_pairs(module.cfg, module.hparams.get("norm_stats") or {}, root, [name],
                               progress=False)[name]
        batches = _pair_batches(pairs, n_pairs, batch_size)
    if not batches:
        raise UserError(f"sequence {name} has no pairs to compare on", root)
    example = {k: torch.cat([v, v])[:2] for k, v in batches[0].items()}   # N = 2: no batch-1 special case
    blob = onnx_bytes(module, example)
    result = {"onnx": "model.onnx", "checkpoint": str(checkpoint), "opset": OPSET, "compared_on": described,
              "inputs": {k: ["pairs", *v.shape[1:]] for k, v in example.items()},
              "outputs": {"translation": ["pairs", 3], "rotation": ["pairs", int(module.cfg.model.rotation_dim)],
                          "log_var": ["pairs", 6]},
              "batch_size": batch_size, "threads": torch.get_num_threads(), "tolerance": TOLERANCE}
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
    return result


# --------------------------------------------------------------------------- CLI


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", required=True, help="a checkpoint of tfodom train")
    parser.add_argument("--out", required=True, help="folder for model.onnx and export.json")
    parser.add_argument("--data", default=None, help="dataset to compare on (default: simulate a short sequence "
                        "in a temporary folder)")
    parser.add_argument("--seq", default=None, help="sequence of --data (default 00)")
    parser.add_argument("--pairs", type=int, default=32, help="pairs compared and timed (default 32)")
    parser.add_argument("--batch-size", type=int, default=8, help="pairs per forward pass (default 8)")
    parser.add_argument("--frames", type=int, default=12, help="frames of the simulated sequence (default 12)")


def run(args: argparse.Namespace) -> int:
    if args.pairs < 1 or args.batch_size < 1:
        raise UserError("--pairs and --batch-size must be >= 1", "tfodom export")
    seq = args.seq.zfill(2) if args.seq and args.seq.isdigit() else args.seq
    result = export(args.checkpoint, args.out, args.data, seq, args.pairs, args.batch_size, args.frames)
    if not result["within_tolerance"]:
        print(f"tfodom export: the ONNX outputs differ from PyTorch by more than {TOLERANCE:g} "
              f"(see {Path(args.out) / 'export.json'})")
        return 1
    return 0
