"""A tiled mesh's pieces: the faces of the cells each tile's core holds, extracted from the
refined levels of the tile and its neighbours, coloured (when the cloud has colours) and joined
into one mesh by their lattice edges. A piece depends on the levels alone, so pieces are
extracted in any order, on any worker (``surfr.api.tile_work``), and travel as bytes."""
from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np

from surfr.mesh.extract import marching_cubes_indexed
from surfr.mesh.trim import used_vertices
from surfr.options import MeshOptions
from surfr.scene.levels import TileLevel
from surfr.scene.plan import TileIndex, TilePlan

KEY_BITS = 20
"""Bits per axis of a lattice edge's key: a million voxels along each axis."""

ExtractRound = Callable[[list[TileIndex]], dict[TileIndex, bytes]]
"""Extracts the pieces of the given tiles (``extract_piece`` each, here or on other workers):
each as ``piece_bytes``."""

VertexColours = Callable[[TileIndex, np.ndarray], np.ndarray]
"""uint8 [V, 3] colours of a tile's piece's input-frame vertices (``PieceColours``)."""


@dataclass(frozen=True)
class MeshPiece:
    """One tile's faces: vertices as global lattice coordinates (float64 [V, 3], voxels from
    the plan's origin, only those the faces use), faces [F, 3] and, for a coloured cloud, the
    vertices' uint8 colours [V, 3]."""

    coordinates: np.ndarray
    faces: np.ndarray
    colours: np.ndarray | None = None


def piece_bytes(piece: MeshPiece) -> bytes:
    """A piece as bytes: vertex and face counts, whether it has colours, then the arrays."""
    coloured = piece.colours is not None
    head = np.array([len(piece.coordinates), len(piece.faces), int(coloured)], np.int64)
    parts = [head.tobytes(), np.ascontiguousarray(piece.coordinates, np.float64).tobytes(),
             np.ascontiguousarray(piece.faces, np.int32).tobytes()]
    if coloured:
        parts.append(np.ascontiguousarray(piece.colours, np.uint8).tobytes())
    return b"".join(parts)


def piece_from_bytes(data: bytes) -> MeshPiece:
    """What :func:`piece_bytes` wrote."""
    vertices, faces, coloured = (int(i) for i in np.frombuffer(data[:24], np.int64))
    at = 24
    coordinates = np.frombuffer(data, np.float64, 3 * vertices, at).reshape(vertices, 3)
    at += 24 * vertices
    face_array = np.frombuffer(data, np.int32, 3 * faces, at).reshape(faces, 3)
    at += 12 * faces
    colours = (np.frombuffer(data, np.uint8, 3 * vertices, at).reshape(vertices, 3)
               if coloured else None)
    return MeshPiece(coordinates, face_array, colours)


def overlaps(level: TileLevel, tile: TileIndex, cores: int):
    """For each tile next to ``tile``: it and the slices of ``level``'s grid its core holds."""
    lo, hi = level.box()
    for offset in np.ndindex(3, 3, 3):
        other = tuple(int(i) + d - 1 for i, d in zip(tile, offset))
        if other == tile:
            continue
        core_lo = np.asarray(other) * cores
        a, b = np.maximum(lo, core_lo), np.minimum(hi, core_lo + cores - 1)
        if np.all(a <= b):
            yield other, a, b


def take_owners_values(levels: Mapping[TileIndex, TileLevel], tile: TileIndex, cores: int,
                       planned: frozenset[TileIndex] = frozenset()) -> np.ndarray:
    """``tile``'s values with every voxel given the one value all grids that hold it use: a
    voxel of a planned core (one with points of its own: ``planned``) takes that tile's value; a
    voxel of any other core takes the value of the nearest planned tile whose grid holds it
    (first in lattice order on a tie), and only where none does the value of the tile whose core
    holds it. A tile without points of its own, refined because the surface ran into it, sees a
    wall in its margin from behind; its values past a planned tile's core had taken the wall
    away. (Empty ``planned``: every voxel takes its core's tile's value.)"""
    level = levels[tile]
    values = level.values.copy()
    lo, _ = level.box()
    claimed = np.zeros(values.shape, dtype=bool)
    if planned:
        claimed = claim_values(levels, tile, cores, planned, values)
    for owner, a, b in overlaps(level, tile, cores):
        if owner not in levels:
            continue
        source, source_lo = levels[owner].values, levels[owner].first
        here = tuple(slice(i - j, k - j + 1) for i, j, k in zip(a, lo, b))
        there = tuple(slice(i - j, k - j + 1) for i, j, k in zip(a, source_lo, b))
        keep = claimed[here]
        values[here] = np.where(keep, values[here], source[there])
    return values


def claim_values(levels: Mapping[TileIndex, TileLevel], tile: TileIndex, cores: int,
                 planned: frozenset[TileIndex], values: np.ndarray) -> np.ndarray:
    """Writes into ``values`` (``tile``'s grid) the planned tiles' values for the voxels of
    cores without points of their own that a planned tile's grid holds (the nearest such
    tile's); the boolean mask of the voxels so set, or kept as ``tile``'s own."""
    level = levels[tile]
    lo, hi = level.box()
    claimed = np.zeros(values.shape, dtype=bool)
    best = np.full(values.shape, np.iinfo(np.int64).max, dtype=np.int64)
    grid_index = [np.arange(l, h + 1) for l, h in zip(lo, hi)]
    core_of = [np.floor_divide(index, cores) for index in grid_index]
    unplanned = np.ones(values.shape, dtype=bool)
    for other in {tuple(int(i) + d - 1 for i, d in zip(tile, offset))
                  for offset in np.ndindex(3, 3, 3)} & planned:
        inside = np.ix_(*[core == o for core, o in zip(core_of, other)])
        unplanned[inside] = False
    if not unplanned.any():
        return claimed
    candidates = sorted(t for t in (tuple(int(i) + d - 2 for i, d in zip(tile, offset))
                                    for offset in np.ndindex(5, 5, 5))
                        if t in planned and t in levels)
    for candidate in candidates:  # lattice order: a later tile wins only when nearer
        c_lo, c_hi = levels[candidate].box()
        a, b = np.maximum(lo, c_lo), np.minimum(hi, c_hi)
        if np.any(a > b):
            continue
        here = tuple(slice(i - j, k - j + 1) for i, j, k in zip(a, lo, b))
        core_lo = np.asarray(candidate) * cores
        distance = np.zeros(tuple(b - a + 1), dtype=np.int64)
        for axis in range(3):
            index = np.arange(a[axis], b[axis] + 1)
            gap = np.maximum(np.maximum(core_lo[axis] - index, index - core_lo[axis] - cores + 1),
                             0)
            distance = np.maximum(distance, gap.reshape([-1 if i == axis else 1
                                                         for i in range(3)]))
        take = unplanned[here] & (distance < best[here])
        if not take.any():
            continue
        best[here] = np.where(take, distance, best[here])
        there = tuple(slice(i - j, k - j + 1) for i, j, k in zip(a, levels[candidate].first, b))
        values[here] = np.where(take, levels[candidate].values[there], values[here])
        claimed[here] |= take
    return claimed


def extract_piece(levels: Mapping[TileIndex, TileLevel], tile: TileIndex, plan: TilePlan,
                  resolution: int, options: MeshOptions,
                  colour: VertexColours | None = None) -> MeshPiece:
    """The faces of the cells whose lower corner ``tile``'s core holds, with the vertices they
    use, coloured by ``colour`` (if any)."""
    cores = plan.core_voxels(resolution)
    level = levels[tile]
    values = take_owners_values(levels, tile, cores, plan.planned)
    coordinates, faces = marching_cubes_indexed(level.grid, values, 0.0, options)
    coordinates = coordinates + level.first
    cells = np.floor(coordinates[faces].mean(axis=1)).astype(np.int64)
    owned = np.all(np.floor_divide(cells, cores) == np.asarray(tile), axis=1)
    coordinates, faces = used_vertices(coordinates, faces[owned])
    colours = None if colour is None else colour(
        tile, plan.origin + coordinates * plan.voxel(resolution))
    return MeshPiece(coordinates, faces, colours)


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


def join_pieces(pieces: list[MeshPiece], plan: TilePlan, resolution: int
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """One mesh of the tiles' pieces (in lattice order): vertices on the same lattice edge are
    one vertex (their values, and so their places, are the same in both tiles), coloured as the
    first piece holding it coloured it; input-frame float64 vertices, faces, colours or None."""
    kept = [p for p in pieces if len(p.faces)]
    if not kept:
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64), None
    offsets = np.cumsum([0] + [len(p.coordinates) for p in kept])
    coordinates = np.concatenate([p.coordinates for p in kept])
    faces = np.concatenate([p.faces.astype(np.int64) + offset
                            for p, offset in zip(kept, offsets)])
    _, first, inverse = np.unique(edge_keys(coordinates), return_index=True,
                                  return_inverse=True)
    vertices = plan.origin + coordinates[first] * plan.voxel(resolution)
    colours = None
    if all(p.colours is not None for p in kept):
        colours = np.concatenate([p.colours for p in kept])[first]
    return vertices, inverse.reshape(-1)[faces], colours
