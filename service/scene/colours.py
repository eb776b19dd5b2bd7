"""A tiled mesh's colours, piece by piece: each vertex of a tile's piece blends the colours of
its nearest points among those in that tile's span, so no search ever spans a survey's millions
of points at once, and a piece is coloured wherever it is extracted (on any worker); the blend
is ``surfr.colour.blend``, as for an object. A memory-mapped ``.npy`` of colours (a survey's
wait on disk while its mesh is made) is mapped afresh for each piece's rows, so its pages are
never all mapped in at once."""
from __future__ import annotations

import time

import numpy as np
from scipy.spatial import cKDTree

from surfr.colour import COLOUR_NEIGHBOURS, blend
from surfr.scene.plan import TileIndex
from surfr.scene.tiles import TiledEncoding, narrow_rows

MAX_REACH = 16
"""Cores a sparse tile's colour search reaches out to before it searches every point."""


class PieceColours:
    """Colours the vertices of one tiled cloud's pieces from the input cloud's ``colours``
    (float 0..1, one row per input point, strays included: ``tiled.kept`` says which rows the
    tiles' points are); ``workers``: threads of the neighbour searches."""

    def __init__(self, tiled: TiledEncoding, colours: np.ndarray, workers: int = -1):
        self.tiled, self.colours, self.workers = tiled, colours, workers
        lo, hi = tiled.bounds()
        self.extent = float((hi - lo).max())
        self._source: np.ndarray | None = None  # input rows of the tiles' points, when needed
        self.seconds = 0.0  # spent colouring, here

    def release(self) -> None:
        """Let go of the input rows' index (a survey's: 80 MB) until the next piece."""
        self._source = None

    def source(self) -> np.ndarray | None:
        """The input row of each of the tiles' points (None: they are the input's rows)."""
        if self.tiled.kept is not None and self._source is None:
            self._source = narrow_rows(np.flatnonzero(self.tiled.kept))
        return self._source

    def __call__(self, tile: TileIndex, vertices: np.ndarray) -> np.ndarray:
        """uint8 [V, 3] colours of input-frame ``vertices`` of ``tile``'s piece. A tile whose
        surroundings hold fewer points than a vertex blends looks further out."""
        start = time.perf_counter()
        try:
            return self._colours(tile, vertices)
        finally:
            self.seconds += time.perf_counter() - start

    def _colours(self, tile: TileIndex, vertices: np.ndarray) -> np.ndarray:
        tiled = self.tiled
        points = tiled.local_points  # relative to plan.origin
        k = min(COLOUR_NEIGHBOURS, len(points))
        if len(vertices) == 0:
            return np.zeros((0, 3), dtype=np.uint8)
        near, reach = tiled.span_rows(tile), 1  # the core and its margin: a few spacings
        while len(near) < k and reach < MAX_REACH:
            reach *= 2
            near = tiled.rows_around(tile, reach)
        if len(near) < k:
            near = np.arange(len(points))
        # the core's corner: a frame near the points
        centre = tiled.plan.origin + np.asarray(tile) * tiled.plan.core_side
        # unbalanced: built in two thirds of the time, the same neighbours
        distances, index = cKDTree(points[near] - (centre - tiled.plan.origin),
                                   balanced_tree=False).query(vertices - centre, k=k,
                                                              workers=self.workers)
        rows = near[index.reshape(len(vertices), k)]
        source = self.source()
        if source is not None:
            rows = source[rows]
        gathered = take_rows(self.colours, rows.reshape(-1)).reshape(len(vertices), k, 3)
        return blend(distances.reshape(len(vertices), k), gathered, self.extent)


def take_rows(colours: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """``colours[rows]`` as float32; from a memory-mapped ``.npy`` (``np.load(...,
    mmap_mode="r")``) through a mapping of its own, let go once the rows are read."""
    filename = getattr(colours, "filename", None)
    if not isinstance(colours, np.memmap) or filename is None:
        return np.asarray(colours)[rows].astype(np.float32, copy=False)
    mapped = np.memmap(filename, dtype=colours.dtype, mode="r", offset=colours.offset,
                       shape=colours.shape)
    try:
        return np.asarray(mapped[rows], dtype=np.float32)
    finally:
        del mapped
