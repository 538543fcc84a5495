"""The roofline's ledger: FLOPs from PyTorch's formulas, bytes of each distinct tensor, views free."""

import pytest
import torch

from transfusionodom.bench.roofline import OpLedger, roofline, stream_bandwidth


def test_roofline_takes_the_larger_term_of_each_operation():
    ops = [("mm", 4e9, 1e8), ("relu", 0.0, 3e9), ("both", 1e9, 1e9)]
    r = roofline(ops, peak_flops=1e9, bandwidth=1e9)
    assert r["s"] == pytest.approx(4.0 + 3.0 + 1.0)
    assert r["memory_bound_s"] == pytest.approx(3.0 + 1.0)          # a tie counts as memory-bound
    assert r["flops"] == pytest.approx(5e9) and r["bytes"] == pytest.approx(4.1e9)
    assert r["compute_s"] == pytest.approx(5.0) and r["memory_s"] == pytest.approx(4.1)


def test_the_ledger_counts_a_matrix_product_and_its_gradient_and_moves_nothing_for_a_view():
    x = torch.randn(64, 128, requires_grad=True)
    w = torch.randn(128, 32, requires_grad=True)
    with OpLedger() as ledger:
        y = x @ w
        ledger.close("forward")
        _ = y.t()                                                    # a view: no traffic
        ledger.close("view")
        torch.relu(y).sum().backward()
        ledger.close("backward")
    fwd = ledger.phases["forward"]
    assert [op[0] for op in fwd] == ["mm"]
    assert fwd[0][1] == 2 * 64 * 128 * 32
    assert fwd[0][2] == 4 * (64 * 128 + 128 * 32 + 64 * 32)
    assert ledger.phases["view"] == []
    bwd = ledger.phases["backward"]
    assert sum(op[1] for op in bwd) == 2 * (2 * 64 * 128 * 32)       # dX and dW
    assert all(op[2] > 0 for op in bwd)
    assert torch.allclose(x.grad, (torch.relu(x @ w) > 0).float() @ w.t())   # the mode changed no result


def test_stream_bandwidth_is_a_positive_rate():
    bw = stream_bandwidth(elements=1 << 16, repeats=3)
    assert 1e6 < bw < 1e14
