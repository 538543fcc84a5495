"""Training the demo's learned models: one after another, or the uni-modal ones in a second process.

- :func:`train_learned`: one model into ``OUT/runs/<name>``; its ``demo.json`` training entry.
- :func:`unimodal_budget`: the fused model's step count under a time cap (s).
- :func:`train_two_lanes`: the fused model here, the uni-modal models beside it in a spawned process.

The models' configs are :func:`transfusionodom.experiments.recipe.learned_config` (``configs/demo/*.yaml``).
"""

from __future__ import annotations

import multiprocessing
import shutil
import time
from pathlib import Path

import torch

from transfusionodom.demo.plan import CHECKPOINT, REFERENCE_STEP_S, VALIDATIONS, Plan, lane_threads, slow_machine_shift
from transfusionodom.experiments import cases, run_context
from transfusionodom.experiments.recipe import learned_config


def train_learned(job: dict, name: str, budget, st, progress: bool, data=None, norm_stats=None) -> dict:
    """Train one learned model of the demo into ``OUT/runs/<name>``; its ``demo.json`` training entry.

    A failure is recorded in the entry (``status: failed``) instead of raised: one model failing
    must not lose the others.
    """
    cfg, ovs = learned_config(name, job["base"], job["split"], Path(job["data"]), job["extra"])
    run_dir = Path(job["out"]) / "runs" / name
    shutil.rmtree(run_dir, ignore_errors=True)
    try:
        tr = st.run(f"train {name} ({budget})", cases.train_case, cfg, run_dir, budget, progress, CHECKPOINT,
                    data, norm_stats, VALIDATIONS)
    except Exception as exc:
        st.log(f"training {name} FAILED: {exc.__class__.__name__}: {exc}")
        return {"status": "failed", "error": f"{exc.__class__.__name__}: {exc}"[:300]}
    st.log(f"{name}: {tr.steps} steps ({tr.budget}; stopped by {tr.stopped_by}) in {tr.seconds:.0f} s "
           f"({tr.step_seconds:.3f} s/step), checkpoint {tr.checkpoint.name}")
    return {"status": "ok", "steps": tr.steps, "epochs": tr.epochs, "seconds": tr.seconds,
            "step_seconds": tr.step_seconds, "checkpoint": str(tr.checkpoint), "checkpoint_kind": tr.checkpoint.stem,
            "budget_run": tr.budget, "stopped_by": tr.stopped_by, "overrides": ovs}


def unimodal_budget(fused_steps: int | None, cap_s: float):
    """A uni-modal model's budget: the fused model's step count under its time cap, or the cap
    alone when the fused model has no step count (its training failed)."""
    if fused_steps:
        return run_context.Budget("steps", fused_steps, cap_s=cap_s)
    return run_context.Budget("seconds", cap_s)


def _unimodal_lane(job: dict, conn) -> None:
    """The second training lane (a spawned process): the uni-modal models one after the other,
    ``job["steps"]`` steps each under their time caps; sends ``{name: training entry}``. IMU-only's
    cap is what is left until ``job["deadline"]`` (``time.perf_counter()``; at least a quarter of its
    planned cap), so an overrun of the LiDAR-only run's overheads does not make the lane end late."""
    torch.set_num_threads(int(job["threads"]))
    run_context.quiet_lightning()
    st = run_context.Stages("demo lane 2")
    st.t0 = job["t0"]                                   # perf_counter is system-wide on Linux / macOS
    entries = {}
    for name in ("lidar_only", "imu_only"):
        cap = job["caps"][name]
        if name == "imu_only" and job.get("deadline"):   # the last one: what is left until the lane's end
            cap = max(job["deadline"] - time.perf_counter(), 0.25 * cap)
        entries[name] = train_learned(job, name, unimodal_budget(job["steps"], cap), st, progress=False)
    conn.send(entries)
    conn.close()


def train_two_lanes(job: dict, plan: Plan, n_threads: int, st, progress: bool) -> dict:
    """The fused model here and the uni-modal models in a second process, at the same time.

    The fused model's step count comes from a probe before the second lane starts (both lanes
    then run that many steps). Returns ``{name: training entry}``.
    """
    t_fused, t_lane = lane_threads(n_threads)
    torch.set_num_threads(t_fused)
    st.log(f"two training lanes: fused with {t_fused} thread(s); LiDAR-only then IMU-only beside it with "
           f"{t_lane} thread(s)")
    entries: dict = {}
    cfg_f, _ = learned_config("fused", job["base"], job["split"], Path(job["data"]), job["extra"])
    run_f = Path(job["out"]) / "runs" / "fused"
    shutil.rmtree(run_f, ignore_errors=True)
    steps, data, norm = None, None, None
    caps, fused_cap = dict(plan.unimodal_cap_s), plan.fused_s * 1.1
    try:
        data, norm = cases.build_case_data(cfg_f)
        budget_f, step_s = st.run("probe the fused step time", cases.time_to_steps, cfg_f, run_f, plan.fused_s,
                                  data=data, norm_stats=norm, validations=VALIDATIONS)
        steps = int(budget_f.value)
        shift = slow_machine_shift(plan, step_s)
        if shift > 0:   # a slower machine: keep more for what follows training
            keep = (plan.fused_s - shift) / plan.fused_s
            steps, caps = max(1, int(steps * keep)), {k: v * keep for k, v in caps.items()}
            fused_cap *= keep
            st.log(f"fused step {step_s:.3f} s is slower than the {REFERENCE_STEP_S} s the reserve was measured "
                   f"with: {shift:.0f} s more kept after training")
        st.log(f"fused step {step_s:.3f} s -> {steps} steps for every model")
    except Exception as exc:   # the uni-modal lane still runs, on its time caps
        entries["fused"] = {"status": "failed", "error": f"{exc.__class__.__name__}: {exc}"[:300]}
        st.log(f"training fused FAILED: {entries['fused']['error']}")
    ctx = multiprocessing.get_context("spawn")
    recv, send = ctx.Pipe(duplex=False)
    # the lane ends when the training time planned for it (both caps) has passed since now
    lane = dict(job, threads=t_lane, steps=steps, caps=caps, t0=st.t0, deadline=time.perf_counter() + sum(caps.values()))
    proc = ctx.Process(target=_unimodal_lane, args=(lane, send), name="demo-lane-2", daemon=True)
    proc.start()
    send.close()
    if steps:
        entries["fused"] = train_learned(job, "fused", run_context.Budget("steps", steps, cap_s=fused_cap),
                                         st, progress, data, norm)
    t = time.perf_counter()
    got: dict = {}
    try:   # the pipe also wakes the poll when lane 2 dies without sending (EOF)
        if recv.poll(sum(caps.values()) + 120.0):
            got = recv.recv()
    except EOFError:
        pass
    if not got:
        proc.terminate()
    proc.join(timeout=30)
    st.durations["wait for lane 2"] = time.perf_counter() - t
    torch.set_num_threads(n_threads)
    for name in ("lidar_only", "imu_only"):
        entries[name] = got.get(name) or {"status": "failed",
                                          "error": f"lane 2 ended without a result (exit code {proc.exitcode})"}
    return entries

