"""Scene-crop training samples: tiles of scanned procedural scenes, cut as inference cuts them.

    python -m training.scene_samples --out data/train-scenes-1 --shards 40 --per-shard 64

The shipped network saw only whole objects in their cube; on a tile of ground it sees a sheet
and calls the space under it outside. These samples teach it scenes: a procedural scene
(``training.scenes``, training seeds only) is scanned by the terrestrial scanner or the drone
(``training.scene_scanner``), its tiles are planned by serving's own ``plan_tiles`` and each
chosen tile's points are ``TiledEncoding.tile_cloud`` of it, the very points inference encodes.
Queries lie in the tile's model frame; their signed distances (negative inside the ground's
solid, the objects and a room's walls) come from the scene's watertight union, its ground made
as deep and wide as a tile reaches (``training_solid``), in the tile's model units.

Shards have the object samples' format (``training.samples``: the same arrays, one point count
per shard, the same file names), so ``training.train --data <objects>,<scenes>`` mixes them.
Shard i of a seed is a pure function of (seed, i); existing shards are kept.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path

import manifold3d as m3
import numpy as np
import open3d as o3d
import trimesh
from tqdm import tqdm

from surfr.core.contract import K, SCALES
from surfr.core.features import MODEL_EXTENT, InCellKNN, Normalisation
from surfr.options import DEFAULT_TILES, TileOptions
from surfr.prepare.checks import MIN_POINTS
from surfr.scene.plan import TileIndex, TilePlan, occupied_cells, plan_tiles
from surfr.scene.tiles import TiledEncoding, local_frame
from training.samples import QUERY_NEAR_POINTS, QUERY_SURFACE, QUERY_UNIFORM, SampleConfig
from training.scene_scanner import (RANGE_NOISE_RANGE, DroneConfig, Scan, TerrestrialConfig,
                                    drone_scan, terrestrial_scan)
from training.scenes import (BENCHMARK_SEED_START, KINDS, TRAINING, Heightfield, Scene,
                             build_scene, ground_slab)

log = logging.getLogger("surfr.training.scene_samples")

SCENE_KINDS: tuple[str, ...] = tuple(KINDS)
"""The kinds in the order the shards' ``scene_kind`` indexes them."""
KIND_WEIGHTS: tuple[tuple[str, float], ...] = (
    ("room", 0.30), ("yard", 0.30), ("facade", 0.10), ("stairs", 0.10), ("kerb", 0.10),
    ("poles_and_rails", 0.10))
"""How often each scene kind is drawn: rooms and yards (the scenes users scan) most, each
family patch a tenth."""
MODEL_VERSION = "training"
"""The model version the crops' ``TiledEncoding`` records (nothing is encoded)."""
EDGE_BAND: float = 0.05
"""Scan points this near an outdoor scene's edge (m) are left out: beyond the edge the scene's
ground slab has sides a drone's oblique view can hit, which no real ground has."""
SURFACE_SPLIT: int = 4
"""Truth faces are split to edges of at most this fraction of a tile's cube side before its
surface queries are drawn (a room's wall is two triangles metres across)."""
SURFACE_DRAWS: int = 8
"""Rounds of drawing surface samples in a tile's cube before its surface share is left to
the near-point queries."""
SIGN_RAYS: int = 5
"""Rays whose parity votes on a query's sign (odd)."""
SCENE_ATTEMPTS: int = 10
"""Fresh draws tried when a scene finds no layout or no free spot for its stations."""


@dataclass(frozen=True)
class SceneSampleConfig:
    kinds: tuple[tuple[str, float, float, float], ...] = tuple(
        (name, weight, KINDS[name].min_size, KINDS[name].default_size)
        for name, weight in KIND_WEIGHTS)
    """(kind, weight, least size, largest size): a scene's kind is drawn with these weights and
    its size (m) uniformly between the two (each kind's least and default size)."""
    drone_fraction: float = 0.25
    """Share of outdoor scans made by the drone (rooms are closed: always terrestrial)."""
    oblique_fraction: float = 0.5
    """Share of drone surveys that add the four oblique views to the nadir ones."""
    stations: tuple[int, int] = (1, 4)
    """Terrestrial stations per scan, drawn uniformly (their heads 1.5–2 m above the ground)."""
    angular_step_deg: tuple[float, float] = (0.2, 0.5)
    """The terrestrial sweep's angular step, log-uniform in this range: tiles follow the point
    spacing, so a finer step makes the same tiles smaller, not fuller, and costs time."""
    max_rays: int = 1_500_000
    """Rays of one terrestrial scan at most (all its stations; a closed room returns about one
    point a ray): a step drawn finer than that allows is coarsened to it."""
    range_noise: tuple[float, float] = RANGE_NOISE_RANGE
    """Range noise σ (m) of both scanners, uniform in this range."""
    origin_jitter: float = 1.0
    """The tile grid's origin moves back by U[0, ``origin_jitter``) of a core along each axis, per
    scan (0: serving's origin, the scan's lowest corner): serving puts a scan's surfaces anywhere
    in a tile (one more point moves every tile), and with the grid pinned to the lowest corner
    a room's near walls always lay on a core's first voxel, its far ones anywhere."""
    tiles_per_scan: int = 6
    """Tiles taken from one scan (fewer where fewer qualify)."""
    min_fill: float = 0.5
    """A tile qualifies for a shard of P points when its span holds at least ``min_fill`` · P,
    so few points are repeated; a scan with none offers its fullest tiles."""
    point_counts: tuple[int, ...] = SampleConfig.point_counts
    point_count_weights: tuple[float, ...] = SampleConfig.point_count_weights
    """Points per sample, one count per shard, drawn as the object shards draw it. A tile's
    cloud (whatever it holds, at most ``TileOptions.max_tile_points``) is subsampled without
    replacement to the count, or, when it holds fewer, kept whole and topped up with points
    drawn from it with replacement; the points stay in the tile cloud's order."""
    num_queries: int = SampleConfig.num_queries
    """Queries per sample: the object shards' count, so both load into one group per P."""
    surface_fraction: float = SampleConfig.surface_fraction
    near_points_fraction: float = SampleConfig.near_points_fraction
    surface_offset: float = SampleConfig.surface_offset * MODEL_EXTENT
    """U[-a, a] along the truth surface's normal, model units (the object samples' offset)."""
    near_points_sigma: float = SampleConfig.near_points_sigma * MODEL_EXTENT
    """Gaussian offset around the tile's points, model units (the object samples' σ)."""
    k: int = K

    def __post_init__(self) -> None:
        unknown = [row[0] for row in self.kinds if row[0] not in KINDS]
        if unknown:
            raise ValueError(f"unknown scene kinds {unknown}; kinds are {sorted(KINDS)}")
        if len(self.point_counts) != len(self.point_count_weights):
            raise ValueError("point_counts and point_count_weights differ in length")


# --- scenes and scans --------------------------------------------------------------------------

def training_scene(kind: str, seed: int, size: float) -> Scene:
    """The scene of ``kind`` for a training-split ``seed`` (ValueError for a benchmark seed)."""
    return build_scene(kind, seed, size, split=TRAINING)


def draw_scene(rng: np.random.Generator, cfg: SceneSampleConfig) -> Scene:
    """A scene of a random kind, training seed and size (a draw whose layout fails is redrawn)."""
    names = [row[0] for row in cfg.kinds]
    weights = np.array([row[1] for row in cfg.kinds], dtype=np.float64)
    for _ in range(SCENE_ATTEMPTS):
        row = cfg.kinds[int(rng.choice(len(names), p=weights / weights.sum()))]
        seed = int(rng.integers(0, BENCHMARK_SEED_START))
        size = float(rng.uniform(row[2], row[3]))
        try:
            return training_scene(row[0], seed, size)
        except RuntimeError as error:
            log.debug("no %s for seed %d: %s", row[0], seed, error)
    raise RuntimeError(f"no scene after {SCENE_ATTEMPTS} draws")


def scan_scene(scene: Scene, rng: np.random.Generator, cfg: SceneSampleConfig
               ) -> tuple[Scan, float]:
    """A simulated scan of ``scene`` and its range noise σ (m): the drone for a share of
    outdoor scenes (nadir, or with oblique views), else the terrestrial scanner (spherical
    sweeps from ``cfg.stations`` stations). Outdoors, points by the scene's edge are left out
    (``EDGE_BAND``)."""
    sigma = float(rng.uniform(*cfg.range_noise))
    if not scene.indoor and rng.random() < cfg.drone_fraction:
        config = DroneConfig(oblique=bool(rng.random() < cfg.oblique_fraction), range_noise=sigma)
        scan = drone_scan(scene, rng, config)
    else:
        stations = int(rng.integers(cfg.stations[0], cfg.stations[1] + 1))
        low, high = (math.log(s) for s in cfg.angular_step_deg)
        step = math.exp(rng.uniform(low, high))
        sweep = 360.0 * (90.0 - TerrestrialConfig.elevation_min_deg)   # deg² of one sweep
        step = max(step, math.sqrt(sweep * stations / cfg.max_rays))
        config = TerrestrialConfig(angular_step_deg=step, range_noise=sigma)
        scan = terrestrial_scan(scene, stations, rng, config)
    if not scene.indoor:
        keep = np.all(np.abs(scan.points[:, :2]) < scene.size / 2 - EDGE_BAND, axis=1)
        scan = Scan(points=scan.points[keep], station_index=scan.station_index[keep],
                    stations=scan.stations)
    return scan, sigma


def tile_plan(points: np.ndarray, options: TileOptions = DEFAULT_TILES
              ) -> tuple[TilePlan, TileOptions]:
    """Serving's tile plan of a scan and the options that made it: ``options``, or, for a scan
    small enough to fit one cube, the same with ``tile_above_points`` lowered so it is tiled
    anyway (the tile geometry still comes from ``plan_tiles``)."""
    plan = plan_tiles(points, options)
    if plan is None:
        options = options.replace(tile_above_points=len(points) - 1)
        plan = plan_tiles(points, options)
    return plan, options


def shifted_plan(plan: TilePlan, points: np.ndarray, shares: np.ndarray) -> TilePlan:
    """``plan`` with its origin moved back by ``shares`` [3] of a core and its tiles re-found."""
    origin = plan.origin - np.asarray(shares, np.float64) * plan.core_side
    return dataclasses.replace(plan, origin=origin,
                               tiles=occupied_cells(points, origin, plan.core_side))


def span_counts(plan: TilePlan, points: np.ndarray) -> dict[TileIndex, int]:
    """Points in each planned tile's span (``TilePlan.span_points`` for every tile at once: a
    point lies in the span of tile i along an axis for i = floor(s) and, where s's fraction is
    below the two margins' share of a core, i = floor(s) - 1; s = (p - origin + margin) / core)."""
    margin = plan.margin_share * plan.span_side
    shifted = (points - plan.origin + margin) / plan.core_side
    top = np.floor(shifted).astype(np.int64)
    second = (shifted - top) < 2.0 * margin / plan.core_side
    tiles = np.asarray(plan.tiles, dtype=np.int64).reshape(-1, 3)
    low = np.minimum(top.min(axis=0) - 1, tiles.min(axis=0))
    extent = np.maximum(top.max(axis=0), tiles.max(axis=0)) - low + 1
    counts = np.zeros(int(np.prod(extent)), dtype=np.int64)
    for step in np.ndindex(2, 2, 2):
        down = np.asarray(step, dtype=bool)
        rows = np.all(second[:, down], axis=1)
        counts += np.bincount(np.ravel_multi_index((top[rows] - down - low).T, extent),
                              minlength=len(counts))
    held = counts[np.ravel_multi_index((tiles - low).T, extent)]
    return {tile: int(n) for tile, n in zip(plan.tiles, held)}


def choose_tiles(counts: dict[TileIndex, int], num_points: int, rng: np.random.Generator,
                 cfg: SceneSampleConfig) -> list[TileIndex]:
    """Up to ``cfg.tiles_per_scan`` distinct tiles at random among those whose span holds at
    least ``cfg.min_fill`` · ``num_points`` points; the fullest tiles where none does."""
    tiles = sorted(counts)
    full = [t for t in tiles if counts[t] >= cfg.min_fill * num_points]
    if not full:
        return sorted(tiles, key=lambda t: -counts[t])[:cfg.tiles_per_scan]
    picks = rng.choice(len(full), min(cfg.tiles_per_scan, len(full)), replace=False)
    return [full[int(i)] for i in picks]


def resample_rows(count: int, num_points: int, rng: np.random.Generator) -> np.ndarray:
    """Sorted rows of a ``count``-point cloud making ``num_points``: a subset without
    replacement, or every row plus rows drawn with replacement when the cloud is smaller."""
    if count >= num_points:
        return np.sort(rng.choice(count, num_points, replace=False))
    return np.sort(np.concatenate([np.arange(count), rng.integers(0, count, num_points - count)]))


# --- ground truth ------------------------------------------------------------------------------

def training_solid(scene: Scene, reach: float) -> trimesh.Trimesh:
    """The watertight solid signed distances are taken to: the scene's union, with an outdoor
    scene's ground slab made ``reach`` deeper and wider (its edge heights carried on), so every
    query of a tile (within ``reach`` of the scan) under the ground is inside the ground, as
    real ground is, not below or beside a slab that ends."""
    if "ground" not in scene.solids:
        return scene.solid
    ground = scene.ground
    pad = int(math.ceil(reach / ground.spacing)) + 1
    wide = Heightfield((ground.origin[0] - pad * ground.spacing,
                        ground.origin[1] - pad * ground.spacing), ground.spacing,
                       np.pad(ground.heights, pad, mode="edge"))
    slab = ground_slab(wide, float(ground.heights.min()) - reach)
    objects = [mesh for name, mesh in scene.solids.items() if name != "ground"]
    return union_of_solids([slab, *objects])


def union_of_solids(meshes: list[trimesh.Trimesh]) -> trimesh.Trimesh:
    """The exact union (manifold3d) of closed meshes. Called on manifold3d directly: an object
    whose blocks touch along an edge comes back from ``training.scenes`` with that edge shared
    by four faces once trimesh merges its vertices, which trimesh's own boolean refuses."""
    solids = [m3.Manifold(m3.Mesh64(vert_properties=np.ascontiguousarray(m.vertices, np.float64),
                                    tri_verts=np.ascontiguousarray(m.faces, np.uint32)))
              for m in meshes]
    bad = [str(solid.status()) for solid in solids if solid.status() != m3.Error.NoError]
    if bad:
        raise ValueError(f"not closed oriented manifolds: {', '.join(bad)}")
    union = m3.Manifold.batch_boolean(solids, m3.OpType.Add).to_mesh64()
    return trimesh.Trimesh(np.asarray(union.vert_properties, np.float64)[:, :3],
                           np.asarray(union.tri_verts, np.int64), process=False)


def signed_distance(solid: trimesh.Trimesh, points: np.ndarray, rng: np.random.Generator
                    ) -> np.ndarray:
    """Distance [N] from ``points`` [N, 3] to the closed ``solid``, negative inside: the
    distance from Open3D, the sign by the parity of ``SIGN_RAYS`` rays in random directions,
    the majority deciding. (Open3D's own signed distance, ``training.samples``'s, flips the
    sign on whole planes of points below a ground slab, whatever its sample count.)"""
    caster = o3d.t.geometry.RaycastingScene()
    caster.add_triangles(o3d.core.Tensor(np.asarray(solid.vertices, np.float32)),
                         o3d.core.Tensor(np.asarray(solid.faces, np.uint32)))
    points = np.asarray(points, np.float32)
    distance = caster.compute_distance(o3d.core.Tensor(points)).numpy()
    directions = rng.normal(size=(SIGN_RAYS, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    odd = np.zeros(len(points), dtype=np.int64)
    for direction in directions.astype(np.float32):
        rays = np.concatenate([points, np.broadcast_to(direction, points.shape)], axis=1)
        odd += caster.count_intersections(o3d.core.Tensor(rays)).numpy() % 2
    return np.where(2 * odd > SIGN_RAYS, -distance, distance).astype(np.float32)


def cube_surface(truth: trimesh.Trimesh, lo: np.ndarray, hi: np.ndarray, count: int,
                 rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """``count`` area-uniform points [N, 3] of the open ``truth`` surface inside the box
    [lo, hi] and their faces' normals [N, 3] (none where it holds no surface): the faces that
    reach into the box, split until their edges are at most a ``SURFACE_SPLIT``-th of its side
    (keeping those that still reach in) so that few samples fall outside, sampled, and the
    outside ones redrawn."""
    none = np.empty((0, 3))
    max_edge = float((hi - lo).min()) / SURFACE_SPLIT
    vertices, faces = truth.vertices, truth.faces
    while True:
        corners = vertices[faces]
        faces = faces[np.all((corners.max(axis=1) >= lo) & (corners.min(axis=1) <= hi), axis=1)]
        if len(faces) == 0 or count == 0:
            return none, none
        corners = vertices[faces]
        longest = np.linalg.norm(corners - np.roll(corners, 1, axis=1), axis=2).max(axis=1)
        if longest.max() <= max_edge:
            break
        vertices, faces = trimesh.remesh.subdivide(vertices, faces,
                                                   face_index=np.flatnonzero(longest > max_edge))
    part = trimesh.Trimesh(vertices, faces, process=False)
    if not part.area > 0:
        return none, none
    points, normals, found = [], [], 0
    for _ in range(SURFACE_DRAWS):
        drawn, face = trimesh.sample.sample_surface(part, 2 * count, seed=rng)
        inside = np.all((drawn >= lo) & (drawn <= hi), axis=1)
        points.append(drawn[inside])
        normals.append(part.face_normals[face[inside]])
        found += int(inside.sum())
        if found >= count:
            break
    return np.concatenate(points)[:count], np.concatenate(normals)[:count]


def crop_queries(truth: trimesh.Trimesh, norm: Normalisation, cloud: np.ndarray,
                 rng: np.random.Generator, cfg: SceneSampleConfig
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Model-frame queries [Q, 3] of one tile and their ``QUERY_*`` kinds: on the truth
    surface inside the cube [-1, 1]³ offset along its normal, around the tile's points, and
    uniform in the cube (where the cube holds no truth surface its share goes to the points);
    ``norm`` is the tile's model frame, ``cloud`` its model-frame points."""
    n_surface = int(cfg.num_queries * cfg.surface_fraction)
    n_near = int(cfg.num_queries * cfg.near_points_fraction)
    n_uniform = cfg.num_queries - n_surface - n_near
    on_surface, normal = cube_surface(truth, norm.to_input(-np.ones((1, 3)))[0],
                                      norm.to_input(np.ones((1, 3)))[0], n_surface, rng)
    offset = rng.uniform(-cfg.surface_offset, cfg.surface_offset, (len(on_surface), 1))
    surface = norm.to_model(on_surface) + offset * normal
    n_near += n_surface - len(surface)
    near = (cloud[rng.integers(0, len(cloud), n_near)]
            + rng.normal(0.0, cfg.near_points_sigma, (n_near, 3)))
    uniform = rng.uniform(-1.0, 1.0, (n_uniform, 3))
    queries = np.concatenate([surface, near, uniform]).astype(np.float32)
    kind = np.repeat([QUERY_SURFACE, QUERY_NEAR_POINTS, QUERY_UNIFORM],
                     [len(surface), n_near, n_uniform]).astype(np.int8)
    return queries, kind


def scan_samples(scene: Scene, scan: Scan, sigma: float, num_points: int,
                 rng: np.random.Generator, cfg: SceneSampleConfig,
                 tiles: list[TileIndex] | None = None) -> list[dict[str, np.ndarray]]:
    """Samples of ``num_points`` points from tiles of one scan (``tiles``, or chosen by
    ``choose_tiles``), each in its tile's model frame, with the arrays of an object sample
    (``noise_sigma``: the range noise in the tile's unit frame, as an object sample's σ;
    ``views``: the scan's stations, a drone's views) plus the tile's index, the points its
    cloud held, and the scene's kind (a row of ``SCENE_KINDS``) and seed."""
    plan, options = tile_plan(scan.points)
    if cfg.origin_jitter > 0:
        plan = shifted_plan(plan, scan.points, rng.uniform(0.0, cfg.origin_jitter, 3))
    tiled = TiledEncoding(plan=plan, local_points=local_frame(scan.points, plan.origin),
                          model_version=MODEL_VERSION, options=options)
    if tiles is None:
        tiles = choose_tiles(span_counts(plan, scan.points), num_points, rng, cfg)
    crops = []
    for tile in tiles:
        cloud = tiled.tile_cloud(tile)
        if len(cloud) == 0:
            continue
        points = cloud[resample_rows(len(cloud), num_points, rng)]
        queries, kind = crop_queries(scene.truth, plan.normalisation(tile), points, rng, cfg)
        crops.append((tile, len(cloud), points, queries, kind))
    if not crops:
        return []
    norms = [plan.normalisation(tile) for tile, *_ in crops]
    reach = 2.0 * 2.0 / norms[0].scale   # twice a cube's side: beyond every query
    solid = training_solid(scene, reach)
    distance = signed_distance(solid, np.concatenate(
        [norm.to_input(queries) for norm, (_, _, _, queries, _) in zip(norms, crops)]), rng)
    samples, begin = [], 0
    for norm, (tile, held, points, queries, kind) in zip(norms, crops):
        sdf = (distance[begin:begin + len(queries)] * norm.scale).astype(np.float32)
        begin += len(queries)
        neighbours = InCellKNN(points, k=cfg.k).query(queries)
        samples.append({
            "points": points, "queries": queries, "sdf": sdf, "query_kind": kind,
            "knn_index": np.stack([n.index for n in neighbours]).astype(np.int16),
            "knn_weight": np.stack([n.weight for n in neighbours]),
            "noise_sigma": np.float32(sigma * norm.scale / MODEL_EXTENT),
            "views": np.int16(len(scan.stations)),
            "centre": norm.centre.astype(np.float32), "scale": np.float32(norm.scale),
            "scales": np.asarray(SCALES, np.int16), "k": np.int16(cfg.k),
            "tile": np.asarray(tile, np.int32), "tile_points": np.int32(held),
            "scene_kind": np.int8(SCENE_KINDS.index(scene.kind)),
            "scene_seed": np.int64(scene.seed),
        })
    return samples


# --- shards ------------------------------------------------------------------------------------

def write_shard(out: Path, split: str, seed: int, shard: int, count: int,
                cfg: SceneSampleConfig) -> Path:
    """Generate shard ``shard`` of ``count`` scene-crop samples to ``out``/{split}-{shard:05d}.npz
    (all with one point count, drawn from ``cfg.point_counts``); kept if it exists."""
    path = out / f"{split}-{shard:05d}.npz"
    if path.exists():
        return path
    rng = np.random.default_rng([seed, shard])
    weights = np.asarray(cfg.point_count_weights)
    num_points = int(rng.choice(cfg.point_counts, p=weights / weights.sum()))
    samples: list[dict[str, np.ndarray]] = []
    while len(samples) < count:
        scene = draw_scene(rng, cfg)
        try:
            scan, sigma = scan_scene(scene, rng, cfg)
        except RuntimeError as error:   # no free spots for the stations
            log.debug("no scan of %s %d: %s", scene.kind, scene.seed, error)
            continue
        if len(scan.points) < MIN_POINTS:
            continue
        samples += scan_samples(scene, scan, sigma, num_points, rng, cfg)[:count - len(samples)]
    tmp = path.with_suffix(".tmp.npz")
    np.savez(tmp, **{key: np.stack([s[key] for s in samples]) for key in samples[0]})
    tmp.rename(path)
    return path


def main(argv: list[str] | None = None, cfg: SceneSampleConfig = SceneSampleConfig()) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--shards", type=int, default=40)
    parser.add_argument("--per-shard", type=int, default=64)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "train-config.json").write_text(json.dumps(
        {"scene_sample_config": asdict(cfg), "seed": args.seed, "shards": args.shards,
         "per_shard": args.per_shard, "scales": SCALES, "scene_kinds": SCENE_KINDS,
         "tile_options": asdict(DEFAULT_TILES)}, indent=1))
    with ProcessPoolExecutor(args.workers) as pool:
        futures = [pool.submit(write_shard, args.out, "train", args.seed, i, args.per_shard, cfg)
                   for i in range(args.shards)]
        for future in tqdm(futures, desc="scene shards", unit="shard"):
            future.result()


if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO)
    main()
