"""``tfodom bench --what step``: one training step split into its parts."""

from __future__ import annotations

import pytest

from transfusionodom.bench.step import PHASES, bench_step, op_category
from transfusionodom.config import load_config
from transfusionodom.model.info import model_info


def test_profiler_ops_fall_into_the_named_parts():
    assert op_category("aten::mkldnn_convolution") == op_category("aten::convolution_backward") == "convolutions"
    assert op_category("aten::native_batch_norm_backward") == "BatchNorm"
    for name in ("aten::addmm", "aten::bmm", "aten::_softmax", "aten::native_layer_norm", "MmBackward0"):
        assert op_category(name) == "Transformer", name
    assert op_category("aten::add_") == op_category("aten::max_pool2d") == "other network"


def test_a_tiny_step_is_split_into_parts_that_add_up():
    icp, res_reused = {}, None
    for prior in ("point_to_plane", "none"):
        lines = []
        res = bench_step("tiny.yaml", steps=2, warmup=1, frames=16, log=lines.append,
                         overrides=(f"model.lidar_prior={prior}", "optim.batch_size=4", "trainer.precision=32-true"))
        ph = res["phases"]
        assert list(ph) == list(PHASES) and all(v >= 0 for v in ph.values())
        assert res["step_s"] == pytest.approx(sum(ph.values()))
        assert sum(res["percent"].values()) == pytest.approx(100.0)
        assert ph["convolutions"] > 0 and ph["Transformer"] > 0 and ph["optimiser"] > 0 and ph["data loading"] > 0
        assert res["batch_pairs"] == 4 * 2                      # 4 windows of tiny.yaml's 2 pairs
        assert res["percent_of_matmul"] == pytest.approx(100 * res["gflops"] / res["matmul"]["gflops"]["fp32"],
                                                         abs=0.06)
        assert lines[0].startswith("  tiny.yaml: 8 pairs a step, 32-true") and "% of the fp32 matmul" in lines[0]
        assert len(lines) == 2 + len(PHASES) + (prior != "none")    # + the roofline's and the ICP's reuse line
        roof = res["roofline"]                                      # the measured roofline of the step
        assert "of its roofline" in lines[1] and roof["bandwidth_gbs"] > 0
        assert roof["step_s"] == pytest.approx(sum(roof["phases"].values()))
        assert roof["percent_of_roofline"] == pytest.approx(100 * roof["step_s"] / res["step_s"], abs=0.06)
        assert roof["phases"]["convolutions"] > 0 and roof["phases"]["optimiser"] > 0
        gflop = roof["gflop_by_part"]                               # PyTorch's FLOP formulas, as model-info's
        fwd = model_info(load_config("tiny.yaml", [f"model.lidar_prior={prior}"]))["flops_per_pair"] * 8 / 1e9
        assert gflop["forward"] + gflop["ICP prior"] == pytest.approx(fwd, rel=0.02)  # model-info counts the ICP in
        assert (gflop["ICP prior"] > 0) == (prior != "none")
        assert 1.2 < gflop["backward"] / gflop["forward"] <= 2.0    # <= 2: the first layers need no input gradient
        assert (res["icp_reused_s"] is None) == (prior == "none")
        icp[prior] = ph["ICP prior"]
        res_reused = res if prior != "none" else res_reused
    assert res_reused["icp_reused_s"] < icp["point_to_plane"]   # handing over is cheaper than computing
    assert icp["point_to_plane"] > 5 * icp["none"]              # the ICP is where its time is counted
