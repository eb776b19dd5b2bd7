"""A tiled mesh's colours, tile by tile: each vertex blends the colours of its nearest points
among those in the span of the tile whose core holds it, so no search ever spans a survey's
millions of points at once; the blend is ``surfr.colour.blend``, as for an object. The colours
are read once, for the rows the vertices need, in file order when they are a memory-mapped
``.npy`` (a survey's colours wait on disk while its mesh is made)."""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from surfr.colour import COLOUR_NEIGHBOURS, blend
from surfr.scene.plan import cell_keys, key_cell
from surfr.scene.tiles import TiledEncoding, narrow_rows

MAX_REACH = 16
"""Cores a sparse tile's colour search reaches out to before it searches every point."""
READ_ROWS = 1 << 20
"""Rows of a memory-mapped colour file read at a time."""


def tiled_vertex_colours(vertices: np.ndarray, tiled: TiledEncoding, colours: np.ndarray,
                         workers: int = -1) -> np.ndarray:
    """uint8 [V, 3] colours of a tiled mesh's input-frame ``vertices`` from the input cloud's
    ``colours`` (float 0..1, one row per input point, strays included: ``tiled.kept`` says
    which rows the tiles' points are). A tile whose surroundings hold fewer points than a
    vertex blends looks further out."""
    neighbours, distances = nearest_inputs(vertices, tiled, workers)
    lo, hi = tiled.bounds()
    gathered = take_rows(colours, neighbours.reshape(-1)).reshape(len(vertices), -1, 3)
    return blend(distances, gathered, float((hi - lo).max()))


def nearest_inputs(vertices: np.ndarray, tiled: TiledEncoding, workers: int = -1
                   ) -> tuple[np.ndarray, np.ndarray]:
    """For each vertex its ``COLOUR_NEIGHBOURS`` nearest points among those around its owner
    tile: their input rows (int64 [V, k]) and distances (float64 [V, k])."""
    plan, points = tiled.plan, tiled.local_points  # relative to plan.origin
    k = min(COLOUR_NEIGHBOURS, len(points))
    source = None if tiled.kept is None else narrow_rows(np.flatnonzero(tiled.kept))
    neighbours = np.empty((len(vertices), k), dtype=np.int64)
    distances = np.empty((len(vertices), k), dtype=np.float64)
    vertices = vertices - plan.origin
    keys = cell_keys(vertices, np.zeros(3), plan.core_side)
    order = np.argsort(keys, kind="stable")
    owners, starts = np.unique(keys[order], return_index=True)
    ends = np.append(starts[1:], len(order))
    for owner, begin, end in zip(key_cell(owners), starts, ends):
        rows = order[begin:end]
        tile = tuple(int(i) for i in owner)
        near, reach = tiled.span_rows(tile), 1  # the core and its margin: a few spacings
        while len(near) < k and reach < MAX_REACH:
            reach *= 2
            near = tiled.rows_around(tile, reach)
        if len(near) < k:
            near = np.arange(len(points))
        centre = np.asarray(tile) * plan.core_side  # the core's corner: a frame near the points
        # unbalanced: built in two thirds of the time, the same neighbours
        found, index = cKDTree(points[near] - centre, balanced_tree=False).query(
            vertices[rows] - centre, k=k, workers=workers)
        index = near[index.reshape(len(rows), k)]
        neighbours[rows] = index if source is None else source[index]
        distances[rows] = found.reshape(len(rows), k)
    return neighbours, distances


def take_rows(colours: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """``colours[rows]`` as float32; from a memory-mapped ``.npy`` (``np.load(...,
    mmap_mode="r")``) read in file order, ``READ_ROWS`` at a time, so its pages are never all
    mapped in at once."""
    filename = getattr(colours, "filename", None)
    if not isinstance(colours, np.memmap) or filename is None:
        return np.asarray(colours)[rows].astype(np.float32, copy=False)
    width = int(np.prod(colours.shape[1:]))
    order = np.argsort(rows, kind="stable")
    wanted = rows[order]
    out = np.empty((len(rows),) + colours.shape[1:], dtype=np.float32)
    for begin in range(0, len(colours), READ_ROWS):
        lo, hi = np.searchsorted(wanted, [begin, begin + READ_ROWS])
        if lo == hi:
            continue
        count = min(READ_ROWS, len(colours) - begin)
        block = np.fromfile(filename, dtype=colours.dtype, count=count * width,
                            offset=colours.offset + begin * width * colours.dtype.itemsize
                            ).reshape((count,) + colours.shape[1:])
        out[order[lo:hi]] = block[wanted[lo:hi] - begin]
    return out
