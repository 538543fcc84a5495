"""Spinning LiDAR models (HDL-64E-like, VLP-16-like) and one scan of the world.

By default a scan is a snapshot at the scan time (no motion distortion): every ray leaves the
sensor's pose at that instant. Given one pose per column (:func:`.realism.column_poses`), each
column's rays leave the pose of its own firing time and its points stay in that sensor frame
(a rotating sweep stored without deskewing, as KITTI raw). Points are returned in the sensor (Velodyne) frame, x forward, y left,
z up, ordered ring by ring from the top beam down, each ring sweeping clockwise from behind
the vehicle (azimuth +180 deg down to -180 deg), as float32 x, y, z, reflectance (0..1).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from transfusionodom.errors import UserError

from transfusionodom.sim.raycast import cast_rays
from transfusionodom.sim.realism import extra_losses


@dataclass(frozen=True)
class LidarModel:
    """Beam layout and error model. Angles in degrees, distances in metres."""

    name: str
    elevation_deg: tuple[float, ...]   # one per beam, top first
    columns: int                       # firings per revolution
    max_range: float
    min_range: float = 0.9
    range_noise: float = 0.02          # std of the Gaussian range error, m
    dropout: float = 0.01              # base probability that a return is lost
    grazing_dropout: float = 0.3       # extra loss at grazing incidence: p += g * (1 - |cos|)^6
    dark_dropout: float = 0.3          # extra loss on very dark surfaces (albedo < 0.08)
    reflectance_noise: float = 0.01

    @property
    def beams(self) -> int:
        return len(self.elevation_deg)

    def directions(self) -> np.ndarray:
        """(beams * columns, 3) unit ray directions in the sensor frame, ring-major."""
        el = np.deg2rad(np.asarray(self.elevation_deg))[:, None]
        az = np.pi - 2 * np.pi * (np.arange(self.columns) + 0.5) / self.columns
        d = np.stack(np.broadcast_arrays(np.cos(el) * np.cos(az), np.cos(el) * np.sin(az),
                                         np.sin(el) * np.ones_like(az)), axis=-1)
        return np.ascontiguousarray(d.reshape(-1, 3))

    def to_dict(self) -> dict:
        d = asdict(self)
        d["elevation_deg"] = [round(float(e), 4) for e in self.elevation_deg]
        d["beams"] = self.beams
        return d


_HDL64_EL = tuple(np.r_[np.linspace(2.0, -8.33, 32), np.linspace(-8.87, -24.8, 32)].round(4).tolist())
_VLP16_EL = tuple(np.linspace(15.0, -15.0, 16).round(4).tolist())
PRESETS = {
    "hdl64": LidarModel("hdl64", _HDL64_EL, 2048, 120.0),
    "vlp16": LidarModel("vlp16", _VLP16_EL, 1800, 100.0, range_noise=0.03),
}


def lidar_model(name: str, columns: int | None = None, elevation_deg: tuple[float, ...] | None = None) -> LidarModel:
    """A preset by name (``hdl64`` | ``vlp16``), optionally with another column count or beam table."""
    if name not in PRESETS:
        raise UserError(f"unknown LiDAR model {name!r} (choose from {', '.join(PRESETS)})")
    m = PRESETS[name]
    if columns is not None:
        if columns < 8:
            raise UserError(f"--columns {columns} is too small (>= 8)")
        m = LidarModel(**{**asdict(m), "columns": int(columns)})
    if elevation_deg is not None:
        m = LidarModel(**{**asdict(m), "elevation_deg": tuple(float(e) for e in elevation_deg)})
    return m


class Lidar:
    """Casts one model's rays from a pose; caches the sensor-frame directions."""

    def __init__(self, model: LidarModel):
        self.model = model
        self.dirs = model.directions()            # (R, 3) sensor frame

    def scan(self, world, T_world_sensor: np.ndarray, rng: np.random.Generator, losses: bool = False) -> np.ndarray:
        """(N, 4) float32 points x, y, z, reflectance in the sensor frame.

        ``T_world_sensor`` is one pose (4, 4) or one per column (C, 4, 4) (a rotating sweep).
        ``losses``: also lose returns to glass and range (:func:`.realism.extra_losses`; one more draw per ray).
        """
        m = self.model
        T = np.asarray(T_world_sensor, np.float64)
        if T.ndim == 2:
            dirs_world = self.dirs @ T[:3, :3].T
            origin = T[:3, 3]
        else:   # rays ring-major: ray b * C + c belongs to column c
            d = self.dirs.reshape(m.beams, m.columns, 3)
            dirs_world = np.einsum("cij,bcj->bci", T[:, :3, :3], d).reshape(-1, 3)
            origin = np.broadcast_to(T[None, :, :3, 3], (m.beams, m.columns, 3)).reshape(-1, 3)
        hit = cast_rays(world, origin, dirs_world, m.max_range)
        n = len(self.dirs)
        # the same number of draws every scan keeps the random stream aligned
        u = rng.random(n)
        e_r = rng.standard_normal(n)
        e_i = rng.standard_normal(n)
        t = hit["t"]
        cosi = np.abs(np.einsum("ij,ij->i", hit["normal"], dirs_world))
        alb = hit["albedo"]
        p_drop = m.dropout + m.grazing_dropout * (1 - cosi) ** 6 + m.dark_dropout * (alb < 0.08)
        keep = np.isfinite(t) & (t > m.min_range) & (u >= p_drop)
        if losses:
            keep &= ~extra_losses(t, alb, cosi, rng.random(n), m.max_range)
        r = t[keep] + m.range_noise * e_r[keep]
        pts = np.empty((int(keep.sum()), 4), np.float32)
        pts[:, :3] = self.dirs[keep] * r[:, None]
        pts[:, 3] = np.clip(alb[keep] * (0.3 + 0.7 * cosi[keep]) + m.reflectance_noise * e_i[keep], 0.0, 1.0)
        return pts
