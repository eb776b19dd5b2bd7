"""The grids meshing samples the decoder on: one lattice through the model frame's origin, a
whole cloud's levels and a region's, coarse to fine."""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from surfr.core.features import MODEL_EXTENT, bounds
from surfr.errors import InputError
from surfr.model.lattice import KEY_RESOLUTION, key_resolution, pack_keys
from surfr.mesh.region import Region
from surfr.options import MeshOptions


Evaluate = Callable[["Grid", np.ndarray], np.ndarray]
"""What meshing asks of the decoder: the SDF (model units, negative inside) of a grid's voxels
given by row-major flat indices. ``surfr.model.lattice.CachedEvaluator`` answers from the cloud's
value cache first; ``at_positions`` adapts a plain function of model-frame positions."""


MIN_RESOLUTION = 32
MAX_RESOLUTION = 512
"""Resolutions (voxels along the largest side of the box meshed) a mesh may be asked at."""


@dataclass(frozen=True)
class Grid:
    """A regular grid of sample points in the model frame.

    Voxel ``(i, j, k)`` sits at ``origin + (i, j, k) * voxel``; ``shape`` counts samples per axis.
    A grid on the value lattice (``surfr.model.lattice``; every grid this module makes) also has
    ``family`` (its key resolution), ``start`` (lattice coordinates of voxel 0) and ``step``
    (lattice units per voxel): voxel ``ijk`` is lattice point ``start + ijk · step``, at
    ``(start + ijk · step) · MODEL_EXTENT / family`` exactly.
    """

    origin: np.ndarray
    voxel: float
    shape: tuple[int, int, int]
    family: int | None = None
    start: tuple[int, int, int] | None = None
    step: int = 0

    @property
    def size(self) -> int:
        return int(np.prod(self.shape))

    def _lattice_coordinates(self, flat_index: np.ndarray) -> np.ndarray:
        ijk = np.stack(np.unravel_index(flat_index, self.shape), axis=1).astype(np.int64)
        return np.asarray(self.start, dtype=np.int64) + ijk * self.step

    def positions(self, flat_index: np.ndarray) -> np.ndarray:
        """Model-frame float32 positions [M, 3] of voxels given by row-major flat indices."""
        if self.family is not None:
            unit = MODEL_EXTENT / self.family
            return (self._lattice_coordinates(flat_index) * unit).astype(np.float32)
        ijk = np.stack(np.unravel_index(flat_index, self.shape), axis=1)
        return (self.origin + ijk * self.voxel).astype(np.float32)

    def keys(self, flat_index: np.ndarray) -> np.ndarray:
        """int64 value-lattice keys of voxels given by flat indices (lattice grids only)."""
        if self.family is None:
            raise ValueError("this grid is not on the value lattice")
        return pack_keys(self._lattice_coordinates(flat_index))

    def index_range(self) -> tuple[np.ndarray, np.ndarray]:
        """Lattice indices (in voxels of this grid) of its first and last sample per axis."""
        first = np.asarray(self.start, dtype=np.int64) // self.step
        return first, first + np.asarray(self.shape) - 1


def at_positions(sdf: Callable[[np.ndarray], np.ndarray]) -> Evaluate:
    """An ``Evaluate`` that calls ``sdf`` on the model-frame positions of the voxels."""
    return lambda grid, flat_index: np.asarray(sdf(grid.positions(flat_index)),
                                               dtype=np.float32)


def check_resolution(resolution: object) -> int:
    """The resolution as an int, or InputError when it is not an integer in 32..512."""
    if isinstance(resolution, bool) or not isinstance(resolution, (int, np.integer)):
        raise InputError(f"resolution must be an integer from {MIN_RESOLUTION} to "
                         f"{MAX_RESOLUTION}, got {resolution!r}")
    if not MIN_RESOLUTION <= resolution <= MAX_RESOLUTION:
        raise InputError(f"resolution must be from {MIN_RESOLUTION} to {MAX_RESOLUTION} voxels "
                         f"along the largest side, got {resolution}")
    return int(resolution)


def lattice_grid(family: int, step: int, first: np.ndarray, last: np.ndarray) -> Grid:
    """The grid of lattice indices ``first``..``last`` (inclusive, per axis, in voxels of
    ``step`` lattice units) on the lattice of key resolution ``family``."""
    first = np.asarray(first, dtype=np.int64)
    last = np.maximum(np.asarray(last, dtype=np.int64), first + 1)
    voxel = step * MODEL_EXTENT / family
    return Grid(origin=first * voxel, voxel=voxel, shape=tuple(int(n) for n in last - first + 1),
                family=family, start=tuple(int(i) for i in first * step), step=step)


def _covering_indices(lo: np.ndarray, hi: np.ndarray, voxel: float) -> tuple[np.ndarray, np.ndarray]:
    """Lattice indices of the samples just covering [lo, hi]; the 1e-6 tolerance keeps an exact
    multiple of the voxel from gaining a sample through float rounding."""
    return (np.floor(lo / voxel + 1e-6).astype(np.int64),
            np.ceil(hi / voxel - 1e-6).astype(np.int64))


def lattice_resolution(grid: Grid) -> float:
    """Voxels of ``grid`` along the model frame's largest side (MODEL_EXTENT / voxel)."""
    return grid.family / grid.step


def _coarser_levels(grid: Grid, coarser, options: MeshOptions) -> list[Grid]:
    """``grid`` and its coarse-to-fine levels (each ``coarser(previous)``), finest first.

    By lattice resolution, the same for a whole cloud and a region: none below ``grid`` under
    ``coarse_to_fine_samples``, else down to the last level of at least ``base_samples``. So a region
    on the lattice of a whole-cloud mesh runs the same levels, and the signs its base level
    propagates match the whole cloud's away from the region's border.
    """
    levels = [grid]
    if lattice_resolution(grid) < options.coarse_to_fine_samples:
        return levels
    while lattice_resolution(coarse := coarser(levels[-1])) >= options.base_samples:
        levels.append(coarse)
    return levels


def cloud_levels(points: np.ndarray, resolution: int, options: MeshOptions) -> list[Grid]:
    """The grids that mesh the whole cloud at ``resolution``, finest first (``cloud_grid`` and
    its coarse-to-fine levels).

    The grid for resolution N has voxel MODEL_EXTENT / N (the model frame's largest side is
    MODEL_EXTENT) and covers the points' bounding box plus ``options.padding`` voxels on every side, on
    the lattice through the model frame's origin. Each coarser level is the grid for N/2 by the
    same rule (it covers the finer one), so a level depends on its resolution alone: meshing at
    2N evaluates N's levels exactly as meshing at N does, and reuses their cached values.
    """
    lo, hi = bounds(np.asarray(points, dtype=np.float64))
    family = key_resolution(resolution)

    def level(step: int) -> Grid:
        first, last = _covering_indices(lo, hi, step * MODEL_EXTENT / family)
        return lattice_grid(family, step, first - options.padding, last + options.padding)

    return _coarser_levels(level(family // resolution), lambda grid: level(2 * grid.step),
                           options)


def cloud_grid(points: np.ndarray, resolution: int, options: MeshOptions) -> Grid:
    """The grid over the whole cloud (model-frame points [P, 3]) at ``resolution``: voxel
    MODEL_EXTENT / resolution, ``options.padding`` voxels beyond the bounding box (``cloud_levels``)."""
    return cloud_levels(points, resolution, options)[0]


def region_lattice_resolution(extent: float, resolution: int) -> int:
    """The lattice a region of largest side ``extent`` (model units) asked at ``resolution`` is
    meshed on: resolution · 2^k, the member of the cloud's lattice family nearest (in log scale)
    to ``resolution`` voxels along the region, never coarser than the whole cloud's and at most
    KEY_RESOLUTION. A region inside a mesh already made at that lattice reuses its values."""
    doublings = max(0, int(np.round(np.log2(MODEL_EXTENT / extent))))
    lattice = resolution * 2 ** doublings
    while lattice > KEY_RESOLUTION and lattice % 2 == 0:
        lattice //= 2
    return lattice


def region_levels(points: np.ndarray, region_lo: np.ndarray, region_hi: np.ndarray,
                  resolution: int, options: MeshOptions) -> list[Grid]:
    """The grids that mesh a region (model frame), finest first.

    The region is first clipped to the cloud's bounding box grown by ``options.region_margin``; the
    finest grid is on the lattice of ``region_lattice_resolution`` and stays inside the clipped
    region (no padding); each coarser level is the grid of twice the voxel covering the finer.
    Raises InputError when the region does not overlap the cloud or contains none of its points.
    """
    points = np.asarray(points, dtype=np.float64)
    lo_cloud, hi_cloud = bounds(points)
    margin = options.region_margin * float((hi_cloud - lo_cloud).max())
    lo = np.maximum(region_lo, lo_cloud - margin)
    hi = np.minimum(region_hi, hi_cloud + margin)
    if np.any(hi <= lo):
        raise InputError("the region lies outside the cloud's bounding box: give a box that "
                         "overlaps the cloud")
    inside = np.all((points >= lo) & (points <= hi), axis=1)
    if not inside.any():
        raise InputError("the region contains none of the cloud's points, so it has no surface "
                         "to mesh: give a box around part of the cloud")
    lattice = region_lattice_resolution(float((hi - lo).max()), resolution)
    family = key_resolution(lattice)
    step = family // lattice
    voxel = step * MODEL_EXTENT / family
    first = np.ceil(lo / voxel - 1e-6).astype(np.int64)
    last = np.floor(hi / voxel + 1e-6).astype(np.int64)

    def coarser(grid: Grid) -> Grid:
        fine_first, fine_last = grid.index_range()
        return lattice_grid(family, 2 * grid.step, fine_first // 2, -(-fine_last // 2))

    return _coarser_levels(lattice_grid(family, step, first, last), coarser, options)


def region_grid(points: np.ndarray, region_lo: np.ndarray, region_hi: np.ndarray,
                resolution: int, options: MeshOptions) -> Grid:
    """The finest grid of ``region_levels``."""
    return region_levels(points, region_lo, region_hi, resolution, options)[0]


def nearest_voxel(grid: Grid, points: np.ndarray) -> np.ndarray:
    """Grid index coordinates [P, 3] (float64, rounded, possibly outside the grid) of the voxel
    nearest to each model-frame point."""
    return np.rint((np.asarray(points, dtype=np.float64) - grid.origin) / grid.voxel)


def coarse_offset(grid: Grid, coarse: Grid) -> np.ndarray:
    """Per axis, how many fine voxels ``coarse``'s voxel 0 lies before ``grid``'s voxel 0 (both
    on one lattice, ``coarse`` of twice the voxel and covering ``grid``)."""
    return (np.asarray(grid.start) - np.asarray(coarse.start)) // grid.step


def grid_neighbours(index: np.ndarray, shape: tuple[int, ...]):
    """For each of the 6 face neighbours (−1 and +1 along each axis): which of the flat voxel
    indices ``index`` (C order) have that neighbour inside the grid, and its flat indices."""
    strides = np.cumprod((1, *shape[:0:-1]))[::-1]  # (ny·nz, nz, 1)
    for axis in range(len(shape)):
        coordinate = (index // strides[axis]) % shape[axis]
        for step, edge in ((-1, 0), (1, shape[axis] - 1)):
            ok = coordinate != edge
            yield ok, index[ok] + step * int(strides[axis])


def border_mask(shape: tuple[int, ...]) -> np.ndarray:
    """Boolean grid of ``shape``, true on its outermost layer of voxels."""
    border = np.ones(shape, dtype=bool)
    border[1:-1, 1:-1, 1:-1] = False
    return border


def border_faces(shape: tuple[int, ...]) -> list[tuple[np.ndarray, ...]]:
    """Per face of a grid of ``shape``, the integer index arrays of its voxels (the border,
    without a full-size mask)."""
    faces = []
    for axis in range(3):
        for end in (0, shape[axis] - 1):
            others = [a for a in range(3) if a != axis]
            grids = np.meshgrid(*[np.arange(shape[a]) for a in others], indexing="ij")
            index = [None, None, None]
            index[axis] = np.full(grids[0].size, end)
            for a, g in zip(others, grids):
                index[a] = g.reshape(-1)
            faces.append(tuple(index))
    return faces


def mesh_levels(points: np.ndarray, normalisation, resolution: int, region: Region | None,
                options: MeshOptions) -> list[Grid]:
    """The levels (finest first) that mesh the whole cloud (model-frame ``points``) or
    ``region`` (input frame; mapped by the cloud's ``normalisation``) at ``resolution``."""
    if region is None:
        return cloud_levels(points, resolution, options)
    corners = normalisation.to_model(region.corners()).astype(np.float64)
    return region_levels(points, corners[0], corners[1], resolution, options)


def tile_levels(resolution: int, first: np.ndarray, last: np.ndarray,
                options: MeshOptions) -> list[Grid]:
    """The levels (finest first) of a tile's grid: lattice indices ``first``..``last`` of the
    lattice of ``resolution`` about the tile's model-frame origin, each coarser level the grid of
    twice the voxel covering the finer (as a region's)."""
    family = key_resolution(resolution)

    def coarser(grid: Grid) -> Grid:
        fine_first, fine_last = grid.index_range()
        return lattice_grid(family, 2 * grid.step, fine_first // 2, -(-fine_last // 2))

    return _coarser_levels(lattice_grid(family, family // resolution, first, last), coarser,
                           options)
