"""Experiments: budgets, case configs, the 32 rotation cases, failure isolation, and each experiment
end to end at a tiny budget on a tiny simulated dataset (tables, JSON, PNGs, HTML with inline images)."""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np
import pytest

from transfusionodom.cli import main
from transfusionodom.errors import UserError
from transfusionodom.experiments import ablation, cases, modalities, rotation, run_context, simulate, splits
from transfusionodom.evaluation.report import PNG_MAGIC, Section, is_png, markdown_table, write_report

# A tiny dataset: 1 training + 1 validation world, 2 test worlds (other seed), camera on
# (for the modalities experiment), 256 LiDAR columns.
TINY_SPEC = simulate.SimSpec(n_train=1, n_val=1, n_test=2, frames_train=20, frames_test=24, frames_val=22, seed=3,
                           columns=256, camera=True)


def tiny_dataset(tmp_path_factory) -> tuple[Path, splits.Split]:
    """Simulated once per test session (a second call finds spec.json and reuses it)."""
    root = tmp_path_factory.getbasetemp() / "tfodom_tiny_sim"
    data, split, _ = simulate.simulate_dataset(root, TINY_SPEC, progress=False)
    return data, split


@pytest.fixture(scope="session")
def sim(tmp_path_factory):
    return tiny_dataset(tmp_path_factory)


# --------------------------------------------------------------------------- pieces


def test_parse_budget_units_and_trainer_limits():
    b = run_context.parse_budget("2m")
    assert (b.kind, b.value) == ("seconds", 120.0)
    assert b.trainer_overrides()["max_time"].total_seconds() == 120.0
    assert run_context.parse_budget("90s").value == 90.0
    e = run_context.parse_budget("3e")
    assert (e.kind, e.value) == ("epochs", 3) and e.trainer_overrides()["max_epochs"] == 3
    s = run_context.Budget("steps", 7, cap_s=30)
    kw = s.trainer_overrides()
    assert kw["max_steps"] == 7 and kw["max_time"].total_seconds() == 30
    for bad in ("", "2", "x3m", "-1m", "0e"):
        with pytest.raises(UserError):
            run_context.parse_budget(bad)


def test_case_config_applies_only_the_keys_the_case_sets_on_the_small_base(tmp_path):
    split = splits.Split(["00"], [], ["01"])
    cfg, ovs = cases.case_config("small", "ablation/case7.yaml", split, tmp_path)
    assert cfg.model.fixed_token_grid is True                      # from case7.yaml
    assert cfg.model.widths == [16, 32, 64, 128]                   # small's, not the paper's 64..512
    assert cfg.preprocess.height == 32 and cfg.data.train_seqs == ["00"]
    cfg1, _ = cases.case_config("small", "ablation/case1.yaml", split, tmp_path)
    assert (cfg1.model.homogeneous_fusion, cfg1.model.heterogeneous_fusion) == ("concat", "concat")
    cfg_m, _ = cases.case_config("small", "modalities/rgb_depth_imu.yaml", split, tmp_path)
    assert cfg_m.data.modalities == ["rgb", "depth", "imu"]


def test_rotation_has_the_papers_16_combinations_times_l1_l2():
    combos = rotation.combinations()
    assert [c[0] for c in combos] == list(range(1, 17))
    assert len({(f, g) for _, f, g in combos}) == 16
    assert combos[8] == (9, "euler", "se3") and combos[9] == (10, "se3", "euler")  # the paper's winner, opposite
    cases = rotation.cases()
    assert len(cases) == 32 and len({c.name for c in cases}) == 32
    assert [c.name for c in cases if c.paper["paper_best"]] == ["c09_l2"]


def test_every_case_yaml_exists_and_loads_on_the_tiny_base(tmp_path):
    split = splits.Split(["00"], [], ["01"])
    for mod in (ablation, modalities):
        for case in mod.cases():
            cfg, _ = cases.case_config("tiny", case.yaml, split, tmp_path)
            assert cfg.data.window == 2, case.name
    assert {c.paper["case"] for c in ablation.cases()} == set(range(1, 8)) | {None}   # None: extra rows


def test_default_split_keeps_test_worlds_out_of_training():
    sp = splits.default_split(["03", "00", "01", "02", "04", "05"])
    assert sp.test == ["04", "05"] and sp.val == ["03"] and sp.train == ["00", "01", "02"]
    with pytest.raises(UserError):
        splits.default_split(["00"])


def test_report_html_inlines_pngs_as_base64(tmp_path):
    from matplotlib.figure import Figure

    fig = Figure()
    fig.add_subplot().plot([0, 1], [1, 0])
    png = tmp_path / "f.png"
    fig.savefig(png)
    md, html = write_report(tmp_path, "T", [Section("S", markdown_table(["a", "b"], [["x", 1.5]]), [(png, "cap")])])
    assert "![cap](f.png)" in md.read_text()
    h = html.read_text()
    assert "data:image/png;base64," in h and "<table>" in h and 'src="f.png"' not in h
    assert is_png(png) and not is_png(md)


def test_a_failing_case_is_recorded_and_does_not_raise(sim, tmp_path):
    data, split = sim
    bad = cases.Case("broken", None, overrides=["model.homogeneous_fusion=nonsense"])
    rec = cases.run_case(bad, "tiny", data, split, run_context.Budget("steps", 1), tmp_path)
    assert rec["status"] == "failed" and "homogeneous_fusion" in rec["error"]


def _record(name, paper, t_rel, ate, status="ok", steps=5):
    """A case record shaped like run_case's, with made-up metrics (for the table/figure code)."""
    m = {"all": {"t_rel": t_rel, "r_rel": 2 * t_rel, "ate_rmse": ate, "attitude_rmse_deg": ate / 3,
                 "rpe_trans_rmse": 0.1, "rpe_rot_rmse_deg": 0.2, "segments": 3}}
    rec = {"case": name, "label": name, "paper": paper, "status": status, "train": {"steps": steps},
           "curves": {"train/loss_step": [[0, 3.0], [1, 2.0], [2, 1.5]], "val/loss": [[2, 2.5]]}}
    if status == "ok":
        rec.update(test=m, train_metrics=m)
    else:
        rec["error"] = "RuntimeError: boom"
    return rec


def test_ablation_table_and_overfitting_figure_from_records(tmp_path):
    cs = ablation.cases()
    recs = [_record("case1", cs[0].paper, 12.0, 5.0), _record("case6", cs[8].paper, 3.0, 2.0),
            _record("case7", cs[9].paper, float("nan"), 1.0, status="failed")]
    md = ablation.table(recs)
    assert md.count("\n| case") == 3 and "12.00 (10.82)" in md and "failed (3.12)" in md
    assert "Lowest test t_rel here: **case6**" in md                # computed, the failed one left out
    figs = ablation.figures(recs, tmp_path)
    assert is_png(figs[0][0])


def test_rotation_ranks_by_mean_per_frame_error(tmp_path):
    cs = {c.name: c for c in rotation.cases()}
    recs = []
    for k, name in enumerate(["c01_l1", "c09_l2", "c03_l2", "c04_l1", "c05_l2", "c06_l1"]):
        r = _record(name, cs[name].paper, 1.0, 1.0)
        r["label"] = cs[name].label
        r["rot_err_deg"] = list(np.full(10, 0.1 * (6 - k)))       # c06_l1 lowest
        recs.append(r)
    assert [r["case"] for r in rotation.ranked(recs)][:2] == ["c06_l1", "c05_l2"]
    md = rotation.table(recs)
    assert "Best five here: **c06_l1**" in md and "c01_l1" not in md.split("Best five here:")[1]
    figs = rotation.figures(recs, tmp_path)
    assert is_png(figs[0][0])


def test_modalities_table_says_whether_the_imu_helps(tmp_path):
    cs = {c.name: c for c in modalities.cases()}
    recs = [_record("L", cs["L"].paper, 5.0, 8.0), _record("L_imu", cs["L_imu"].paper, 2.0, 3.0)]
    md = modalities.table(recs)
    assert "8.00 (10.32)" in md and "L_imu beats L in position RMSE (3.00 vs 8.00 m)" in md
    assert is_png(modalities.figures(recs, tmp_path)[0][0])


# --------------------------------------------------------------------------- end to end


def _check_outputs(out: Path, name: str, n_cases: int, figure: str) -> dict:
    doc = json.loads((out / f"{name}.json").read_text())
    assert len(doc["cases"]) == n_cases
    for rec in doc["cases"]:
        assert rec["status"] == "ok", rec.get("traceback") or rec.get("error")
        a = rec["test"]["all"]
        assert math.isfinite(a["ate_rmse"]) and a["ate_rmse"] >= 0
        assert math.isfinite(a["attitude_rmse_deg"]) and math.isfinite(a["rpe_rot_rmse_deg"])
        assert rec["train"]["steps"] >= 1 and rec["config"]["seed"] == 0
    prov = doc["provenance"]
    assert prov["torch"] and prov["transfusionodom"] and "cpu" in prov["machine"]
    md = (out / f"{name}.md").read_text()
    for rec in doc["cases"]:
        assert f"| {rec['case']} |" in md                          # a table row per case
    assert "Scale and set-up" in md and "paper" in md
    assert is_png(out / figure)
    html = (out / f"{name}.html").read_text()
    assert "data:image/png;base64," in html
    return doc


def test_ablation_end_to_end_tiny(sim, tmp_path):
    data, split = sim
    out = tmp_path / "abl"
    rc = main(["experiment", "ablation", "--config", "tiny", "--data", str(data), "--budget", "2st",
               "--cases", "case1", "case6", "--out", str(out), "--no-progress",
               "--train-seqs", *split.train, "--val-seqs", *split.val, "--test-seqs", *split.test])
    assert rc == 0
    doc = _check_outputs(out, "ablation", 2, "ablation_overfitting.png")
    for rec in doc["cases"]:
        assert math.isfinite(rec["train_metrics"]["all"]["ate_rmse"])   # the train columns
        assert rec["paper"]["test_t_rel"] in (11.25, 0.61)
    md = (out / "ablation.md").read_text()
    assert "(11.25)" in md and "(0.61)" in md                        # the paper's numbers beside ours


def test_rotation_end_to_end_tiny(sim, tmp_path):
    data, split = sim
    out = tmp_path / "rot"
    rc = main(["experiment", "rotation", "--config", "tiny", "--data", str(data), "--budget", "1st",
               "--cases", "c09_l2", "c01_l1", "--out", str(out), "--no-progress",
               "--train-seqs", *split.train, "--val-seqs", "--test-seqs", *split.test])
    assert rc == 0
    doc = _check_outputs(out, "rotation", 2, "rotation_boxplot.png")
    n_pairs = sum(TINY_SPEC.frames_test - 1 for _ in split.test)
    for rec in doc["cases"]:
        e = np.asarray(rec["rot_err_deg"])
        assert e.shape == (n_pairs,) and np.all(np.isfinite(e)) and np.all(e >= 0)
    assert {r["config"]["loss"]["distance"] for r in doc["cases"]} == {"l1", "l2"}


def test_modalities_end_to_end_tiny_with_camera(sim, tmp_path):
    data, split = sim
    out = tmp_path / "mod"
    rc = main(["experiment", "modalities", "--config", "tiny", "--data", str(data), "--budget", "1st",
               "--cases", "L_imu", "rgb_depth", "--out", str(out), "--no-progress",
               "--train-seqs", *split.train, "--val-seqs", "--test-seqs", *split.test])
    assert rc == 0
    doc = _check_outputs(out, "modalities", 2, "modalities_rmse.png")
    assert [r["config"]["data"]["modalities"] for r in doc["cases"]] == [["vertex", "normal", "imu"], ["rgb", "depth"]]
    assert "(4.67)" in (out / "modalities.md").read_text()


@pytest.mark.slow
def test_ablation_all_cases_tiny(sim, tmp_path):
    data, split = sim
    out = tmp_path / "abl_all"
    assert main(["experiment", "ablation", "--config", "tiny", "--data", str(data), "--budget", "1st",
                 "--out", str(out), "--no-progress", "--train-seqs", *split.train, "--val-seqs",
                 "--test-seqs", *split.test]) == 0
    _check_outputs(out, "ablation", len(ablation.CASES), "ablation_overfitting.png")


def test_experiment_refuses_unknown_case_and_bad_budget(sim, tmp_path, capsys):
    data, _ = sim
    assert main(["experiment", "ablation", "--data", str(data), "--cases", "nope", "--out", str(tmp_path)]) == 2
    assert "unknown case" in capsys.readouterr().err
    assert main(["experiment", "ablation", "--data", str(data), "--budget", "soon", "--out", str(tmp_path)]) == 2
    assert not (tmp_path / "ablation.json").exists()
    assert PNG_MAGIC.startswith(b"\x89PNG")


def test_busy_cores_sees_a_spinning_process():
    import multiprocessing
    import os

    ctx = multiprocessing.get_context("spawn")
    stop = ctx.Event()
    p = ctx.Process(target=_spin, args=(stop,), daemon=True)
    p.start()
    try:
        time.sleep(1.0)                                    # let it start spinning
        busy = run_context.busy_cores(0.5)
    finally:
        stop.set()
        p.join(10)
    assert 0.7 <= busy <= (os.cpu_count() or 1) + 0.05, busy


def _spin(stop):
    while not stop.is_set():
        pass


# --------------------------------------------------------------------------- learning curve


LC_SPEC = simulate.SimSpec(n_train=1, n_val=1, n_test=0, frames_train=20, frames_test=24, frames_val=22, seed=3,
                         columns=256)


def test_learning_curve_scores_development_worlds_at_evenly_spread_steps(tmp_path, monkeypatch):
    monkeypatch.setattr(simulate, "default_spec", lambda: simulate.SimSpec(**LC_SPEC.to_dict()))
    out = tmp_path / "lc"
    rc = main(["experiment", "learning-curve", "--config", "tiny", "--steps", "4", "--points", "2",
               "--modalities", "lidar", "fused", "--dev-worlds", "1", "--dev-frames", "24", "--dev-seed", "77",
               "--out", str(out), "--no-progress"])
    assert rc == 0
    doc = json.loads((out / "learning_curve.json").read_text())
    meta = json.loads((out / "data" / "dataset.json").read_text())
    assert [p["seed"] for p in meta["parts"] if p["role"] == "test"] == [77]       # the development seed
    assert doc["dev_worlds"] == ["02"] and doc["train_worlds"] == ["00"]
    assert [r["model"] for r in doc["runs"]] == ["lidar_only", "fused"]
    for r in doc["runs"]:
        assert [p["step"] for p in r["points"]] == [0, 2, 4] and r["steps"] == 4
        assert r["points"][0]["train_s"] == 0 <= r["points"][1]["train_s"] <= r["points"][2]["train_s"]
        for p in r["points"]:
            assert math.isfinite(p["t_rel"]) and math.isfinite(p["r_rel"])
            assert "LiDAR still" in p["reliance"] and "x" in p["reliance"]["as recorded"]
    assert "IMU at mean" in doc["runs"][1]["points"][0]["reliance"]
    assert "IMU at mean" not in doc["runs"][0]["points"][0]["reliance"]
    assert is_png(out / "learning_curve.png")


def test_learning_curve_refuses_the_demos_test_seed(tmp_path, monkeypatch):
    monkeypatch.setattr(simulate, "default_spec", lambda: simulate.SimSpec(**LC_SPEC.to_dict()))
    rc = main(["experiment", "learning-curve", "--dev-seed", str(LC_SPEC.seed + 1000), "--out", str(tmp_path / "x")])
    assert rc == 2
    assert not (tmp_path / "x").exists()


def test_learning_curve_overfit_check_trains_and_scores_one_training_world(tmp_path, monkeypatch):
    monkeypatch.setattr(simulate, "default_spec", lambda: simulate.SimSpec(**LC_SPEC.to_dict()))
    out = tmp_path / "of"
    rc = main(["experiment", "learning-curve", "--config", "tiny", "--steps", "2", "--points", "1", "--overfit",
               "--modalities", "lidar", "--dev-worlds", "1", "--dev-frames", "24", "--out", str(out), "--no-progress"])
    assert rc == 0
    doc = json.loads((out / "learning_curve.json").read_text())
    assert doc["overfit"] and doc["train_worlds"] == doc["dev_worlds"] == ["00"]
    assert list(doc["runs"][0]["points"][-1]["worlds"]) == ["00"]


def test_a_time_budget_pays_the_icp_prior_in_the_first_epoch_only():
    assert cases.steps_within(100.0, 1.0) == 100                        # no memo: every step pays it
    assert cases.steps_within(100.0, 1.0, 0.2, epoch=200) == 100        # the run never leaves epoch 1
    assert cases.steps_within(100.0, 1.0, 0.2, epoch=20) == 20 + 100    # 80 s left at 0.8 s a step
    assert cases.steps_within(0.5, 1.0, 0.2, epoch=20) == 1

    class Data:
        train = list(range(65))                                         # 65 windows

    from transfusionodom.config import load_config

    cfg = load_config("tiny.yaml", ["optim.batch_size=32"])
    assert cases.epoch_steps(Data(), cfg) == 3 and cases.epoch_steps(object(), cfg) == 1
