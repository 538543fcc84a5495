"""The TransFusionOdom network: every config builds and runs, the variants are what they say,
weights are shared, attention is well-formed, gradients reach everything, export works."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from transfusionodom.config import CONFIG_DIR, load_config
from transfusionodom.model import model_from_config
from transfusionodom.model.fusion import (Attention, ConcatFusion, SMAF, TransformerFusion,
                                          TransformerSpec)
from transfusionodom.model.info import example_inputs, model_info
from transfusionodom.model.network import optimize_for_inference

# the size fields of configs/tiny.yaml, applied to any config: structure stays, sizes shrink
# (one Transformer encoder layer per stage as in tiny.yaml; paper.yaml's depth 8 is built at full
# size in test_paper_parameter_count_follows_the_table)
TINY = [
    "model.depth=1",
    "preprocess.height=16", "preprocess.width=64",
    "model.lidar_layers=[1,1,1,1]", "model.imu_layers=[1,1,1,1]",
    "model.widths=[8,16,16,32]", "model.stem_width=8", "model.head_width=64",
    "model.token_grids=[[4,8],[2,4],[2,4],[1,2]]",
]
@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """Tiny models gain nothing from a second thread, and on a shared 2-core machine its
    spin-waits cost seconds per test."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


ALL_CONFIGS = sorted(str(p.relative_to(CONFIG_DIR)) for p in CONFIG_DIR.rglob("*.yaml"))


def tiny(name: str, *extra: str):
    return load_config(name, TINY + list(extra))


def build(name: str, *extra: str, seed: int = 0):
    cfg = tiny(name, *extra)
    torch.manual_seed(seed)
    return cfg, model_from_config(cfg)


def test_config_sweep_finds_every_family():
    for must in ("paper.yaml", "small.yaml", "tiny.yaml", "lidar_only.yaml", "imu_only.yaml",
                 "ablation/case3_joint.yaml", "ablation/case3_two_stage.yaml", "ablation/case4_concat_smaf.yaml",
                 "ablation/case4_smaf_concat.yaml", "ablation/case5_concat_transformer.yaml",
                 "ablation/case5_transformer_concat.yaml", "ablation/case7.yaml",
                 "ablation/multi_layer_off.yaml", "ablation/multi_task_off.yaml", "modalities/rgb_depth_imu.yaml"):
        assert must in ALL_CONFIGS


@pytest.mark.parametrize("name", ALL_CONFIGS)
def test_every_config_shapes_and_finite(name):
    cfg, model = build(name)
    n = 3
    x = example_inputs(cfg, batch=n)
    out = model(x, return_attention=True)
    assert out["translation"].shape == (n, 3)
    assert out["rotation"].shape == (n, cfg.model.rotation_dim)
    assert out["log_var"].shape == (n, 6)
    for k in ("translation", "rotation", "log_var"):
        assert torch.isfinite(out[k]).all(), k
    n_fused = 4 if cfg.model.multi_layer else 1
    has_t = cfg.model.heterogeneous_fusion == "transformer" or cfg.model.transformer_mode == "joint" \
        and cfg.model.homogeneous_fusion == "transformer"
    assert len(out["attention"]) == (n_fused if has_t else 0)
    assert len(out["token_counts"]) == len(out["attention"])
    for attn, counts in zip(out["attention"], out["token_counts"]):
        m = sum(counts)
        assert attn.shape == (n, cfg.model.heads, m, m)


@pytest.mark.parametrize("name", ["paper.yaml", "ablation/case3_joint.yaml", "ablation/case1.yaml",
                                  "ablation/multi_task_off.yaml", "modalities/rgb_depth_imu.yaml",
                                  "ablation/case5_transformer_concat.yaml", "imu_only.yaml"])
def test_gradient_reaches_every_parameter(name):
    cfg, model = build(name)
    model.train()
    out = model(example_inputs(cfg, batch=4))
    loss = out["translation"].square().sum() + out["rotation"].square().sum() + out["log_var"].sum()
    loss.backward()
    dead = [k for k, p in model.named_parameters() if p.grad is None or not torch.isfinite(p.grad).all()
            or p.grad.abs().sum() == 0]
    assert not dead, dead


def test_vertex_and_normal_share_one_parameter_set():
    cfg, shared = build("paper.yaml")
    _, separate = build("ablation/no_sharing.yaml")
    lidar = shared.branches[0]
    assert lidar.members == ["vertex", "normal"] and lidar.shared
    assert isinstance(lidar.layers, torch.nn.ModuleList) and len(lidar.layers) == 4
    # one set of ResNet layers: sharing saves exactly one copy of the lidar layers
    n_layers = sum(p.numel() for p in lidar.layers.parameters())
    n_shared = sum(p.numel() for p in shared.parameters())
    n_sep = sum(p.numel() for p in separate.parameters())
    assert n_sep - n_shared == n_layers
    # gradients from both branches: each input changes the shared layers' gradient
    shared.eval()
    w = lidar.layers[0][0].conv1.weight

    def grad_of(x):
        shared.zero_grad()
        shared(x)["translation"].sum().backward()
        return w.grad.clone()

    x = example_inputs(cfg, batch=2)
    g = grad_of(x)
    g_n = grad_of(dict(x, normal=torch.zeros_like(x["normal"])))
    g_v = grad_of(dict(x, vertex=torch.zeros_like(x["vertex"])))
    assert not torch.allclose(g, g_n) and not torch.allclose(g, g_v)
    assert lidar.stems["normal"].conv.weight.grad.abs().sum() > 0   # only reachable through the shared layers


def test_attention_row_stochastic_with_four_blocks():
    cfg, model = build("paper.yaml")
    model.eval()
    out = model(example_inputs(cfg, batch=2), return_attention=True)
    # tiny sizes: features 4x16, 2x8, 1x4, 1x2; grids (4,8), (2,4), (2,4), (1,2) as configured:
    # like the paper's AdaptiveAvgPool2d, a grid taller than the layer-3 map (1 row) repeats it
    assert out["token_counts"] == [(32, 32), (8, 8), (8, 8), (2, 2)]
    for attn, (n_l, n_i) in zip(out["attention"], out["token_counts"]):
        assert torch.allclose(attn.sum(-1), torch.ones(()), atol=1e-5)
        assert (attn >= 0).all()
        blocks = {"lidar_self": attn[..., :n_l, :n_l], "lidar_to_imu": attn[..., :n_l, n_l:],
                  "imu_to_lidar": attn[..., n_l:, :n_l], "imu_self": attn[..., n_l:, n_l:]}
        assert blocks["lidar_self"].shape[-2:] == (n_l, n_l) and blocks["lidar_to_imu"].shape[-2:] == (n_l, n_i)
        assert blocks["imu_to_lidar"].shape[-2:] == (n_i, n_l) and blocks["imu_self"].shape[-2:] == (n_i, n_i)
        row_mass = blocks["lidar_self"].sum(-1) + blocks["lidar_to_imu"].sum(-1)
        assert torch.allclose(row_mass, torch.ones(()), atol=1e-5)
        assert blocks["lidar_to_imu"].sum() > 0 and blocks["imu_to_lidar"].sum() > 0


def test_clamped_token_grid_never_exceeds_the_feature_map():
    cfg, model = build("paper.yaml", "model.clamp_token_grid=true")
    model.eval()
    out = model(example_inputs(cfg, batch=1), return_attention=True)
    assert out["token_counts"] == [(32, 32), (8, 8), (4, 4), (2, 2)]       # (2,4) -> (1,4) at layer 3
    assert [a.shape[-1] for a in out["attention"]] == [64, 16, 8, 4]


def test_attention_capture_changes_nothing_and_matches_fused_path():
    cfg, model = build("paper.yaml")
    model.eval()
    x = example_inputs(cfg, batch=2)
    with torch.no_grad():
        a, b = model(x), model(x, return_attention=True)
    for k in ("translation", "rotation", "log_var"):
        torch.testing.assert_close(a[k], b[k], rtol=1e-5, atol=1e-6)
    att = Attention(16, 4, dropout=0.0).eval()
    t = torch.randn(2, 7, 16)
    fused, none = att(t)
    explicit, mats = att(t, return_attention=True)
    assert none is None and mats.shape == (2, 4, 7, 7)
    torch.testing.assert_close(fused, explicit, rtol=1e-5, atol=1e-6)


def test_deterministic_in_eval_mode():
    cfg, model = build("paper.yaml")
    model.eval()
    x = example_inputs(cfg, batch=2)
    with torch.no_grad():
        a, b = model(x), model(x)
    for k in ("translation", "rotation", "log_var"):
        assert torch.equal(a[k], b[k])
    model.train()   # dropout + batch statistics: training mode does differ
    torch.manual_seed(1)
    c = model(x)
    assert not torch.equal(a["translation"], c["translation"])


EXPECTED = {
    # config: (homogeneous module, heterogeneous module, joint)
    "ablation/case1.yaml": (ConcatFusion, ConcatFusion, False),
    "ablation/case2.yaml": (SMAF, SMAF, False),
    "ablation/case3_joint.yaml": (None, None, True),
    "ablation/case3_two_stage.yaml": (TransformerFusion, TransformerFusion, False),
    "ablation/case4_concat_smaf.yaml": (ConcatFusion, SMAF, False),
    "ablation/case4_smaf_concat.yaml": (SMAF, ConcatFusion, False),
    "ablation/case5_concat_transformer.yaml": (ConcatFusion, TransformerFusion, False),
    "ablation/case5_transformer_concat.yaml": (TransformerFusion, ConcatFusion, False),
    "ablation/case6.yaml": (SMAF, TransformerFusion, False),
    "ablation/case7.yaml": (SMAF, TransformerFusion, False),
}


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_ablation_config_builds_the_variant_it_names(name):
    homo, hetero, joint = EXPECTED[name]
    _, model = build(name)
    assert list(model.stages) == ["l1", "l2", "l3", "l4"]
    grids = []
    for stage in model.stages.values():
        if joint:
            assert stage.jointly is not None and stage.heterogeneous is None and not stage.homogeneous
            assert stage.token_sets == ["vertex", "normal", "imu"]
            assert len(stage.jointly.fuse.pos_embed) == 3
            grids.append(stage.jointly.fuse.grid)
            continue
        assert isinstance(stage.homogeneous["lidar"].fuse, homo)
        assert isinstance(stage.heterogeneous.fuse, hetero)
        if isinstance(stage.heterogeneous.fuse, TransformerFusion):
            grids.append(stage.heterogeneous.fuse.grid)
    if name == "ablation/case7.yaml":
        assert grids == [(1, 2)] * 4                      # the layer-4 grid everywhere
    elif grids:
        assert grids == [(4, 8), (2, 4), (2, 4), (1, 2)]  # multi-scale


def test_switches_multi_layer_multi_task_sharing():
    cfg, model = build("ablation/multi_layer_off.yaml")
    assert list(model.stages) == ["l4"]
    out = model(example_inputs(cfg, batch=2), return_attention=True)
    assert len(out["attention"]) == 1 and len(out["smaf_masks"]) == 1
    cfg, model = build("ablation/multi_task_off.yaml")
    assert not hasattr(model.head, "log_var_translation")
    assert torch.equal(model(example_inputs(cfg, batch=2))["log_var"], torch.zeros(2, 6))
    _, model = build("ablation/no_sharing.yaml")
    assert not model.branches[0].shared and set(model.branches[0].layers) == {"vertex", "normal"}


@pytest.mark.parametrize("name,groups", [
    ("lidar_only.yaml", {"lidar": ["vertex", "normal"]}),
    ("imu_only.yaml", {"imu": ["imu"]}),
    ("modalities/L_rgb.yaml", {"lidar": ["vertex", "normal"], "camera": ["rgb"]}),
    ("modalities/rgb_depth.yaml", {"camera": ["rgb", "depth"]}),
    ("modalities/rgb_depth_imu.yaml", {"camera": ["rgb", "depth"], "imu": ["imu"]}),
])
def test_modality_groups(name, groups):
    _, model = build(name)
    assert dict(model.groups) == groups
    for stage in model.stages.values():
        assert set(stage.homogeneous) == {g for g, m in groups.items() if len(m) > 1}
        assert all(isinstance(h.fuse, SMAF) for h in stage.homogeneous.values())
        assert isinstance(stage.heterogeneous.fuse, TransformerFusion)
        assert stage.token_sets == list(groups)


def test_smaf_masks_are_probabilities_of_layer_size():
    cfg, model = build("paper.yaml")
    out = model(example_inputs(cfg, batch=2))
    sizes = [(4, 16), (2, 8), (1, 4), (1, 2)]
    assert len(out["smaf_masks"]) == 4
    for (mv, mn), hw in zip(out["smaf_masks"], sizes):
        assert mv.shape == (2, *hw) and mn.shape == (2, *hw)
        assert ((mv > 0) & (mv < 1)).all() and ((mn > 0) & (mn < 1)).all()


def test_token_grid_larger_than_feature_map_is_clamped():
    t = TransformerFusion(8, 2, (15, 18), TransformerSpec(heads=2, dropout=0.0, clamp_grid=True))
    xs = [torch.randn(2, 8, 3, 5), torch.randn(2, 8, 6, 40)]
    outs, attn = t(xs, return_attention=True)
    assert [o.shape for o in outs] == [x.shape for x in xs]
    assert attn.shape == (2, 2, 15 + 6 * 18, 15 + 6 * 18)


def test_token_grid_larger_than_feature_map_is_pooled_up_as_in_the_paper():
    t = TransformerFusion(8, 2, (15, 18), TransformerSpec(heads=2, dropout=0.0))
    xs = [torch.randn(2, 8, 3, 5), torch.randn(2, 8, 6, 40)]
    outs, attn = t(xs, return_attention=True)
    assert [o.shape for o in outs] == [x.shape for x in xs]
    assert attn.shape == (2, 2, 2 * 15 * 18, 2 * 15 * 18)


def test_folded_batchnorm_and_channels_last_give_the_same_outputs():
    cfg, model = build("paper.yaml")
    model.train()
    model(example_inputs(cfg, batch=4, channels_last=False))   # non-trivial running statistics
    model.eval()
    fast = optimize_for_inference(model)
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in fast.modules())
    x = example_inputs(cfg, batch=2)
    with torch.no_grad():
        a = model(x)
        b = fast({k: v.contiguous(memory_format=torch.channels_last) for k, v in x.items()})
    torch.testing.assert_close(a["translation"], b["translation"], rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(a["log_var"], b["log_var"], rtol=1e-4, atol=1e-5)


def test_torch_export_of_forward():
    cfg, model = build("paper.yaml")
    model.eval()
    x = example_inputs(cfg, batch=2)

    class PoseOnly(torch.nn.Module):   # tensor outputs only (what ONNX export needs)
        def __init__(self, net):
            super().__init__()
            self.net = net

        def forward(self, vertex, normal, imu):
            out = self.net({"vertex": vertex, "normal": normal, "imu": imu})
            return out["translation"], out["rotation"], out["log_var"]

    wrapped = PoseOnly(model).eval()
    exported = torch.export.export(wrapped, (x["vertex"], x["normal"], x["imu"]))
    with torch.no_grad():
        ref = wrapped(x["vertex"], x["normal"], x["imu"])
        got = exported.module()(x["vertex"], x["normal"], x["imu"])
    for r, g in zip(ref, got):
        torch.testing.assert_close(r, g, rtol=1e-5, atol=1e-6)


def test_missing_modality_is_a_clear_error():
    cfg, model = build("paper.yaml")
    x = example_inputs(cfg, batch=1)
    del x["imu"]
    with pytest.raises(KeyError, match="imu"):
        model(x)


def test_model_info_tiny_and_cli(capsys):
    from transfusionodom.cli import main

    cfg = load_config("tiny.yaml")
    info = model_info(cfg)
    assert info["parameters"] == sum(info["parameters_per_block"].values())
    assert info["flops_per_pair"] > 0
    assert abs(sum(info["gflops_per_block"].values()) - info["gflops_per_pair"]) < 1e-3 + 1e-3 * info["gflops_per_pair"]
    assert info["token_counts"] == [[32, 32], [8, 8], [8, 8], [2, 2]]
    assert info["plain_resnet_parameters"]["resnet34"] == 21797672   # torchvision's resnet34
    assert info["plain_resnet_parameters"]["resnet18"] == 11689512   # torchvision's resnet18
    assert main(["model-info", "--config", "tiny.yaml", "--no-flops"]) == 0
    line = capsys.readouterr().out.strip().splitlines()
    assert len(line) == 1 and json.loads(line[0])["parameters"] == info["parameters"]
    assert main(["model-info", "--config", "no/such.yaml"]) == 2


def test_paper_parameter_count_follows_the_table():
    """ResNet34 layers (shared) + ResNet18 layers + 3 stems + SMAF + T1..T4 + four Linear(1024, 3)."""
    cfg = load_config("paper.yaml")
    model = model_from_config(cfg)
    from transfusionodom.model.info import parameter_blocks, plain_resnet_parameters

    blocks, plain = parameter_blocks(model), plain_resnet_parameters()
    stem3 = 3 * 64 * 49 + 2 * 64
    assert blocks["lidar.layers"] == plain["resnet34_without_fc"] - stem3
    assert blocks["imu.layers"] == plain["resnet18_without_fc"] - stem3
    assert blocks["head"] == 4 * (1024 * 3 + 3)
    smaf = sum(2 * (2 * c * c + c) for c in (64, 128, 256, 512))
    assert sum(v for k, v in blocks.items() if "smaf" in k) == smaf
    # T_l at depth 8 (TransFuser's 8 encoder layers); at depth 1 the model had 38,287,884
    per_layer = {c: 12 * c * c + 13 * c for c in (64, 128, 256, 512)}    # qkv, proj, 2 MLP (x4), 2 LayerNorms
    assert blocks["l4.heterogeneous.transformer"] == 8 * per_layer[512] + 512 * 2 + 2 * 512 * 6 * 10 + 2 * 512
    assert sum(p.numel() for p in model.parameters()) == 67_620_684
    assert all(len(st.heterogeneous.fuse.blocks) == 8 for st in model.stages.values())


def test_bench_model_runs_on_tiny_config():
    from transfusionodom.bench.model import bench_model_config, calibrate_batchnorm_

    lines = []
    res = bench_model_config("tiny.yaml", batches=(2,), train_batch=2, repeats=1, log=lines.append, precision="all")
    assert set(res["forward"]) == {"fp32", "fp32_channels_last", "bf16_channels_last"}
    assert set(res["train"]) == {"fp32", "bf16", "bf16_channels_last"}
    assert all(v[2]["pairs_per_s"] > 0 for v in res["forward"].values())
    assert 0 <= res["bf16_relative_error_outputs"] < 0.5
    assert any("forward b2" in s for s in lines)
    # BatchNorm calibration sets non-trivial running statistics and leaves eval mode
    cfg, model = build("paper.yaml")
    calibrate_batchnorm_(model, example_inputs(cfg, batch=2))
    bn = model.branches[0].stems["vertex"].bn
    assert not model.training and not torch.allclose(bn.running_var, torch.ones_like(bn.running_var))


def test_stem_is_conv_bn_relu_maxpool():
    from transfusionodom.model.backbone import Stem

    stem = Stem(6, 8).train()
    x = torch.randn(2, 6, 16, 40)
    stem(x)
    stem.eval()
    ref = stem.pool(torch.relu(stem.bn(stem.conv(x))))       # the paper's order
    assert torch.equal(stem(x), ref) and ref.shape == (2, 8, 4, 10)


def test_unbuildable_model_config_is_a_user_error():
    # refused when the config is loaded (config_checks), before any model is built
    from transfusionodom.errors import UserError

    with pytest.raises(UserError, match="divisor of every model.widths"):
        model_from_config(tiny("paper.yaml", "model.heads=3"))


def test_pair_input_difference_is_the_stack_model_on_recoded_inputs():
    from transfusionodom.model.pair_encoding import pair_differences

    x = {"vertex": torch.randn(2, 6, 4, 5), "normal": torch.randn(2, 6, 4, 5), "imu": torch.randn(2, 1, 4, 5)}
    d = pair_differences(x)
    assert torch.equal(d["vertex"][:, :3], x["vertex"][:, :3])
    torch.testing.assert_close(d["vertex"][:, 3:], x["vertex"][:, 3:] - x["vertex"][:, :3])
    assert d["imu"] is x["imu"]
    cfg = load_config("tiny.yaml", ["model.pair_input=difference"])
    torch.manual_seed(0)
    diff = model_from_config(cfg).eval()
    cfg.model.pair_input = "stack"
    stack = model_from_config(cfg).eval()
    stack.load_state_dict(diff.state_dict())
    inputs = example_inputs(cfg, batch=2)
    with torch.no_grad():
        a, b = diff(inputs), stack(pair_differences(inputs))
    torch.testing.assert_close(a["translation"], b["translation"])
    with pytest.raises(Exception, match="pair_input"):
        load_config("tiny.yaml", ["model.pair_input=sum"])


def test_solve_spd_equals_torch_solve():
    from transfusionodom.model.priors.icp import solve_spd, solve_spd_elementwise

    g = torch.Generator().manual_seed(1)
    M = torch.randn(4, 6, 6, generator=g, dtype=torch.float64)
    A = M @ M.transpose(1, 2) + 0.1 * torch.eye(6, dtype=torch.float64)
    b = torch.randn(4, 6, generator=g, dtype=torch.float64)
    torch.testing.assert_close(solve_spd(A, b), torch.linalg.solve(A, b[..., None])[..., 0])
    torch.testing.assert_close(solve_spd_elementwise(A, b), torch.linalg.solve(A, b[..., None])[..., 0])


def _room_scan(R: torch.Tensor, t: torch.Tensor, H: int = 32, W: int = 256, fov=(3.0, -25.0),
               box=((-12.0, -7.0, -1.7), (18.0, 9.0, 3.5))):
    """Vertex and normal maps (3, H, W) of a sensor at pose (R, t) inside a box room (every motion
    observable): one ray per pixel centre, the first wall hit, in the sensor's frame."""
    import math

    from transfusionodom.preprocess.normals import normals

    up, down = math.radians(fov[0]), math.radians(fov[1])
    v = (torch.arange(H, dtype=torch.float64) + 0.5) / H
    u = (torch.arange(W, dtype=torch.float64) + 0.5) / W
    elev = up - v * (up - down)
    azim = math.pi * (1 - 2 * u)
    el, az = torch.meshgrid(elev, azim, indexing="ij")
    d = torch.stack([el.cos() * az.cos(), el.cos() * az.sin(), el.sin()], 0).reshape(3, -1)   # sensor frame
    dw = R @ d                                                      # room frame
    lo = torch.tensor(box[0], dtype=torch.float64)
    hi = torch.tensor(box[1], dtype=torch.float64)
    with torch.no_grad():
        lam = torch.where(dw > 0, (hi[:, None] - t[:, None]) / dw, (lo[:, None] - t[:, None]) / dw)
        lam = torch.where(dw.abs() < 1e-12, torch.full_like(lam, float("inf")), lam).min(0).values
    pts = (d * lam).T.reshape(H, W, 3).numpy().astype("float32")
    rng = (lam.reshape(H, W)).numpy().astype("float32")
    mask = rng < 120
    n = normals(pts, rng, mask)
    to_chw = lambda x: torch.from_numpy(x).permute(2, 0, 1).float()     # noqa: E731
    return to_chw(pts), to_chw(n)


def test_projective_icp_recovers_a_known_motion_in_a_room_and_zero_for_a_still_pair():
    from transfusionodom import geometry
    from transfusionodom.model.priors.icp import projective_icp

    theta = torch.tensor([0.002, -0.003, 0.012], dtype=torch.float64)
    t = torch.tensor([0.8, 0.06, -0.02], dtype=torch.float64)
    R = geometry.so3_exp(theta)
    v0, n0 = _room_scan(torch.eye(3, dtype=torch.float64), torch.zeros(3, dtype=torch.float64))
    v1, n1 = _room_scan(R, t)                                   # frame i+1 at (R, t) in frame i
    pair_v, pair_n = torch.cat([v0, v1])[None], torch.cat([n0, n1])[None]
    est = projective_icp(pair_v, pair_n, 3.0, -25.0)
    torch.testing.assert_close(est[0, :3], t.float(), atol=0.02, rtol=0)
    torch.testing.assert_close(est[0, 3:], theta.float(), atol=1e-3, rtol=0)
    one = projective_icp(pair_v, pair_n, 3.0, -25.0, iterations=1)
    assert (one[0, :3] - t.float()).norm() > (est[0, :3] - t.float()).norm()   # the iterations matter
    still = projective_icp(torch.cat([v1, v1])[None], torch.cat([n1, n1])[None], 3.0, -25.0)
    assert still.abs().max() < 1e-4


def test_projective_icp_follows_a_fast_pair_whose_step_exceeds_a_small_first_threshold(monkeypatch):
    """2.5 and 4.5 m pairs (25 and 45 m/s at 10 Hz): the walls facing the direction of travel are off
    by the whole step at zero motion. The default thresholds follow both. With a first threshold of
    1.0 m the step-aware threshold (never below STEP_FACTOR x the last translation step) still follows
    the 2.5 m pair; a fixed halving schedule from 1.0 m (STEP_FACTOR 0) stalls short of it."""
    from transfusionodom import geometry
    from transfusionodom.model.priors import icp as lidar_prior

    theta = torch.tensor([0.001, 0.002, -0.01], dtype=torch.float64)
    v0, n0 = _room_scan(torch.eye(3, dtype=torch.float64), torch.zeros(3, dtype=torch.float64))

    def pair(forward):
        t = torch.tensor([forward, -0.1, 0.02], dtype=torch.float64)
        v1, n1 = _room_scan(geometry.so3_exp(theta), t)
        return torch.cat([v0, v1])[None], torch.cat([n0, n1])[None], t

    for forward in (2.5, 4.5):
        pair_v, pair_n, t = pair(forward)
        est = lidar_prior.projective_icp(pair_v, pair_n, 3.0, -25.0)
        torch.testing.assert_close(est[0, :3], t.float(), atol=0.03, rtol=0)
        torch.testing.assert_close(est[0, 3:], theta.float(), atol=1e-3, rtol=0)
    pair_v, pair_n, t = pair(2.5)
    monkeypatch.setattr(lidar_prior, "MAX_RESIDUAL_M", (1.0, 0.5, 0.3))
    followed = lidar_prior.projective_icp(pair_v, pair_n, 3.0, -25.0)
    torch.testing.assert_close(followed[0, :3], t.float(), atol=0.03, rtol=0)
    monkeypatch.setattr(lidar_prior, "STEP_FACTOR", 0.0)
    stalled = lidar_prior.projective_icp(pair_v, pair_n, 3.0, -25.0)
    assert abs(float(stalled[0, 0]) - 2.5) > 0.3


def test_icp_gauss_newton_sigma_grows_on_the_axis_a_corridor_leaves_free():
    """In the room every axis is pinned; in a corridor whose end walls are out of range (120 m) the
    forward axis is not (the ICP misses the 0.8 m step), and the ICP's Gauss-Newton sigma on x,
    against the lateral one, says so."""
    from transfusionodom.model.priors.icp import projective_icp

    t = torch.tensor([0.8, 0.05, 0.0], dtype=torch.float64)
    eye = torch.eye(3, dtype=torch.float64)
    sig = {}
    for name, box in (("room", ((-12.0, -7.0, -1.7), (18.0, 9.0, 3.5))),
                      ("corridor", ((-500.0, -4.0, -1.7), (500.0, 4.0, 3.5)))):
        v0, n0 = _room_scan(eye, torch.zeros(3, dtype=torch.float64), box=box)
        v1, n1 = _room_scan(eye, t, box=box)
        motion, sig[name] = projective_icp(torch.cat([v0, v1])[None], torch.cat([n0, n1])[None], 3.0, -25.0,
                                           with_sigma=True)
        assert torch.isfinite(sig[name]).all() and (sig[name] > 0).all()
        assert motion.shape == sig[name].shape == (1, 6)
    ratio = {k: float(v[0, 0] / v[0, 1]) for k, v in sig.items()}   # forward over lateral
    assert ratio["corridor"] > 10 and ratio["corridor"] > 5 * ratio["room"]   # forward: free in the corridor
    # without the flag the prior is the motion alone (what the head reads)
    v0, n0 = _room_scan(eye, torch.zeros(3, dtype=torch.float64))
    assert projective_icp(torch.cat([v0, v0])[None], torch.cat([n0, n0])[None], 3.0, -25.0).shape == (1, 6)


def test_lidar_prior_model_adds_the_icp_motion_and_needs_normals():
    from transfusionodom.errors import UserError

    cfg = load_config("tiny.yaml", ["model.lidar_prior=point_to_plane"])
    model = model_from_config(cfg).eval()
    inputs = example_inputs(cfg, batch=2)
    with torch.no_grad():
        model.head.set_prior(torch.tensor([0.7, 0.0, 0.0]), torch.zeros(3))
        model.head.translation.weight.zero_()        # the decoder's part is zero: the gain's part alone
        out = model(inputs)
    # gain 1 at the start: the prediction is the prior
    assert out["lidar_prior"].shape == out["lidar_prior_sigma"].shape == (2, 6)
    torch.testing.assert_close(out["translation"], out["lidar_prior"][:, :3])
    with pytest.raises(UserError, match="normal"):
        model_from_config(load_config("tiny.yaml", ["model.lidar_prior=point_to_plane", "data.modalities=[vertex,imu]"]))
    with pytest.raises(Exception, match="lidar_prior"):
        load_config("tiny.yaml", ["model.lidar_prior=icp"])


def test_gyro_weights_read_the_trapezoid_mean_rate_off_the_resized_imu_image():
    """The (3, H, W) weights applied to imu_image(window) give the trapezoid mean of wx, wy, wz
    of the (gamma, 6) window, for an enlarging resize and for the identity (imu_enlarge=learned)."""
    import numpy as np

    from transfusionodom.model.priors.gyro import gyro_weights
    from transfusionodom.preprocess.imu_image import imu_image

    rng = np.random.default_rng(3)
    gamma = 10
    window = rng.standard_normal((gamma, 6))
    tau = np.full(gamma, 1.0)
    tau[[0, -1]] = 0.5
    want = (tau / tau.sum()) @ window[:, 3:]
    for H, W in ((32, 256), (gamma, 6), (16, 64)):
        img = imu_image(window, H, W)[0]                                        # (H, W)
        got = torch.einsum("hw,khw->k", torch.from_numpy(img), gyro_weights(gamma, H, W))
        np.testing.assert_allclose(got.numpy(), want, atol=1e-5)
    # an accelerometer-only window reads as zero rate
    accel = window.copy()
    accel[:, 3:] = 0
    got = torch.einsum("hw,khw->k", torch.from_numpy(imu_image(accel, 32, 256)[0]), gyro_weights(gamma, 32, 256))
    assert got.abs().max() < 1e-5


def test_gyro_prior_model_adds_the_integrated_rotation_and_needs_the_imu():
    cfg = load_config("tiny.yaml", ["model.imu_prior=gyro"])
    model = model_from_config(cfg).eval()
    assert model.head.prior_axes == (3, 4, 5)
    inputs = example_inputs(cfg, batch=2)
    with torch.no_grad():
        model.gyro.set_normalizer([0.0] * 6, [1.0, 1.0, 1.0, 2.0, 2.0, 2.0])
        model.head.set_prior(torch.zeros(3), torch.tensor([0.0, 0.0, 0.01]))
        model.head.rotation.weight.zero_()           # the decoder's part is zero: the gain's part alone
        out = model(inputs)
        twice = model.gyro(inputs["imu"] * 2)
    assert out["gyro_prior"].shape == (2, 3) and "lidar_prior" not in out
    torch.testing.assert_close(out["rotation"], out["gyro_prior"])
    torch.testing.assert_close(twice, 2 * out["gyro_prior"])               # linear in the image (zero mean)
    from transfusionodom.errors import UserError
    with pytest.raises(UserError, match="imu"):
        model_from_config(load_config("tiny.yaml", ["model.imu_prior=gyro", "data.modalities=[vertex,normal]"]))
    with pytest.raises(Exception, match="imu_prior"):
        load_config("tiny.yaml", ["model.imu_prior=strapdown"])
