"""From SDF samples near the points to a mesh: the grid, sign propagation and marching cubes.

DESIGN.md §5 (after Points2Surf's ``sdf.py``). Everything here works in the *model frame* (see
``surfr.features``) on a regular grid of sample points ("voxels"); the engine evaluates the
decoder at the voxels this module selects, and maps the mesh back to the input frame.

Only voxels near the input points are evaluated (the surface passes through the points), and
coarse to fine (``coarse_to_fine_grid``): a coarse grid gets the band (the points' voxels dilated
by 3³, and those beside them that sign propagation cannot decide) and sign propagation; each finer
grid is evaluated only at the ends of the edges where the signs interpolated from the coarser one
change. Every other voxel gets a propagated sign and a magnitude of one voxel, so marching cubes
places triangles at evaluated zero crossings, or halfway between two unknown voxels where the
propagated signs meet (across a hole in the band). On the coarsest grid, lines of sight to the
border (``surfr.visibility``) overrule the decoder: inside voxels that many lines leave without
meeting a point turn outside (``seen_empty``: webs between nearby parts), and outside voxels
beyond the band that no line leaves turn inside (``hidden_cavities``: bubbles in thick parts).
The mesh is the zero set of the decoder's SDF minus the cloud's *surface level*
(``surface_level``): the median of the SDF at the cloud's own points, where the surface passes.
"""
from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from skimage import measure

from surfr.errors import InputError
from surfr.features import MODEL_EXTENT, bounds
from surfr.lattice import KEY_RESOLUTION, ValueLattice, key_resolution, pack_keys
from surfr.timing import StageTimer
from surfr.visibility import DIRECTIONS, open_directions

log = logging.getLogger("surfr.meshing")

Evaluate = Callable[["Grid", np.ndarray], np.ndarray]
"""What meshing asks of the decoder: the SDF (model units, negative inside) of a grid's voxels
given by row-major flat indices. ``surfr.lattice.CachedEvaluator`` answers from the cloud's
value cache first; ``at_positions`` adapts a plain function of model-frame positions."""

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

BASE_SAMPLES = 32
"""Coarse-to-fine halves the grid while the coarser one keeps at least this lattice resolution
(voxels along the model frame's largest side, ``lattice_resolution``); the coarsest grid is
meshed with the band and sign propagation of ``sign_grid``. Measured on examples/example.ply at 128 (bench/NOTES.md, speed log): a base of
32 asks the decoder 22 % fewer queries than a base of 64, at the same Chamfer distance."""

MIN_OPEN_DIRECTIONS = 6
"""A voxel of the coarsest level that the decoder calls inside is outside when at least this many
of the 26 ``surfr.visibility.DIRECTIONS`` see the grid border past the band (``seen_empty``):
webs between parts and sheets in concavities, far from every point. The slot between two long
parallel parts sees out along 8 directions (the ring of its plane), so the threshold must be
below 8 to clear it; ``bench.visibility`` on the validation shapes (bench/NOTES.md, session 7)
measured 6 and 9 alike once ``MAX_FAR_CUT`` guards sparse scans."""
assert 0 < MIN_OPEN_DIRECTIONS <= len(DIRECTIONS)

MAX_FAR_CUT = 0.2
"""Share of a seen-through piece's border with the voxels that stay inside which may lie off the
band (``cuts_near_points``). Without this guard, lines entering the solids of 5-view sparse scans
through their unseen parts cut dents (validation CD×100 +0.03 to +0.27 on procedural sparse
scans at thresholds 9 to 4)."""

FILL_HIDDEN_CAVITIES = True
"""Outside voxels beyond the band that no line of sight leaves turn inside (``hidden_cavities``):
the holed box's bubbles under its flat faces (bench/NOTES.md, session 7)."""

VISIBILITY_RESOLUTION = BASE_SAMPLES
"""Lattice resolution of the whole cloud's grid on which lines of sight run (``seen_empty``): the
coarsest level of every resolution ≥ 64, whose band (voxels of 1/32 of the cloud's extent,
dilated by one) is closed enough that gaps between the points of a sparse scan let no line
through."""

INTERPOLATED_FROM = 128
"""A level is interpolated (``CubicFromCoarse``), not decoded, when the next coarser
level's lattice resolution (``lattice_resolution``) is at least this (``finest_values_kind``): a
mesh at 256 or 512 is decoded at 128 and below, each finer level interpolated from the one below
it. The decoder's own error is several
128-voxels (famous no-noise CD×100 1.568 / 1.556 / 1.561 decoded at 64 / 128 / 256), so decoding
at 256 buys nothing but 60 % of the mesh's queries. From 64 (a mesh at 128) the loss is small on
famous (+0.016) but larger on CAD scans (abc sparse +0.08), so from 64 the finest level is
interpolated only in part (``PARTLY_INTERPOLATED_FROM``) and below it decoded in full
(bench/NOTES.md, sessions 11 and 13)."""

PARTLY_INTERPOLATED_FROM = 64
"""From this coarser lattice resolution up to ``INTERPOLATED_FROM`` (a mesh at 128), the finest
level's first closure pass is interpolated except within ``DECODED_NEAR_SURFACE`` of the
surface, and its later passes are decoded (``FinestValues``)."""

DECODED_NEAR_SURFACE = 0.15
"""Fine voxels: the first pass's ends whose interpolated value lies closer to the surface than
this are decoded, since there the decoder's noise (a median 0.1 voxel from the cubic value) may
change their sign, and so where the surface runs; farther ones keep their sign and only place
a vertex a fraction of a voxel differently. Validation shapes: 0.57 of the decoder queries, CD
within ±0.013 of the decoded level; 0.1 gave 0.53 and +0.02 on dense scans (bench/NOTES.md,
session 13)."""

CUBIC_MIDPOINT = np.array([-1.0, 9.0, 9.0, -1.0], dtype=np.float32) / 16
"""Weights of the four coarse samples around a midpoint in cubic (Catmull-Rom) interpolation
along one axis: exact for cubic polynomials, local (no prefilter over the grid) and through
the samples."""

FINE_REACH = 1
"""The finer levels evaluate voxels up to this many voxels from a point's voxel: 1, the band of
``near_voxels``, as DESIGN §5 asks (beyond it the decoder has no data). Where the band has a gap
the coarse signs still meet there, and marching cubes puts the vertex halfway between the two
unevaluated voxels. Reach 2 (the box filter's) evaluates most of those too: on
examples/example.ply at 128 with exact distances CD 0.0120 instead of 0.0122 (band pipeline
0.0123), for 17 % more queries with exact distances and 80 % more with the interim decoder, whose
spurious sign changes the closure passes then follow."""

COARSE_TO_FINE_SAMPLES = 2 * BASE_SAMPLES
"""Grids of a lower lattice resolution (32 to 63) cannot be halved
down to ``BASE_SAMPLES`` and keep the band of ``sign_grid``. From 64 up coarse to fine pays:
examples/example.ply at 64 asks 18 % fewer queries (53k → 43.6k) at a lower Chamfer distance
(0.064 → 0.053, interim model)."""

MAX_CLOSURE_PASSES = 8
"""Passes that evaluate the unevaluated ends of sign changes; each grows the evaluated set by one
voxel where the coarse signs were wrong. Two to six suffice on the example cloud. After the first
(a scan of the whole grid) each looks only at the neighbours of the voxels just evaluated."""

THIN_PART_LEVEL = 0.5
"""A part thinner than the voxel can fall between voxel centres, so no voxel is inside and the
zero level has no triangles. Meshing then takes the level of half a voxel instead: the closed
shell of what lies within half a voxel of the decoded surface (a blade comes back about one
voxel thick, rather than as an empty mesh)."""

QUANTISED_RANGE = 2.0
"""Finer levels store their values as int8 (``quantise``): ±127 spans ±2 voxels on a square-root
scale, so steps are finest at the surface (1/8000 voxel next to 0, 1/64 at one voxel, 1/32 at
two), where marching cubes interpolates, and the grid takes a quarter of float32's memory (139 MB
instead of 556 MB at 512). Values beyond two voxels are clipped: that moves a vertex whose other
edge end is that far by under 0.03 voxel."""

COVERAGE_LEVELS = (THIN_PART_LEVEL, 1.0)
MIN_POINT_COVERAGE = 0.9
MIN_COVERAGE_GAIN = 0.15
"""The mesh must pass near the points. When the zero level passes within two voxels of fewer
than 90% of them (``point_coverage``), meshing takes whichever level of ``COVERAGE_LEVELS``
(voxels) covers most, if it covers at least 15% more of the points: the decoder then put a thin
part's or a plate's inside slightly outside (a rod's axis at +0.2 voxel; an ABC plate 5% thick
with its interior outside). Measured on 16 dev clouds (bench/NOTES.md, session 3): clouds meshed
right cover 0.97–1.00 (max-noise 0.79–0.88, where other levels gain at most 0.06), the two
failures 0.09 and 0.45, gaining 0.9 and 0.38 (CD×100 39 → 1.4 and 9.7 → 2.2)."""

ONE_VOXEL = int(np.rint(127 * np.sqrt(1 / QUANTISED_RANGE)))
"""The int8 value of +1 voxel: what a voxel with a propagated sign, outside, holds."""

DENSE_INDEX_VOXELS = 2 ** 25
"""Largest grid (voxels, so bytes of a boolean grid: 32 MiB; every grid up to 256)
``near_voxel_index`` builds as a boolean grid rather than packed bits."""

LEVEL_STORE_VOXELS = 2 ** 22
"""A level of a mesh is kept for the cloud's next mesh (``BuiltLevels``) up to this many voxels:
the 32, 64 and 128 levels (a whole cloud's 128 level has ~2.4M, ~2.7 MB kept) that every finer
mesh builds first, not a 256 level's ~20 MB."""

MARCHING_BLOCK = 64
"""Marching cubes runs on blocks of this many cubes per side (``marching_cubes``): each block is
made float32 on its own, and only blocks with a sign change are meshed at all."""

FAR_FIELD_FACTOR = 2
"""Voxels per side of the cells on which the far field's nearest assigned voxel is found: the
ring is two voxels deep and the band at least three, so a cell beside the band never holds voxels
assigned on both of its sides."""


MESH_SURFACE_LEVEL = True
"""Whether meshes are the cloud's ``surface_level`` set of the SDF (True) or its zero set."""

SURFACE_LEVEL_POINTS = 4000
"""How many of the cloud's points the surface level is read at (``surface_level_sample``): one
decoder query each, once per cloud and decoder (cached like the lattice values), about 6 % of a
first mesh at 128."""

MAX_SURFACE_LEVEL = 0.03
"""Bound (model units, 1/60 of the cloud's largest side) on the surface level's magnitude;
measured levels lie within ±0.012 (bench/NOTES.md, session 8)."""

_HASH_MULTIPLIERS = np.array([0x9E3779B1, 0x85EBCA77, 0xC2B2AE3D], dtype=np.uint32)


def hashed_sample(points: np.ndarray, count: int) -> np.ndarray:
    """Sorted indices of ``count`` points (all, when fewer): those of the smallest hashes of
    their float32 coordinates, so the same cloud uploaded in any order gives the same points (in
    the order of their coordinates, so a decoder sees the same batches too)."""
    points = np.ascontiguousarray(points, dtype=np.float32)
    if len(points) <= count:
        chosen = np.arange(len(points))
    else:
        bits = points.view(np.uint32)
        mixed = bits * _HASH_MULTIPLIERS  # wraps modulo 2³²: a multiplicative hash per axis
        hashed = mixed[:, 0] ^ (mixed[:, 1] >> np.uint32(7)) ^ (mixed[:, 2] << np.uint32(5))
        chosen = np.argpartition(hashed, count)[:count]
    return chosen[np.lexsort(points[chosen].T[::-1])].astype(np.int64)


def surface_level_sample(points: np.ndarray) -> np.ndarray:
    """The ``SURFACE_LEVEL_POINTS`` points (``hashed_sample``) the surface level is read at."""
    return hashed_sample(points, SURFACE_LEVEL_POINTS)


def surface_level(sdf_at_points: np.ndarray) -> float:
    """The level (model units) to mesh at: the median of the decoder's SDF at the cloud's own
    points (``surface_level_sample``), within ±``MAX_SURFACE_LEVEL`` (0 with
    ``MESH_SURFACE_LEVEL`` off).

    The surface passes through the points, so a decoder whose zero set does has a median of 0
    there (on noisy clouds too: noise along the rays is symmetric about the surface). The
    network's is negative: it calls a little more than half of a noisy cloud's points inside,
    and its SDF at the median point is about a quarter of a 128-voxel on 10-view σ 0.01 scans
    and two thirds under σ 0.05; meshing that level instead of 0 shrinks the mesh by as much,
    which lowers the validation shapes' CD under noise (bench/NOTES.md, session 8)."""
    values = np.asarray(sdf_at_points, dtype=np.float64)
    if not len(values) or not MESH_SURFACE_LEVEL:
        return 0.0
    return float(np.clip(np.median(values), -MAX_SURFACE_LEVEL, MAX_SURFACE_LEVEL))


def rules_id() -> str:
    """The constants that decide which mesh the same decoded values give, as one string: a
    mesh's ETag names them, so a client never keeps a mesh that a changed rule would make
    differently (the model version alone does not say that)."""
    return (f"base {BASE_SAMPLES}, reach {FINE_REACH}, "
            f"sight {MIN_OPEN_DIRECTIONS}/{len(DIRECTIONS)} cut {MAX_FAR_CUT} "
            f"cavities {FILL_HIDDEN_CAVITIES} at {VISIBILITY_RESOLUTION}, "
            f"surface level {MESH_SURFACE_LEVEL} of {SURFACE_LEVEL_POINTS} points, "
            f"finest level cubic from {INTERPOLATED_FROM}, "
            f"in part from {PARTLY_INTERPOLATED_FROM} decoded within {DECODED_NEAR_SURFACE}")


@dataclass(frozen=True)
class Grid:
    """A regular grid of sample points in the model frame.

    Voxel ``(i, j, k)`` sits at ``origin + (i, j, k) * voxel``; ``shape`` counts samples per axis.
    A grid on the value lattice (``surfr.lattice``; every grid this module makes) also has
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


def _coarser_levels(grid: Grid, coarser) -> list[Grid]:
    """``grid`` and its coarse-to-fine levels (each ``coarser(previous)``), finest first.

    By lattice resolution, the same for a whole cloud and a region: none below ``grid`` under
    COARSE_TO_FINE_SAMPLES, else down to the last level of at least BASE_SAMPLES. So a region
    on the lattice of a whole-cloud mesh runs the same levels, and the signs its base level
    propagates match the whole cloud's away from the region's border.
    """
    levels = [grid]
    if lattice_resolution(grid) < COARSE_TO_FINE_SAMPLES:
        return levels
    while lattice_resolution(coarse := coarser(levels[-1])) >= BASE_SAMPLES:
        levels.append(coarse)
    return levels


def cloud_levels(points: np.ndarray, resolution: int) -> list[Grid]:
    """The grids that mesh the whole cloud at ``resolution``, finest first (``cloud_grid`` and
    its coarse-to-fine levels).

    The grid for resolution N has voxel MODEL_EXTENT / N (the model frame's largest side is
    MODEL_EXTENT) and covers the points' bounding box plus ``PADDING`` voxels on every side, on
    the lattice through the model frame's origin. Each coarser level is the grid for N/2 by the
    same rule (it covers the finer one), so a level depends on its resolution alone: meshing at
    2N evaluates N's levels exactly as meshing at N does, and reuses their cached values.
    """
    lo, hi = bounds(np.asarray(points, dtype=np.float64))
    family = key_resolution(resolution)

    def level(step: int) -> Grid:
        first, last = _covering_indices(lo, hi, step * MODEL_EXTENT / family)
        return lattice_grid(family, step, first - PADDING, last + PADDING)

    return _coarser_levels(level(family // resolution), lambda grid: level(2 * grid.step))


def cloud_grid(points: np.ndarray, resolution: int) -> Grid:
    """The grid over the whole cloud (model-frame points [P, 3]) at ``resolution``: voxel
    MODEL_EXTENT / resolution, ``PADDING`` voxels beyond the bounding box (``cloud_levels``)."""
    return cloud_levels(points, resolution)[0]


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
                  resolution: int) -> list[Grid]:
    """The grids that mesh a region (model frame), finest first.

    The region is first clipped to the cloud's bounding box grown by ``REGION_MARGIN``; the
    finest grid is on the lattice of ``region_lattice_resolution`` and stays inside the clipped
    region (no padding); each coarser level is the grid of twice the voxel covering the finer.
    Raises InputError when the region does not overlap the cloud or contains none of its points.
    """
    points = np.asarray(points, dtype=np.float64)
    lo_cloud, hi_cloud = bounds(points)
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
    lattice = region_lattice_resolution(float((hi - lo).max()), resolution)
    family = key_resolution(lattice)
    step = family // lattice
    voxel = step * MODEL_EXTENT / family
    first = np.ceil(lo / voxel - 1e-6).astype(np.int64)
    last = np.floor(hi / voxel + 1e-6).astype(np.int64)

    def coarser(grid: Grid) -> Grid:
        fine_first, fine_last = grid.index_range()
        return lattice_grid(family, 2 * grid.step, fine_first // 2, -(-fine_last // 2))

    return _coarser_levels(lattice_grid(family, step, first, last), coarser)


def region_grid(points: np.ndarray, region_lo: np.ndarray, region_hi: np.ndarray,
                resolution: int) -> Grid:
    """The finest grid of ``region_levels``."""
    return region_levels(points, region_lo, region_hi, resolution)[0]


def nearest_voxel(grid: Grid, points: np.ndarray) -> np.ndarray:
    """Grid index coordinates [P, 3] (float64, rounded, possibly outside the grid) of the voxel
    nearest to each model-frame point."""
    return np.rint((np.asarray(points, dtype=np.float64) - grid.origin) / grid.voxel)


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


def border_mask(shape: tuple[int, ...]) -> np.ndarray:
    """Boolean grid of ``shape``, true on its outermost layer of voxels."""
    border = np.ones(shape, dtype=bool)
    border[1:-1, 1:-1, 1:-1] = False
    return border


def box_filter_pass(known: np.ndarray, known_sign: np.ndarray,
                    border_outside: bool) -> tuple[np.ndarray, np.ndarray]:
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
    box_sum = ndimage.uniform_filter(seed, size=SIGN_FILTER_SIZE, mode="constant")
    box_sum *= SIGN_FILTER_SIZE ** 3
    votes = np.rint(box_sum).astype(np.int16)
    ring = ~fixed & (np.abs(votes) >= SIGN_FILTER_THRESHOLD)
    sign = np.zeros(known.shape, dtype=np.int8)
    sign[fixed] = np.where(seed[fixed] < 0, -1, 1)
    sign[ring] = np.where(votes[ring] < 0, -1, 1)
    undecided = ~fixed & ~ring & (votes != 0)
    return sign, undecided


def fill_by_nearest_front(sign: np.ndarray) -> np.ndarray:
    """``sign`` with every 0 replaced by the sign of the nearest assigned voxels.

    The nearest assigned voxel is found on cells of ``FAR_FIELD_FACTOR``³ voxels (one Euclidean
    distance transform; each cell holding assigned voxels carries the sign of their sum, ties
    outside). Every voxel is outside when nothing is assigned at all.
    """
    shape = np.array(sign.shape)
    cells = -(-shape // FAR_FIELD_FACTOR)
    padded = np.zeros(cells * FAR_FIELD_FACTOR, dtype=np.int16)
    padded[:shape[0], :shape[1], :shape[2]] = sign
    blocks = padded.reshape(cells[0], FAR_FIELD_FACTOR, cells[1], FAR_FIELD_FACTOR,
                            cells[2], FAR_FIELD_FACTOR)
    votes = blocks.sum(axis=(1, 3, 5), dtype=np.int32)
    seeded = (blocks != 0).any(axis=(1, 3, 5))
    if not seeded.any():
        return np.where(sign == 0, 1, sign).astype(np.int8)
    cell_sign = np.where(votes < 0, -1, 1).astype(np.int8)
    nearest = ndimage.distance_transform_edt(~seeded, return_distances=False, return_indices=True)
    cell_sign = cell_sign[tuple(nearest)]
    far = cell_sign[np.ix_(*[np.arange(n) // FAR_FIELD_FACTOR for n in sign.shape])]
    return np.where(sign == 0, far, sign).astype(np.int8)


def sign_grid(grid: Grid, points: np.ndarray, evaluate: Evaluate, border_outside: bool,
              timer: StageTimer) -> tuple[np.ndarray, np.ndarray]:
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
    distance transform on 8× fewer cells. Measured with exact distances on examples/example.ply
    (8k points) at N = 128: Points2Surf's passes 1.2 s, CD 0.0154, 19 components; this 0.19 s,
    CD 0.0123 (sampling floor 0.0119), one component, for 83% more decoder queries (25% at 64,
    300% at 256, where 8k points leave the band full of gaps); without the undecided queries
    CD 0.0155 and 14 components.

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
        sign, undecided = box_filter_pass(known, known_sign, border_outside)
        undecided_index = np.flatnonzero(undecided)
    if len(undecided_index):
        undecided_sdf = np.asarray(evaluate(grid, undecided_index), dtype=np.float32)
        values.flat[undecided_index] = undecided_sdf
        sign.flat[undecided_index] = np.where(undecided_sdf < 0, -1, 1)

    with timer.stage("sign_propagation"):
        sign = fill_by_nearest_front(sign)
        unknown = np.isnan(values)
        values[unknown] = sign[unknown] * np.float32(grid.voxel)
        counts, sight_band = open_counts(grid, points, band)
        seen = seen_empty(grid, points, values, band, counts)
        values[seen] = np.float32(grid.voxel)
        unknown |= seen
        if FILL_HIDDEN_CAVITIES and (values < 0).any():  # no inside at all: no surface
            hidden = hidden_cavities(values, band, counts, sight_band)
            values[hidden] = -np.float32(grid.voxel)
            unknown |= hidden
    return values, ~unknown


def open_counts(grid: Grid, points: np.ndarray, band: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
    """uint8 over ``grid``: how many of the 26 lines of sight from each voxel reach the border of
    the whole cloud's grid at ``VISIBILITY_RESOLUTION`` past that grid's band (the count of the
    nearest voxel there; ``surfr.visibility``), and whether that voxel is in that band. The
    lines run on the whole cloud's grid for every request, so a region and the whole cloud, and
    every resolution, see the same space. ``band`` is ``near_voxels(grid, points)``, reused when
    ``grid`` is that grid."""
    sight = cloud_grid(points, VISIBILITY_RESOLUTION)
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
               counts: np.ndarray) -> np.ndarray:
    """Boolean grid over ``grid``: the voxels ``values`` calls inside that are visibly empty
    space, to be turned outside: no point's own voxel, and at least ``MIN_OPEN_DIRECTIONS`` of
    their lines of sight (``counts``, ``open_counts``) reach the border. A connected piece of such
    voxels is kept only where turning it outside leaves its new surface near the points
    (``cuts_near_points``): a web between two parts borders on their sampled surfaces, while
    lines that enter a solid through a hole of a sparse scan would cut a dent deep into its
    unsampled interior."""
    inside = values < 0
    seen = inside & (counts >= MIN_OPEN_DIRECTIONS)
    if not seen.any():
        return seen
    seen &= ~near_voxels(grid, points, reach=0)
    return cuts_near_points(seen, inside & ~seen, band)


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


def cuts_near_points(seen: np.ndarray, rest_inside: np.ndarray, band: np.ndarray) -> np.ndarray:
    """The face-connected pieces of ``seen`` whose face neighbours in ``rest_inside`` (the
    inside voxels that stay inside: where the new surface runs) lie in ``band`` for all but
    ``MAX_FAR_CUT`` of them; a piece with no such neighbour (a floating web) is kept."""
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
    keep = far <= MAX_FAR_CUT * contacts
    keep[0] = False
    return keep[labels]


def coarse_offset(grid: Grid, coarse: Grid) -> np.ndarray:
    """Per axis, how many fine voxels ``coarse``'s voxel 0 lies before ``grid``'s voxel 0 (both
    on one lattice, ``coarse`` of twice the voxel and covering ``grid``)."""
    return (np.asarray(grid.start) - np.asarray(coarse.start)) // grid.step


def upsample(values: np.ndarray, offset: np.ndarray, shape: tuple[int, int, int]) -> np.ndarray:
    """``values`` of a coarse grid interpolated trilinearly onto the fine grid of ``shape`` whose
    voxel 0 is ``offset`` fine voxels past the coarse voxel 0 (``coarse_offset``): coarse voxel
    i is fine voxel 2·i − offset, the fine voxels between two coarse ones are midpoints."""
    fine = values
    for axis in range(3):
        moved = np.moveaxis(fine, axis, 0)
        grown = np.empty((2 * len(moved) - 1, *moved.shape[1:]), dtype=values.dtype)
        grown[0::2] = moved
        grown[1::2] = (moved[:-1] + moved[1:]) / 2
        fine = np.moveaxis(grown, 0, axis)
    return np.ascontiguousarray(fine[tuple(slice(o, o + n) for o, n in zip(offset, shape))])


def quantise(sdf: np.ndarray, voxel: float) -> np.ndarray:
    """SDF values (model units) as int8 on the square-root scale of ``QUANTISED_RANGE`` voxels,
    clipped to ±127 and never 0: a value nearer 0 than the first step becomes ±1 with its own
    sign (0 itself counts as outside, as ``values < 0`` does), so every voxel keeps its sign and
    marching cubes never places a vertex exactly on a voxel."""
    sdf = np.asarray(sdf, np.float32)
    scaled = np.sqrt(np.minimum(np.abs(sdf) / np.float32(QUANTISED_RANGE * voxel), 1.0))
    steps = np.rint(127 * scaled).astype(np.int8)
    steps = np.where(sdf < 0, -np.maximum(steps, 1), np.maximum(steps, 1)).astype(np.int8)
    return steps


_STEPS = np.arange(-128, 128, dtype=np.float32)
QUANTISED_SHARES = np.sign(_STEPS) * (_STEPS / 127) ** 2
"""Each int8 step of ``quantise`` (indexed by step + 128) as a signed share of
``QUANTISED_RANGE`` voxels (float32)."""
_BYTE_TO_STEP = (np.arange(256) + 128) % 256
"""The index into ``QUANTISED_SHARES`` of each byte value of an int8 code (its uint8 view)."""


def as_model_units(values: np.ndarray, voxel: float) -> np.ndarray:
    """A level's values as float32 model units: ``quantise``d int8 grids are mapped back,
    float32 grids (the coarsest level's) are returned as they are."""
    if values.dtype == np.int8:
        # one gather from the 256 steps scaled once, indexed by the codes' bytes
        table = QUANTISED_SHARES * np.float32(QUANTISED_RANGE * voxel)
        return table[_BYTE_TO_STEP].take(values.view(np.uint8))
    return values


def unevaluated_ends_of_sign_changes(values: np.ndarray, evaluated: np.ndarray) -> np.ndarray:
    """Boolean grid of the unevaluated voxels at an end of a grid edge whose two ends differ in
    sign: the edges marching cubes puts a vertex on, whose place would otherwise be a guess."""
    inside = values < 0
    wanted = np.zeros(values.shape, dtype=bool)
    for axis in range(3):
        low = tuple(slice(0, -1) if a == axis else slice(None) for a in range(3))
        high = tuple(slice(1, None) if a == axis else slice(None) for a in range(3))
        change = inside[low] != inside[high]
        wanted[low] |= change & ~evaluated[low]
        wanted[high] |= change & ~evaluated[high]
    return wanted


class CubicFromCoarse:
    """float32 SDF (model units) at fine voxels, interpolated from a coarse level's values
    (``as_model_units`` of either kind) as ``upsample`` places them (fine voxel f is coarse
    coordinate (f + offset) / 2): cubic along every axis on which the fine voxel lies between
    two coarse samples (``CUBIC_MIDPOINT``), the coarse sample itself along the others; taps
    beyond the coarse grid take its edge sample.

    Made once per coarse level and called pass by pass: the coarse values are made float32
    once, padded by one edge sample per side (a fine voxel between two samples has both inside,
    so its outer taps are at most one sample out), and every tap is then one flat ``take``."""

    def __init__(self, coarse_values: np.ndarray, coarse_voxel: np.float32, offset: np.ndarray):
        self.padded = np.pad(as_model_units(coarse_values, coarse_voxel).astype(np.float32,
                                                                                copy=False),
                             1, mode="edge")
        self.strides = np.array([self.padded.shape[1] * self.padded.shape[2],
                                 self.padded.shape[2], 1])
        self.offset = np.asarray(offset)

    def __call__(self, shape: tuple[int, int, int], flat_index: np.ndarray) -> np.ndarray:
        """The SDF at the fine grid's (of ``shape``) voxels ``flat_index``."""
        fine = np.stack(np.unravel_index(flat_index, shape), axis=1) + self.offset
        odd = (fine % 2).astype(bool)
        base = (fine // 2 + 1) @ self.strides  # flat index of the sample, in the padded grid
        pattern = odd @ np.array([4, 2, 1])
        padded = self.padded.reshape(-1)
        sdf = np.empty(len(flat_index), dtype=np.float32)
        for code in np.unique(pattern):
            rows = np.flatnonzero(pattern == code)
            taps, weights = np.zeros(1, dtype=np.int64), np.ones(1, dtype=np.float32)
            for axis in range(3):
                if odd[rows[0], axis]:
                    taps = (taps[:, None] + np.arange(-1, 3) * self.strides[axis]).reshape(-1)
                    weights = (weights[:, None] * CUBIC_MIDPOINT).reshape(-1)
            total = np.zeros(len(rows), dtype=np.float32)
            row_base = base[rows]
            for tap, weight in zip(taps, weights):
                total += weight * padded.take(row_base + tap)
            sdf[rows] = total
        return sdf


class FinestValues:
    """How a level of ``coarse_to_fine_grid`` finer than its last gets its values at the ends of
    sign changes, pass by pass: ``"decoded"`` (``evaluate``), ``"interpolated"`` (cubic from the
    coarser level, ``CubicFromCoarse``; ``INTERPOLATED_FROM``), or ``"partly"``
    (``PARTLY_INTERPOLATED_FROM``): the first pass's ends lie where the coarser level puts the
    surface, and are interpolated but for those within ``DECODED_NEAR_SURFACE`` of it; a later
    pass's voxels lie where decoded values moved the surface off the coarser level's (thin parts,
    sparse scans, which a cubic cannot resolve), and are decoded."""

    KINDS = ("decoded", "interpolated", "partly")

    def __init__(self, kind: str, grid: Grid, evaluate: Evaluate, coarse_values: np.ndarray,
                 coarse_voxel: np.float32, offset: np.ndarray, timer: StageTimer):
        if kind not in self.KINDS:
            raise ValueError(f"finest level values are one of {self.KINDS}, got {kind!r}")
        self.kind, self.grid, self.evaluate, self.timer = kind, grid, evaluate, timer
        # a decoded level holds no coarse values: at 512 they are a 256 level's
        self.coarse_values = None if kind == "decoded" else coarse_values
        self.coarse_voxel, self.offset = coarse_voxel, offset
        self.cubic: CubicFromCoarse | None = None

    def __call__(self, flat_index: np.ndarray, closure_pass: int) -> np.ndarray:
        """float32 SDF (model units) at the finest grid's voxels ``flat_index`` asked in pass
        ``closure_pass`` (0: the ends of the sign changes the coarser level predicts)."""
        if self.kind == "decoded" or (self.kind == "partly" and closure_pass > 0):
            return self.evaluate(self.grid, flat_index)
        with self.timer.stage("interpolation"):
            if self.cubic is None:
                self.cubic = CubicFromCoarse(self.coarse_values, self.coarse_voxel, self.offset)
            sdf = self.cubic(self.grid.shape, flat_index)
        if self.kind == "partly":
            near = np.abs(sdf) < np.float32(DECODED_NEAR_SURFACE * self.grid.voxel)
            if near.any():
                sdf[near] = self.evaluate(self.grid, flat_index[near])
        return sdf


def finest_values_kind(levels: list[Grid]) -> str:
    """``FinestValues``' kind for ``levels`` (finest first): by the lattice resolution of the
    level below the finest (``INTERPOLATED_FROM``, ``PARTLY_INTERPOLATED_FROM``)."""
    coarse = lattice_resolution(levels[1]) if len(levels) > 1 else 0
    if coarse >= INTERPOLATED_FROM:
        return "interpolated"
    return "partly" if coarse >= PARTLY_INTERPOLATED_FROM else "decoded"


@dataclass(frozen=True)
class BuiltLevels:
    """Where ``coarse_to_fine_grid`` keeps the levels it builds for one cloud's next mesh, in
    that cloud's value lattice. A level of the whole cloud (its values and evaluated voxels) is
    a pure function of the decoded values, its grid and the surface level (``field``: the
    evaluator's ``field_id`` and the level), and the levels of resolutions N and 2N nest (the
    N mesh's grid is the 2N mesh's coarser level), so a re-mesh (another format, other
    post-processing) or a finer mesh starts from the levels held instead of repeating their
    sign propagation, lines of sight and closure passes; marching cubes always runs. Levels
    above ``LEVEL_STORE_VOXELS`` are rebuilt from the values each time."""

    store: ValueLattice
    field: tuple[str, float]

    def _key(self, grid: Grid) -> tuple:
        return (*self.field, grid.family, grid.step, grid.start, grid.shape)

    def recall(self, grid: Grid) -> tuple[np.ndarray, VoxelSet] | None:
        if grid.family is None:
            return None
        return self.store.recall_level(self._key(grid))

    def remember(self, grid: Grid, values: np.ndarray, evaluated: VoxelSet) -> None:
        if grid.family is None or grid.size > LEVEL_STORE_VOXELS:
            return
        values.flags.writeable = False  # shared by every later mesh of the cloud
        self.store.remember_level(self._key(grid), (values, evaluated),
                                  values.nbytes + evaluated.bits.nbytes)


def coarse_to_fine_grid(levels: list[Grid], points: np.ndarray, evaluate: Evaluate,
                        border_outside: bool, timer: StageTimer,
                        built: BuiltLevels | None = None) -> tuple[np.ndarray, VoxelSet]:
    """What ``sign_grid`` gives (values for marching cubes, the evaluated voxels, here as a
    ``VoxelSet``), asking the
    decoder only about the fine voxels next to the surface a coarser grid predicts. Values of a
    finer level are int8 (``quantise``); a single level's are ``sign_grid``'s float32.

    ``levels`` are the grid and its coarser levels, finest first (``cloud_levels``,
    ``region_levels``). The coarser level is meshed first, recursively down to the last level,
    where ``sign_grid`` evaluates the band near the points and
    propagates signs. At each finer level the coarse values are interpolated (``upsample``);
    every fine voxel takes the interpolated sign with a magnitude of one fine voxel, coarse
    samples are reused at the even fine voxels, and the decoder is asked about the ends of the
    fine edges where the signs change, repeatedly (``MAX_CLOSURE_PASSES``) as long as its answers
    make new sign changes next to unevaluated voxels. Marching cubes only places vertices on such
    edges, so that is where exact values matter; every other voxel's sign comes from the coarse
    level, which also closes gaps in the band (no box filter or distance transform at the fine
    level). As in ``sign_grid``, only voxels in the band near the points are evaluated (beyond
    it the decoder has no data), and the border of the whole cloud's grid stays outside.

    How each level's values at those ends are found (decoded, interpolated from the coarser
    level, or partly) depends on the coarser level's lattice resolution (``finest_values_kind``,
    ``FinestValues``), so a level has the same values in a mesh of its own resolution and as a
    coarser level of a finer mesh.

    With ``built``, every level is taken from it where held and kept there when built.

    Measured on examples/example.ply at 128 (bench/NOTES.md): 68k decoder queries instead of
    201k, and with exact distances in place of the decoder CD 0.0122 against 0.0123.
    """
    grid = levels[0]
    held = built.recall(grid) if built is not None else None
    if held is not None:
        return held
    if len(levels) == 1:
        values, evaluated = sign_grid(grid, points, evaluate, border_outside, timer)
        return built_level(built, grid, values, VoxelSet.from_dense(evaluated))
    coarse_values, coarse_evaluated = coarse_to_fine_grid(levels[1:], points, evaluate,
                                                          border_outside, timer, built)
    start = time.perf_counter()
    voxel, coarse_voxel = np.float32(grid.voxel), np.float32(levels[1].voxel)
    offset = coarse_offset(grid, levels[1])
    values, evaluated = predict_from_coarse(coarse_values, coarse_evaluated, offset, grid.shape,
                                            voxel, coarse_voxel)
    del coarse_evaluated
    fine_values = FinestValues(finest_values_kind(levels), grid, evaluate, coarse_values,
                               coarse_voxel, offset, timer)
    del coarse_values
    allowed = near_voxel_index(grid, points, reach=FINE_REACH, skip_border=border_outside)
    if border_outside:
        for face in border_faces(grid.shape):
            face_index = np.ravel_multi_index(face, grid.shape)
            face_index = face_index[~evaluated.contains(face_index)]
            values.flat[face_index] = ONE_VOXEL
    candidates = allowed[~evaluated.contains(allowed)]
    wanted_index = candidates[has_neighbour_of_other_sign(values, candidates)]
    for closure_pass in range(MAX_CLOSURE_PASSES + 1):
        timer.add("sign_propagation", time.perf_counter() - start)
        if not len(wanted_index):
            break
        values.flat[wanted_index] = quantise(fine_values(wanted_index, closure_pass), voxel)
        evaluated.add(wanted_index)
        start = time.perf_counter()
        wanted_index = unevaluated_neighbours_across_sign_changes(values, evaluated, allowed,
                                                                  wanted_index)
    return built_level(built, grid, values, evaluated)


def built_level(built: BuiltLevels | None, grid: Grid, values: np.ndarray,
                evaluated: VoxelSet) -> tuple[np.ndarray, VoxelSet]:
    """``(values, evaluated)``, kept in ``built`` first when there is one."""
    if built is not None:
        built.remember(grid, values, evaluated)
    return values, evaluated


def unevaluated_neighbours_across_sign_changes(values: np.ndarray, evaluated: np.ndarray,
                                               allowed: np.ndarray,
                                               index: np.ndarray) -> np.ndarray:
    """Flat indices of the allowed (sorted flat indices), unevaluated grid neighbours
    (6-connected) of the voxels ``index`` whose sign differs from theirs: after evaluating
    ``index``, the only new ends of sign changes ``unevaluated_ends_of_sign_changes`` could
    find, at the cost of ``index``'s size instead of the grid's."""
    flat_values = values.reshape(-1)
    inside = flat_values[index] < 0
    found = []
    for ok, flat in grid_neighbours(index, values.shape):
        flat = flat[(flat_values[flat] < 0) != inside[ok]]
        found.append(flat[~evaluated.contains(flat) & is_member(allowed, flat)])
    return np.unique(np.concatenate(found))


def grid_neighbours(index: np.ndarray, shape: tuple[int, ...]):
    """For each of the 6 face neighbours (−1 and +1 along each axis): which of the flat voxel
    indices ``index`` (C order) have that neighbour inside the grid, and its flat indices."""
    strides = np.cumprod((1, *shape[:0:-1]))[::-1]  # (ny·nz, nz, 1)
    for axis in range(len(shape)):
        coordinate = (index // strides[axis]) % shape[axis]
        for step, edge in ((-1, 0), (1, shape[axis] - 1)):
            ok = coordinate != edge
            yield ok, index[ok] + step * int(strides[axis])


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


def predict_from_coarse(coarse_values: np.ndarray, coarse_evaluated: VoxelSet,
                        offset: np.ndarray, shape: tuple[int, int, int], voxel: np.float32,
                        coarse_voxel: np.float32, block: int = 32) -> tuple[np.ndarray, VoxelSet]:
    """The fine level's starting values and evaluated voxels from the coarse level: every fine
    voxel takes the sign of the trilinear interpolation of the coarse values with a magnitude of
    one fine voxel, and the fine voxels on coarse samples the coarse level evaluated keep their
    values (and count as evaluated).

    Computed on blocks of ``block`` fine voxels per side: a block whose coarse samples all have
    one sign takes that sign (an interpolation of values of one sign keeps it) without
    interpolating; only blocks the coarse surface crosses are interpolated (``upsample``). So
    no interpolated full-size grid is ever held, and most of a fine grid costs one fill: the
    fine level's memory is its int8 values (``quantise``; the coarse values, of a voxel
    ``coarse_voxel``, may be either kind) and the packed bits of its evaluated voxels.
    """
    values = np.empty(shape, dtype=np.int8)
    coarse_inside = coarse_values < 0  # int8 codes keep the sign of the value they stand for
    fine_shape = np.array(shape)
    for first in np.ndindex(*[-(-n // block) for n in shape]):
        lo = np.array(first) * block
        hi = np.minimum(lo + block, fine_shape)
        coarse_lo = (lo + offset) // 2
        coarse_hi = -(-(hi - 1 + offset) // 2) + 1
        coarse_block = tuple(slice(a, b) for a, b in zip(coarse_lo, coarse_hi))
        fine_block = tuple(slice(a, b) for a, b in zip(lo, hi))
        inside = coarse_inside[coarse_block]
        if inside.all() or not inside.any():
            values[fine_block] = -ONE_VOXEL if inside.flat[0] else ONE_VOXEL
            continue
        predicted = upsample(as_model_units(coarse_values[coarse_block], coarse_voxel),
                             lo + offset - 2 * coarse_lo, tuple(hi - lo))
        values[fine_block] = np.where(predicted < 0, -ONE_VOXEL, ONE_VOXEL)
    # coarse voxel c is fine voxel 2·c − offset: the coarse level's evaluated values carry over
    coarse_index = coarse_evaluated.indices()
    fine_ijk = 2 * np.stack(np.unravel_index(coarse_index, coarse_values.shape), axis=1) - offset
    kept = np.all((fine_ijk >= 0) & (fine_ijk < fine_shape), axis=1)
    fine_index = np.ravel_multi_index(tuple(fine_ijk[kept].T), shape)
    values.flat[fine_index] = quantise(
        as_model_units(coarse_values.reshape(-1)[coarse_index[kept]], coarse_voxel), voxel)
    evaluated = VoxelSet(shape)
    evaluated.add(fine_index)
    return values, evaluated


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


def marching_cubes(grid: Grid, values: np.ndarray, level: float = 0.0
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Triangles of the ``level`` set (model units) of ``values`` (negative inside; float32 or
    ``quantise``d int8): model-frame float64 vertices [V, 3] and int64 faces [F, 3] wound
    counter-clockwise seen from outside (outward normals).

    scikit-image's default ``gradient_direction="descent"`` gives exactly that orientation for a
    field that is negative inside (the tests check the volume sign of closed meshes); degenerate
    triangles are dropped. The grid is meshed in blocks of ``MARCHING_BLOCK`` cubes that share
    their boundary planes, each made float32 on its own and skipped without a sign change, so
    no full-size float copy is ever made; a vertex on a shared plane lies on one grid edge in
    both blocks, and vertices are merged by that edge, so the mesh is one connected whole, as
    a single call would give. Without any sign change the mesh is empty.
    """
    vertex_parts, face_parts, keys, count = [], [], [], 0
    shape = np.array(values.shape)
    for first in np.ndindex(*[max(1, -(-(n - 1) // MARCHING_BLOCK)) for n in values.shape]):
        lo = np.array(first) * MARCHING_BLOCK
        hi = np.minimum(lo + MARCHING_BLOCK + 1, shape)
        block = as_model_units(values[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]], grid.voxel) - level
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
    seam = np.flatnonzero(np.any((positions % MARCHING_BLOCK == 0) & (positions > 0), axis=1))
    _, first, inverse = np.unique(np.concatenate(keys)[seam], return_index=True,
                                  return_inverse=True)
    canonical[seam] = seam[first[inverse.reshape(-1)]]
    kept = canonical == np.arange(len(positions))
    new_index = np.cumsum(kept) - 1
    faces = new_index[canonical][np.concatenate(face_parts)]
    return positions[kept] * grid.voxel + grid.origin, faces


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
                   reach: int = 2, max_points: int = 20000, chunk: int = 65536) -> float:
    """Share of the ``points`` (model frame) inside ``grid`` whose nearest voxel has voxels on
    both sides of the ``level`` set (model units) within ``reach`` voxels: the points that a
    mesh of that level passes within about ``reach`` voxels of. Points outside the grid (a
    region's) do not count; 0 when no point is inside. A share, so a bigger cloud is measured on
    every n-th point (at most ``max_points``, about ±0.5%): the same points on every call."""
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
        below = is_below(flat_values[flat], level, grid.voxel)
        covered += int(np.count_nonzero(below.any(axis=1) & ~below.all(axis=1)))
    return covered / len(nearest)


def is_below(values: np.ndarray, level: float, voxel: float) -> np.ndarray:
    """Boolean: whether ``values`` (float32 model units, or ``quantise``d int8 codes of a grid
    of ``voxel``) lie below ``level`` (model units). For codes, one comparison with the first
    code at or above the level (the codes' values rise with the code), not a float copy."""
    if values.dtype != np.int8:
        return values < np.float32(level)
    code_values = as_model_units(_STEPS.astype(np.int8), voxel)  # rising with the code
    first_not_below = int(np.searchsorted(code_values, np.float32(level), side="left")) - 128
    return values.astype(np.int16) < first_not_below


def mesh_near_points(levels: list[Grid], points: np.ndarray, evaluate: Evaluate,
                     border_outside: bool, timer: StageTimer, level: float = 0.0,
                     built: BuiltLevels | None = None) -> tuple[np.ndarray, np.ndarray, int]:
    """The whole meshing of DESIGN §5 on ``levels`` (the grid and its coarse-to-fine levels,
    finest first; see ``coarse_to_fine_grid``) of the ``level`` set (model units; the cloud's
    ``surface_level``) of ``evaluate``: model-frame vertices, faces, and the number of voxels
    evaluated; adds "marching_cubes" to ``timer``. Everything (which voxels are evaluated, sign
    propagation, lines of sight, the thin-part levels) runs on ``evaluate`` minus ``level``;
    ``built`` keeps and gives the levels built (``BuiltLevels``)."""
    num_queries = 0
    level = np.float32(level)

    def counted(grid: Grid, flat_index: np.ndarray) -> np.ndarray:
        nonlocal num_queries
        num_queries += len(flat_index)
        values = evaluate(grid, flat_index)
        return values - level if level else values

    grid = levels[0]
    values = coarse_to_fine_grid(levels, points, counted, border_outside, timer, built)[0]
    with timer.stage("marching_cubes"):
        coverage_level = covering_level(grid, values, points)
        vertices, faces = marching_cubes(grid, values, level=coverage_level * grid.voxel)
        if len(faces) == 0 and border_outside and coverage_level == 0.0:
            # thin parts: no voxel centre lies inside, so mesh the shell THIN_PART_LEVEL voxels
            # around the decoded surface instead of returning nothing
            vertices, faces = marching_cubes(grid, values, level=THIN_PART_LEVEL * grid.voxel)
    return vertices, faces, num_queries


def covering_level(grid: Grid, values: np.ndarray, points: np.ndarray) -> float:
    """The level (voxels) to mesh at: 0, or one of ``COVERAGE_LEVELS`` when the zero level
    misses the points (``MIN_POINT_COVERAGE``, ``MIN_COVERAGE_GAIN``)."""
    base = point_coverage(grid, values, points, 0.0)
    if base >= MIN_POINT_COVERAGE:
        return 0.0
    coverage = {level: point_coverage(grid, values, points, level * grid.voxel)
                for level in COVERAGE_LEVELS}
    best = max(COVERAGE_LEVELS, key=lambda level: (coverage[level], -level))
    if coverage[best] < base + MIN_COVERAGE_GAIN:
        return 0.0
    log.info("the zero level passes near %.0f%% of the points, the %.1f-voxel level near %.0f%%: "
             "meshing that level", 100 * base, best, 100 * coverage[best])
    return best
