"""Stray points left out before encoding: those far from the cloud's main body.

Scanners, photogrammetry and depth sensors return points that belong to no surface: a far
glitch, a speck of dust, a reflection. One such point moves the bounding box the model frame is
fitted to (``surfr.core.features.Normalisation``), so the whole object shrinks in the grid, and a
floating clump meshes as a blob.

The rule (``PrepareOptions``), in units of the cloud's own spacing ``s`` (the median distance
from a point to its ``spacing_neighbour``-th nearest one, on a ``hashed_sample`` of at most
``outlier_sample`` distinct points): sample points whose neighbour lies farther than
``isolation_spacings``·s are isolated; the others are linked to those of their
``spacing_neighbour`` nearest within ``link_spacings``·s, and the linked pieces holding at least
``min_body_share`` of them (and always the largest) are the body. A point is kept when it lies
within ``keep_spacings``·s of a body sample point (duplicates of a body point, points between
the samples of a large cloud, the sparse tip of a part). The thresholds are far above what
genuine scans show, because removing even a few genuine points of a sparse scan can cost a thin
part; so strays near the surface stay (they mesh as bumps, or as small pieces the clean-up
drops). Measured in docs/results.md, "Stray points".
"""
from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from surfr.core.features import bounds
from surfr.core.sampling import hashed_sample
from surfr.options import DEFAULT_PREPARE, PrepareOptions

MAX_CUBE_TABLE = 2 ** 24
"""Cubes in ``within``'s table (16 MB): a body spread over more of them (no real scan's: ~10⁵ at
20k samples) has every point searched instead."""
WITHIN_CHUNK = 1 << 20
"""Points whose cubes are looked up at a time."""


def find_outliers(points: np.ndarray, options: PrepareOptions = DEFAULT_PREPARE,
                  workers: int = 1) -> np.ndarray:
    """Boolean [P]: the points of ``points`` [P, 3] (any frame) far from the cloud's main body
    (module docstring); all False with ``options.remove_outliers`` off. ``workers``: threads of
    the neighbour searches."""
    points = np.asarray(points, dtype=np.float64)
    none = np.zeros(len(points), dtype=bool)
    if not options.remove_outliers:
        return none
    sample = np.unique(points[hashed_sample(points, options.outlier_sample)], axis=0)
    if len(sample) <= options.spacing_neighbour + 1:
        return none  # (nearly) all points repeat a few: no spacing to measure
    body, spacing = body_of_sample(sample, options, workers)
    return ~within(points, sample[body], options.keep_spacings * spacing, workers)


def within(points: np.ndarray, near: np.ndarray, reach: float, workers: int = 1) -> np.ndarray:
    """Boolean [P]: whether each of ``points`` lies within ``reach`` of some point of ``near``.

    A point sharing a cube of side reach/√3 with a ``near`` point is within reach of it: a
    boolean table of the cubes over ``near``'s bounding box (up to ``MAX_CUBE_TABLE`` cubes)
    settles ~90 % of a big cloud's points without a neighbour search; the rest are searched."""
    inside = np.zeros(len(points), dtype=bool)
    side = reach / np.sqrt(3.0)
    lo, hi = bounds(near)
    shape = np.floor((hi - lo) / side).astype(np.int64) + 1
    if int(np.prod(shape)) <= MAX_CUBE_TABLE:
        table = np.zeros(int(np.prod(shape)), dtype=bool)
        table[cube_of(near, lo, side, shape)[0]] = True
        for begin in range(0, len(points), WITHIN_CHUNK):  # bounded temporaries on a survey
            cube, in_box = cube_of(points[begin:begin + WITHIN_CHUNK], lo, side, shape)
            inside[begin:begin + WITHIN_CHUNK] = in_box & table[cube]
    rest = np.flatnonzero(~inside)
    if len(rest):
        distance, _ = cKDTree(near).query(points[rest], 1, distance_upper_bound=reach,
                                          workers=workers)
        inside[rest] = distance <= reach
    return inside


def cube_of(points: np.ndarray, lo: np.ndarray, side: float,
            shape: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The flat index [P] of each point's cube of ``side`` in the table of ``shape`` cubes from
    ``lo`` (clipped into the table), and whether the point lies in the table's box at all;
    computed column by column (no [P, 3] temporaries)."""
    flat = np.zeros(len(points), dtype=np.int64)
    in_box = np.ones(len(points), dtype=bool)
    for axis in range(3):
        index = np.floor((points[:, axis] - lo[axis]) / side)
        in_box &= (index >= 0) & (index < shape[axis])
        flat *= int(shape[axis])
        flat += np.clip(index, 0, shape[axis] - 1).astype(np.int64)
    return flat, in_box


def body_of_sample(sample: np.ndarray, options: PrepareOptions = DEFAULT_PREPARE,
                   workers: int = 1) -> tuple[np.ndarray, float]:
    """Boolean [S]: which of the distinct ``sample`` points [S, 3] form the body, and their
    spacing (in the points' units)."""
    k = options.spacing_neighbour
    distance, index = cKDTree(sample).query(sample, k + 1, workers=workers)
    spacing = float(np.median(distance[:, k]))
    linked = distance[:, k] <= options.isolation_spacings * spacing
    rows = np.repeat(np.arange(len(sample)), k)
    cols = index[:, 1:].reshape(-1)
    edge = ((distance[:, 1:].reshape(-1) <= options.link_spacings * spacing)
            & linked[rows] & linked[cols])
    graph = coo_matrix((np.ones(int(edge.sum()), dtype=np.int8), (rows[edge], cols[edge])),
                       shape=(len(sample), len(sample)))
    _, labels = connected_components(graph, directed=False)
    sizes = np.bincount(labels[linked], minlength=labels.max() + 1)
    pieces = (sizes >= options.min_body_share * linked.sum()) | (sizes == sizes.max())
    return pieces[labels] & linked, spacing
