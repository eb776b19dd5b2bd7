"""Open space: material the decoder put where the scan shows nothing, carved away.

A clean scan's surface passes through its points, so decoded solid that hangs in space far
from every point — a blob in a bore, a web between two legs, a sheet across a gap — is the
decoder guessing where it has no data. The space farther than a few point spacings from every
point and connected to the grid's border is open: the scanner could have looked through it.
Inside voxels within reach of it (up to ``open_space_approach`` voxels from the points) turn
outside, piece by piece, where the piece hangs in the open: it touches outside space more than
the solid it would be cut from (``open_space_contact_ratio``), and it is thin (no voxel deeper
than ``open_space_max_depth`` below the decoded surface). A gap in the scan lets open space
into a solid's interior; such a piece fails both tests and is kept.
"""
from __future__ import annotations

import logging

import numpy as np
from scipy import ndimage

from surfr.core.sampling import neighbour_spacing
from surfr.mesh.codes import is_below, one_voxel_code
from surfr.mesh.grid import Grid, nearest_voxel
from surfr.options import MeshOptions

log = logging.getLogger("surfr.meshing")

SPACING_SAMPLE = 20_000
"""Points the cloud's spacing is measured on (an order-independent sample)."""
SPACING_NEIGHBOUR = 4
"""The spacing is the median distance to this nearest neighbour."""
SCATTER_CHUNK = 1 << 15
"""Seeds whose balls are scattered at once (bounded temporaries)."""


def carve_open_space(grid: Grid, values: np.ndarray, points: np.ndarray,
                     options: MeshOptions) -> np.ndarray:
    """``values`` (a whole cloud's finest level: int8 codes or float32) with the inside voxels
    that hang in open space turned outside (+1 voxel); ``values`` itself when there are none or
    ``options.open_space_spacings`` is 0. A grid larger than ``open_space_max_side`` voxels a
    side is judged on every n-th voxel (its finer levels are interpolated: the decoder's blobs
    are no finer than that), and a fine voxel is carved with its judged voxel."""
    if options.open_space_spacings <= 0 or len(points) <= SPACING_NEIGHBOUR:
        return values
    inside = is_below(values, 0.0, grid.voxel, options.quantised_range)
    step = -(-max(values.shape) // options.open_space_max_side)
    judged = inside[::step, ::step, ::step]
    carved = open_space_pieces(Grid(grid.origin, grid.voxel * step, judged.shape), judged,
                               points, options)
    if not carved.any():
        return values
    if step > 1:
        for axis in range(3):
            carved = np.repeat(carved, step, axis=axis)
        # voxel i·step + j takes judged voxel i (up to step − 1 fine voxels off it); only what
        # the fine level calls inside is carved
        carved = carved[:values.shape[0], :values.shape[1], :values.shape[2]] & inside
    log.debug("open space: %d inside voxels carved", int(carved.sum()))
    out = values.copy()
    out[carved] = (one_voxel_code(options.quantised_range) if values.dtype == np.int8
                   else np.float32(grid.voxel))
    return out


def open_space_pieces(grid: Grid, inside: np.ndarray, points: np.ndarray,
                      options: MeshOptions) -> np.ndarray:
    """Boolean grid: the ``inside`` voxels to carve. Open space is the space farther than
    ``open_space_reach`` from every point and connected to the border; the candidates are the
    inside voxels in it or within ``open_space_approach`` voxels of the points' side of it; a
    face-connected piece of them is carved when it hangs in the open (``hanging_pieces``)."""
    reach = open_space_reach(grid, points, options)
    open_space = border_connected(~ball_dilation(nearest_voxel(grid, points), reach,
                                                 inside.shape))
    edge = open_space & ~ndimage.binary_erosion(open_space)
    candidates = inside & (open_space | ball_dilation(
        np.argwhere(edge), reach - options.open_space_approach, inside.shape))
    return hanging_pieces(candidates, inside, options)


def open_space_reach(grid: Grid, points: np.ndarray, options: MeshOptions) -> float:
    """Voxels from the nearest point beyond which space is open: ``open_space_spacings`` times
    the cloud's point spacing, at least ``open_space_min_reach``."""
    spacing = neighbour_spacing(points, SPACING_NEIGHBOUR, SPACING_SAMPLE)[0] / grid.voxel
    return max(options.open_space_min_reach, options.open_space_spacings * spacing)


def ball_offsets(radius: float) -> np.ndarray:
    """Integer offsets [N, 3] within Euclidean ``radius`` (voxels) of a voxel."""
    r = int(np.floor(radius))
    axis = np.arange(-r, r + 1)
    offsets = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(-1, 3)
    return offsets[np.sum(offsets ** 2, axis=1) <= radius ** 2]


def ball_dilation(seeds: np.ndarray, radius: float, shape: tuple[int, ...]) -> np.ndarray:
    """Boolean grid of ``shape``: the voxels within ``radius`` of any seed voxel (integer
    coordinates [S, 3], which may lie outside the grid). Each seed's ball is scattered into a
    grid padded by twice the radius; only seeds whose ball can reach the grid count (a seed
    given twice is scattered twice, which costs less than finding the repeats)."""
    radius = max(float(radius), 0.0)
    pad = int(np.ceil(radius))
    padded = np.array(shape) + 4 * pad
    seeds = np.asarray(seeds, np.int64).reshape(-1, 3) + 2 * pad
    seeds = seeds[np.all((seeds >= pad) & (seeds < padded - pad), axis=1)]
    strides = np.array([padded[1] * padded[2], padded[2], 1])
    flat_offsets = ball_offsets(radius) @ strides
    grown = np.zeros(int(np.prod(padded)), dtype=bool)
    for first in range(0, len(seeds), SCATTER_CHUNK):
        flat = (seeds[first:first + SCATTER_CHUNK] @ strides)[:, None] + flat_offsets
        grown[flat.ravel()] = True
    inner = tuple(slice(2 * pad, 2 * pad + n) for n in shape)
    return grown.reshape(padded)[inner]


def border_connected(space: np.ndarray) -> np.ndarray:
    """The voxels of ``space`` connected (by faces) to the grid's border through ``space``."""
    labels, count = ndimage.label(space)
    if not count:
        return space
    on_border = np.zeros(count + 1, dtype=bool)
    for axis in range(3):
        for end in (0, -1):
            on_border[np.take(labels, end, axis=axis)] = True
    on_border[0] = False
    return on_border[labels]


def hanging_pieces(candidates: np.ndarray, inside: np.ndarray,
                   options: MeshOptions) -> np.ndarray:
    """The face-connected pieces of ``candidates`` that touch outside voxels on at least
    1 / ``open_space_contact_ratio`` as many faces as the inside voxels they are cut from, and
    lie nowhere deeper than ``open_space_max_depth`` of the grid's largest side below the
    decoded surface."""
    labels, count = ndimage.label(candidates)
    if not count:
        return candidates
    to_outside = np.zeros(count + 1)
    to_solid = np.zeros(count + 1)
    solid = inside & ~candidates
    for axis in range(3):
        lower = tuple(slice(None, -1) if a == axis else slice(None) for a in range(3))
        upper = tuple(slice(1, None) if a == axis else slice(None) for a in range(3))
        for here, there in ((lower, upper), (upper, lower)):
            piece = labels[here]
            to_outside += np.bincount(piece[(piece > 0) & ~inside[there]], minlength=count + 1)
            to_solid += np.bincount(piece[(piece > 0) & solid[there]], minlength=count + 1)
    hanging = to_solid <= options.open_space_contact_ratio * to_outside
    hanging[0] = False
    if not hanging.any():  # the depth transforms are the costly part; most clouds stop here
        return np.zeros_like(candidates)
    max_depth = options.open_space_max_depth * max(inside.shape)
    # the mean of the taxicab and chessboard distances: within 15 % of Euclid's, and fast
    depth = 0.5 * (ndimage.distance_transform_cdt(inside, metric="taxicab")
                   + ndimage.distance_transform_cdt(inside, metric="chessboard"))
    hanging[np.unique(labels[(labels > 0) & (depth > max_depth)])] = False
    return hanging[labels]
