"""A tiled cloud's mesh: each tile meshes the cells of its core on the one global lattice, each
voxel's value from the tile whose core holds it, and the pieces are joined by their lattice edges
into one seamless mesh; open surfaces are then trimmed where no point is.

The steps: per tile, levels on the tile's lattice (its core and a ring of ``SCENE_RING`` voxels)
and coarse to fine with signs propagated inside the tile (no border assumed outside); then per
tile, its ring's voxels take their own tile's values and marching cubes keeps the faces of the
cells whose lower corner the core holds, and colours their vertices if the cloud has colours
(``surfr.scene.pieces``); then join → trim (open surfaces) → clean up.
"""
from __future__ import annotations

import logging
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np
from tqdm import tqdm

from surfr.cleanup import clean_up
from surfr.errors import NoSurfaceError
from surfr.mesh.grid import check_resolution
from surfr.mesh.refine import coarse_to_fine_grid
from surfr.mesh.region import Region
from surfr.memory import release_memory
from surfr.mesh.trim import trim_far_faces, used_mask, used_vertices
from surfr.options import CleanupOptions, MeshOptions
from surfr.result import Mesh
from surfr.scene.levels import StoredLevels, TileLevel, level_bytes, planes_of_tiles, tile_grid
from surfr.scene.colours import PieceColours
from surfr.scene.pieces import (ExtractRound, extract_piece, join_pieces,
                                overlaps, piece_from_bytes)
from surfr.scene.plan import TileIndex, TilePlan, tile_resolution
from surfr.scene.tiles import TiledEncoding, TileFields
from surfr.timing import StageTimer

if TYPE_CHECKING:
    from surfr.model.engine import Engine

log = logging.getLogger("surfr.scene")

TileProgress = Callable[[int, int], None]
"""Called with (tiles refined, tiles to refine so far) after each tile is refined."""


def scene_meshing(meshing: MeshOptions) -> MeshOptions:
    """The meshing settings of a tile: the lines-of-sight rules off (a tile's cube is not the
    scan's outside: lines leave it through the ground) and the zero level (one level for every
    tile, so the pieces meet)."""
    return meshing.replace(min_open_directions=27, fill_hidden_cavities=False,
                           mesh_surface_level=False)


def mesh_tiled(engine: Engine, tiled: TiledEncoding, resolution: int, region: Region | None,
               meshing: MeshOptions, cleanup: CleanupOptions,
               progress: TileProgress | None = None,
               refine_round: RefineRound | None = None,
               colour: PieceColours | None = None,
               extract_round: ExtractRound | None = None) -> Mesh:
    """The mesh of a tiled cloud (or of ``region``) at ``resolution`` voxels a tile span (the
    nearest multiple of 8); ``progress`` hears of each tile refined; ``refine_round`` refines
    each round of tiles and ``extract_round`` extracts the pieces (default: here, one tile after
    the other; a job spreads both over workers); ``colour`` colours each piece's vertices."""
    resolution = tile_resolution(check_resolution(resolution))
    plan, timer = tiled.plan, StageTimer()
    options, fields = scene_meshing(meshing), TileFields(engine, tiled, timer)
    tiles = tiles_meeting(plan, plan.tiles, region)
    levels = refine_tiles(fields, tiles, resolution, options, timer, progress,   # refine
                          refine_round, region)
    tiled.release_encodings()
    release_memory()  # the heap the tiles' work freed, for the assembly (hundreds of MB)
    owned, refined = tiles_meeting(plan, sorted(levels), region), len(levels)
    with timer.stage("marching_cubes"):                                      # extract
        if extract_round is None:
            pieces = [extract_piece(levels, tile, plan, resolution, options, colour)
                      for tile in owned]
            del levels
            if colour is not None:
                colour.release()
        else:  # the workers read the levels from their board: these go first
            del levels
            release_memory()
            pieces = [piece_from_bytes(data) for _, data in sorted(extract_round(owned).items())]
    if colour is not None and colour.seconds:  # the colours' share of this worker's pieces
        timer.add("colour", colour.seconds)
        timer.add("marching_cubes", -colour.seconds)
    with timer.stage("marching_cubes"):                                      # join
        vertices, faces, colours = join_pieces(pieces, plan, resolution)
        del pieces
        if region is not None:
            faces = faces_in_region(vertices, faces, region)
    if meshing.surface in ("auto", "open"):
        with timer.stage("trim"):                                            # trim
            faces = trim_far_faces(vertices - plan.origin, faces, tiled.local_points,
                                   plan.voxel(resolution), meshing, engine.workers)
    if colours is not None:
        colours = colours[used_mask(faces, len(vertices))]
    vertices, faces = used_vertices(vertices, faces)
    if len(faces) == 0:
        raise NoSurfaceError("no surface found in the tiles meshed: choose a region that the "
                             "scan's surface crosses")
    release_memory()
    with timer.stage("postprocess"):                                         # clean up
        vertices, faces = clean_up(vertices, faces, resolution,
                                   cleanup.replace(min_component_share=0.0))
    release_memory()
    timings = {**tiled.timings, **timer.as_dict()}
    timings["total"] = sum(timings.values())
    log.info("meshed %d tiles at %d (voxel %.4g): %d faces", refined, resolution,
             plan.voxel(resolution), len(faces))
    return Mesh(vertices=vertices, faces=faces, timings=timings, num_queries=fields.voxels,
                decoder_queries=fields.decoded,
                tiles=plan.describe(resolution, engine.tile_network),
                colors=colours)


def tiles_meeting(plan: TilePlan, tiles, region: Region | None) -> list[TileIndex]:
    """The ``tiles`` whose core meets ``region`` (all without one), in lattice order."""
    tiles = sorted(tiles)
    if region is None or not tiles:
        return tiles
    lo = plan.origin + np.array(tiles) * plan.core_side
    meets = np.all((lo <= np.asarray(region.hi)) & (lo + plan.core_side >= np.asarray(region.lo)),
                   axis=1)
    return [tile for tile, keep in zip(tiles, meets) if keep]


def refine_tile(fields: TileFields, tile: TileIndex, resolution: int, options: MeshOptions,
                timer: StageTimer) -> TileLevel:
    """The tile's finest level, refined coarse to fine with signs propagated inside the tile (no
    border assumed outside) and every value decoded by the tile itself: what one tile gives
    depends on that tile alone, so tiles refine in any order, on any worker, to the same
    values. (Where tiles overlap, the mesh takes each voxel's value from its owner:
    ``take_owners_values``.)"""
    encoding, _ = fields.tiled.tile_encoding(fields.engine, tile, timer)
    levels, first = tile_grid(fields.tiled.plan, tile, resolution, options)
    values, _ = coarse_to_fine_grid(levels, encoding.points, fields[tile], False, timer,
                                    options)
    fields.commit()
    return TileLevel(levels[0], values, first)


RefineRound = Callable[[list[TileIndex]], dict[TileIndex, bytes]]
"""Refines a round of tiles (``refine_tile`` each, here or on other workers): their levels as
``level_bytes``."""


def refine_tiles(fields: TileFields, tiles: list[TileIndex], resolution: int,
                 options: MeshOptions, timer: StageTimer,
                 progress: TileProgress | None = None,
                 refine_round: RefineRound | None = None,
                 region: Region | None = None) -> StoredLevels:
    """Every tile of ``tiles`` refined, then, round after round, every tile next to a refined
    one whose surface runs into its core (its ring there holds both signs), whose span has
    points and whose core meets ``region`` (if any). ``refine_round`` refines one round
    (default: one tile after the other, here). The levels are kept compressed
    (``surfr.scene.levels``)."""
    plan = fields.tiled.plan
    cores = plan.core_voxels(resolution)
    bar = tqdm(total=len(tiles), desc="tiles", unit="tile", leave=False,
               disable=True if progress is not None else None)
    levels = StoredLevels(plan, resolution, options, planes_of_tiles(plan))

    def refine_here(round_tiles: list[TileIndex]) -> dict[TileIndex, bytes]:
        refined = {}
        for tile in round_tiles:
            refined[tile] = level_bytes(refine_tile(fields, tile, resolution, options, timer))
            bar.update()
            if progress is not None:
                progress(len(levels) + len(refined), bar.total)
        return refined

    pending, queued = sorted(tiles), set(tiles)
    while pending:
        for tile, data in (refine_round or refine_here)(pending).items():
            levels.put(tile, data)
        reached = {neighbour for tile in pending
                   for neighbour in reached_neighbours(levels[tile], tile, cores)
                   if neighbour not in queued and fields.tiled.has_points(neighbour)}
        pending = tiles_meeting(plan, reached, region)
        queued.update(reached)
        bar.total += len(pending)
        bar.n = len(levels)
        bar.refresh()
    bar.close()
    return levels


def reached_neighbours(level: TileLevel, tile: TileIndex, cores: int) -> list[TileIndex]:
    """The tiles next to ``tile`` that own a cell of ``level`` the surface crosses (a cell
    belongs to the core holding its lower corner)."""
    lo, hi = level.box()
    reached = []
    for other, a, b in overlaps(level, tile, cores):
        b = np.minimum(b + 1, hi)  # the cells' upper corners
        inside = level.values[tuple(slice(i - j, k - j + 1) for i, j, k in zip(a, lo, b))] < 0
        if inside.any() and not inside.all():
            reached.append(other)
    return reached


def faces_in_region(vertices: np.ndarray, faces: np.ndarray, region: Region) -> np.ndarray:
    centroids = vertices[faces].mean(axis=1)
    inside = np.all((centroids >= region.lo) & (centroids <= region.hi), axis=1)
    return faces[inside]
