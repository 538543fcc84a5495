"""The demo end to end at a tiny budget on a tiny simulated dataset, the budget plan, and the
computed (not hand-written) statements of where the fused model does or does not beat a baseline."""

from __future__ import annotations

import json
import math
import shutil

import pytest

from transfusionodom.cli import main
from transfusionodom.demo import findings, pipeline, plan, report
from transfusionodom.experiments import recipe, simulate
from transfusionodom.evaluation.report import is_png

from test_experiments import TINY_SPEC, tiny_dataset  # the session's one tiny simulation


@pytest.fixture(scope="session")
def sim(tmp_path_factory):
    return tiny_dataset(tmp_path_factory)


def _result(fused_t, fused_ate, other_t, other_ate):
    def method(t, ate):
        return {"all": {"t_rel": t}, "sequences": {"05": {"ate_rmse": ate}, "06": {"ate_rmse": ate}}}

    return {"sequences": ["05", "06"], "methods": {"fused": method(fused_t, fused_ate),
                                                   "zero": method(other_t, other_ate)}}


def test_comparisons_are_computed_both_ways():
    worse = findings.comparisons(_result(5.0, 9.0, 3.0, 4.0))
    assert "t_rel does NOT beat (5.00 vs 3.00 %)" in worse[0] and "ATE does NOT beat" in worse[0]
    better = findings.comparisons(_result(1.0, 2.0, 3.0, 4.0))
    assert "t_rel beats (1.00 vs 3.00 %)" in better[0] and "ATE beats (2.00 vs 4.00 m)" in better[0]
    nan = findings.comparisons(_result(float("nan"), 2.0, 3.0, 4.0))
    assert "t_rel" not in nan[0] and "ATE beats" in nan[0]        # no segments: only ATE compared
    assert "no prediction" in findings.comparisons({"sequences": [], "methods": {"zero": {}}})[0]


def test_the_report_says_which_rows_coincide():
    def method(t, ate, rpe=0.05):
        seq = {"t_rel": t, "r_rel": 0.1, "ate_rmse": ate, "rpe_trans_rmse": rpe, "rpe_rot_rmse_deg": 0.01}
        return {"all": {"t_rel": t}, "sequences": {"05": dict(seq), "06": dict(seq, ate_rmse=ate * 2)}}

    res = {"sequences": ["05", "06"], "methods": {"fused": method(0.5, 2.0), "fused_priors": method(0.5, 2.0),
                                                   "zero": method(80.0, 300.0), "constant-velocity": method(0.5, 2.0, 0.06)}}
    line = findings.coinciding_rows(res)
    assert "TransFusionOdom (fused) and fused: priors alone" in line
    assert "zero" not in line and "constant velocity" not in line       # one RPE differs: not the same row
    res["methods"]["fused_priors"]["sequences"]["06"]["ate_rmse"] = 4.0001
    assert findings.coinciding_rows(res).startswith("No two rows coincide")


def test_lidar_checks_state_which_acceptance_lines_hold():
    def method(t, ate):
        return {"all": {"t_rel": t}, "sequences": {"05": {"ate_rmse": ate}}}

    res = {"sequences": ["05"], "methods": {"fused": method(4.0, 2.0), "lidar_only": method(8.0, 3.0),
                                            "imu_only": method(20.0, 9.0), "zero": method(80.0, 50.0),
                                            "constant-velocity": method(80.0, 50.0), "imu": method(3.0, 60.0),
                                            "kiss-icp": method(1.0, 0.5)}}
    rel = {"variants": {"as recorded": {"x": {"slope": 0.8}}, "LiDAR still": {"x": {"slope": 0.6}}}}
    lines = findings.lidar_checks(res, rel)
    assert "8.00 % — **holds**" in lines[0]                               # LiDAR-only <= 10 %
    assert "= 6.40 %: 4.00 % — **holds**" in lines[1]                    # 4 < 0.8 x 8
    assert "**does not hold**" in lines[2]                               # the strapdown's t_rel 3 % wins
    assert "0.80 -> 0.60 (25 %) — **does not hold**" in lines[3]
    assert "(3.00 %): 4.00 % — **does not hold**" in lines[4]
    assert len(findings.lidar_checks(res, None)) == 4                       # no reliance: no slope line


def _per_length(values, segments=5):
    return {k: {"t_rel": v, "r_rel": 1.0, "segments": segments if v == v else 0} for k, v in values.items()}


def test_comparisons_name_the_segment_lengths_a_baseline_wins():
    res = _result(5.0, 2.0, 6.0, 4.0)
    res["methods"]["fused"]["all"]["per_length"] = _per_length({"100": 7.0, "200": 5.0, "800": 3.0})
    res["methods"]["zero"]["all"]["per_length"] = _per_length({"100": 2.0, "200": 6.0, "800": 10.0})
    line = findings.comparisons(res)[0]
    assert "t_rel beats (5.00 vs 6.00 %)" in line and "does NOT beat it on the 100 m segments" in line
    res["methods"]["zero"]["all"]["per_length"] = _per_length({"100": 8.0, "200": 6.0, "800": 10.0})
    assert "segments" not in findings.comparisons(res)[0]              # better at every length: nothing to add
    table = findings.length_table(res)
    assert "| t_rel % over | 100 m | 200 m | 800 m |" in table and "| zero motion | 8.00 | 6.00 | 10.00 |" in table
    assert "| segments | 5 | 5 | 5 |" in table


def test_missing_segment_lengths_are_named():
    res = _result(5.0, 2.0, 6.0, 4.0)
    res["methods"]["fused"]["all"]["per_length"] = _per_length({"100": 7.0, "700": float("nan"),
                                                                "800": float("nan")})
    assert findings.missing_lengths(res) == ["700", "800"]
    res["methods"]["fused"]["all"]["per_length"] = _per_length({"100": 7.0})
    assert findings.missing_lengths(res) == []


def test_default_test_worlds_hold_every_devkit_segment_length():
    spec = simulate.default_spec()
    assert spec.frames_test >= 1100 and spec.val_frames() < spec.frames_test   # KITTI 06/07 have 1101 frames
    assert simulate.SimSpec(frames_test=30).val_frames() == 30                     # no frames_val: as the test worlds


def test_default_test_worlds_are_longer_than_the_longest_devkit_segment():
    import numpy as np

    from transfusionodom.experiments.simulate import TEST_SEED_OFFSET
    from transfusionodom.evaluation.metrics import KITTI_LENGTHS, path_distances
    from transfusionodom.sim.simulate import ground_truth

    spec = simulate.default_spec()
    for seq in spec.split().test:   # the trajectories only (no ray casting): ~1.5 s a world
        sc = ground_truth(seq, spec.frames_test, spec.seed + TEST_SEED_OFFSET, "town")
        assert path_distances(sc.poses())[-1] > max(KITTI_LENGTHS), seq
    assert np.isclose(max(KITTI_LENGTHS), 800.0)


def test_calibration_words_follow_the_coverage():
    assert "too large" in findings.calibration_word(0.99)
    assert "too small" in findings.calibration_word(0.2)
    assert "calibrated" in findings.calibration_word(0.7)


def test_budget_plan_fits_the_minutes():
    assert plan.reserve_seconds(10_000, 80, 900.0) == 0.4 * 900.0            # never more than 40 %
    assert plan.reserve_seconds(800, 40, 900.0) < plan.reserve_seconds(2600, 40, 900.0)
    one = plan.plan_budget(900.0, 150.0, plan.reserve_seconds(2600, 40, 900.0))   # the demo's two test worlds
    assert 150 < one.reserve_s <= 0.4 * 900.0                                 # a third of the budget, about
    real = plan.reserve_seconds(2600, 40, 900.0, real_frames=22)               # the real drive: on top of it
    assert real == pytest.approx(one.reserve_s + plan.REAL_BASE_S + 22 * plan.REAL_FRAME_S)
    train = one.fused_s + sum(one.unimodal_cap_s.values())
    assert abs(150.0 + one.reserve_s + train - 900.0) < 1e-6   # every second is planned, none twice
    assert one.fused_s > one.unimodal_cap_s["lidar_only"] > one.unimodal_cap_s["imu_only"]
    two = plan.plan_budget(900.0, 150.0, one.reserve_s, lanes=2)
    left = 900.0 - 150.0 - two.reserve_s
    lane2 = sum(two.unimodal_cap_s.values())
    assert two.lanes == 2 and max(two.fused_s, lane2) <= left + 1e-6   # both lanes end inside the budget
    assert two.fused_s > 1.9 * one.fused_s                            # side by side: ~2x the fused time
    assert "at the same time" in two.describe() and "after it" in one.describe()
    assert plan.lane_threads(2) == (1, 1) and plan.lane_threads(5) == (2, 3) and plan.lane_threads(1) == (1, 1)


def test_simulated_dataset_is_reused_when_the_spec_matches(sim):
    data, split = sim
    again, split2, reused = simulate.simulate_dataset(data, TINY_SPEC, progress=False)
    assert reused and again == data and split2 == split
    meta = json.loads((data / "dataset.json").read_text())
    seeds = {p["role"]: p["seed"] for p in meta["parts"]}
    assert seeds["test"] != seeds["train"] == seeds["val"]         # test worlds: another seed
    frames = {p["role"]: p["frames"] for p in meta["parts"]}
    assert frames == {"train": TINY_SPEC.frames_train, "val": TINY_SPEC.frames_val, "test": TINY_SPEC.frames_test}
    assert sorted(meta["sequences"]) == split.all()


@pytest.mark.parametrize("lanes", [2, 1])
def test_demo_end_to_end_tiny(sim, tmp_path, lanes):
    data, split = sim
    out = tmp_path / "demo"
    shutil.copytree(data, out / "data", ignore=shutil.ignore_patterns("cache"))  # simulated once per session
    state = pipeline.demo(out, minutes=0.4, base="tiny", spec=TINY_SPEC, progress=False, attention_pairs=2,
                      extra_overrides=["trainer.log_every_n_steps=1"], threads=2, lanes=lanes)
    assert state["training"]["fused"]["status"] == "ok", state["failures"]
    assert state["plan"].count("at the same time" if lanes == 2 else "after it") == 1
    for name in plan.LEARNED:                                       # the demo predicts with the last checkpoint
        assert state["training"][name]["checkpoint_kind"] == "last", name
    assert not state["failures"], state["failures"]
    res = state["evaluation"]
    assert set(res["methods"]) == {"fused", "lidar_only", "imu_only", "kiss-icp", "imu", "zero", "constant-velocity",
                                   *plan.PRIOR_ROWS.values()}
    for name, m in res["methods"].items():
        for s in split.test:
            assert math.isfinite(m["sequences"][s]["ate_rmse"]), name
    md = (out / "report.md").read_text()
    for name in res["methods"]:
        assert f"| {plan.LABELS[name]} |" in md                     # a metrics row per method
    assert md.count("fused vs **") == 8                             # one computed statement per baseline
    assert findings.coinciding_rows(res) in md
    for line in findings.prior_checks(res):                         # against the priors alone, computed
        assert line in md and any(w in line for w in ("**holds**", "**does not hold**", "**not computed**"))
    assert "## Real KITTI drive" not in md                           # no drive given
    assert "| t_rel % over | 100 m |" in md and "| segments |" in md    # the by-length table
    assert "No test world is long enough for the 100, 200, 300, 400, 500, 600, 700, 800 m segments" in md
    for section in ("Trajectories", "Training curves", "Uncertainty of the fused model",
                    "Attention inside the fusion", "Which input the fused model follows",
                    "Scale, training and timings"):
        assert f"## {section}" in md
    for s in split.test:                                               # the per-world error offset, computed
        off = state["uncertainty"][s]["offset"]
        assert set(off) == {"x", "y", "z", "roll", "pitch", "yaw"} and all(-1 <= v <= 1 for v in off.values())
        assert f"- {s}: mean f2f error / its RMS (1 = a constant offset): x {off['x']:+.2f}" in md
    rel = json.loads((out / "reliance" / "reliance.json").read_text())
    assert list(rel["variants"]) == ["as recorded", "LiDAR still", "IMU at mean"]
    # 24 s of budget are long gone: the table reads one pair in RELIANCE_MAX_EVERY, and says so
    assert rel["every"] == plan.RELIANCE_MAX_EVERY
    assert rel["pairs"] == sum(math.ceil((TINY_SPEC.frames_test - 1) / rel["every"]) for _ in split.test)
    assert f"(one pair in {rel['every']})" in md
    assert "| LiDAR still |" in md and "the forward motion slope goes from" in md
    imgs = [out / line.split("](", 1)[1].rstrip(")") for line in md.splitlines() if line.startswith("![")]
    assert len(imgs) >= 8 and all(is_png(p) for p in imgs)
    html = (out / "report.html").read_text()
    assert html.count("data:image/png;base64,") == len(imgs)
    doc = json.loads((out / "demo.json").read_text())
    assert doc["stages"]["simulate worlds"] < 5.0                    # reused, not simulated again
    if lanes == 1:   # one after the other: the uni-modal models get the steps the fused model made
        assert doc["training"]["lidar_only"]["steps"] <= doc["training"]["fused"]["steps"]
    else:            # the second lane was given the fused model's step budget; time caps may stop any
        planned = {k: int(v["budget_run"].split()[0]) for k, v in doc["training"].items()}   # of them earlier
        assert planned["lidar_only"] == planned["imu_only"] == planned["fused"] > 0, planned
        assert all(0 < v["steps"] <= planned[k] for k, v in doc["training"].items())
    assert "machine" in doc["provenance"] and doc["split"]["test"] == split.test
    # the report is a function of the results JSON: --report-only writes it again, byte for byte
    written = {name: (out / name).read_bytes() for name in ("report.md", "report.html")}
    for name in written:
        (out / name).unlink()
    assert main(["demo", "--report-only", str(out)]) == 0
    assert {name: (out / name).read_bytes() for name in written} == written


def _fake_run(out):
    """A finished demo run's results without running one: demo.json and eval/metrics.json of two
    short straight trajectories (too short for a KITTI segment: t_rel NaN, null in the JSON)."""
    import numpy as np

    from transfusionodom.evaluation.evaluate import evaluate_poses

    gt = np.tile(np.eye(4), (30, 1, 1))
    gt[:, 2, 3] = np.arange(30) * 1.0
    zero = np.tile(np.eye(4), (30, 1, 1))
    res = evaluate_poses({"05": gt}, {"fused": {"05": gt * 1.0}, "zero": {"05": zero}}, out_dir=out / "eval",
                         plots=False)
    prov = {"machine": {"cpu": "test cpu", "cores": 2, "memory_gb": 4.0, "gpu": None}, "torch": "t",
            "torch_threads": 1, "lightning": "l", "transfusionodom": "v", "git_commit": None}
    state = {"provenance": prov, "base": "tiny", "budget_s": 60.0, "failures": ["baseline imu: boom"],
             "training": {"fused": {"status": "ok", "steps": 3, "epochs": 1, "seconds": 2.5,
                                    "step_seconds": float("nan"), "checkpoint_kind": "last", "budget_run": "3 steps"}},
             "data_text": "two fake worlds.", "config_text": "Scale: tiny.", "overrides": ["a=1"],
             "plan": "Plan: fake.", "stages": {"simulate worlds": 1.25}, "total_s": 12.4, "report_total_s": 12.4,
             "reliance": {"sequences": ["05"], "pairs": 29, "variants": {
                 "as recorded": {a: {"slope": float("nan"), "rmse": 0.5} for a in ("x", "y", "z", "roll", "pitch", "yaw")}},
                 "forward_mean": {"as recorded": 1.0, "ground truth": 1.0}},
             "evaluation": res}
    from transfusionodom.demo.pipeline import write_results
    from transfusionodom.experiments.splits import Split

    write_results(out, state, Split(["00"], [], ["05"]), TINY_SPEC)
    return state


def test_report_only_rebuilds_the_report_from_the_results_json(tmp_path):
    state = _fake_run(tmp_path)
    md_ref, html_ref = (p.read_text() for p in report.build_report(tmp_path, state))   # from the objects in memory
    assert "| TransFusionOdom (fused) |" in md_ref and "Total wall time: 12 s" in md_ref
    assert "n/a" in md_ref and "baseline imu: boom" in md_ref          # NaN metrics, failures
    (tmp_path / "report.md").unlink()
    assert main(["demo", "--report-only", str(tmp_path)]) == 0
    assert (tmp_path / "report.md").read_text() == md_ref and (tmp_path / "report.html").read_text() == html_ref
    assert not (tmp_path / "runs").exists()                            # nothing was run


def test_report_only_refuses_a_folder_that_is_not_a_finished_run(tmp_path, capsys):
    assert main(["demo", "--report-only", str(tmp_path / "nowhere")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "nowhere" in err
    (tmp_path / "demo.json").write_text("{not json")
    assert main(["demo", "--report-only", str(tmp_path)]) == 2
    assert "demo.json" in capsys.readouterr().err
    assert not (tmp_path / "report.md").exists()


def test_a_slower_machine_keeps_more_time_after_training():
    p = plan.plan_budget(900.0, 200.0, 300.0, lanes=2)
    assert plan.slow_machine_shift(p, plan.REFERENCE_STEP_S) == 0.0        # the reference machine: as planned
    assert plan.slow_machine_shift(p, 0.4) == 0.0                          # a faster one too
    assert plan.slow_machine_shift(p, 1.5 * plan.REFERENCE_STEP_S) == pytest.approx(150.0)   # half again
    assert plan.slow_machine_shift(p, 10.0) == pytest.approx(0.6 * p.fused_s)   # never more than 60 % of the training


def test_the_reliance_table_thins_its_pairs_to_the_time_left():
    assert plan.reliance_every(40.0, 200.0) == 1                 # two 40 s passes fit in 200 s: every pair
    assert plan.reliance_every(40.0, 80.0) == 1
    assert plan.reliance_every(40.0, 79.0) == 2
    assert plan.reliance_every(60.0, 50.0) == 3
    assert plan.reliance_every(60.0, 5.0) == plan.RELIANCE_MAX_EVERY
    assert plan.reliance_every(60.0, -10.0) == plan.RELIANCE_MAX_EVERY   # already late


def test_validation_epochs_are_paid_from_the_training_time():
    from types import SimpleNamespace

    from transfusionodom.experiments.cases import ICP_PASS_STEPS, validation_cost_s

    data = SimpleNamespace(val_pairs=[0] * 399)
    data.val = type("W", (list,), {"window": 8})([0] * 49)
    one = validation_cost_s(data, 1.2, 32, 1, calibrated=0)
    assert one == pytest.approx((49 * 8 + 399) * 1.2 / 96)              # a forward pass: a third of a step
    assert validation_cost_s(data, 1.2, 32, 4, calibrated=2) == pytest.approx(4 * one + 2 * 399 * 1.2 / 96)
    assert validation_cost_s(data, 1.2, 32, 0) == 0.0                    # no validation, no calibration
    assert validation_cost_s(SimpleNamespace(), 1.2, 32, 8) == 0.0       # a data module without validation
    # a model with both priors: one ICP pass over every training and validation pair
    data.train_pairs = [0] * 4784
    with_icp = validation_cost_s(data, 1.2, 32, 4, calibrated=2, icp=True)
    assert with_icp == pytest.approx(4 * one + 2 * 399 * 1.2 / 96 + ICP_PASS_STEPS * (4784 + 399) * 1.2 / 32)
    assert validation_cost_s(data, 1.2, 32, 4, calibrated=0, icp=True) == pytest.approx(4 * one)
    # calibration.fit_on=train+val: each calibrated checkpoint also predicts every training pair
    with_train = validation_cost_s(data, 1.2, 32, 4, calibrated=1, turn_pairs=800, with_training=True)
    assert with_train == pytest.approx(4 * one + (399 + 4784) * 1.2 / 96)     # the turn pairs are among them
    assert validation_cost_s(data, 1.2, 32, 4, calibrated=1, turn_pairs=800) == pytest.approx(
        4 * one + (399 + 800) * 1.2 / 96)
    assert validation_cost_s(data, 1.2, 32, 4, calibrated=0, with_training=True) == pytest.approx(4 * one)
    # ... and its own pass measures the ICP's offsets: no separate ICP pass then
    assert validation_cost_s(data, 1.2, 32, 4, calibrated=1, icp=True, with_training=True) == pytest.approx(with_train)


def test_the_demo_calibrates_its_predicted_checkpoint_on_the_training_worlds_too():
    from transfusionodom.config import load_config
    from transfusionodom.demo.plan import CHECKPOINT

    for name in ("fused", "lidar_only", "imu_only"):
        cal = load_config("small.yaml", recipe.recipe_overrides(name)).calibration
        assert cal.fit_on == "train+val" and cal.checkpoints == [CHECKPOINT] and 0 < cal.bin_quantile < 1


def test_the_report_says_where_the_calibration_was_fitted():
    from transfusionodom.demo.findings import calibration_fit_text

    overrides = pipeline.recipe_text("small")          # what demo.json records for the report
    assert "train+val" in calibration_fit_text(overrides) and "95.45 % quantile" in calibration_fit_text(overrides)
    assert "4 of the training worlds" in calibration_fit_text(overrides)
    plain = calibration_fit_text(["optim.lr=1e-3"])
    assert "validation world's pairs" in plain and "RMS" in plain and "quantile" not in plain


# The demo's learned models before their recipe moved into configs/demo/*.yaml (computed with the
# Python tuples it had): what each resolved config changes in its base config, data and split aside.
RECIPE = {"calibration.bin_quantile": 0.9545, "calibration.checkpoints": ["last"], "calibration.fit_on": "train+val",
          "calibration.train_worlds": 4,
          "loss.nll_beta": 1.0, "optim.lr": 0.001, "optim.warmup_steps": 20, "trainer.log_every_n_steps": 2}
OLD_RECIPES = {"fused": {**RECIPE, "model.imu_prior": "gyro", "model.lidar_prior": "point_to_plane"},
               "lidar_only": {**RECIPE, "data.modalities": ["vertex", "normal"], "model.lidar_prior": "point_to_plane"},
               "imu_only": {**RECIPE, "data.modalities": ["imu"], "model.imu_prior": "gyro"}}
OLD_OVERRIDES_TEXT = ["trainer.log_every_n_steps=2", "optim.lr=1e-3", "optim.warmup_steps=20", "loss.nll_beta=1.0",
                      "calibration.fit_on=train+val", "calibration.train_worlds=4", "calibration.bin_quantile=0.9545", "calibration.checkpoints=[last]",
                      "model.lidar_prior=point_to_plane (fused, LiDAR-only)", "model.imu_prior=gyro (fused, IMU-only)"]


def _changes(cfg, base: str) -> dict:
    from transfusionodom.config import load_config, to_dict
    from transfusionodom.experiments.cases import flatten

    ref = dict(flatten(to_dict(load_config(base))))
    return {k: v for k, v in flatten(to_dict(cfg)) if ref[k] != v}


@pytest.mark.parametrize("base", ["small", "paper"])
@pytest.mark.parametrize("name", ["fused", "lidar_only", "imu_only"])
def test_the_demo_yamls_give_the_configs_of_the_old_recipe(name, base):
    from transfusionodom.experiments.cases import cpu_overrides
    from transfusionodom.experiments.splits import Split

    split = Split(["00", "01"], ["02"], ["03"])
    data = {"data.root": "/data/sim", "data.train_seqs": ["00", "01"], "data.val_seqs": ["02"]}
    cpu = {"trainer.accelerator": "cpu", "trainer.devices": 1} if cpu_overrides() else {}
    cfg, _ = recipe.learned_config(name, base, split, "/data/sim")
    assert _changes(cfg, f"{base}.yaml") == {**OLD_RECIPES[name], **data, **cpu}
    cfg, _ = recipe.learned_config(name, base, split, "/data/sim", ["optim.lr=5e-4", "seed=3"])
    assert _changes(cfg, f"{base}.yaml") == {**OLD_RECIPES[name], **data, **cpu, "optim.lr": 0.0005, "seed": 3}


@pytest.mark.parametrize("name", ["fused", "lidar_only", "imu_only"])
def test_tfodom_train_with_a_demo_yaml_trains_the_demos_model(name):
    from transfusionodom.config import load_config

    assert _changes(load_config(f"configs/demo/{name}.yaml"), "small.yaml") == OLD_RECIPES[name]
    assert _changes(load_config(f"demo/{name}.yaml"), "small.yaml") == OLD_RECIPES[name]


def test_the_report_lists_the_demos_overrides_as_before():
    from transfusionodom.experiments.cases import cpu_overrides

    text = pipeline.recipe_text("small", ["seed=3"])
    old = [o.replace("optim.lr=1e-3", "optim.lr=0.001") for o in OLD_OVERRIDES_TEXT]
    assert text == [*cpu_overrides(), *old[:8], "seed=3", *old[8:]]


def test_the_demo_command_simulates_the_default_worlds(monkeypatch, tmp_path):
    seen = {}
    monkeypatch.setattr(pipeline, "demo", lambda out, minutes, fresh, config, spec, *rest: seen.update(spec=spec))
    assert main(["demo", "--out", str(tmp_path / "d"), "--real", "none"]) == 0
    assert seen["spec"] == simulate.default_spec()            # a second run reuses the worlds either way
    assert seen["spec"].realism == simulate.DEMO_REALISM and simulate.DEMO_REALISM["vibration"]
