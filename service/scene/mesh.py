"""A tiled cloud's mesh: each tile meshes the cells of its core on the one global lattice, each
voxel's value from the tile whose core holds it, and the pieces are joined by their lattice edges
into one seamless mesh; open surfaces are then trimmed where no point is.

The steps, per tile: levels on the tile's lattice (its core and a ring of ``SCENE_RING`` voxels)
→ coarse to fine with signs propagated inside the tile (no border assumed outside) → marching
cubes → the faces of the cells whose lower corner the core holds. Then: join → trim (open
surfaces) → clean up.
"""
from __future__ import annotations

import logging
from typing import TYPE_CHECKING

import numpy as np
from scipy.spatial import cKDTree
from tqdm import tqdm

from surfr.cleanup import clean_up
from surfr.core.sampling import hashed_sample
from surfr.errors import NoSurfaceError
from surfr.mesh.extract import marching_cubes_indexed
from surfr.mesh.grid import check_resolution, tile_levels
from surfr.mesh.refine import coarse_to_fine_grid
from surfr.mesh.region import Region
from surfr.options import CleanupOptions, MeshOptions
from surfr.result import Mesh
from surfr.scene.plan import TileIndex, TilePlan, check_tile_resolution
from surfr.scene.tiles import OwnedField, TiledEncoding, TileFields
from surfr.timing import StageTimer

if TYPE_CHECKING:
    from surfr.model.engine import Engine

log = logging.getLogger("surfr.scene")

SCENE_RING = 2
"""Voxels of context meshed beyond a tile's core on each side (one more above, where the core's
last cells end): sign propagation sees past the core's border."""
TRIM_SAMPLE = 200_000
"""Points the open-surface trim measures distances and local spacings on."""
KEY_BITS = 20
"""Bits per axis of a lattice edge's key: a million voxels along each axis."""


def scene_meshing(meshing: MeshOptions) -> MeshOptions:
    """The meshing settings of a tile: the lines-of-sight rules off (a tile's cube is not the
    scan's outside: lines leave it through the ground) and the zero level (one level for every
    tile, so the pieces meet)."""
    return meshing.replace(min_open_directions=27, fill_hidden_cavities=False,
                           mesh_surface_level=False)


def mesh_tiled(engine: Engine, tiled: TiledEncoding, resolution: int, region: Region | None,
               meshing: MeshOptions, cleanup: CleanupOptions) -> Mesh:
    """The mesh of a tiled cloud (or of ``region``) at ``resolution`` voxels a tile span."""
    resolution = check_tile_resolution(check_resolution(resolution))
    plan, timer = tiled.plan, StageTimer()
    options, fields = scene_meshing(meshing), TileFields(engine, tiled, timer)
    tiles = tiles_meshed(plan, region)
    pieces = []
    for tile in tqdm(tiles, desc="tiles", unit="tile", disable=None, leave=False):
        pieces.append(mesh_tile(fields, tile, resolution, options, timer))
        fields.commit()  # the next tile reads what this one decoded
    with timer.stage("marching_cubes"):                                      # join
        vertices, faces = join_pieces(pieces, plan, resolution)
        if region is not None:
            faces = faces_in_region(vertices, faces, region)
    if meshing.surface in ("auto", "open"):
        with timer.stage("trim"):                                            # trim
            faces = trim_far_faces(vertices, faces, tiled.points, plan.voxel(resolution),
                                   meshing)
    vertices, faces = used_vertices(vertices, faces)
    if len(faces) == 0:
        raise NoSurfaceError("no surface found in the tiles meshed: choose a region that the "
                             "scan's surface crosses")
    with timer.stage("postprocess"):                                         # clean up
        vertices, faces = clean_up(vertices, faces, resolution,
                                   cleanup.replace(min_component_share=0.0))
    timings = {**tiled.timings, **timer.as_dict()}
    timings["total"] = sum(timings.values())
    log.info("meshed %d tiles at %d: %d faces", len(tiles), resolution, len(faces))
    return Mesh(vertices=vertices, faces=faces, timings=timings, num_queries=fields.voxels,
                decoder_queries=fields.decoded, tiles=plan.describe(resolution))


def tiles_meshed(plan: TilePlan, region: Region | None) -> list[TileIndex]:
    """The planned tiles whose core meets ``region`` (all without one), in lattice order."""
    if region is None:
        return sorted(plan.tiles)
    lo = plan.origin + np.array(plan.tiles) * plan.core_side
    meets = np.all((lo <= np.asarray(region.hi)) & (lo + plan.core_side >= np.asarray(region.lo)),
                   axis=1)
    return sorted(tile for tile, keep in zip(plan.tiles, meets) if keep)


def mesh_tile(fields: TileFields, tile: TileIndex, resolution: int, options: MeshOptions,
              timer: StageTimer) -> tuple[np.ndarray, np.ndarray]:
    """The faces of the cells whose lower corner ``tile``'s core holds: vertices as global
    lattice coordinates (float64 [V, 3], voxels from the plan's origin) and faces [F, 3]."""
    plan = fields.tiled.plan
    encoding, _ = fields.tiled.tile_encoding(fields.engine, tile, timer)
    cores = plan.core_voxels(resolution)
    first = np.full(3, -(cores // 2) - SCENE_RING)
    last = np.full(3, cores // 2 - 1 + SCENE_RING + 1)
    levels = tile_levels(resolution, first, last, options)
    values, _ = coarse_to_fine_grid(levels, encoding.points, OwnedField(fields, tile, resolution),
                                    False, timer, options)
    with timer.stage("marching_cubes"):
        coordinates, faces = marching_cubes_indexed(levels[0], values, 0.0, options)
    coordinates = coordinates + (plan.centre_voxel(tile, resolution) + first)
    cells = np.floor(coordinates[faces].mean(axis=1)).astype(np.int64)
    owned = np.all(np.floor_divide(cells, cores) == np.asarray(tile), axis=1)
    return coordinates, faces[owned]


def edge_keys(coordinates: np.ndarray) -> np.ndarray:
    """One int64 key per vertex (global lattice coordinates [V, 3]): the lattice edge it lies
    on, the same in every tile; a vertex off the edges gets a negative key of its own."""
    lower = np.floor(coordinates)
    on_edge = (coordinates - lower) != 0.0
    axis = np.argmax(on_edge, axis=1).astype(np.int64)
    shifted = lower.astype(np.int64) + (1 << (KEY_BITS - 1))
    key = ((shifted[:, 0] << (2 * KEY_BITS + 2)) | (shifted[:, 1] << (KEY_BITS + 2))
           | (shifted[:, 2] << 2) | axis)
    alone = on_edge.sum(axis=1) != 1
    key[alone] = -1 - np.flatnonzero(alone)
    return key


def join_pieces(pieces: list[tuple[np.ndarray, np.ndarray]], plan: TilePlan,
                resolution: int) -> tuple[np.ndarray, np.ndarray]:
    """One mesh of the tiles' pieces: vertices on the same lattice edge are one vertex (their
    values, and so their places, are the same in both tiles); input-frame float64 vertices."""
    kept = [(c, f) for c, f in pieces if len(f)]
    if not kept:
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)
    offsets = np.cumsum([0] + [len(c) for c, _ in kept])
    coordinates = np.concatenate([c for c, _ in kept])
    faces = np.concatenate([f + offset for (_, f), offset in zip(kept, offsets)])
    _, first, inverse = np.unique(edge_keys(coordinates), return_index=True,
                                  return_inverse=True)
    vertices = plan.origin + coordinates[first] * plan.voxel(resolution)
    return vertices, inverse.reshape(-1)[faces]


def faces_in_region(vertices: np.ndarray, faces: np.ndarray, region: Region) -> np.ndarray:
    centroids = vertices[faces].mean(axis=1)
    inside = np.all((centroids >= region.lo) & (centroids <= region.hi), axis=1)
    return faces[inside]


def trim_far_faces(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray, voxel: float,
                   options: MeshOptions) -> np.ndarray:
    """The faces of an open surface: those whose centroid lies within ``trim_spacings`` local
    point spacings (the nearest point's distance to its 8th neighbour, on an order-independent
    sample) or ``trim_voxels`` voxels of a point."""
    if not len(faces):
        return faces
    sample = points[hashed_sample(points, TRIM_SAMPLE)]
    tree = cKDTree(sample)
    spacing = tree.query(sample, 9, workers=-1)[0][:, -1]
    distance, nearest = tree.query(vertices[faces].mean(axis=1), 1, workers=-1)
    reach = np.maximum(options.trim_spacings * spacing[nearest], options.trim_voxels * voxel)
    return faces[distance <= reach]


def used_vertices(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The mesh without vertices no face uses (their order kept)."""
    used = np.zeros(len(vertices), dtype=bool)
    used[faces.reshape(-1)] = True
    remap = np.cumsum(used) - 1
    return vertices[used], remap[faces]
