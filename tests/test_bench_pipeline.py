"""``tfodom bench --what pipeline``: end-to-end frames/s of predict, the streaming Predictor and KISS-ICP."""

from __future__ import annotations

import json
import re

import pytest
import torch

from conftest import SHARED
from transfusionodom.bench.pipeline import METHODS, bench_pipeline, ratio_text
from transfusionodom.cli import main

REAL = SHARED / "data" / "kitti-raw" / "2011_09_26" / "2011_09_26_drive_0048_sync"


def test_ratio_text_names_kiss_icp():
    assert ratio_text(30.0, 12.0) == "2.5x KISS-ICP" and ratio_text(1.0, 10.0) == "0.1x KISS-ICP"


def test_pipeline_on_a_dataset_with_a_checkpoint(tmp_path):
    from fake_kitti import make_kitti
    from test_predict import _prior_model

    data = make_kitti(tmp_path / "d", seqs=("00", "01"), n=8)
    module = _prior_model()
    ckpt = tmp_path / "m.ckpt"
    torch.save({"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams)}, ckpt)
    lines = []
    res = bench_pipeline(data, str(ckpt), ["01"], repeats=1, log=lines.append)
    assert res["frames"] == 8 and res["model"] == str(ckpt) and res["recording"].startswith("sequence 01 of")
    assert list(res["methods"]) == list(METHODS)
    assert res["methods"].pop("streaming Predictor, torch.compile") == {"skipped": "not asked (tfodom bench --compile)"}
    kiss = res["methods"]["KISS-ICP"]["fps"]
    for name, m in res["methods"].items():
        assert m["fps"] > 0 and m["fps"] == pytest.approx(8 / m["seconds"])
        assert m["x_kiss"] == pytest.approx(m["fps"] / kiss)
        assert any(ln.startswith(f"  {name}: ") and ln.endswith(f"({ratio_text(m['fps'], kiss)})") for ln in lines)
        if name.startswith("streaming"):     # also loaded once and timed from reset, on the line below its own
            warm = m["from_reset_fps"]
            assert warm > 0 and m["from_reset_x_kiss"] == pytest.approx(warm / kiss)
            below = lines[lines.index(next(ln for ln in lines if ln.startswith(f"  {name}: "))) + 1]
            assert below == f"    loaded once, timed from reset: {warm:.1f} frames/s ({ratio_text(warm, kiss)})"
        else:
            assert "from_reset_fps" not in m
    assert not any(p.name.startswith("cache") for p in data.rglob("*"))      # the timed caches were temporary


@pytest.mark.skipif(not REAL.is_dir(), reason="the real KITTI raw drive is not in ../shared")
def test_pipeline_on_the_real_drive_through_the_command(tmp_path, capsys):
    out = tmp_path / "bench.json"
    assert main(["bench", "--what", "pipeline", "--data", str(REAL), "--repeats", "1", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    res = json.loads(out.read_text())["pipeline"]
    assert res["frames"] == 22 and "2011_09_26_drive_0048_sync" in res["recording"]
    assert "demo/fused.yaml, freshly built" in res["model"]
    assert "  streaming Predictor, torch.compile: skipped (not asked" in text
    for name in (m for m in METHODS if not m.endswith("torch.compile")):
        assert re.search(rf"  {re.escape(name)}: \d+\.\d frames/s, \d+\.\d\d s \(\d+\.\dx KISS-ICP\)", text), name
    assert res["methods"]["KISS-ICP"]["x_kiss"] == pytest.approx(1.0)


def test_pipeline_refuses_a_folder_that_is_neither_a_drive_nor_a_dataset(tmp_path, capsys):
    (tmp_path / "junk").mkdir()
    assert main(["bench", "--what", "pipeline", "--data", str(tmp_path / "junk")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "junk" in err[0]
    assert main(["bench", "--what", "pipeline"]) == 2
    assert "--what pipeline needs --data" in capsys.readouterr().err
