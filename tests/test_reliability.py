"""Errors and recovery (issue 20): one line for every bad input, no silent loss of a cache or a run."""

from __future__ import annotations

import errno
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch
from lightning.pytorch.callbacks import Callback

from fake_kitti import make_kitti
from test_train import Recorder, data_for, tiny_cfg
from transfusionodom import cli
from transfusionodom.config import from_dict, load_config, to_dict
from transfusionodom.errors import UserError
from transfusionodom.preprocess.cache import preprocess
from transfusionodom.preprocess.manifest import read_manifest
from transfusionodom.training.checkpoints import DIGEST_KEY, newest_checkpoint, read_checkpoint
from transfusionodom.training.trainer import fit


def one_line(exc_info) -> str:
    text = str(exc_info.value)
    assert "\n" not in text
    return text


# --------------------------------------------------------------------------- config values


@pytest.mark.parametrize("override, key, allowed", [
    ("optim.lr=-1", "optim.lr=-1.0", "> 0"),
    ("optim.lr=nan", "optim.lr=nan", "> 0"),
    ("optim.batch_size=0", "optim.batch_size=0", ">= 1"),
    ("optim.weight_decay=-1", "optim.weight_decay=-1.0", ">= 0"),
    ("trainer.max_steps=-5", "trainer.max_steps=-5", ">= -1"),
    ("trainer.precision=bogus", "trainer.precision='bogus'", "32-true"),
    ("trainer.devices=bogus", "trainer.devices='bogus'", "auto"),
    ("model.heads=3", "model.heads=3", "divisor of every model.widths"),
    ("preprocess.max_range=0.5", "preprocess.max_range=0.5", "preprocess.min_range"),
])
def test_a_value_out_of_range_is_refused_with_key_value_and_range(override, key, allowed):
    with pytest.raises(UserError) as e:
        load_config("tiny.yaml", [override])
    assert key in one_line(e) and allowed in str(e.value)


def test_a_stored_config_is_checked_like_a_file():
    d = to_dict(load_config("tiny.yaml"))
    d["optim"]["lr"] = -1.0
    with pytest.raises(UserError, match=r"ckpt: optim\.lr=-1\.0 is out of range"):
        from_dict(d, where="ckpt")
    d = to_dict(load_config("tiny.yaml"))
    d["model"]["bogus_key"] = 1
    with pytest.raises(UserError, match="bogus_key"):
        from_dict(d, where="ckpt")


def test_train_with_a_bad_value_writes_nothing(tmp_path):
    root = make_kitti(tmp_path / "d", seqs=("00", "01"), n=5)
    args = ["train", "--config", "tiny.yaml", f"data.root={root}", "data.imu_source=oxts", "data.train_seqs=[00]",
            "data.val_seqs=[01]", "optim.lr=-1", "--out", str(tmp_path / "run")]
    assert cli.main(args) == 2
    assert not (tmp_path / "run").exists() and not (root / "cache").exists()


# --------------------------------------------------------------------------- checkpoints


@pytest.fixture
def saved(tmp_path):
    """A short run (3 pairs -> one batch an epoch, validation after each step) and its run folder."""
    cfg = tiny_cfg("trainer.max_steps=2", "trainer.checkpoint_every_n_steps=1000", "trainer.max_epochs=5")
    fit(cfg, tmp_path / "run", data_for(cfg, n_train=3, val=True), logger=False, enable_progress_bar=False)
    return cfg, tmp_path / "run"


def test_last_ckpt_is_written_after_validation_and_holds_a_weights_digest(saved):
    _, run = saved
    # checkpoint_every_n_steps=1000, yet last.ckpt exists: it is written after every validation
    ck = read_checkpoint(run / "checkpoints" / "last.ckpt")
    assert ck["global_step"] == 2 and len(ck[DIGEST_KEY]) == 64
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["best.ckpt", "last.ckpt"]


def test_malformed_checkpoints_end_in_one_line(saved, tmp_path):
    from transfusionodom.inference.predict import load_module

    _, run = saved
    good = run / "checkpoints" / "last.ckpt"
    raw = good.read_bytes()
    ck = torch.load(good, weights_only=True)
    cases = {"empty.ckpt": (b"", "empty"), "cut.ckpt": (raw[: len(raw) // 2], "cannot read"),
             "text.ckpt": (b"hello\n", "cannot read")}
    for name, (data, match) in cases.items():
        (tmp_path / name).write_bytes(data)
    variants = {}
    bad = dict(ck, hyper_parameters=dict(ck["hyper_parameters"]))
    bad["hyper_parameters"]["config"] = to_dict(load_config("tiny.yaml", ["model.widths=[8,16,16,64]"]))
    bad.pop(DIGEST_KEY)
    variants["shape.ckpt"] = (bad, "weights do not fit the config")
    unknown = dict(ck, hyper_parameters=dict(ck["hyper_parameters"]))
    unknown["hyper_parameters"]["config"] = dict(to_dict(load_config("tiny.yaml")), extra={"x": 1})
    variants["unknown.ckpt"] = (unknown, "extra")
    edited = dict(ck, state_dict=dict(ck["state_dict"]))
    name = sorted(k for k, v in edited["state_dict"].items() if v.is_floating_point())[0]
    edited["state_dict"][name] = edited["state_dict"][name].clone()
    edited["state_dict"][name].view(-1)[0] += 1e-3
    variants["edited.ckpt"] = (edited, "weights changed since the checkpoint was written")
    variants["list.ckpt"] = ([1, 2], "not a transfusionodom checkpoint")
    for name, (obj, match) in variants.items():
        torch.save(obj, tmp_path / name)
        cases[name] = (None, match)
    for name, (_, match) in cases.items():
        with pytest.raises(UserError) as e:
            load_module(tmp_path / name)
        assert match in one_line(e), (name, str(e.value))
    assert load_module(good) is not None


def test_cli_empty_checkpoint_is_one_line_for_predict_and_resume(tmp_path, capsys):
    (tmp_path / "e.ckpt").write_bytes(b"")
    rc = cli.main(["predict", "--checkpoint", str(tmp_path / "e.ckpt"), "--data", str(tmp_path), "--seqs", "00",
                   "--out", str(tmp_path / "p")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and err[-1].endswith("checkpoint is empty (0 bytes)") and len(err) == 1
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    (run / "checkpoints" / "last.ckpt").write_bytes(b"")
    shutil.copy(Path(cli.__file__).parents[1] / "configs" / "small.yaml", run / "config.yaml")
    (run / "config.yaml").write_text("base: tiny.yaml\n")
    assert cli.main(["train", "--out", str(run), "--resume"]) == 2
    err = capsys.readouterr().err
    assert "no readable checkpoint" in err and "Traceback" not in err


def test_a_moved_run_resumes_from_its_own_newest_checkpoint(saved, tmp_path):
    cfg, run = saved
    moved = tmp_path / "moved"
    shutil.move(run, moved)
    more = tiny_cfg("trainer.max_steps=4", "trainer.checkpoint_every_n_steps=1000", "trainer.max_epochs=5")
    fit(more, moved, data_for(more, n_train=3, val=True), resume=True, logger=False, enable_progress_bar=False)
    names = sorted(p.name for p in (moved / "checkpoints").iterdir())
    assert names == ["best.ckpt", "last.ckpt"]                 # no last-v1.ckpt
    assert read_checkpoint(moved / "checkpoints" / "last.ckpt")["global_step"] == 4
    # only best.ckpt left (a kill before the first last.ckpt): --resume takes it
    (moved / "checkpoints" / "last.ckpt").unlink()
    assert newest_checkpoint(moved).name == "best.ckpt"


def test_resume_is_exact_from_the_checkpoint_of_an_epochs_last_batch(tmp_path):
    # 11 windows, batch 2 -> 5 batches an epoch, validation after each epoch: the step-5 save falls on
    # the epoch's last batch; it is taken after that epoch's validation, where resuming is exact
    over = ["trainer.max_steps=8", "trainer.checkpoint_every_n_steps=5", "trainer.max_epochs=100"]
    cfg = tiny_cfg(*over)
    ref = Recorder()
    ref_module, _ = fit(cfg, tmp_path / "a", data_for(cfg, val=True), callbacks=[ref], logger=False,
                        enable_progress_bar=False)

    class Killed(Exception):
        pass

    class Kill(Callback):
        def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
            if trainer.global_step == 7:
                raise Killed

    with pytest.raises(Killed):
        fit(cfg, tmp_path / "b", data_for(cfg, val=True), callbacks=[Kill()], logger=False,
            enable_progress_bar=False)
    assert read_checkpoint(tmp_path / "b" / "checkpoints" / "last.ckpt")["global_step"] == 5
    again = Recorder()
    module, _ = fit(cfg, tmp_path / "b", data_for(cfg, val=True), resume=True, callbacks=[again], logger=False,
                    enable_progress_bar=False)
    assert sorted(again.losses) == [6, 7, 8]
    assert [again.losses[k] for k in (6, 7, 8)] == [ref.losses[k] for k in (6, 7, 8)]
    ref_sd, sd = ref_module.state_dict(), module.state_dict()
    assert all(torch.equal(ref_sd[k], sd[k]) for k in ref_sd)


def test_a_failed_fresh_start_leaves_no_run_folder_and_a_retry_no_old_tensorboard(tmp_path):
    cfg = tiny_cfg("trainer.max_steps=2")

    class Boom(Callback):
        def on_train_batch_start(self, *a):
            raise RuntimeError("boom")

    with pytest.raises(RuntimeError):
        fit(cfg, tmp_path / "run", data_for(cfg), callbacks=[Boom()], logger=True, enable_progress_bar=False)
    assert not (tmp_path / "run").exists()
    # a start killed before its first checkpoint (files left, no checkpoint): the retry starts clean
    (tmp_path / "run" / "tensorboard").mkdir(parents=True)
    (tmp_path / "run" / "tensorboard" / "events.out.tfevents.old").write_text("x")
    (tmp_path / "run" / "config.yaml").write_text("x")
    (tmp_path / "run" / "norm_stats.json").write_text("{}")
    fit(cfg, tmp_path / "run", data_for(cfg), logger=True, enable_progress_bar=False, limit_val_batches=0)
    assert not (tmp_path / "run" / "tensorboard" / "events.out.tfevents.old").exists()


# --------------------------------------------------------------------------- caches and locks


def _cfg(root, *over):
    return load_config("tiny.yaml", ["data.imu_source=oxts", f"data.root={root}", *over])


def test_a_stale_cache_is_refused_and_a_rebuild_keeps_every_sequence(tmp_path):
    root = make_kitti(tmp_path / "d", seqs=("00", "01", "02"), n=5)
    cache = tmp_path / "c"
    preprocess(_cfg(root), cache, progress=False)
    other = _cfg(root, "preprocess.height=8")
    with pytest.raises(UserError, match="another pre-processing config.*--rebuild-cache") as e:
        preprocess(other, cache, ["01"], progress=False)
    one_line(e)
    assert read_manifest(cache)["preprocess"]["height"] == 16
    rep = preprocess(other, cache, ["01"], progress=False, rebuild=True)
    assert rep.built == ["00", "01", "02"]                    # not shrunk to the one asked for
    m = read_manifest(cache)
    assert sorted(m["sequences"]) == ["00", "01", "02"] and m["preprocess"]["height"] == 8


def test_a_second_writer_of_a_folder_is_refused(tmp_path):
    from transfusionodom.fsutil import folder_lock

    holder = subprocess.Popen([sys.executable, "-c", textwrap.dedent(f"""
        import sys, time
        from transfusionodom.fsutil import folder_lock
        with folder_lock({str(tmp_path / 'c')!r}):
            print("held", flush=True)
            time.sleep(60)
        """)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        root = make_kitti(tmp_path / "d", n=4)
        with pytest.raises(UserError, match=rf"another tfodom process \(pid {holder.pid}\) is writing") as e:
            preprocess(_cfg(root), tmp_path / "c", progress=False)
        one_line(e)
        assert not (tmp_path / "c").exists()
    finally:
        holder.kill()
        holder.wait()
    with folder_lock(tmp_path / "c"):     # the kernel released the dead holder's lock
        pass
    assert not (tmp_path / ".c.lock").exists()


# --------------------------------------------------------------------------- the CLI's top level


def test_a_bug_is_one_line_naming_the_traceback_file(tmp_path, monkeypatch, capsys):
    import transfusionodom.cli.evaluate as ev

    monkeypatch.setenv("TFODOM_LOG_DIR", str(tmp_path / "logs"))
    monkeypatch.setattr(ev, "run", lambda args: 1 / 0)
    assert cli.main(["evaluate", "--gt", "x", "--pred", "y", "--out", "z"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("tfodom evaluate: bug: ZeroDivisionError")
    log = next((tmp_path / "logs").iterdir())
    assert str(log) in err[0] and "Traceback" in log.read_text()


@pytest.mark.parametrize("err, text", [
    (PermissionError(errno.EACCES, "Permission denied", "/ro/out"), "/ro/out: permission denied"),
    (OSError(errno.ENOSPC, "No space left on device", "/full"), "/full: no space left on the device"),
    (OSError("122176 requested and 98304 written"),     # numpy's short write on a full disk: no errno
     'a write stopped short ("122176 requested and 98304 written"): the disk is probably full'),
])
def test_permission_and_disk_full_are_one_line_exit_2(monkeypatch, capsys, err, text):
    import transfusionodom.cli.evaluate as ev

    def fail(args):
        raise err

    monkeypatch.setattr(ev, "run", fail)
    assert cli.main(["evaluate", "--gt", "x", "--pred", "y", "--out", "z"]) == 2
    assert capsys.readouterr().err.strip() == f"tfodom evaluate: error: {text}" + (
        " (choose a folder you may write, e.g. --out or --cache)" if err.errno == errno.EACCES
        else " (choose another --out or --cache, or free space)")


def test_prefix_is_printed_once_and_a_bad_device_is_one_line(tiny_checkpoint, tmp_path, capsys):
    root, ckpt = tiny_checkpoint
    rc = cli.main(["predict", "--checkpoint", str(ckpt), "--data", str(root), "--seqs", "00", "--out",
                   str(tmp_path / "p"), "--device", "bogus"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and err.count("tfodom predict:") == 1 and "--device 'bogus' is not a device" in err


def test_a_full_disk_while_writing_names_the_target_folder_and_leaves_nothing(tmp_path, monkeypatch):
    from transfusionodom import fsutil

    def full(self, data):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(Path, "write_text", full)
    with pytest.raises(OSError) as e:
        fsutil.write_text(tmp_path / "out" / "a.txt", "x")
    assert e.value.filename == str(tmp_path / "out") and os.listdir(tmp_path / "out") == []


def test_scan_reads_a_pcd_now_and_refuses_a_damaged_one_in_one_line(tmp_path, capsys):
    from transfusionodom.io.clouds import write_pcd

    write_pcd(tmp_path / "a.pcd", np.random.default_rng(0).uniform(-20, 20, (500, 4)).astype(np.float32))
    assert cli.main(["scan", str(tmp_path / "a.pcd"), "--out", str(tmp_path / "o")]) == 0
    (tmp_path / "b.pcd").write_bytes((tmp_path / "a.pcd").read_bytes()[:300])
    assert cli.main(["scan", str(tmp_path / "b.pcd"), "--out", str(tmp_path / "o2")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "b.pcd" in err[0] and not (tmp_path / "o2").exists()
