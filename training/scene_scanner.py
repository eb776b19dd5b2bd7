"""Simulated scene scanners: a terrestrial laser scanner on a tripod, and a drone.

Both cast rays at a scene's closed ``solid`` with Open3D's ``RaycastingScene`` (as the object
scanner, ``training.scanner``) and keep the first hit of each ray, so whatever a nearer surface
hides is in shadow. Each hit gets Gaussian noise along its ray. The result carries, for every
point, the index of the station (sensor position) that measured it.

- **Terrestrial**: stations stand 1.5–2 m above the ground at spread-out free spots; each sweeps
  a full turn in azimuth and ``elevation_min_deg``..90° in elevation at one fixed angular step,
  so the density on a surface falls with the square of its range by construction. Hits nearer
  than ``min_range`` or farther than ``max_range`` are dropped.
- **Drone**: square pinhole views from ``altitude`` above the ground's mean, over a grid of
  ground points: one straight down (nadir) above each point and, optionally, four tilted ones
  aimed at it from the four compass directions (oblique views see walls).
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass, replace

import numpy as np
import open3d as o3d

from training.scenes import Scene

log = logging.getLogger("surfr.training.scene_scanner")

STATION_HEIGHT_RANGE: tuple[float, float] = (1.5, 2.0)
"""A terrestrial scanner's head stands this high above the ground below it (m)."""
RANGE_NOISE_RANGE: tuple[float, float] = (0.002, 0.005)
"""The terrestrial scanner's range noise σ must lie in this interval (m)."""
STATION_CANDIDATES: int = 600
"""Random spots tried when choosing stations (the farthest apart of the free ones are kept)."""
STATION_LLOYD_STEPS: int = 10
"""Lloyd steps that move the chosen stations towards the middles of the free area they cover."""
RAY_CHUNK: int = 2_000_000
"""Rays cast at a time (bounds the memory of one station's sweep)."""
PILOT_STEP_DEG: float = 1.0
"""Angular step of the cheap sweep ``scan_to_count`` measures the hit rate with."""


@dataclass(frozen=True)
class Scan:
    """Scanned points and where they were measured from."""

    points: np.ndarray          # [N, 3] float64
    station_index: np.ndarray   # [N] int64, row of ``stations``
    stations: np.ndarray        # [S, 3] float64, sensor positions


@dataclass(frozen=True)
class TerrestrialConfig:
    angular_step_deg: float = 0.2
    elevation_min_deg: float = -60.0
    """The blind cone under the tripod: nothing is measured below this elevation."""
    min_range: float = 0.5
    max_range: float = 60.0
    range_noise: float = 0.003
    clearance: float = 0.4
    """A station keeps at least this far from every surface (m)."""

    def __post_init__(self):
        lo, hi = RANGE_NOISE_RANGE
        if not lo <= self.range_noise <= hi:
            raise ValueError(f"range_noise must be {lo}..{hi} m, got {self.range_noise}")
        if not 0 < self.angular_step_deg <= 10:
            raise ValueError(f"angular_step_deg must be in (0, 10], got {self.angular_step_deg}")
        if not 0 <= self.min_range < self.max_range:
            raise ValueError("need 0 <= min_range < max_range")


@dataclass(frozen=True)
class DroneConfig:
    altitude: float = 25.0
    """Height of the drone above the ground's mean (m)."""
    waypoint_spacing: float = 8.0
    """Grid step of the ground points the views aim at (m)."""
    fov_deg: float = 60.0
    rays_across: int = 200
    """Rays per side of each view's square pattern."""
    oblique: bool = True
    oblique_tilt_deg: float = 40.0
    """Tilt of the four oblique views away from nadir."""
    range_noise: float = 0.01
    max_range: float = 150.0


def raycasting_scene(scene: Scene) -> o3d.t.geometry.RaycastingScene:
    """Open3D's ray caster over the scene's closed solid (what a scanner's beam hits)."""
    caster = o3d.t.geometry.RaycastingScene()
    caster.add_triangles(o3d.core.Tensor(np.asarray(scene.solid.vertices, np.float32)),
                         o3d.core.Tensor(np.asarray(scene.solid.faces, np.uint32)))
    return caster


def _first_hits(caster: o3d.t.geometry.RaycastingScene, origin: np.ndarray,
                directions: np.ndarray) -> np.ndarray:
    """Distance [N] to the first hit of each unit ray from ``origin`` (inf: no hit)."""
    t_hit = np.empty(len(directions), dtype=np.float64)
    for begin in range(0, len(directions), RAY_CHUNK):
        chunk = directions[begin:begin + RAY_CHUNK]
        rays = np.concatenate([np.broadcast_to(origin, chunk.shape), chunk], axis=1)
        t_hit[begin:begin + RAY_CHUNK] = caster.cast_rays(
            o3d.core.Tensor(rays.astype(np.float32)))["t_hit"].numpy()
    return t_hit


def _noisy_points(origin: np.ndarray, directions: np.ndarray, t_hit: np.ndarray, sigma: float,
                  rng: np.random.Generator) -> np.ndarray:
    return origin + (t_hit + rng.normal(0.0, sigma, len(t_hit)))[:, None] * directions


def place_stations(scene: Scene, count: int, rng: np.random.Generator,
                   config: TerrestrialConfig = TerrestrialConfig()) -> np.ndarray:
    """``count`` station positions [S, 3]: free spots (the head ``clearance`` from every surface,
    nothing but the ground below it) 1.5–2 m above the ground, spread evenly over the free area
    (farthest-point picks, then Lloyd steps)."""
    caster = raycasting_scene(scene)
    xmin, ymin, xmax, ymax = scene.walkable
    xy = rng.uniform([xmin, ymin], [xmax, ymax], (STATION_CANDIDATES, 2))
    ground = scene.ground.height(xy)
    heads = np.column_stack([xy, ground + rng.uniform(*STATION_HEIGHT_RANGE, len(xy))])
    free = caster.compute_signed_distance(
        o3d.core.Tensor(heads.astype(np.float32))).numpy() > config.clearance
    down = np.concatenate([heads, np.tile([0.0, 0.0, -1.0], (len(heads), 1))], axis=1)
    floor = caster.cast_rays(o3d.core.Tensor(down.astype(np.float32)))["t_hit"].numpy()
    free &= np.abs(floor - (heads[:, 2] - ground)) < 0.01
    candidates = heads[free]
    if len(candidates) < count:
        raise RuntimeError(f"only {len(candidates)} free spots for {count} stations")
    xy = candidates[:, :2]
    chosen = [int(rng.integers(len(candidates)))]
    nearest = np.linalg.norm(xy - xy[chosen[0]], axis=1)
    for _ in range(count - 1):
        chosen.append(int(np.argmax(nearest)))
        nearest = np.minimum(nearest, np.linalg.norm(xy - xy[chosen[-1]], axis=1))
    for _ in range(STATION_LLOYD_STEPS):   # farthest-point picks hug the edges: even them out
        owner = np.argmin(np.linalg.norm(xy[:, None] - xy[chosen][None], axis=2), axis=1)
        for k in range(count):
            mean = xy[owner == k].mean(axis=0)
            chosen[k] = int(np.argmin(np.linalg.norm(xy - mean, axis=1)))
    return candidates[chosen]


def sweep_directions(step_deg: float, elevation_min_deg: float, azimuth_offset: float = 0.0
                     ) -> np.ndarray:
    """Unit directions [N, 3] of one spherical sweep: azimuth a full turn, elevation from
    ``elevation_min_deg`` to the zenith, both at ``step_deg``."""
    step = math.radians(step_deg)
    azimuth = azimuth_offset + step * np.arange(int(round(2 * math.pi / step)))
    elevation = np.arange(math.radians(elevation_min_deg), math.pi / 2 + 1e-9, step)
    az, el = np.meshgrid(azimuth, elevation, indexing="ij")
    az, el = az.ravel(), el.ravel()
    return np.column_stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])


def terrestrial_scan(scene: Scene, stations: int | np.ndarray, rng: np.random.Generator,
                     config: TerrestrialConfig = TerrestrialConfig()) -> Scan:
    """A terrestrial scan from ``stations`` (a count, placed by ``place_stations``, or
    positions [S, 3])."""
    if isinstance(stations, (int, np.integer)):
        stations = place_stations(scene, int(stations), rng, config)
    stations = np.asarray(stations, dtype=np.float64).reshape(-1, 3)
    caster = raycasting_scene(scene)
    points, index = [], []
    for s, origin in enumerate(stations):
        directions = sweep_directions(config.angular_step_deg, config.elevation_min_deg,
                                      float(rng.uniform(0, math.radians(config.angular_step_deg))))
        t_hit = _first_hits(caster, origin, directions)
        keep = np.isfinite(t_hit) & (t_hit >= config.min_range) & (t_hit <= config.max_range)
        points.append(_noisy_points(origin, directions[keep], t_hit[keep], config.range_noise,
                                    rng))
        index.append(np.full(int(keep.sum()), s, dtype=np.int64))
        log.debug("station %d at %s: %d of %d rays hit", s, np.round(origin, 2), keep.sum(),
                  len(directions))
    return Scan(points=np.concatenate(points), station_index=np.concatenate(index),
                stations=stations)


def scan_to_count(scene: Scene, stations: int | np.ndarray, target: int,
                  rng: np.random.Generator, config: TerrestrialConfig = TerrestrialConfig()
                  ) -> tuple[Scan, TerrestrialConfig]:
    """A terrestrial scan with at least ``target`` points: the angular step is set from a pilot
    sweep's hit count (hits grow as 1/step²), then shrunk until the scan reaches the target.
    Returns the scan and the configuration it used."""
    if isinstance(stations, (int, np.integer)):
        stations = place_stations(scene, int(stations), rng, config)
    pilot_config = replace(config, angular_step_deg=PILOT_STEP_DEG)
    pilot = terrestrial_scan(scene, stations, rng, pilot_config)
    if len(pilot.points) == 0:
        raise RuntimeError("the pilot sweep hit nothing")
    step = PILOT_STEP_DEG * math.sqrt(len(pilot.points) / (1.03 * target))
    for _ in range(5):
        used = replace(config, angular_step_deg=step)
        scan = terrestrial_scan(scene, stations, rng, used)
        log.info("angular step %.4f°: %d points from %d stations", step, len(scan.points),
                 len(stations))
        if len(scan.points) >= target:
            return scan, used
        step *= 0.99 * math.sqrt(len(scan.points) / target)
    raise RuntimeError(f"could not reach {target} points")


def _view_directions(forward: np.ndarray, fov_deg: float, across: int) -> np.ndarray:
    """Unit directions [across², 3] of a square pinhole pattern looking along ``forward``."""
    up = np.array([0.0, 1.0, 0.0]) if abs(forward[2]) > 0.9 else np.array([0.0, 0.0, 1.0])
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    u = math.tan(math.radians(fov_deg) / 2) * np.linspace(-1, 1, across)
    uu, vv = np.meshgrid(u, u)
    directions = forward + uu.reshape(-1, 1) * right + vv.reshape(-1, 1) * up
    return directions / np.linalg.norm(directions, axis=1, keepdims=True)


def drone_scan(scene: Scene, rng: np.random.Generator, config: DroneConfig = DroneConfig()
               ) -> Scan:
    """A drone survey over a grid of ground points: a nadir view straight above each one and,
    if ``config.oblique``, four tilted views aimed at it from the four compass directions (each
    view's position is its station)."""
    xmin, ymin, xmax, ymax = scene.walkable
    xs = np.arange(xmin, xmax + 1e-9, config.waypoint_spacing)
    ys = np.arange(ymin, ymax + 1e-9, config.waypoint_spacing)
    xs += (xmax - xs[-1]) / 2
    ys += (ymax - ys[-1]) / 2
    altitude = float(scene.ground.heights.mean()) + config.altitude
    targets = np.array([(x, y, altitude) for x in xs for y in ys], dtype=np.float64)
    views = [(np.array([0.0, 0.0, -1.0]), np.zeros(3))]
    if config.oblique:
        tilt = math.radians(config.oblique_tilt_deg)
        for a in np.arange(4) * math.pi / 2:
            heading = np.array([math.cos(a), math.sin(a), 0.0])
            views.append((np.array([*(math.sin(tilt) * heading[:2]), -math.cos(tilt)]),
                          -config.altitude * math.tan(tilt) * heading))
    caster = raycasting_scene(scene)
    stations, points, index = [], [], []
    for forward, offset in views:
        directions = _view_directions(forward, config.fov_deg, config.rays_across)
        for target in targets:
            origin = target + offset
            t_hit = _first_hits(caster, origin, directions)
            keep = np.isfinite(t_hit) & (t_hit <= config.max_range)
            points.append(_noisy_points(origin, directions[keep], t_hit[keep],
                                        config.range_noise, rng))
            index.append(np.full(int(keep.sum()), len(stations), dtype=np.int64))
            stations.append(origin)
    return Scan(points=np.concatenate(points), station_index=np.concatenate(index),
                stations=np.array(stations))
