"""The surface out of the finest level: marching cubes in blocks, at the level that passes near
the points."""
from __future__ import annotations

import logging

import numpy as np
from scipy import ndimage
from skimage import measure

from surfr.mesh.codes import as_model_units, is_below
from surfr.mesh.band import box_offsets, near_voxels
from surfr.mesh.grid import Grid, nearest_voxel
from surfr.options import MeshOptions

log = logging.getLogger("surfr.meshing")


def marching_cubes(grid: Grid, values: np.ndarray, level: float, options: MeshOptions
                   ) -> tuple[np.ndarray, np.ndarray]:
    """``marching_cubes_indexed``'s mesh with model-frame vertices."""
    positions, faces = marching_cubes_indexed(grid, values, level, options)
    return positions * grid.voxel + grid.origin, faces


def marching_cubes_indexed(grid: Grid, values: np.ndarray, level: float, options: MeshOptions
                           ) -> tuple[np.ndarray, np.ndarray]:
    """Triangles of the ``level`` set (model units) of ``values`` (negative inside; float32 or
    int8 codes): float64 vertices [V, 3] in grid index coordinates and int64 faces [F, 3] wound
    counter-clockwise seen from outside (outward normals).

    scikit-image's default ``gradient_direction="descent"`` gives exactly that orientation for a
    field that is negative inside (the tests check the volume sign of closed meshes); degenerate
    triangles are dropped. The grid is meshed in blocks of ``options.marching_block`` cubes that share
    their boundary planes, each made float32 on its own and skipped without a sign change, so
    no full-size float copy is ever made; a vertex on a shared plane lies on one grid edge in
    both blocks, and vertices are merged by that edge, so the mesh is one connected whole, as
    a single call would give. Without any sign change the mesh is empty.
    """
    vertex_parts, face_parts, keys, count = [], [], [], 0
    block_size = options.marching_block
    shape = np.array(values.shape)
    for first in np.ndindex(*[max(1, -(-(n - 1) // block_size)) for n in values.shape]):
        lo = np.array(first) * block_size
        hi = np.minimum(lo + block_size + 1, shape)
        block = as_model_units(values[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]], grid.voxel,
                               options.quantised_range) - level
        if block.ndim != 3 or min(block.shape) < 2 or not (block.min() < 0.0 < block.max()):
            continue
        # a value exactly at the level would put a vertex on a voxel, shared by several edges
        block[block == 0.0] = np.float32(1e-3 * grid.voxel)
        local, faces, _, _ = measure.marching_cubes(np.ascontiguousarray(block, np.float32),
                                                    level=0.0, allow_degenerate=False,
                                                    mask=crossed_cubes(block))
        position = local.astype(np.float64) + lo
        vertex_parts.append(position)
        face_parts.append(faces.astype(np.int64) + count)
        keys.append(edge_keys(position, values.shape, count))
        count += len(position)
    if not face_parts:
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)
    positions = np.concatenate(vertex_parts)
    # Only a vertex on a plane two blocks share can appear twice: merge those by their edge
    # key onto their first appearance; every vertex keeps the order of its first appearance.
    canonical = np.arange(len(positions))
    seam = np.flatnonzero(np.any((positions % block_size == 0) & (positions > 0), axis=1))
    _, first, inverse = np.unique(np.concatenate(keys)[seam], return_index=True,
                                  return_inverse=True)
    canonical[seam] = seam[first[inverse.reshape(-1)]]
    kept = canonical == np.arange(len(positions))
    new_index = np.cumsum(kept) - 1
    faces = new_index[canonical][np.concatenate(face_parts)]
    return positions[kept], faces


def crossed_cubes(block: np.ndarray) -> np.ndarray:
    """Boolean of ``block``'s shape: the cubes whose corners are not all on one side of 0, each
    marked at its upper corner (voxel ``ijk + 1``), as scikit-image's marching cubes reads its
    ``mask``. The other cubes hold no triangle; skipping them saves ~15 % of a block's time."""
    below = block < 0
    lower = below[:-1, :-1, :-1]
    crossed = np.zeros(lower.shape, dtype=bool)
    n0, n1, n2 = lower.shape
    for d0, d1, d2 in np.ndindex(2, 2, 2):
        if d0 or d1 or d2:
            crossed |= lower != below[d0:d0 + n0, d1:d1 + n1, d2:d2 + n2]
    mask = np.zeros(block.shape, dtype=bool)
    mask[1:, 1:, 1:] = crossed
    return mask


def edge_keys(position: np.ndarray, shape: tuple[int, ...], first_vertex: int) -> np.ndarray:
    """One int64 key per marching-cubes vertex (grid index coordinates [V, 3]): the grid edge it
    lies on (3 · the flat index of the edge's lower voxel + its axis), the same in every block
    that holds that edge. A vertex off the grid edges (scikit-image adds some inside ambiguous
    cubes, which belong to one block only) keeps a key of its own, below every edge key."""
    lower = np.floor(position)
    on_edge = (position - lower) != 0.0
    axis = np.argmax(on_edge, axis=1)
    lower = lower.astype(np.int64)
    key = 3 * np.ravel_multi_index(tuple(np.minimum(lower, np.array(shape) - 1).T), shape) + axis
    inside_cube = on_edge.sum(axis=1) != 1
    key[inside_cube] = -1 - (first_vertex + np.flatnonzero(inside_cube))
    return key


def point_coverage(grid: Grid, values: np.ndarray, points: np.ndarray, level: float,
                   options: MeshOptions, chunk: int = 65536) -> float:
    """Share of the ``points`` (model frame) inside ``grid`` whose nearest voxel has voxels on
    both sides of the ``level`` set (model units) within ``options.coverage_reach`` voxels: the
    points that a mesh of that level passes near. Points outside the grid (a region's) do not
    count; 0 when no point is inside. A share, so a bigger cloud is measured on every n-th point
    (at most ``options.coverage_max_points``, about ±0.5%): the same points on every call."""
    reach, max_points = options.coverage_reach, options.coverage_max_points
    shape = np.array(grid.shape)
    nearest = nearest_voxel(grid, points[::max(1, -(-len(points) // max_points))])
    nearest = nearest[np.all((nearest >= 0) & (nearest < shape), axis=1)].astype(np.int64)
    if not len(nearest):
        return 0.0
    offsets = box_offsets(reach)
    # boxes wholly inside the grid (always, for a whole cloud's padded grid) are flat offsets
    strides = np.array([shape[1] * shape[2], shape[2], 1])
    whole_boxes = bool(np.all(nearest >= reach) and np.all(nearest < shape - reach))
    flat_values = values.reshape(-1)
    covered = 0
    for first in range(0, len(nearest), chunk):
        part = nearest[first:first + chunk]
        if whole_boxes:
            flat = (part @ strides)[:, None] + offsets @ strides
        else:
            box = np.clip(part[:, None, :] + offsets, 0, shape - 1)
            flat = np.ravel_multi_index(tuple(np.moveaxis(box, -1, 0)), grid.shape)
        below = is_below(flat_values[flat], level, grid.voxel, options.quantised_range)
        covered += int(np.count_nonzero(below.any(axis=1) & ~below.all(axis=1)))
    return covered / len(nearest)


def covering_level(grid: Grid, values: np.ndarray, points: np.ndarray,
                   options: MeshOptions) -> float:
    """The level (voxels) to mesh at: 0, or one of ``options.coverage_levels`` when the zero
    level passes near fewer than ``min_point_coverage`` of the points and that level covers
    ``min_coverage_gain`` more (the decoder put a thin part's or a plate's inside slightly
    outside)."""
    base = point_coverage(grid, values, points, 0.0, options)
    if base >= options.min_point_coverage:
        return 0.0
    coverage = {level: point_coverage(grid, values, points, level * grid.voxel, options)
                for level in options.coverage_levels}
    best = max(options.coverage_levels, key=lambda level: (coverage[level], -level))
    if coverage[best] < base + options.min_coverage_gain:
        return 0.0
    log.info("the zero level passes near %.0f%% of the points, the %.1f-voxel level near %.0f%%: "
             "meshing that level", 100 * base, best, 100 * coverage[best])
    return best


MEDIAN_CHUNK = 1 << 18
"""Band voxels whose neighbourhoods are gathered at once (bounded temporaries at 512)."""

MEDIAN_FOOTPRINTS: dict[str, np.ndarray] = {
    "none": np.zeros((1, 3), dtype=np.int64),
    "cross": np.array([[0, 0, 0], [-1, 0, 0], [1, 0, 0], [0, -1, 0], [0, 1, 0], [0, 0, -1],
                       [0, 0, 1]]),
    "box": box_offsets(1)}
"""``MeshOptions.median_filter``'s neighbourhoods: the voxel alone (no filter), the voxel and
its six face neighbours, or its 3³ box."""


def median_near_surface(grid: Grid, values: np.ndarray, footprint: str,
                        options: MeshOptions, inside: np.ndarray | None = None) -> np.ndarray:
    """``values`` with each voxel whose 3³ box holds both signs replaced by the median over the
    ``footprint`` (``MEDIAN_FOOTPRINTS``) around it; int8 codes rise with their values, so the
    median code is the median's code. The decoder's noise leaves voxel-sized pits and bumps on
    flat faces and one-voxel tunnels and rods; a median over the cross removes them and keeps
    what four of its seven voxels agree on: a straight edge, a corner, a wall one voxel thick
    (the 3³ box's median also rounds edges and corners off and opens one-voxel walls). Voxels
    whose box holds one sign keep their value: they carry no surface. ``inside``: the values'
    signs, when the caller has them."""
    offsets = MEDIAN_FOOTPRINTS[footprint]
    if len(offsets) == 1:
        return values
    if inside is None:
        inside = is_below(values, 0.0, grid.voxel, options.quantised_range)
    band = (ndimage.maximum_filter(inside, 3, mode="nearest")
            & ~ndimage.minimum_filter(inside, 3, mode="nearest"))
    cells = np.argwhere(band)
    if not len(cells):
        return values
    shape = np.array(values.shape)
    flat_values, out = values.reshape(-1), values.copy()
    flat_out, middle = out.reshape(-1), len(offsets) // 2
    for first in range(0, len(cells), MEDIAN_CHUNK):
        part = cells[first:first + MEDIAN_CHUNK]
        around = np.clip(part[:, None, :] + offsets, 0, shape - 1)
        gathered = flat_values[np.ravel_multi_index(tuple(np.moveaxis(around, -1, 0)),
                                                    values.shape)]
        flat_out[np.ravel_multi_index(tuple(part.T), values.shape)] = np.partition(
            gathered, middle, axis=1)[:, middle]
    return out


def filtered_lattice(grid: Grid, values: np.ndarray, points: np.ndarray,
                     options: MeshOptions) -> np.ndarray:
    """``values`` after ``options.median_passes`` passes of ``median_near_surface``. An inside
    voxel a pass would turn outside keeps its value where it is part of something one voxel
    thin (outside on both sides along an axis) within a voxel of a point's nearest voxel: the
    points show the rod or blade is there (a sparse scan's thin parts), where a web between two
    parts has no points along it."""
    filtered, near = values, None
    inside = is_below(values, 0.0, grid.voxel, options.quantised_range)
    for _ in range(options.median_passes):
        out = median_near_surface(grid, filtered, options.median_filter, options, inside)
        if out is filtered:
            break
        after = is_below(out, 0.0, grid.voxel, options.quantised_range)
        eroded = inside & ~after
        if eroded.any():
            near = near_voxels(grid, points, 1) if near is None else near
            kept = eroded & one_voxel_thin(inside) & near
            out[kept] = filtered[kept]
            after |= kept
        filtered, inside = out, after
    return filtered


def one_voxel_thin(inside: np.ndarray) -> np.ndarray:
    """Boolean: the inside voxels whose two neighbours along some axis are both outside."""
    thin = np.zeros_like(inside)
    for axis in range(3):
        middle, lower, upper = ([slice(None)] * 3 for _ in range(3))
        middle[axis], lower[axis], upper[axis] = slice(1, -1), slice(None, -2), slice(2, None)
        thin[tuple(middle)] |= ~inside[tuple(lower)] & ~inside[tuple(upper)]
    return thin & inside


def extract_surface(grid: Grid, values: np.ndarray, points: np.ndarray, border_outside: bool,
                    options: MeshOptions) -> tuple[np.ndarray, np.ndarray]:
    """Model-frame vertices and faces of the finest level's ``values``, median-filtered near
    the surface (``filtered_lattice``; a part the filter removes whole is meshed from the
    values as they were): at the level that passes near the points (``covering_level``); a
    whole cloud whose zero level has no triangles (a part thinner than a voxel falls between the
    voxel centres) gives the shell ``options.thin_part_level`` voxels around the decoded surface
    instead of nothing."""
    filtered = filtered_lattice(grid, values, points, options)
    vertices, faces = extract_level(grid, filtered, points, border_outside, options)
    if len(faces) == 0 and filtered is not values:
        vertices, faces = extract_level(grid, values, points, border_outside, options)
    return vertices, faces


def extract_level(grid: Grid, values: np.ndarray, points: np.ndarray, border_outside: bool,
                  options: MeshOptions) -> tuple[np.ndarray, np.ndarray]:
    """``extract_surface`` of values as they are."""
    coverage_level = covering_level(grid, values, points, options)
    vertices, faces = marching_cubes(grid, values, coverage_level * grid.voxel, options)
    if len(faces) == 0 and border_outside and coverage_level == 0.0:
        vertices, faces = marching_cubes(grid, values, options.thin_part_level * grid.voxel,
                                         options)
    return vertices, faces
