"""A virtual time-of-flight scanner (the benchmark clouds' protocol, as their data set's README
describes it).

The shape is normalised to largest side 1. Each view is a pinhole camera at distance 4 from the
origin looking at it, 176 × 144 rays over a 43.6° × 34.6° field of view; hits get Gaussian noise
along the ray.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d
import trimesh


@dataclass(frozen=True)
class ScannerConfig:
    width: int = 176
    height: int = 144
    fov_x_deg: float = 43.6
    fov_y_deg: float = 34.6
    distance: float = 4.0


def _view_rays(direction: np.ndarray, cfg: ScannerConfig, zoom: int) -> np.ndarray:
    """Rays [H·W, 6] (origin, unit direction) of a camera at ``cfg.distance``·direction."""
    origin = direction * cfg.distance
    forward = -direction
    up = np.array([0.0, 0.0, 1.0]) if abs(forward[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    u = np.tan(np.radians(cfg.fov_x_deg) / 2) * np.linspace(-1, 1, cfg.width * zoom)
    v = np.tan(np.radians(cfg.fov_y_deg) / 2) * np.linspace(-1, 1, cfg.height * zoom)
    uu, vv = np.meshgrid(u, v)
    dirs = forward + uu[..., None] * right + vv[..., None] * up
    dirs = dirs.reshape(-1, 3)
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    return np.concatenate([np.broadcast_to(origin, dirs.shape), dirs], axis=1)


def scan(mesh: trimesh.Trimesh, num_views: int, noise_sigma: float, rng: np.random.Generator,
         cfg: ScannerConfig = ScannerConfig(), zoom: int = 1) -> np.ndarray:
    """Points [N, 3] seen from ``num_views`` random directions, noise σ along each ray."""
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)),
                        o3d.core.Tensor(np.asarray(mesh.faces, np.uint32)))
    directions = rng.normal(size=(num_views, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    rays = np.concatenate([_view_rays(d, cfg, zoom) for d in directions]).astype(np.float32)
    t_hit = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    hit = np.isfinite(t_hit)
    t = t_hit[hit] + rng.normal(0.0, noise_sigma, hit.sum()) if noise_sigma > 0 else t_hit[hit]
    return rays[hit, :3] + t[:, None] * rays[hit, 3:]
