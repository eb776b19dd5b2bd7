"""Lines of sight against the decoder: inside voxels in visibly empty space turn outside, and
outside voxels that no line leaves (closed cavities) turn inside."""
from __future__ import annotations

import numpy as np
from scipy import ndimage

from surfr.mesh.band import near_voxels
from surfr.mesh.grid import Grid, cloud_grid, nearest_voxel
from surfr.mesh.visibility import open_directions
from surfr.options import MeshOptions


def open_counts(grid: Grid, points: np.ndarray, band: np.ndarray, options: MeshOptions
                ) -> tuple[np.ndarray, np.ndarray]:
    """uint8 over ``grid``: how many of the 26 lines of sight from each voxel reach the border of
    the whole cloud's grid at ``options.visibility_resolution`` past that grid's band (the count of the
    nearest voxel there; ``surfr.mesh.visibility``), and whether that voxel is in that band. The
    lines run on the whole cloud's grid for every request, so a region and the whole cloud, and
    every resolution, see the same space. ``band`` is ``near_voxels(grid, points)``, reused when
    ``grid`` is that grid."""
    sight = cloud_grid(points, options.visibility_resolution, options)
    same = (sight.shape, sight.start, sight.step, sight.family) == (
        grid.shape, grid.start, grid.step, grid.family)
    sight_band = band if same else near_voxels(sight, points)
    counts = open_directions(sight_band)
    if same:
        return counts, sight_band
    ijk = nearest_voxel(sight, grid.positions(np.arange(grid.size))).astype(np.int64)
    ijk = np.clip(ijk, 0, np.array(sight.shape) - 1)  # regions lie inside the cloud's grid
    at = (ijk[:, 0], ijk[:, 1], ijk[:, 2])
    return counts[at].reshape(grid.shape), sight_band[at].reshape(grid.shape)


def seen_empty(grid: Grid, points: np.ndarray, values: np.ndarray, band: np.ndarray,
               counts: np.ndarray, options: MeshOptions) -> np.ndarray:
    """Boolean grid over ``grid``: the voxels ``values`` calls inside that are visibly empty
    space, to be turned outside: no point's own voxel, and at least
    ``options.min_open_directions`` of their lines of sight (``counts``, ``open_counts``) reach the border. A connected piece of such
    voxels is kept only where turning it outside leaves its new surface near the points
    (``cuts_near_points``): a web between two parts borders on their sampled surfaces, while
    lines that enter a solid through a hole of a sparse scan would cut a dent deep into its
    unsampled interior."""
    inside = values < 0
    seen = inside & (counts >= options.min_open_directions)
    if not seen.any():
        return seen
    seen &= ~near_voxels(grid, points, reach=0)
    return cuts_near_points(seen, inside & ~seen, band, options.max_far_cut)


def hidden_cavities(values: np.ndarray, band: np.ndarray, counts: np.ndarray,
                    sight_band: np.ndarray) -> np.ndarray:
    """Boolean grid: the voxels ``values`` calls outside that no line of sight leaves (``counts``
    0) and that lie beyond the ``band`` and the lines' own (``sight_band``; the same array when
    the grid is the lines' grid): space enclosed by the scanned surface on every side, which no
    scan from outside can have seen empty — the decoder's bubbles under flat faces of thick
    parts. Within the band they are left alone: noisy points enclose outside voxels next
    to the true surface. ``sign_grid`` fills them only when the decoder called some voxel
    inside: a decoder that finds no inside at all has found no surface, which meshing reports
    rather than making one out of the points."""
    return (values >= 0) & (counts == 0) & ~band & ~sight_band


def cuts_near_points(seen: np.ndarray, rest_inside: np.ndarray, band: np.ndarray,
                     max_far_cut: float) -> np.ndarray:
    """The face-connected pieces of ``seen`` whose face neighbours in ``rest_inside`` (the
    inside voxels that stay inside: where the new surface runs) lie in ``band`` for all but
    ``max_far_cut`` of them; a piece with no such neighbour (a floating web) is kept."""
    labels, count = ndimage.label(seen)
    contacts = np.zeros(count + 1, dtype=np.int64)
    far = np.zeros(count + 1, dtype=np.int64)
    for axis in range(3):
        for here, there in ((slice(1, None), slice(None, -1)), (slice(None, -1), slice(1, None))):
            a = [slice(None)] * 3
            b = [slice(None)] * 3
            a[axis], b[axis] = here, there
            piece = labels[tuple(b)]
            contact = rest_inside[tuple(a)] & (piece > 0)
            contacts += np.bincount(piece[contact], minlength=count + 1)
            far += np.bincount(piece[contact & ~band[tuple(a)]], minlength=count + 1)
    keep = far <= max_far_cut * contacts
    keep[0] = False
    return keep[labels]
