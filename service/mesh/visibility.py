"""Which voxels of a grid the scanner could have seen through: straight lines to the grid border
that pass no point.

A scan records surfaces that lines of sight reach, so space from which many straight lines run
to the open border without passing near any input point is empty space: outside. The decoder
sees only its cells' neighbourhoods, and between parts close to each other (legs side by side,
the inside of a concavity) it can call such space inside, which meshes as webs and sheets far
from every point. ``open_directions`` counts, per voxel, the grid directions (the 26 of a 3³
box) along which the voxel sees the border past a blocking set (the points' voxels dilated by
one: the coarse band, so that gaps between the points of a sparse scan do not let lines through).
"""
from __future__ import annotations

import itertools

import numpy as np

DIRECTIONS = tuple(d for d in itertools.product((-1, 0, 1), repeat=3) if any(d))
"""The 26 grid directions along which lines of sight are traced (steps of one voxel per axis)."""


def open_directions(blocked: np.ndarray) -> np.ndarray:
    """uint8 grid: for each voxel, how many of ``DIRECTIONS`` run from it to the grid border
    without entering a ``blocked`` voxel (the voxel itself not counted)."""
    blocked = np.asarray(blocked, dtype=bool)
    count = np.zeros(blocked.shape, dtype=np.uint8)
    for direction in DIRECTIONS:
        count += ~blocked_ahead(blocked, direction)
    return count


def blocked_ahead(blocked: np.ndarray, direction: tuple[int, int, int]) -> np.ndarray:
    """Boolean grid: a blocked voxel lies at v + t·direction for some t ≥ 1 inside the grid.

    One sweep over the slices across the first axis that ``direction`` moves along, from the
    far end back: a slice's answer is the next slice's (blocked or blocked ahead), shifted by
    the direction's step in the other two axes."""
    axis = next(i for i in range(3) if direction[i])
    others = [i for i in range(3) if i != axis]
    slices = np.moveaxis(blocked, axis, 0)
    ahead = np.zeros_like(slices)
    step = direction[axis]
    dy, dz = direction[others[0]], direction[others[1]]
    ny, nz = slices.shape[1:]
    target_y = slice(max(0, -dy), ny - max(0, dy))
    source_y = slice(max(0, dy), ny - max(0, -dy))
    target_z = slice(max(0, -dz), nz - max(0, dz))
    source_z = slice(max(0, dz), nz - max(0, -dz))
    order = range(len(slices) - 2, -1, -1) if step > 0 else range(1, len(slices))
    for x in order:
        nxt = x + step
        ahead[x][target_y, target_z] = (slices[nxt] | ahead[nxt])[source_y, source_z]
    return np.moveaxis(ahead, 0, axis)
