"""Refined tile levels, kept compressed: a tile's finest level is int8 values on its grid (its
core and a ring), mostly one voxel's magnitude away from the surface, so zlib shrinks it about
twentyfold. A scene of hundreds of tiles is held as bytes; extraction expands the few levels it
is working near (the tiles of three planes of the tile grid), then lets them go."""
from __future__ import annotations

import zlib
from collections import OrderedDict
from collections.abc import Iterator, Mapping
from dataclasses import dataclass

import numpy as np

from surfr.mesh.grid import Grid, tile_levels
from surfr.options import MeshOptions
from surfr.scene.plan import TileIndex, TilePlan

SCENE_RING = 2
"""Voxels of context meshed beyond a tile's core on each side (one more above, where the core's
last cells end): sign propagation sees past the core's border."""


@dataclass(frozen=True)
class TileLevel:
    """A tile's finest level after refinement: its grid, its values, and the global lattice
    index of its voxel (0, 0, 0)."""

    grid: Grid
    values: np.ndarray
    first: np.ndarray

    def box(self) -> tuple[np.ndarray, np.ndarray]:
        """Global lattice indices of the grid's first and last voxel per axis."""
        return self.first, self.first + np.asarray(self.grid.shape) - 1


def tile_grid(plan: TilePlan, tile: TileIndex, resolution: int,
              options: MeshOptions) -> tuple[list[Grid], np.ndarray]:
    """The levels (finest first) of the tile's grid, its core and a ring of ``SCENE_RING``
    voxels (one more above, where the core's last cells end), and the global lattice index of
    the finest grid's voxel (0, 0, 0)."""
    cores = plan.core_voxels(resolution)
    first = np.full(3, -(cores // 2) - SCENE_RING)
    last = np.full(3, cores // 2 - 1 + SCENE_RING + 1)
    return (tile_levels(resolution, first, last, options),
            plan.centre_voxel(tile, resolution) + first)


def level_bytes(level: TileLevel) -> bytes:
    """A refined level as bytes: its first voxel's global index, its values' dtype, and the
    values zlib-compressed."""
    return (np.asarray(level.first, dtype=np.int64).tobytes()
            + level.values.dtype.str.encode().ljust(8)
            + zlib.compress(np.ascontiguousarray(level.values).tobytes(), 1))


def level_from_bytes(data: bytes, plan: TilePlan, tile: TileIndex, resolution: int,
                     options: MeshOptions) -> TileLevel:
    """What :func:`level_bytes` wrote, on the tile's own grid; ValueError for another grid's."""
    levels, first = tile_grid(plan, tile, resolution, options)
    if not np.array_equal(np.frombuffer(data[:24], dtype=np.int64), first):
        raise ValueError(f"tile {tile}'s stored level is of another grid")
    dtype = np.dtype(data[24:32].decode().strip())
    values = np.frombuffer(zlib.decompress(data[32:]), dtype=dtype).reshape(levels[0].shape)
    return TileLevel(levels[0], values.copy(), first)


class StoredLevels(Mapping):
    """Tile → TileLevel, held as :func:`level_bytes` and expanded when read; the ``keep`` most
    recently read stay expanded."""

    def __init__(self, plan: TilePlan, resolution: int, options: MeshOptions, keep: int):
        self.plan, self.resolution, self.options, self.keep = plan, resolution, options, keep
        self._stored: dict[TileIndex, bytes] = {}
        self._expanded: OrderedDict[TileIndex, TileLevel] = OrderedDict()

    def put(self, tile: TileIndex, data: bytes) -> None:
        self._stored[tile] = data
        self._expanded.pop(tile, None)

    def __getitem__(self, tile: TileIndex) -> TileLevel:
        level = self._expanded.get(tile)
        if level is None:
            level = level_from_bytes(self._stored[tile], self.plan, tile, self.resolution,
                                     self.options)
            self._expanded[tile] = level
            while len(self._expanded) > self.keep:
                self._expanded.popitem(last=False)
        else:
            self._expanded.move_to_end(tile)
        return level

    def __iter__(self) -> Iterator[TileIndex]:
        return iter(self._stored)

    def __len__(self) -> int:
        return len(self._stored)

    def __contains__(self, tile: object) -> bool:
        return tile in self._stored


def planes_of_tiles(plan: TilePlan) -> int:
    """Tiles in three neighbouring planes (along x) of the plan's tiles and the ring of
    neighbours they may reach, at most: what extraction in lattice order reads around the tile
    it is at."""
    reach = {tuple(int(i) + d - 1 for i, d in zip(tile, offset))
             for tile in plan.tiles for offset in np.ndindex(3, 3, 3)}
    per_plane: dict[int, int] = {}
    for tile in reach:
        per_plane[tile[0]] = per_plane.get(tile[0], 0) + 1
    return max(sum(per_plane.get(x + d, 0) for d in (-1, 0, 1)) for x in per_plane)
