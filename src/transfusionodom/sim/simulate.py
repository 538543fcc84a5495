"""Simulate whole sequences: scenario (world + trajectory + clocks), sensors, layout on disk.

Public API::

    simulate(out, seqs=("00",), frames=300, seed=0, preset="town", lidar="hdl64", camera=False, ...)
    ground_truth(seq, frames, seed, preset="town", ...) -> Scenario      # for tests and checks

``realism`` (:class:`.realism.Realism`, every effect off by default) adds the rotating sweep,
KITTI-like IMUs, degenerate stretches, KITTI's beam table and lost returns.

Every random choice comes from ``numpy.random.SeedSequence([seed, crc32(seq)])``, so the same
seed gives byte-identical output whatever the number of workers, and sequences differ.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import time
import zlib
from concurrent.futures import wait
from dataclasses import dataclass, field
from pathlib import Path

import numba
import numpy as np
from scipy.io import loadmat
from tqdm import tqdm

from transfusionodom import __version__
from transfusionodom.errors import UserError
from transfusionodom.fsutil import atomic_dir, folder_lock, write_text
from transfusionodom.io.formats import read_poses, write_poses
from transfusionodom.io.kitti_calib import SEQUENCE_TO_DRIVE, kitti_tr
from transfusionodom.io.writers import GazeboSequenceWriter, KittiSequenceWriter, drive_name
from transfusionodom.sim.camera import Camera, CameraModel
from transfusionodom.sim.imu import ImuNoise, imu_times, simulate_imu
from transfusionodom.sim.lidar import Lidar, LidarModel, lidar_model
from transfusionodom.sim.realism import (HDL64_KITTI_EL, Realism, column_poses, imu_extrinsic, imu_noise,
                                         simulate_imu_realistic, sweep_bounds, sync_times)
from transfusionodom.sim.trajectory import Trajectory, replay_trajectory, town_trajectory
from transfusionodom.sim.ground import SmoothTerrain
from transfusionodom.sim.world import SENSOR_HEIGHT, World, build_world
from transfusionodom.workers import process_pool

PRESETS = ("town", "kitti-replay")
LAYOUTS = ("kitti", "gazebo")
SCAN_PERIOD = 0.1036      # s, KITTI's mean Velodyne period
SCAN_JITTER = 0.0005      # s, uniform +- on each scan time after the first (town)
IMU_MARGIN = 0.05         # s of IMU before the first and after the last scan
TOWN_TR_SEQ = "00"        # the town rig uses KITTI sequence 00's Velodyne -> cam0 extrinsics


def default_kitti_root() -> Path:
    """../shared/data/kitti beside the repository (or $TFODOM_KITTI_ROOT)."""
    env = os.environ.get("TFODOM_KITTI_ROOT")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[4] / "shared" / "data" / "kitti"


@dataclass
class Scenario:
    """Everything about one sequence that is not sensor noise."""

    seq: str
    preset: str
    world: World
    trajectory: Trajectory        # LiDAR (= IMU body) frame in the world
    times: np.ndarray             # (N,) scan times, s (times[0] = 0)
    imu_times: np.ndarray         # (K,) IMU sample times, s
    Tr: np.ndarray                # (4, 4) Velodyne -> cam0
    real_imu: np.ndarray | None = None   # (K, 7) rows from a real KITTI .mat (kitti-replay --real-imu)
    info: dict = field(default_factory=dict)
    realism: Realism = field(default_factory=Realism)

    def poses(self) -> np.ndarray:
        """(N, 4, 4) GT poses of the LiDAR frame relative to frame 0 (the KITTI convention)."""
        T = self.trajectory.pose(self.times)
        return np.linalg.inv(T[0]) @ T

    def imu(self, noise: ImuNoise | None, rng: np.random.Generator) -> np.ndarray:
        if self.real_imu is not None:
            return self.real_imu
        r = self.realism
        if r.imu_rate == 100 and r.imu_latency == 0.0 and not r.imu_extrinsic:
            return simulate_imu(self.trajectory, self.imu_times, noise, rng)
        return simulate_imu_realistic(self.trajectory, self.imu_times, noise, rng, r.imu_latency, r.imu_extrinsic)

    def scan_pose(self, i: int, columns: int) -> np.ndarray:
        """The LiDAR pose of scan i: (4, 4), or (columns, 4, 4) one per column with the sweep on."""
        if self.realism.sweep:
            return column_poses(self.trajectory, float(self.times[i]), columns, SCAN_PERIOD)
        return self.trajectory.pose(self.times[i])[0]


def _seeds(seed: int, seq: str) -> list[np.random.SeedSequence]:
    """world, trajectory, clocks, imu, lidar."""
    return np.random.SeedSequence([int(seed), zlib.crc32(seq.encode())]).spawn(5)


def _realism_rngs(seed: int, seq: str) -> list[np.random.Generator]:
    """degenerate stretches, 10 Hz IMU clock, body vibration: a sixth child, so the other five streams are unchanged."""
    s = np.random.SeedSequence([int(seed), zlib.crc32(seq.encode())]).spawn(6)[5]
    return [np.random.default_rng(c) for c in s.spawn(3)]


def _replay_poses(kitti_root: Path, seq: str) -> np.ndarray:
    path = Path(kitti_root) / "poses" / f"{seq}.txt"
    if not path.is_file():
        raise UserError("KITTI pose file for kitti-replay not found", path)
    return read_poses(path)[0]


def _load_real_imu(kitti_root: Path, seq: str, frames: int, times: np.ndarray) -> np.ndarray:
    path = Path(kitti_root) / "imu" / f"{seq}.mat"
    if not path.is_file():
        raise UserError("real IMU file for --real-imu not found", path)
    data = loadmat(path)["imu_data_interp"]
    need = (frames - 1) * 10 + 1
    if data.shape[0] < need or data.shape[1] != 6:
        raise UserError(f"expected at least {need} rows of 6 columns, got {data.shape}", path)
    t = np.concatenate([times[i] + (times[i + 1] - times[i]) * np.arange(10) / 10 for i in range(frames - 1)]
                       + [times[-1:]])
    return np.c_[t, data[:need]]


def ground_truth(seq: str, frames: int, seed: int = 0, preset: str = "town", real_imu: bool = False,
                 kitti_root: str | Path | None = None, realism: Realism | None = None) -> Scenario:
    """The scenario of one sequence: world, analytic trajectory, scan and IMU clocks."""
    realism = realism or Realism()
    if preset not in PRESETS:
        raise UserError(f"unknown preset {preset!r} (choose from {', '.join(PRESETS)})")
    if frames < 2:
        raise UserError(f"--frames {frames}: a sequence needs at least 2 frames")
    s_world, s_traj, s_clock, _, _ = _seeds(seed, seq)
    r_world, r_traj, r_clock = (np.random.default_rng(s) for s in (s_world, s_traj, s_clock))
    r_deg, r_sync, r_vib = _realism_rngs(seed, seq)
    r_deg = r_deg if realism.degenerate else None
    info: dict = {}
    if preset == "town":
        times = np.arange(frames) * SCAN_PERIOD
        times[1:] += r_clock.uniform(-SCAN_JITTER, SCAN_JITTER, frames - 1)
        terrain = SmoothTerrain.random(r_traj)
        traj, path = town_trajectory(r_traj, float(times[-1]), terrain, SENSOR_HEIGHT,
                                     vibration_rng=r_vib if realism.vibration else None)
        world = build_world(r_world, path, terrain=terrain, degenerate_rng=r_deg)
        Tr = kitti_tr(TOWN_TR_SEQ)
        info["tr"] = f"kitti_tr('{TOWN_TR_SEQ}')"
    else:
        from transfusionodom.geometry import velo_from_cam   # geometry pulls in torch: the workers stay without it

        root = Path(kitti_root) if kitti_root is not None else default_kitti_root()
        poses_cam = _replay_poses(root, seq)
        try:
            Tr = kitti_tr(seq)
        except KeyError:
            raise UserError(f"kitti-replay needs a KITTI sequence 00-10, got {seq!r}") from None
        if frames > len(poses_cam):
            raise UserError(f"--frames {frames}: KITTI sequence {seq} has only {len(poses_cam)} poses",
                            root / "poses" / f"{seq}.txt")
        use = min(len(poses_cam), frames + 10)
        T_velo = velo_from_cam(poses_cam[:use], Tr)
        traj = replay_trajectory(T_velo, np.arange(use) * SCAN_PERIOD)
        times = np.arange(frames) * SCAN_PERIOD
        tp = np.arange(traj.t_min, traj.t_max, 0.1)
        p = traj.position(tp)
        world = build_world(r_world, p[:, :2], path_ground_z=p[:, 2] - SENSOR_HEIGHT, degenerate_rng=r_deg)
        info["tr"] = f"kitti_tr('{seq}')"
        info["source_poses"] = str(root / "poses" / f"{seq}.txt")
    it = imu_times(r_clock, times[0] - IMU_MARGIN, times[-1] + IMU_MARGIN)
    if realism.imu_rate == 10:
        it = sync_times(r_sync, times)
    sc = Scenario(seq, preset, world, traj, times, it, Tr, info=info, realism=realism)
    if real_imu:
        if preset != "kitti-replay":
            raise UserError("--real-imu needs --preset kitti-replay")
        sc.real_imu = _load_real_imu(root, seq, frames, times)
        sc.imu_times = sc.real_imu[:, 0]
        info["imu"] = f"real KITTI OXTS from {root / 'imu' / f'{seq}.mat'} (OXTS body frame)"
    return sc


# ----------------------------------------------------------------------------- one sequence


@dataclass
class Job:
    root: str
    seq: str
    frames: int
    seed: int
    preset: str
    lidar: LidarModel
    camera: CameraModel | None
    layout: str
    imu_noise: ImuNoise | None
    real_imu: bool
    kitti_root: str | None
    realism: Realism = field(default_factory=Realism)


def run_sequence(job: Job, progress=None) -> dict:
    """Simulate and write one sequence into ``job.root``; returns its poses and statistics."""
    sc = ground_truth(job.seq, job.frames, job.seed, job.preset, job.real_imu, job.kitti_root, job.realism)
    _, _, _, s_imu, s_lidar = _seeds(job.seed, job.seq)
    lidar = Lidar(job.lidar)
    cam = Camera(job.camera, sc.Tr) if job.camera is not None else None
    T_world = sc.trajectory.pose(sc.times)
    writer_cls = KittiSequenceWriter if job.layout == "kitti" else GazeboSequenceWriter
    writer = writer_cls(Path(job.root), job.seq, cam is not None)
    n_points = []
    for i, (rng_seed, T) in enumerate(zip(s_lidar.spawn(job.frames), T_world)):
        T_scan = sc.scan_pose(i, job.lidar.columns) if job.realism.sweep else T
        pts = lidar.scan(sc.world, T_scan, np.random.default_rng(rng_seed), losses=job.realism.losses)
        rgb = depth = None
        if cam is not None:
            rgb, depth = cam.render(sc.world, T)
        writer.frame(i, float(sc.times[i]), pts, rgb, depth)
        n_points.append(len(pts))
        if progress is not None:
            progress(1)
    imu = sc.imu(job.imu_noise, np.random.default_rng(s_imu))
    if job.layout == "kitti":
        writer.finish(sc.times, sc.Tr, job.camera.P if job.camera is not None else None, sc.trajectory, imu,
                      sweep=sweep_bounds(sc.times, SCAN_PERIOD) if job.realism.sweep else None,
                      imu_to_velo=imu_extrinsic(True) if job.realism.imu_extrinsic else None)
    else:
        sensors = {"lidar": job.lidar.to_dict(), "T_lidar_camera": np.linalg.inv(sc.Tr).tolist(),
                   "camera": job.camera.to_dict() if job.camera is not None else None,
                   "imu_frame": "lidar", "gravity": [0.0, 0.0, -9.81]}
        if not job.realism.is_default():
            sensors["realism"] = job.realism.to_dict()
            sensors["imu_frame"] = "kitti imu (calib_imu_to_velo)" if job.realism.imu_extrinsic else "lidar"
        writer.finish(sc.times, T_world, imu, sensors)
    counts = np.histogram(np.diff(np.searchsorted(imu[:, 0], sc.times, side="left")), bins=[0, 10, 11, 12, 13, 14, 10**6])[0]
    return {"seq": job.seq, "poses_velo": sc.poses(), "Tr": sc.Tr,
            "stats": {"frames": job.frames, "imu_samples": int(len(imu)),
                      "points_per_scan_mean": float(np.mean(n_points)), "points_per_scan_min": int(np.min(n_points)),
                      "path_length_m": float(np.sum(np.linalg.norm(np.diff(T_world[:, :3, 3], axis=0), axis=1))),
                      "imu_per_interval": dict(zip(["<10", "10", "11", "12", "13", ">13"], map(int, counts))),
                      "world": sc.world.summary(), **sc.info}}


_QUEUE = None


def _init_worker(queue, threads: int) -> None:
    global _QUEUE
    _QUEUE = queue
    numba.set_num_threads(max(1, threads))


def _worker(job: Job) -> dict:
    return run_sequence(job, progress=lambda n: _QUEUE.put(n))


# ----------------------------------------------------------------------------- whole dataset


def _check_out(out: Path, overwrite: bool) -> None:
    if out.exists() and not out.is_dir():
        raise UserError("output path exists and is not a folder", out)
    if out.is_dir() and any(out.iterdir()):
        if not overwrite:
            raise UserError("output folder is not empty (it holds a dataset?); pass --overwrite to replace it", out)
        if not (out / "dataset.json").is_file():
            raise UserError("refusing to overwrite a non-empty folder that is not a simulator dataset "
                            "(no dataset.json)", out)


def simulate(out: str | Path, seqs=("00",), frames: int = 300, seed: int = 0, preset: str = "town",
             lidar: str | None = None, camera: bool = False, workers: int = 1, overwrite: bool = False,
             layout: str = "kitti", real_imu: bool = False, imu_noise: float = 1.0, columns: int | None = None,
             image_size: tuple[int, int] = (96, 320), kitti_root: str | Path | None = None,
             progress: bool = False, realism: Realism | dict | None = None) -> dict:
    """Write a dataset to ``out`` (atomically) and return the content of its dataset.json.

    ``imu_noise`` scales every IMU noise level (0: noiseless). ``lidar`` defaults to hdl64 for
    the KITTI layout and vlp16 for the Gazebo one. ``realism``: :class:`.realism.Realism` (or its
    dict), every effect off by default. See docs/simulator.md.
    """
    realism = realism if isinstance(realism, Realism) else Realism.from_dict(realism)
    out = Path(out)
    seqs = [str(s) for s in seqs]
    if preset not in PRESETS:
        raise UserError(f"unknown preset {preset!r} (choose from {', '.join(PRESETS)})")
    if layout not in LAYOUTS:
        raise UserError(f"unknown layout {layout!r} (choose from {', '.join(LAYOUTS)})")
    if frames < 2:
        raise UserError(f"--frames {frames}: a sequence needs at least 2 frames")
    if not seqs:
        raise UserError("no sequences given (--seqs)")
    bad = [s for s in seqs if not s or not all(c.isalnum() or c in "_-" for c in s)]
    if bad or len(set(seqs)) != len(seqs):
        raise UserError(f"sequence names must be distinct letters/digits/_/- (got {seqs})")
    if imu_noise < 0:
        raise UserError(f"--imu-noise {imu_noise} must be >= 0")
    if real_imu and preset != "kitti-replay":
        raise UserError("--real-imu needs --preset kitti-replay")
    name = lidar or ("hdl64" if layout == "kitti" else "vlp16")
    if realism.beams == "kitti" and name != "hdl64":
        raise UserError(f"--beams kitti is the HDL-64E's table (got --lidar {name})")
    model = lidar_model(name, columns, HDL64_KITTI_EL if realism.beams == "kitti" else None)
    if real_imu and not realism.is_default() and (realism.imu_rate, realism.imu_latency, realism.imu_extrinsic,
                                                  realism.imu_profile) != (100, 0.0, False, "sim"):
        raise UserError("--real-imu writes the real IMU: it takes none of the --imu-* realism options")
    cam = CameraModel(*image_size) if camera else None
    kroot = Path(kitti_root) if kitti_root is not None else default_kitti_root()
    if preset == "kitti-replay":
        for s in seqs:
            if s not in SEQUENCE_TO_DRIVE:
                raise UserError(f"kitti-replay needs KITTI sequences 00-10, got {s!r}")
            n = len(_replay_poses(kroot, s))
            if frames > n:
                raise UserError(f"--frames {frames}: KITTI sequence {s} has only {n} poses", kroot / "poses" / f"{s}.txt")
            if real_imu and not (kroot / "imu" / f"{s}.mat").is_file():
                raise UserError("real IMU file for --real-imu not found", kroot / "imu" / f"{s}.mat")
    with folder_lock(out, "dataset folder"):   # one writer; SIGTERM stops the workers, the folder is removed
        _check_out(out, overwrite)
        return _simulate_locked(out, seqs, frames, seed, preset, model, cam, workers, layout, real_imu, imu_noise,
                                kroot, progress, realism)


def _simulate_locked(out, seqs, frames, seed, preset, model, cam, workers, layout, real_imu, imu_noise_scale, kroot,
                     progress, realism) -> dict:
    noise = imu_noise(realism.imu_profile, imu_noise_scale)
    t0 = time.perf_counter()
    with atomic_dir(out, overwrite=True) as tmp:
        jobs = [Job(str(tmp), s, frames, seed, preset, model, cam, layout, noise, real_imu, str(kroot), realism)
                for s in seqs]
        results = _run_jobs(jobs, workers, progress)
        meta = _metadata(seed, preset, layout, frames, model, cam, noise, real_imu, results)
        if not realism.is_default():
            meta["realism"] = realism.to_dict()
            meta["imu"]["rate_hz"] = realism.imu_rate
            if realism.imu_rate == 10:
                meta["imu"]["clock"] = "10 Hz (KITTI sync): one sample within +-2 ms of each scan"
            if realism.imu_extrinsic:
                meta["imu"]["frame"] = "KITTI IMU (calib_imu_to_velo.txt in each raw drive)"
        if layout == "kitti":
            from transfusionodom.geometry import cam_from_velo   # torch: only where needed

            for r in results:
                write_poses(tmp / "poses" / f"{r['seq']}.txt", cam_from_velo(r["poses_velo"], r["Tr"]))
            drives = {r["seq"]: {"drive": drive_name(r["seq"]), "start_frame": 0} for r in results}
            write_text(tmp / "raw" / "drives.json", json.dumps(drives, indent=2, sort_keys=True) + "\n")
        write_text(tmp / "dataset.json", json.dumps(meta, indent=2, sort_keys=True) + "\n")
    meta["elapsed_s"] = time.perf_counter() - t0
    return meta


def _run_jobs(jobs: list[Job], workers: int, progress: bool) -> list[dict]:
    total = sum(j.frames for j in jobs)
    bar = tqdm(total=total, unit="scan", desc="simulate", disable=not progress, leave=False, mininterval=1.0)
    workers = max(1, min(int(workers), len(jobs)))
    try:
        if workers == 1:
            return [run_sequence(j, progress=bar.update) for j in jobs]
        # spawn, not fork: the parent may already run numba threads. A worker that dies
        # breaks the pool and raises here instead of hanging.
        ctx = mp.get_context("spawn")
        queue = ctx.Queue()
        threads = max(1, (os.cpu_count() or 1) // workers)
        # SIGTERM / Ctrl-C here: the workers are terminated, then atomic_dir removes the folder
        with process_pool(workers, ctx, _init_worker, (queue, threads)) as pool:
            futures = [pool.submit(_worker, j) for j in jobs]
            pending = set(futures)
            while pending:
                _, pending = wait(pending, timeout=0.2)
                while not queue.empty():
                    bar.update(queue.get())
            return [f.result() for f in futures]
    finally:
        bar.close()


def _metadata(seed, preset, layout, frames, model, cam, noise, real_imu, results) -> dict:
    return {
        "generator": f"transfusionodom {__version__} tfodom simulate",
        "seed": int(seed), "preset": preset, "layout": layout, "frames": int(frames),
        "sequences": {r["seq"]: r["stats"] for r in results},
        "seq_to_drive": ({r["seq"]: {"drive": drive_name(r["seq"]), "start_frame": 0} for r in results}
                         if layout == "kitti" else None),
        "lidar": model.to_dict(),
        "camera": cam.to_dict() if cam is not None else None,
        "imu": {"source": "real KITTI OXTS (.mat)" if real_imu else "simulated",
                "rate_hz": 100, "frame": ("OXTS body (x forward, y left, z up)" if real_imu else
                                           "body = LiDAR (Velodyne) frame: the simulator's IMU sits at the LiDAR"),
                "gravity_world": [0.0, 0.0, -9.81], "specific_force": "R^T (a - g), m/s^2 (az = +9.81 at rest)",
                "noise": None if real_imu or noise is None else noise.to_dict(),
                "clock": ("the .mat rows: 10 evenly spaced samples per scan interval (11 with the shared end)"
                          if real_imu else "100 Hz, +-1.5 ms jitter, 4% extra samples between ticks; "
                          "10-13 samples between two scans")},
        "scan_period_s": SCAN_PERIOD, "sensor_height_m": SENSOR_HEIGHT,
        "frames_convention": {"poses": "poses/NN.txt: cam0, T_cam = Tr @ T_velo @ inv(Tr)",
                              "world": "x east, y north, z up; OXTS lat/lon by KITTI's Mercator"},
    }
