"""Fault suite (``make test-slow``): kills, signals and a full disk against the real command.

- SIGKILL at seeded random moments of ``tfodom train`` (and once inside a checkpoint write), then
  ``--resume`` until it finishes: every checkpoint left is readable, and the final weights equal
  those of an uninterrupted run (CPU).
- SIGTERM to ``tfodom simulate`` / ``tfodom preprocess`` with two workers: exit 143, no process and
  no temporary folder left.
- A size-limited folder (a small tmpfs; needs root) filling up while a cache, a checkpoint and
  predictions are written: one line naming the folder, exit 2, nothing half-written.
"""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from fake_kitti import make_kitti

pytestmark = pytest.mark.slow
PY = sys.executable
ENV = dict(os.environ, OMP_NUM_THREADS="1", MPLBACKEND="Agg")
TRAIN = ["--config", "tiny.yaml", "data.imu_source=oxts", "data.train_seqs=[00]", "data.val_seqs=[01]",
         "trainer.max_steps=40", "trainer.max_epochs=100", "trainer.checkpoint_every_n_steps=2",
         "trainer.accelerator=cpu", "trainer.devices=1", "trainer.log_every_n_steps=1"]
# torch.save made slow *after* writing the temporary file, before its rename: a kill lands inside the write
SLOW_SAVE = ("import time, torch; _save = torch.save\n"
             "def save(*a, **k):\n    _save(*a, **k); time.sleep(1.5)\n"
             "torch.save = save\n")


def tfodom(*args, prelude: str = "", **kw) -> subprocess.Popen:
    code = prelude + "import sys; from transfusionodom.cli import main; sys.exit(main(sys.argv[1:]))"
    return subprocess.Popen([PY, "-c", code, *map(str, args)], env=ENV, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, **kw)


def finish(p: subprocess.Popen, timeout: float = 300) -> tuple[int, str]:
    _, err = p.communicate(timeout=timeout)
    return p.returncode, err


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = make_kitti(tmp_path_factory.mktemp("faults") / "d", seqs=("00", "01"), n=16)
    p = tfodom("preprocess", "--data", root, "--config", "tiny.yaml", "--imu-source", "oxts", "--no-progress",
               "--workers", "1")
    assert finish(p)[0] == 0
    return root


def _weights(run: Path) -> dict:
    return torch.load(run / "checkpoints" / "last.ckpt", weights_only=True)["state_dict"]


def _checkpoint_steps(run: Path) -> dict[str, int]:
    from transfusionodom.training.checkpoints import read_checkpoint

    return {p.name: int(read_checkpoint(p)["global_step"]) for p in sorted((run / "checkpoints").glob("[!.]*.ckpt"))}


def test_sigkill_at_random_moments_then_resume_equals_an_uninterrupted_run(data, tmp_path):
    ref = tmp_path / "ref"
    t0 = time.monotonic()
    rc, err = finish(tfodom("train", *TRAIN, f"data.root={data}", "--out", ref))
    took = time.monotonic() - t0
    assert rc == 0, err
    rng = random.Random(20)
    run = tmp_path / "run"
    kills, steps_seen, in_write = 0, [], False
    for attempt in range(6):
        resume = run.is_dir() and any((run / "checkpoints").glob("*.ckpt"))
        slow = attempt == 1                 # the second start is killed inside a checkpoint write
        p = tfodom("train", *TRAIN, f"data.root={data}", "--out", run, *(["--resume"] if resume else []),
                   prelude=SLOW_SAVE if slow else "")
        # five starts are killed (the second inside a checkpoint write), the sixth runs to the end
        wait = 60 if slow else rng.uniform(0.3, 0.55) * took if attempt < 5 else 600
        deadline = time.monotonic() + wait
        killed = False
        while p.poll() is None and time.monotonic() < deadline:
            if slow and list((run / "checkpoints").glob(".last.*.ckpt")):
                in_write = True
                break
            time.sleep(0.02)
        if p.poll() is None:
            p.send_signal(signal.SIGKILL)
            killed = True
        rc, err = finish(p)
        if not killed:
            assert rc == 0, err
            break
        kills += 1
        if run.is_dir() and any((run / "checkpoints").glob("*.ckpt")):
            steps = _checkpoint_steps(run)          # every checkpoint left is readable (digest checked)
            steps_seen.append(max(steps.values()))
    else:
        pytest.fail(f"training did not finish in 6 starts ({kills} kills)")
    assert kills >= 3 and in_write, (kills, in_write)   # a start may finish before its kill
    assert steps_seen == sorted(steps_seen)          # never went back
    assert not list((run / "checkpoints").glob(".*.ckpt"))   # the killed write's temporary file is gone
    a, b = _weights(ref), _weights(run)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def _children(pid: int) -> set[int]:
    out = set()
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            out |= {int(c) for c in (task / "children").read_text().split()}
        except OSError:
            pass
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.parametrize("command", ["simulate", "preprocess"])
def test_sigterm_stops_workers_and_removes_the_temporary_folder(command, data, tmp_path):
    out = tmp_path / "out"
    if command == "simulate":
        args = ["simulate", "--out", out, "--seqs", "00", "01", "--frames", "400", "--workers", "2",
                "--lidar", "vlp16"]
    else:
        args = ["preprocess", "--data", data, "--out", out, "--workers", "2", "--imu-source", "oxts",
                "--no-progress", "--force", "preprocess.height=64", "preprocess.width=1024"]
    p = tfodom(*args)
    workers: set[int] = set()
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and p.poll() is None:
        workers |= _children(p.pid)
        if len(workers) >= 2 and list(tmp_path.glob(".out.*")):
            break
        time.sleep(0.05)
    assert p.poll() is None and len(workers) >= 2, "the workers did not start"
    time.sleep(1.0)
    p.send_signal(signal.SIGTERM)
    rc, err = finish(p, 60)
    assert rc == 143 and "terminated" in err and "Traceback" not in err, err
    time.sleep(1.0)
    assert not [w for w in workers if _alive(w)]
    assert sorted(x.name for x in tmp_path.iterdir()) == [], list(tmp_path.iterdir())


@pytest.fixture
def small_disk(tmp_path):
    """A 3 MiB tmpfs (root only); skipped where it cannot be mounted."""
    mnt = tmp_path / "small"
    mnt.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=3m", "tmpfs", str(mnt)], capture_output=True)
    if r.returncode:
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.decode().strip()}")
    yield mnt
    subprocess.run(["umount", "-l", str(mnt)], check=False)


def _fill(mnt: Path, leave: int) -> None:
    """Fill ``mnt`` (one more file) until about ``leave`` bytes are free."""
    import shutil

    free = shutil.disk_usage(mnt).free
    with open(mnt / f"fill{len(list(mnt.glob('fill*')))}", "wb") as f:
        f.write(b"\0" * max(free - leave, 0))


def test_a_full_folder_while_writing_a_cache_a_checkpoint_and_predictions(data, small_disk, tmp_path):
    # cache: 64 x 1024 maps of 32 frames need more than 3 MiB
    rc, err = finish(tfodom("preprocess", "--data", data, "--out", small_disk / "cache", "--imu-source", "oxts",
                            "--no-progress", "preprocess.height=64", "preprocess.width=1024"))
    assert rc == 2 and err.strip().endswith("(choose another --out or --cache, or free space)"), err
    assert f"{small_disk / 'cache'}: no space left on the device" in err and len(err.strip().splitlines()) == 1
    assert sorted(p.name for p in small_disk.iterdir()) == []
    # checkpoint: the run folder on a disk with 200 kB left (a checkpoint is ~1.2 MB)
    _fill(small_disk, 200_000)
    run = small_disk / "run"
    rc, err = finish(tfodom("train", *TRAIN, f"data.root={data}", "trainer.max_steps=2", "--out", run))
    assert rc == 2 and "no space left on the device" in err and "Traceback" not in err, err
    assert not run.exists() or not list(run.rglob("*.ckpt"))
    # predictions: a trained checkpoint elsewhere, predictions onto the full disk
    ok = tmp_path / "ok"
    assert finish(tfodom("train", *TRAIN, f"data.root={data}", "trainer.max_steps=2", "--out", ok))[0] == 0
    _fill(small_disk, 0)
    rc, err = finish(tfodom("predict", "--checkpoint", ok / "checkpoints" / "last.ckpt", "--data", data,
                            "--seqs", "01", "--out", small_disk / "pred"))
    assert rc == 2 and f"{small_disk / 'pred'}: no space left on the device" in err, err
    assert not (small_disk / "pred").exists() or not list((small_disk / "pred").iterdir())
