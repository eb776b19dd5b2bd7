"""The tile plan: whether a cloud is reconstructed in tiles, and where the tiles are.

Tiles are cubes of one size. A tile's *core* is what it meshes; its *span* adds a margin of
context on every side and is what its model frame is fitted to: the span's centre at the origin
and its side at ``MODEL_EXTENT``, as one cloud's bounding box is. All tiles share the scale and
their centres lie a whole number of voxels apart at every allowed resolution, so every tile's
meshing lattice is one global lattice, and each voxel belongs to the one core that holds it.
The size follows the cloud's point spacing, so a tile looks like the clouds the network was
trained on.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from surfr.core.features import MODEL_EXTENT, Normalisation, bounds
from surfr.core.sampling import hashed_sample, neighbour_spacing
from surfr.prepare.checks import principal_spread
from surfr.options import TileOptions

log = logging.getLogger("surfr.scene")

TileIndex = tuple[int, int, int]
KEY_BITS = 21
"""Bits per axis of a cell key: two million cells a side, with a sign."""


@dataclass(frozen=True)
class TilePlan:
    """Cubic tiles of core side ``core_side`` (input units), tile (0, 0, 0)'s core starting at
    ``origin``; ``tiles`` lists the tiles whose core holds points. A tile's span adds
    ``margin_share`` of the span on each side. At a mesh resolution R (voxels along a span, a
    multiple of 8) the voxel is span / R and a core holds ``core_voxels(R)`` voxels a side."""

    origin: np.ndarray
    core_side: float
    margin_share: float
    tiles: tuple[TileIndex, ...]
    spacing: float
    """The cloud's distance to its ``spacing_neighbour``-th nearest point at
    ``TileOptions.spacing_quantile`` (input units): what the tiles are sized for."""
    tile_spacing: float | None = None
    """The spacing the tiles are sized for (None: ``spacing``); coarser for a survey whose own
    spacing would need more than ``TileOptions.max_tiles`` tiles."""
    slivers: tuple[TileIndex, ...] = ()
    """Cores holding points that are not meshed (``sliver_tiles``)."""

    @cached_property
    def planned(self) -> frozenset[TileIndex]:
        """``tiles`` as a set, for membership tests."""
        return frozenset(self.tiles)

    @property
    def keep_share(self) -> float:
        """The share of its points a tile keeps (1: all): on a surface, keeping a share f of
        the points spaces them 1/√f further apart."""
        if self.tile_spacing is None:
            return 1.0
        return min(1.0, (self.spacing / self.tile_spacing) ** 2)

    def kept_count(self, count: int) -> int:
        """How many of a span's ``count`` points its tile keeps (``keep_share``)."""
        return int(np.ceil(count * self.keep_share))

    @property
    def span_side(self) -> float:
        return self.core_side / (1.0 - 2.0 * self.margin_share)

    def core_voxels(self, resolution: int) -> int:
        return int(round(resolution * (1.0 - 2.0 * self.margin_share)))

    def voxel(self, resolution: int) -> float:
        return self.span_side / resolution

    def resolution_for_voxel(self, voxel: float) -> int:
        """The mesh resolution (``tile_resolution``) whose voxel is nearest ``voxel`` (input
        units): a scene is meshed at a size of its own, not at a count per tile."""
        if not voxel > 0:
            raise ValueError(f"a voxel must be positive, got {voxel}")
        return tile_resolution(self.span_side / voxel)

    def normalisation(self, tile: TileIndex) -> Normalisation:
        """The tile's model frame: its span centred, its side ``MODEL_EXTENT``."""
        centre = self.origin + (np.asarray(tile, np.float64) + 0.5) * self.core_side
        return Normalisation(centre=centre, scale=MODEL_EXTENT / self.span_side)

    def centre_voxel(self, tile: TileIndex, resolution: int) -> np.ndarray:
        """Global lattice index (int64 [3]) of the tile's centre, its model frame's origin, on
        the lattice of ``resolution`` (voxel (0, 0, 0) at ``origin``)."""
        cores = self.core_voxels(resolution)
        return np.asarray(tile, np.int64) * cores + cores // 2

    def span_points(self, points: np.ndarray, tile: TileIndex) -> np.ndarray:
        """Boolean [P]: the points in the tile's span (core and margin)."""
        margin = self.margin_share * self.span_side
        lo = self.origin + np.asarray(tile) * self.core_side - margin
        return np.all((points >= lo) & (points < lo + self.span_side), axis=1)

    def describe(self, resolution: int | None = None, network: str | None = None) -> dict:
        """The decision, as the upload's answer and the CLI report it (``network``: the one
        that runs the tiles, ``Engine.tile_network``)."""
        extent = np.ptp(np.array(self.tiles), axis=0) + 1
        about = {"tiles": len(self.tiles), "grid": [int(n) for n in extent],
                 "core_side": round(self.core_side, 6), "span_side": round(self.span_side, 6),
                 "spacing": round(self.spacing, 6)}
        if self.keep_share < 1.0:
            about["keep_share"] = round(self.keep_share, 4)
        if self.slivers:
            about["slivers"] = len(self.slivers)
        if resolution is not None:
            about["voxel"] = round(self.voxel(resolution), 6)
        if network is not None:
            about["network"] = network
        return about


def tile_resolution(resolution: int) -> int:
    """A tiled mesh's resolution (voxels along a tile's span): the nearest multiple of 8 (its
    core and margins whole, even voxels), at least 32."""
    return max(32, int(round(resolution / 8)) * 8)


def is_flat_and_dense(points: np.ndarray, options: TileOptions) -> bool:
    """A ground or a façade rather than an object: more than ``flat_above_points`` points whose
    least principal spread is below ``max_flatness`` of the largest."""
    if len(points) <= options.flat_above_points:
        return False
    spread = principal_spread(points[hashed_sample(points, options.spacing_sample)])
    return bool(spread[0] < options.max_flatness * spread[2])


def plan_tiles(points: np.ndarray, options: TileOptions, workers: int = 1) -> TilePlan | None:
    """The tile plan of an input-frame cloud [P, 3], or None when one cube fits it (it is then
    reconstructed exactly as an object); ``workers``: threads of the spacing's search."""
    lo, hi = bounds(points)
    median, spacing = neighbour_spacing(points, options.spacing_neighbour,
                                        options.spacing_sample, workers,
                                        (0.5, options.spacing_quantile))
    model_spacing = median * MODEL_EXTENT / float((hi - lo).max())
    if (len(points) <= options.tile_above_points and model_spacing >= options.min_model_spacing
            and not is_flat_and_dense(points, options)):
        return None
    tile_spacing = spacing
    while True:
        core = tile_spacing * MODEL_EXTENT / options.target_model_spacing * (
            1.0 - 2.0 * options.margin_share)
        origin = np.asarray(lo, np.float64) - np.asarray(options.grid_shift, np.float64) * core
        tiles = occupied_cells(points, origin, float(core))
        if len(tiles) <= options.max_tiles:
            break
        # tiles on surfaces go as 1/spacing²: a little more than that reaches the bound (at
        # most twice as far a step, where tiles of a few points each scale otherwise)
        tile_spacing *= min(2.0, 1.02 * np.sqrt(len(tiles) / options.max_tiles))
    if tile_spacing != spacing:
        log.info("a scan of %d points at spacing %.4g would need more than %d tiles: tiled "
                 "for spacing %.4g (%d tiles)", len(points), spacing, options.max_tiles,
                 tile_spacing, len(tiles))
    slivers = sliver_tiles(points, origin, float(core), options.sliver_share)
    if slivers:
        log.info("%d of %d tiles hold slivers of points at a neighbour's edge: not meshed",
                 len(slivers), len(tiles))
        tiles = tuple(tile for tile in tiles if tile not in slivers)
    return TilePlan(origin=origin, core_side=float(core), margin_share=options.margin_share,
                    tiles=tiles, spacing=spacing, slivers=tuple(sorted(slivers)),
                    tile_spacing=None if tile_spacing == spacing else float(tile_spacing))


def cell_keys(points: np.ndarray, origin: np.ndarray, side: float) -> np.ndarray:
    """int64 [P]: one key per point, of the cube of ``side`` from ``origin`` that holds it
    (``key_cell`` undoes it); column by column, no [P, 3] temporaries."""
    key = np.zeros(len(points), dtype=np.int64)
    for axis in range(3):
        key = pack_key(key, np.floor((points[:, axis] - origin[axis]) / side).astype(np.int64))
    return key


def pack_key(key: np.ndarray, index: np.ndarray) -> np.ndarray:
    """``key`` with the next axis's cell ``index`` appended (x first, so keys sort as cells
    do in lattice order)."""
    return (key << KEY_BITS) | (index + (1 << (KEY_BITS - 1)))


def cells_keys(cells: np.ndarray) -> np.ndarray:
    """int64 [K]: the ``cell_keys`` key of each cube index [K, 3]."""
    key = np.zeros(len(cells), dtype=np.int64)
    for axis in range(3):
        key = pack_key(key, cells[:, axis])
    return key


def key_cell(keys: np.ndarray) -> np.ndarray:
    """int64 [K, 3]: the cube indices of ``cell_keys``' keys."""
    mask = (1 << KEY_BITS) - 1
    return np.stack([((keys >> (KEY_BITS * (2 - axis))) & mask) - (1 << (KEY_BITS - 1))
                     for axis in range(3)], axis=1)


MAX_CELL_TABLE = 1 << 24
"""Cubes in ``occupied_cells``' table of the cloud's box (16 MB); a box of more is sorted."""
CELL_CHUNK = 1 << 20
"""Points marked in the table at a time."""


def occupied_cells(points: np.ndarray, origin: np.ndarray, side: float) -> tuple[TileIndex, ...]:
    """The cubes of ``side`` from ``origin`` holding points, in lattice order: marked in a
    boolean table of the cubes over the points' box (no sort of a survey's millions of keys)
    when that box has at most ``MAX_CELL_TABLE`` cubes."""
    lo, hi = bounds(points)
    first = np.floor((lo - origin) / side).astype(np.int64)
    shape = np.floor((hi - origin) / side).astype(np.int64) - first + 1
    if int(np.prod(shape)) > MAX_CELL_TABLE:
        cells = key_cell(np.unique(cell_keys(points, origin, side)))
    else:
        table = np.zeros(int(np.prod(shape)), dtype=bool)
        for begin in range(0, len(points), CELL_CHUNK):
            flat = np.zeros(min(CELL_CHUNK, len(points) - begin), dtype=np.int64)
            for axis in range(3):  # as cell_keys: x first, so the table is in lattice order
                index = np.floor((points[begin:begin + CELL_CHUNK, axis] - origin[axis])
                                 / side).astype(np.int64) - first[axis]
                flat = flat * int(shape[axis]) + np.clip(index, 0, shape[axis] - 1)
            table[flat] = True
        cells = np.stack(np.unravel_index(np.flatnonzero(table), tuple(shape)), axis=1) + first
    return tuple(tuple(int(i) for i in cell) for cell in cells)


FACE_DIRECTIONS = np.concatenate([-np.eye(3, dtype=np.int64), np.eye(3, dtype=np.int64)])
"""The tile across each face of a core: its three low faces, then its three high ones."""


def sliver_tiles(points: np.ndarray, origin: np.ndarray, side: float,
                 share: float) -> set[TileIndex]:
    """The cores (of ``side`` from ``origin``) whose points all lie within ``share`` of a core
    of one and the same face, where the core across that face holds a point deeper than
    ``share`` from all of its faces. Empty for a cloud whose box has more than
    ``MAX_CELL_TABLE`` cores (its cores are found by sorting, not in a table)."""
    lo, hi = bounds(points)
    first = np.floor((lo - origin) / side).astype(np.int64)
    shape = np.floor((hi - origin) / side).astype(np.int64) - first + 1
    if share <= 0 or int(np.prod(shape)) > MAX_CELL_TABLE:
        return set()
    deep = np.zeros(int(np.prod(shape)), dtype=bool)
    near_face = np.zeros((int(np.prod(shape)), 6), dtype=bool)
    for begin in range(0, len(points), CELL_CHUNK):
        position = (points[begin:begin + CELL_CHUNK] - origin) / side
        index = np.floor(position)
        fraction = position - index
        index = np.clip(index.astype(np.int64) - first, 0, shape - 1)
        flat = np.ravel_multi_index(tuple(index.T), tuple(shape))
        to_faces = np.concatenate([fraction, 1.0 - fraction], axis=1)
        is_deep = to_faces.min(axis=1) > share
        deep[flat[is_deep]] = True
        near_face[flat[~is_deep], np.argmin(to_faces[~is_deep], axis=1)] = True
    slivers = set()
    for flat in np.flatnonzero(~deep & (near_face.sum(axis=1) == 1)):
        cell = np.array(np.unravel_index(flat, tuple(shape)))
        across = cell + FACE_DIRECTIONS[int(np.argmax(near_face[flat]))]
        if np.all((across >= 0) & (across < shape)) and deep[np.ravel_multi_index(
                tuple(across), tuple(shape))]:
            slivers.add(tuple(int(i) for i in cell + first))
    return slivers
