"""Pinhole RGB-D camera rendered by the same ray caster as the LiDAR.

The camera sits at KITTI's cam0 pose on the rig: its frame is cam0 (x right, y down,
z forward) and ``Tr`` (Velodyne -> cam0, calib.txt) places it, so the image is taken at the
scan's time from ``T_world_cam = T_world_velo @ inv(Tr)``. Intrinsics are KITTI's scaled to
the image size. RGB is simple Lambertian shading of per-object colours and the ground's
material texture under a fixed sun, with a sky gradient and distance haze. Depth is the
z coordinate in the camera frame, millimetres in uint16; 0 marks no return (sky or farther
than 65.535 m).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from transfusionodom.sim.ground import ALBEDO, MAT_GRASS, MAT_MARKING, MAT_ROAD, MAT_SIDEWALK
from transfusionodom.sim.raycast import KIND_GROUND, KIND_MISS, cast_rays

_KITTI_W, _KITTI_H, _KITTI_F, _KITTI_CX, _KITTI_CY = 1241.0, 376.0, 718.856, 607.1928, 185.2157
_MAT_RGB = {MAT_GRASS: (0.32, 0.52, 0.22), MAT_ROAD: (0.3, 0.3, 0.32), MAT_SIDEWALK: (0.62, 0.6, 0.57),
            MAT_MARKING: (0.95, 0.95, 0.9)}
_SUN = np.array([0.45, 0.3, 0.84]) / np.linalg.norm([0.45, 0.3, 0.84])
DEPTH_SCALE = 1000.0  # depth PNG units per metre


@dataclass(frozen=True)
class CameraModel:
    height: int = 96
    width: int = 320
    max_range: float = 120.0

    @property
    def K(self) -> np.ndarray:
        """(3, 3) intrinsics: KITTI's cam0 scaled to this size."""
        sx, sy = self.width / _KITTI_W, self.height / _KITTI_H
        return np.array([[_KITTI_F * sx, 0, _KITTI_CX * sx], [0, _KITTI_F * sy, _KITTI_CY * sy], [0, 0, 1.0]])

    @property
    def P(self) -> np.ndarray:
        return np.c_[self.K, np.zeros(3)]

    def directions(self) -> np.ndarray:
        """(H*W, 3) unit rays through the pixel centres, camera frame, row-major."""
        v, u = np.mgrid[0:self.height, 0:self.width]
        pix = np.stack([u.ravel() + 0.5, v.ravel() + 0.5, np.ones(u.size)], axis=1)
        d = pix @ np.linalg.inv(self.K).T
        return np.ascontiguousarray(d / np.linalg.norm(d, axis=1, keepdims=True))

    def to_dict(self) -> dict:
        return {**asdict(self), "K": self.K.round(6).tolist(), "frame": "cam0 (x right, y down, z forward)",
                "depth": "uint16 PNG, z in the camera frame, millimetres; 0 = no return"}


class Camera:
    def __init__(self, model: CameraModel, Tr: np.ndarray):
        self.model = model
        self.dirs = model.directions()
        self.T_velo_cam = np.linalg.inv(Tr)

    def render(self, world, T_world_velo: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """RGB (H, W, 3) uint8 and depth (H, W) uint16 (mm) seen from the rig at ``T_world_velo``."""
        m = self.model
        T = T_world_velo @ self.T_velo_cam
        dw = self.dirs @ T[:3, :3].T
        hit = cast_rays(world, T[:3, 3], dw, m.max_range)
        t, kind = hit["t"], hit["kind"]
        sky = np.clip(0.5 + 0.5 * dw[:, 2:3], 0, 1)
        rgb = (1 - sky) * np.array([0.75, 0.82, 0.92]) + sky * np.array([0.35, 0.55, 0.9])
        solid = kind != KIND_MISS
        base = np.zeros((len(t), 3))
        g = solid & (kind == KIND_GROUND)
        if g.any():
            p = T[:3, 3] + dw[g] * t[g, None]
            mat = world.grid.material_at(p[:, 0], p[:, 1])
            col = np.array([_MAT_RGB[int(k)] for k in range(4)])[mat]
            ref = np.array([ALBEDO[int(k)] for k in range(4)])[mat]
            base[g] = col * (hit["albedo"][g] / ref)[:, None]
        o = solid & ~g
        if o.any():
            idx = hit["index"][o]
            base[o] = world.colors[idx] * (hit["albedo"][o] / world.prims[idx, 9])[:, None]
        shade = 0.4 + 0.6 * np.clip(hit["normal"] @ _SUN, 0, 1)
        haze = np.exp(-np.where(solid, t, 0) / 250.0)[:, None]
        lit = base * shade[:, None]
        rgb = np.where(solid[:, None], haze * lit + (1 - haze) * rgb, rgb)
        rgb8 = np.clip(np.rint(rgb * 255), 0, 255).astype(np.uint8).reshape(m.height, m.width, 3)
        z = np.where(solid, t * self.dirs[:, 2], 0.0) * DEPTH_SCALE
        depth = np.where((z > 0) & (z < 65535.5), np.rint(z), 0).astype(np.uint16).reshape(m.height, m.width)
        return rgb8, depth
