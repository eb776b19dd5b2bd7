"""From SDF samples near the points to a mesh: the grid, sign propagation and marching cubes.

DESIGN.md §5 (after Points2Surf's ``sdf.py``). Everything here works in the *model frame* (see
``service.features``) on a regular grid of sample points ("voxels"); the engine evaluates the
decoder at the voxels this module selects, and maps the mesh back to the input frame.

Only the voxels near the input points are evaluated (the surface passes through the points); every
other voxel gets a sign from its evaluated neighbours and a magnitude of one voxel, so marching
cubes places triangles only at evaluated zero crossings, or halfway between two unknown voxels
where the propagated signs meet.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from skimage import measure

from service.errors import InputError

MIN_RESOLUTION = 32
MAX_RESOLUTION = 512

PADDING = 3
"""Voxels added beyond the cloud's bounding box on every side. A point's voxel is its nearest
sample (≤ 0.5 voxel away) and the evaluated band reaches one voxel further, so with 3 voxels the
grid border is never evaluated: it is outside, as sign propagation assumes."""

REGION_MARGIN = 0.05
"""A region is clipped to the cloud's bounding box grown by this share of its largest side on
each side: beyond it the network has seen nothing (the model cube is only 5% larger)."""

SIGN_FILTER_SIZE = 5
SIGN_FILTER_THRESHOLD = 13
"""Points2Surf's sign propagation: an unknown voxel takes the sign of the 5³ box sum of the signs
around it when that sum's magnitude is at least 13 (of 125)."""

FAR_FIELD_FACTOR = 2
"""Voxels per side of the coarse cells in which the far field's nearest seed is found."""


@dataclass(frozen=True)
class Grid:
    """A regular grid of sample points in the model frame.

    Voxel ``(i, j, k)`` sits at ``origin + (i, j, k) * voxel``; ``shape`` counts samples per axis.
    """

    origin: np.ndarray
    voxel: float
    shape: tuple[int, int, int]

    @property
    def size(self) -> int:
        return int(np.prod(self.shape))

    def positions(self, flat_index: np.ndarray) -> np.ndarray:
        """Model-frame float32 positions [M, 3] of voxels given by row-major flat indices."""
        ijk = np.stack(np.unravel_index(flat_index, self.shape), axis=1)
        return (self.origin + ijk * self.voxel).astype(np.float32)


def check_resolution(resolution: object) -> int:
    """The resolution as an int, or InputError when it is not an integer in 32..512."""
    if isinstance(resolution, bool) or not isinstance(resolution, (int, np.integer)):
        raise InputError(f"resolution must be an integer from {MIN_RESOLUTION} to "
                         f"{MAX_RESOLUTION}, got {resolution!r}")
    if not MIN_RESOLUTION <= resolution <= MAX_RESOLUTION:
        raise InputError(f"resolution must be from {MIN_RESOLUTION} to {MAX_RESOLUTION} voxels "
                         f"along the largest side, got {resolution}")
    return int(resolution)


def _centred_grid(lo: np.ndarray, hi: np.ndarray, resolution: int, padding: int,
                  cover: bool) -> Grid:
    """A grid of voxel size largest-side/resolution centred on the box [lo, hi].

    ``cover`` rounds the sample count up (the grid covers the box) instead of down (the grid stays
    inside it); the 1e-6 tolerance keeps an exact multiple of the voxel from gaining a sample
    through float rounding, so that clouds equal up to scale and shift get the same grid.
    """
    extent = hi - lo
    voxel = float(extent.max()) / resolution
    steps = extent / voxel
    steps = np.ceil(steps - 1e-6) if cover else np.floor(steps + 1e-6)
    counts = np.maximum(steps.astype(np.int64), 1) + 1 + 2 * padding
    origin = (lo + hi) / 2.0 - (counts - 1) / 2.0 * voxel
    return Grid(origin=origin, voxel=voxel, shape=tuple(int(c) for c in counts))


def cloud_grid(points: np.ndarray, resolution: int) -> Grid:
    """The grid over the whole cloud: ``resolution`` voxels along the largest side of its bounding
    box plus ``PADDING`` voxels on every side. ``points`` are model-frame [P, 3]."""
    points = np.asarray(points, dtype=np.float64)
    return _centred_grid(points.min(axis=0), points.max(axis=0), resolution, PADDING, cover=True)


def region_grid(points: np.ndarray, region_lo: np.ndarray, region_hi: np.ndarray,
                resolution: int) -> Grid:
    """The grid of a region (model frame), ``resolution`` voxels along its largest side.

    The region is first clipped to the cloud's bounding box grown by ``REGION_MARGIN``; the grid
    stays inside the clipped region (no padding). Raises InputError when the region does not
    overlap the cloud or contains none of its points.
    """
    points = np.asarray(points, dtype=np.float64)
    lo_cloud, hi_cloud = points.min(axis=0), points.max(axis=0)
    margin = REGION_MARGIN * float((hi_cloud - lo_cloud).max())
    lo = np.maximum(region_lo, lo_cloud - margin)
    hi = np.minimum(region_hi, hi_cloud + margin)
    if np.any(hi <= lo):
        raise InputError("the region lies outside the cloud's bounding box: give a box that "
                         "overlaps the cloud")
    inside = np.all((points >= lo) & (points <= hi), axis=1)
    if not inside.any():
        raise InputError("the region contains none of the cloud's points, so it has no surface "
                         "to mesh: give a box around part of the cloud")
    return _centred_grid(lo, hi, resolution, 0, cover=False)


def near_voxels(grid: Grid, points: np.ndarray) -> np.ndarray:
    """Boolean grid of the voxels to evaluate: each point's nearest voxel, dilated by a 3³ box.

    Points outside the grid contribute the dilated voxels that fall inside it. ``points`` are
    model-frame [P, 3]. Works on the points (27 scatters of P voxels) rather than dilating the
    whole grid, which would touch every voxel.
    """
    shape = np.array(grid.shape)
    nearest = np.rint((np.asarray(points, dtype=np.float64) - grid.origin) / grid.voxel)
    nearest = nearest[np.all((nearest >= -1) & (nearest <= shape), axis=1)].astype(np.int64)
    known = np.zeros(grid.shape, dtype=bool)
    for offset in np.stack(np.meshgrid(*[(-1, 0, 1)] * 3, indexing="ij"), -1).reshape(-1, 3):
        voxel = nearest + offset
        voxel = voxel[np.all((voxel >= 0) & (voxel < shape), axis=1)]
        known[voxel[:, 0], voxel[:, 1], voxel[:, 2]] = True
    return known


def propagate_signs(known: np.ndarray, known_sign: np.ndarray, border_outside: bool) -> np.ndarray:
    """Inside (-1) / outside (+1) for every voxel, from the signs of the evaluated voxels.

    ``known`` is the boolean grid of evaluated voxels and ``known_sign`` an int8 grid holding their
    signs (±1; anything elsewhere). ``border_outside`` makes the grid's border outside (the whole
    cloud's grid; not a region's, whose border may cut through the solid).

    Points2Surf repeats its 5³ box filter (take the sign where |sum| ≥ 13) until nothing changes:
    fronts start at the evaluated band and the border and advance two voxels per pass, so each
    voxel ends with the sign of the front that reaches it first, i.e. of its nearest assigned
    voxel. This computes the same thing without the passes (≈ N/4 full-grid filters, seconds at
    N = 128): one pass of the filter assigns the ring within two voxels of the band exactly as
    Points2Surf's first pass does, and every voxel beyond the ring takes the sign of its nearest
    assigned voxel, found by one Euclidean distance transform on cells of ``FAR_FIELD_FACTOR``³
    voxels (each cell carrying the majority sign of the ring voxels in it; the ring is two voxels
    deep and the band at least three, so a cell next to the band never holds both sides).

    Why not connected components of the unknown region (one sign per component, by vote): it is
    faster still, but scans leave holes in the band where no point was seen; a single hole joins
    the inside to the outside and the whole interior turns outside. Nearest-front signs, like
    Points2Surf's, close such a hole where the two fronts meet.
    """
    seed = np.where(known, known_sign, 0).astype(np.float32)
    if border_outside:
        border = np.ones(known.shape, dtype=bool)
        border[1:-1, 1:-1, 1:-1] = False
        seed[border] = 1.0
    else:
        border = np.zeros(known.shape, dtype=bool)
    box_mean = ndimage.uniform_filter(seed, size=SIGN_FILTER_SIZE, mode="constant", cval=0.0)
    threshold = SIGN_FILTER_THRESHOLD / SIGN_FILTER_SIZE ** 3 - 1e-6
    ring = ~known & ~border & (np.abs(box_mean) >= threshold)
    sign = np.where(box_mean >= 0, 1, -1).astype(np.int8)
    sign[known | border] = np.where(seed[known | border] >= 0, 1, -1)
    assigned = known | border | ring

    far_sign = _nearest_cell_sign(assigned, np.where(ring | border, sign, 0), FAR_FIELD_FACTOR)
    return np.where(assigned, sign, far_sign).astype(np.int8)


def _nearest_cell_sign(assigned: np.ndarray, front_sign: np.ndarray, factor: int) -> np.ndarray:
    """Sign of the nearest cell holding front voxels, per voxel (cells of ``factor``³ voxels).

    ``front_sign`` is ±1 on the front (the outermost assigned voxels) and 0 elsewhere; a cell's
    sign is the sign of the sum over its front voxels (ties outside). Voxels in cells without any
    assigned voxel reached nowhere: every voxel is outside when nothing is assigned at all.
    """
    shape = np.array(assigned.shape)
    cells = -(-shape // factor)
    padded = np.zeros(cells * factor, dtype=np.int32)
    padded[:shape[0], :shape[1], :shape[2]] = front_sign
    blocks = padded.reshape(cells[0], factor, cells[1], factor, cells[2], factor)
    votes = blocks.sum(axis=(1, 3, 5))
    has_front = np.zeros(cells * factor, dtype=bool)
    has_front[:shape[0], :shape[1], :shape[2]] = front_sign != 0
    seeded = has_front.reshape(blocks.shape).any(axis=(1, 3, 5))
    if not seeded.any():
        return np.ones(assigned.shape, dtype=np.int8)
    cell_sign = np.where(votes >= 0, 1, -1).astype(np.int8)
    nearest = ndimage.distance_transform_edt(~seeded, return_distances=False, return_indices=True)
    cell_sign = cell_sign[tuple(nearest)]
    index = [np.arange(n) // factor for n in assigned.shape]
    return cell_sign[np.ix_(*index)]


def sdf_grid(grid: Grid, known: np.ndarray, known_sdf: np.ndarray, sign: np.ndarray) -> np.ndarray:
    """The float32 grid marching cubes runs on: the decoder's SDF where evaluated, ±one voxel
    (the propagated sign) elsewhere. ``known_sdf`` lists the evaluated values in row-major order
    of ``known``'s True voxels (model units)."""
    values = (sign * np.float32(grid.voxel)).astype(np.float32)
    values[known] = known_sdf
    return values


def marching_cubes(grid: Grid, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Triangles of the zero level of ``values`` (negative inside): model-frame float64 vertices
    [V, 3] and int64 faces [F, 3] wound counter-clockwise seen from outside (outward normals).

    scikit-image's default ``gradient_direction="descent"`` gives exactly that orientation for a
    field that is negative inside (the tests check the volume sign of closed meshes); degenerate
    triangles are dropped, vertices are shared between triangles. Without any sign change the
    mesh is empty.
    """
    if not (values.min() < 0.0 < values.max()):
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)
    vertices, faces, _, _ = measure.marching_cubes(values, level=0.0,
                                                   spacing=(grid.voxel,) * 3,
                                                   allow_degenerate=False)
    return vertices.astype(np.float64) + grid.origin, faces.astype(np.int64)
