"""precision auto: chosen by the (mocked) hardware; explicit values win; emulated bf16 warns once;
the bench skips emulated modes; the GPU check's CPU-testable parts."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch

from transfusionodom import precision as P
from transfusionodom.cli import main
from transfusionodom.config import load_config
from transfusionodom.errors import UserError

AMX = P.CpuInfo("Intel Xeon (mocked)", {"avx2": True, "avx512f": True, "avx512_bf16": True, "amx": True})
AVX512_BF16 = P.CpuInfo("AMD EPYC 9004 (mocked)", {"avx2": True, "avx512f": True, "avx512_bf16": True, "amx": False})
AVX2 = P.CpuInfo("AMD EPYC (mocked)", {"avx2": True, "avx512f": False, "avx512_bf16": False, "amx": False})


@pytest.fixture
def machine(monkeypatch):
    """machine(cpu, cuda=None): pretend to run on that CPU and CUDA device (name, bf16) or none."""
    monkeypatch.setattr(P, "_warned", set())
    monkeypatch.setattr(P, "_announced", set())
    monkeypatch.setattr(P, "bf16_slowdown", lambda n=256: 187.0)

    def set_(cpu: P.CpuInfo, cuda=None):
        monkeypatch.setattr(P, "cpu_info", lambda: cpu)
        monkeypatch.setattr(P, "cuda_status", lambda: cuda)

    return set_


@pytest.mark.parametrize("cpu,train,infer", [(AMX, "bf16-mixed", "bf16"), (AVX512_BF16, "bf16-mixed", "bf16"),
                                             (AVX2, "32-true", "fp32")])
def test_auto_picks_bf16_only_on_cpus_with_native_bf16(machine, cpu, train, infer):
    machine(cpu)
    choice = P.training_precision("auto", "auto")
    assert choice.precision == train
    assert cpu.model in choice.reason
    assert P.inference_precision("auto", "cpu").precision == infer
    # an explicit GPU accelerator without CUDA does not change the CPU's answer
    assert P.training_precision("auto", "cpu").precision == train


@pytest.mark.parametrize("cuda,train,infer", [(("NVIDIA A100", True), "bf16-mixed", "bf16"),
                                              (("Tesla V100", False), "16-mixed", "fp16")])
def test_auto_on_cuda_picks_bf16_or_fp16_with_loss_scaling(machine, cuda, train, infer):
    machine(AVX2, cuda)
    assert P.training_precision("auto", "auto").precision == train
    assert P.training_precision("auto", "gpu").precision == train
    assert P.inference_precision("auto", "cuda:0").precision == infer
    assert cuda[0] in P.training_precision("auto", "gpu").reason
    # trainer.accelerator=cpu on a GPU machine: the CPU decides
    assert P.training_precision("auto", "cpu").precision == "32-true"


def test_explicit_precision_wins_and_emulated_bf16_warns_once(machine):
    machine(AMX)
    assert P.training_precision("32-true", "cpu").precision == "32-true"
    assert P.inference_precision("fp32", "cpu").precision == "fp32"
    machine(AVX2)
    with pytest.warns(P.EmulatedPrecisionWarning, match="187x slower"):
        assert P.training_precision("bf16-mixed", "cpu").precision == "bf16-mixed"
    with warnings.catch_warnings():
        warnings.simplefilter("error")          # a second warning would raise here
        assert P.inference_precision("bf16", "cpu").precision == "bf16"
        assert P.training_precision("bf16-mixed", "cpu").precision == "bf16-mixed"
    # no warning where bf16 is native
    machine(AMX)
    P._warned.clear()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        P.training_precision("bf16-mixed", "cpu")
    # an explicit bf16 on a GPU without bf16 becomes fp16 with loss scaling
    machine(AVX2, ("Tesla V100", False))
    assert P.training_precision("bf16-mixed", "gpu").precision == "16-mixed"


def test_one_line_says_what_auto_chose_and_why(machine, capsys):
    from transfusionodom.training.trainer import resolve_precision

    machine(AVX2)
    assert resolve_precision("auto", "auto") == "32-true"
    assert resolve_precision("auto", "auto") == "32-true"     # said once only
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["training precision: auto -> 32-true (CPU AMD EPYC (mocked) has no AMX or AVX512-BF16, "
                   "bf16 would be emulated)"]


def test_configs_default_to_auto_and_validation_accepts_it(machine, tmp_path):
    from transfusionodom.training.trainer import build_trainer

    assert load_config("paper.yaml").trainer.precision == "auto"
    assert load_config("ablation/case1.yaml").trainer.precision == "auto"
    assert load_config("small.yaml").trainer.precision == "32-true"   # measured: fp32 faster at small widths
    assert load_config("paper.yaml", ["trainer.precision=16-mixed"]).trainer.precision == "16-mixed"
    with pytest.raises(UserError, match="trainer.precision='fp8'"):
        load_config("paper.yaml", ["trainer.precision=fp8"])
    machine(AVX2)
    cfg = load_config("tiny.yaml", ["trainer.precision=auto", "trainer.accelerator=cpu"])
    assert build_trainer(cfg, tmp_path, logger=False).precision == "32-true"
    machine(AMX)
    assert build_trainer(cfg, tmp_path, logger=False).precision == "bf16-mixed"


def test_predict_auto_takes_the_bf16_path_only_where_native(machine, tiny_checkpoint, capsys):
    from transfusionodom.inference.predict import Predictor, load_module, model_pair_fn

    _, ckpt = tiny_checkpoint
    module = load_module(ckpt)
    torch.manual_seed(1)
    from transfusionodom.model.info import example_inputs

    batch = {"inputs": {k: v[:, None] for k, v in example_inputs(module.cfg, batch=3).items()}}   # (B, 1, C, H, W)
    fp32 = model_pair_fn(module, precision="fp32")(batch)
    machine(AVX2)
    auto = model_pair_fn(module)  # the library default stays fp32 ...
    assert torch.equal(auto(batch)[0], fp32[0])
    assert torch.equal(Predictor(module)._fn(batch)[0], fp32[0])   # ... and the Predictor's auto is fp32 here
    machine(AMX)
    low = Predictor(module)._fn(batch)[0]
    assert not torch.equal(low, fp32[0])                            # bf16 rounding
    assert torch.allclose(low, fp32[0], atol=0.05)
    err = capsys.readouterr().err
    assert "inference precision: auto -> fp32" in err and "inference precision: auto -> bf16" in err
    with pytest.raises(UserError, match="fp32 or bf16"):
        model_pair_fn(module, precision="fp16")                     # fp16 only on CUDA


def test_bench_skips_modes_the_cpu_only_emulates(machine):
    from transfusionodom.bench.model import bench_model_config, percent_of, timed_dtypes

    matmul = {"gflops": {"fp32": 100.0, "bf16": 1.0}, "size": {"fp32": 4096, "bf16": 512}}
    machine(AVX2)
    assert timed_dtypes("auto")[0] == ("fp32",)
    assert timed_dtypes("all")[0] == ("fp32", "bf16")
    lines = []
    res = bench_model_config("tiny.yaml", batches=(2,), train_batch=2, repeats=1, log=lines.append, matmul=matmul)
    assert set(res["forward"]) == {"fp32", "fp32_channels_last"} and set(res["train"]) == {"fp32"}
    assert set(res["skipped"]) == {"forward bf16_channels_last", "train bf16", "train bf16_channels_last"}
    skipped = [s for s in lines if "skipped" in s]
    assert len(skipped) == 3 and all("emulated" in s for s in skipped)
    assert "bf16_relative_error_outputs" not in res
    fwd = res["forward"]["fp32"][2]
    assert fwd["percent_of_matmul"] == percent_of(fwd["gflops_achieved"], matmul, "fp32")
    assert any("% of the fp32 matmul" in s for s in lines)
    machine(AMX)
    res = bench_model_config("tiny.yaml", batches=(2,), train_batch=2, repeats=1, log=lines.append, matmul=matmul)
    assert "bf16_channels_last" in res["forward"] and not res["skipped"]
    assert percent_of(5.0, matmul, "bf16") == 500.0


def test_bench_gpu_without_cuda_says_so_in_one_line_and_exits_0(monkeypatch, capsys):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert main(["bench", "--what", "gpu"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == 1 and out[0].startswith("gpu-check: no CUDA device here")


def test_gpu_check_parts_that_run_on_a_cpu(tmp_path):
    from torch.utils.tensorboard import SummaryWriter

    from transfusionodom import geometry
    from transfusionodom.bench.gpu import forward_backward, pose_difference, step_seconds, train_command, within
    from transfusionodom.model.network import model_from_config

    cmd = train_command(tmp_path / "sim", tmp_path / "run", devices=4, steps=50)
    assert {"trainer.strategy=ddp", "trainer.devices=4", "trainer.max_steps=50", "trainer.precision=auto",
            "trainer.accelerator=gpu", "optim.batch_size=8"} <= set(cmd)   # global: 2 windows a GPU
    assert cmd[cmd.index("--config") + 1] == "paper.yaml"
    w = SummaryWriter(str(tmp_path / "run" / "tensorboard"))
    for step in range(4):
        w.add_scalar("train/loss_step", 1.0, step, walltime=100.0 + 0.5 * step)
    w.close()
    assert step_seconds(tmp_path / "run") == pytest.approx([0.5, 0.5, 0.5])
    a = geometry.se3_exp(torch.tensor([[1.0, 0, 0, 0, 0, 0.1], [0.5, 0, 0, 0, 0, 0]], dtype=torch.float64))
    b = a.clone()
    b[0, 0, 3] += 2e-3
    d = pose_difference(a, b)
    assert d["translation_m"] == pytest.approx(2e-3) and d["rotation_rad"] < 1e-12
    assert not within(d) and within(pose_difference(a, a))
    cfg = load_config("tiny.yaml")
    r = forward_backward(cfg, "cpu", "32-true", batch=2, repeats=1)
    assert r["loss_finite"] and r["grads_finite"] and r["relative_error_vs_fp32"] == 0.0
    assert r["parameters_with_grad"] == len(list(model_from_config(cfg).parameters()))
    r = forward_backward(cfg, "cpu", "16-mixed", batch=2, repeats=1)
    assert r["grads_finite"] and 0 < r["relative_error_vs_fp32"] < 0.05


def test_cpu_info_reads_flags(monkeypatch):
    info = P.cpu_info()
    assert set(info.flags) == set(P.ISA_FLAGS) and info.model
    assert ("no " in info.describe()) == (not all(info.flags.values()))
    assert np.isfinite(P.matmul_gflops(torch.float32, 64, 1))


def test_bench_command_names_the_cpu_and_its_instruction_sets(machine, monkeypatch, tmp_path, capsys):
    import json

    from transfusionodom.bench import model as model_bench

    matmul = {"gflops": {"fp32": 180.0, "bf16": 0.9}, "size": {"fp32": 4096, "bf16": 512}}
    monkeypatch.setattr(model_bench, "matmul_figures", lambda repeats=5: matmul)
    machine(AVX2)
    out = tmp_path / "bench.json"
    assert main(["bench", "--configs", "tiny.yaml", "--batches", "2", "--repeats", "1", "--train-batch", "2",
                 "--out", str(out)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("CPU: AMD EPYC (mocked) (avx2; no avx512f, avx512_bf16, amx)")
    assert any("matmul: fp32 180.0 GFLOP/s (4096^2), bf16 0.9 GFLOP/s (512^2)" in s for s in lines)
    assert sum("skipped: bf16 is emulated" in s for s in lines) == 3
    res = json.loads(out.read_text())
    assert res["cpu"]["flags"] == AVX2.flags
    assert res["model"]["configs"][0]["train"]["fp32"]["percent_of_matmul"] > 0
