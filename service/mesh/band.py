"""The band: the voxels near the points, where the decoder has data and meshing evaluates it;
and sets of voxels as flat indices or packed bits."""
from __future__ import annotations

import numpy as np

from surfr.mesh.grid import Grid, grid_neighbours, nearest_voxel


def box_offsets(reach: int) -> np.ndarray:
    """The (2·reach + 1)³ integer offsets [N, 3] of a box around a voxel."""
    offsets = np.arange(-reach, reach + 1)
    return np.stack(np.meshgrid(offsets, offsets, offsets, indexing="ij"), -1).reshape(-1, 3)


def near_voxels(grid: Grid, points: np.ndarray, reach: int = 1) -> np.ndarray:
    """Boolean grid of the voxels to evaluate: each point's nearest voxel, dilated by a 3³ box
    (a (2·reach + 1)³ box for another ``reach``).

    Points outside the grid contribute the dilated voxels that fall inside it. ``points`` are
    model-frame [P, 3]. Works on the points ((2·reach + 1)³ scatters of P voxels) rather than
    dilating the whole grid, which would touch every voxel.
    """
    known = np.zeros(grid.shape, dtype=bool)
    for flat in box_flat_indices(grid, points, reach):
        known.flat[flat] = True
    return known


def box_flat_indices(grid: Grid, points: np.ndarray, reach: int,
                     skip_border: bool = False) -> list[np.ndarray]:
    """Flat indices (with repeats, in parts) of the voxels of the (2·reach + 1)³ boxes around
    each point's nearest voxel that lie in the grid (not on its outermost layer when
    ``skip_border``). Boxes wholly inside (all of a whole cloud's, which is padded) are one sum
    of flat offsets; only boxes cut by the border are clipped offset by offset."""
    shape = np.array(grid.shape)
    low = 1 if skip_border else 0
    high = shape - 1 if skip_border else shape
    nearest = nearest_voxel(grid, points)
    nearest = nearest[np.all((nearest >= low - reach) & (nearest < high + reach), axis=1)]
    nearest = nearest.astype(np.int64)
    whole = np.all((nearest >= low + reach) & (nearest < high - reach), axis=1)
    strides = np.array([shape[1] * shape[2], shape[2], 1])
    offsets = box_offsets(reach)
    parts = [((nearest[whole] @ strides)[:, None] + offsets @ strides).reshape(-1)]
    cut = nearest[~whole]
    if len(cut):
        for offset in offsets:
            voxel = cut + offset
            voxel = voxel[np.all((voxel >= low) & (voxel < high), axis=1)]
            parts.append(voxel @ strides)
    return parts


DENSE_INDEX_VOXELS = 2 ** 25
"""Largest grid (voxels, so bytes of a boolean grid: 32 MiB; every grid up to 256)
``near_voxel_index`` builds as a boolean grid rather than packed bits."""


def near_voxel_index(grid: Grid, points: np.ndarray, reach: int = 1,
                     skip_border: bool = False) -> np.ndarray:
    """Sorted flat indices of ``near_voxels`` (each point's nearest voxel dilated by a
    (2·reach + 1)³ box), without the grid's outermost layer when ``skip_border``: the same set
    as the boolean grid, at the cost of the points instead of the grid. Up to
    ``DENSE_INDEX_VOXELS`` a boolean grid is the fastest way there (4–5× the packed bits' speed at
    64 and 128, 2× at 256); above it, packed bits (``VoxelSet``; 5× faster than ``np.unique`` at
    512) keep the memory an eighth."""
    parts = box_flat_indices(grid, points, reach, skip_border)
    if grid.size <= DENSE_INDEX_VOXELS:
        near_mask = np.zeros(grid.size, dtype=bool)
        for flat in parts:
            near_mask[flat] = True
        return np.flatnonzero(near_mask)
    near = VoxelSet(grid.shape)
    for flat in parts:
        near.add(flat)
    return near.indices()


class VoxelSet:
    """A set of a grid's voxels as packed bits: 1/8 of a boolean grid's memory, so a fine level
    holds little beside its float32 values."""

    def __init__(self, shape: tuple[int, ...], bits: np.ndarray | None = None):
        self.shape = tuple(shape)
        self.size = int(np.prod(self.shape))
        self.bits = np.zeros(-(-self.size // 8), np.uint8) if bits is None else bits

    @classmethod
    def from_dense(cls, mask: np.ndarray) -> VoxelSet:
        return cls(mask.shape, np.packbits(mask.reshape(-1)))

    def contains(self, flat: np.ndarray) -> np.ndarray:
        """Boolean [M]: whether each flat index is in the set."""
        flat = np.asarray(flat, dtype=np.int64)
        return ((self.bits[flat >> 3] >> (7 - (flat & 7)).astype(np.uint8)) & 1).astype(bool)

    def add(self, flat: np.ndarray) -> None:
        flat = np.asarray(flat, dtype=np.int64)
        np.bitwise_or.at(self.bits, flat >> 3, (1 << (7 - (flat & 7))).astype(np.uint8))

    def indices(self) -> np.ndarray:
        """Sorted int64 flat indices of the voxels in the set, from the nonzero bytes alone."""
        nonzero = np.flatnonzero(self.bits)
        byte, bit = np.nonzero(np.unpackbits(self.bits[nonzero]).reshape(-1, 8))
        return nonzero[byte].astype(np.int64) * 8 + bit

    def dense(self) -> np.ndarray:
        """The boolean grid."""
        return np.unpackbits(self.bits, count=self.size).reshape(self.shape).view(bool)

    def sum(self) -> int:
        return int(np.unpackbits(self.bits, count=self.size).sum())


def is_member(sorted_index: np.ndarray, flat: np.ndarray) -> np.ndarray:
    """Boolean [M]: whether each of ``flat`` is in the sorted array ``sorted_index``."""
    if not len(sorted_index):
        return np.zeros(len(flat), dtype=bool)
    position = np.minimum(np.searchsorted(sorted_index, flat), len(sorted_index) - 1)
    return sorted_index[position] == flat


def has_neighbour_of_other_sign(values: np.ndarray, index: np.ndarray) -> np.ndarray:
    """Boolean [M]: whether voxel ``index[m]`` has a 6-connected neighbour of the other sign
    (an end of an edge marching cubes puts a vertex on)."""
    flat_values = values.reshape(-1)
    inside = flat_values[index] < 0
    found = np.zeros(len(index), dtype=bool)
    for ok, flat in grid_neighbours(index, values.shape):
        found[ok] |= (flat_values[flat] < 0) != inside[ok]
    return found
