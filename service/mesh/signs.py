"""The coarsest level: the decoder evaluated on the band, signs propagated to every other voxel,
and lines of sight overruling the decoder where the scan shows empty space or a closed cavity."""
from __future__ import annotations

import numpy as np
from scipy import ndimage

from surfr.mesh.band import near_voxels
from surfr.mesh.grid import Evaluate, Grid, border_mask
from surfr.mesh.sight import hidden_cavities, open_counts, seen_empty
from surfr.options import MeshOptions
from surfr.timing import StageTimer


def box_filter_pass(known: np.ndarray, known_sign: np.ndarray, border_outside: bool,
                    options: MeshOptions) -> tuple[np.ndarray, np.ndarray]:
    """Points2Surf's first pass of sign propagation, and the voxels it leaves undecided.

    ``known`` is the boolean grid of evaluated voxels, ``known_sign`` an int8 grid of their signs
    (±1; anything elsewhere); ``border_outside`` makes the grid border outside (the whole cloud's
    grid, not a region's, whose border may cut through the solid). Returns ``sign`` (int8: ±1 on
    evaluated voxels, the border and the ring of unknown voxels whose 5³ box sum of signs has
    magnitude ≥ 13; 0 elsewhere) and ``undecided``: unknown voxels that see evaluated voxels in
    their box but no clear majority (|sum| in 1..12), where the band has a gap or the decoder
    disagrees with itself.
    """
    seed = np.where(known, known_sign, 0).astype(np.float32)
    fixed = known.copy()
    if border_outside:
        border = border_mask(known.shape)
        seed[border & ~known] = 1.0
        fixed |= border
    size = options.sign_filter_size
    box_sum = ndimage.uniform_filter(seed, size=size, mode="constant")
    box_sum *= size ** 3
    votes = np.rint(box_sum).astype(np.int16)
    ring = ~fixed & (np.abs(votes) >= options.sign_filter_threshold)
    sign = np.zeros(known.shape, dtype=np.int8)
    sign[fixed] = np.where(seed[fixed] < 0, -1, 1)
    sign[ring] = np.where(votes[ring] < 0, -1, 1)
    undecided = ~fixed & ~ring & (votes != 0)
    return sign, undecided


def fill_by_nearest_front(sign: np.ndarray, factor: int) -> np.ndarray:
    """``sign`` with every 0 replaced by the sign of the nearest assigned voxels.

    The nearest assigned voxel is found on cells of ``factor``³ voxels (``MeshOptions.far_field_factor``) (one Euclidean
    distance transform; each cell holding assigned voxels carries the sign of their sum, ties
    outside). Every voxel is outside when nothing is assigned at all.
    """
    shape = np.array(sign.shape)
    cells = -(-shape // factor)
    padded = np.zeros(cells * factor, dtype=np.int16)
    padded[:shape[0], :shape[1], :shape[2]] = sign
    blocks = padded.reshape(cells[0], factor, cells[1], factor, cells[2], factor)
    votes = blocks.sum(axis=(1, 3, 5), dtype=np.int32)
    seeded = (blocks != 0).any(axis=(1, 3, 5))
    if not seeded.any():
        return np.where(sign == 0, 1, sign).astype(np.int8)
    cell_sign = np.where(votes < 0, -1, 1).astype(np.int8)
    nearest = ndimage.distance_transform_edt(~seeded, return_distances=False, return_indices=True)
    cell_sign = cell_sign[tuple(nearest)]
    far = cell_sign[np.ix_(*[np.arange(n) // factor for n in sign.shape])]
    return np.where(sign == 0, far, sign).astype(np.int8)


def sign_grid(grid: Grid, points: np.ndarray, evaluate: Evaluate, border_outside: bool,
              timer: StageTimer, options: MeshOptions) -> tuple[np.ndarray, np.ndarray]:
    """The float32 grid marching cubes runs on, and the boolean grid of the voxels evaluated.

    Values are the decoder's SDF (model units) at the voxels near ``points`` (model frame) and
    at the undecided voxels of the box filter, ±one voxel (the propagated sign) elsewhere.
    ``evaluate`` (``Evaluate``) gives the SDF of voxels of ``grid`` and accounts for its own
    time; this adds "grid" and "sign_propagation" to ``timer``.

    Sign propagation. Points2Surf repeats its 5³ box filter (assign the sign where |sum| ≥ 13)
    until nothing changes: fronts start at the evaluated band and the border and advance two
    voxels per pass, so each voxel ends with the sign of the front that reaches it first, that
    of its nearest assigned voxel. Here one pass of that filter assigns the ring within two voxels
    of the band exactly as Points2Surf's first pass does; the voxels it leaves undecided next to
    the band (where the band has gaps) are asked of the decoder instead of being settled by later
    passes; every other voxel takes the sign of its nearest assigned voxel
    (``fill_by_nearest_front``). That replaces ≈ N/4 full-grid filter passes by one pass and one
    distance transform on 8× fewer cells, at a lower Chamfer distance and with fewer stray
    components than Points2Surf's passes, for more decoder queries (docs/results.md, "Sign
    propagation").

    Last, lines of sight to the border (``open_counts``) overrule the decoder: inside voxels in
    visibly empty space turn outside (``seen_empty``), and outside voxels beyond the band
    that no line leaves turn inside (``hidden_cavities``), with a magnitude of
    one voxel and counted as not evaluated.

    Why not connected components of the unknown region, one sign per component by vote: faster
    still, but scans leave holes in the band where no point was seen, and one hole joins the
    inside to the outside so that the whole interior turns outside. Nearest-front signs, like
    Points2Surf's, close such a hole where the two fronts meet.
    """
    with timer.stage("grid"):
        band = near_voxels(grid, points)
        known = band & ~border_mask(grid.shape) if border_outside else band
        known_index = np.flatnonzero(known)

    values = np.full(grid.shape, np.nan, dtype=np.float32)
    values.flat[known_index] = evaluate(grid, known_index)

    with timer.stage("sign_propagation"):
        known_sign = np.where(values < 0, -1, 1).astype(np.int8)
        sign, undecided = box_filter_pass(known, known_sign, border_outside, options)
        undecided_index = np.flatnonzero(undecided)
    if len(undecided_index):
        undecided_sdf = np.asarray(evaluate(grid, undecided_index), dtype=np.float32)
        values.flat[undecided_index] = undecided_sdf
        sign.flat[undecided_index] = np.where(undecided_sdf < 0, -1, 1)

    with timer.stage("sign_propagation"):
        sign = fill_by_nearest_front(sign, options.far_field_factor)
        unknown = np.isnan(values)
        values[unknown] = sign[unknown] * np.float32(grid.voxel)
        counts, sight_band = open_counts(grid, points, band, options)
        seen = seen_empty(grid, points, values, band, counts, options)
        values[seen] = np.float32(grid.voxel)
        unknown |= seen
        if options.fill_hidden_cavities and (values < 0).any():  # no inside at all: no surface
            hidden = hidden_cavities(values, band, counts, sight_band)
            values[hidden] = -np.float32(grid.voxel)
            unknown |= hidden
    return values, ~unknown
